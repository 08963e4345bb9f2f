"""Dense settled bed on the CPU: dem_warp on 1 and 2 devices against LIGGGHTS on 1 and 2 ranks.

The settle of issue 14: 10,000 spheres (d 2 mm, rho 2500) from a jittered lattice (this file's
generator) in a box with 5 walls (x-, x+, y-, y+, z-), Hertz with the Tsuji dashpot, e 0.5,
mu 0.5 with tangential history (Mindlin spring capped by Coulomb), Y 1e7, nu 0.3, dt 1e-5 s,
25,000 steps (0.25 s: the lattice lands and comes to rest). LIGGGHTS (`pair_style gran model
hertz tangential history`, `fix wall/gran` on the same five planes) reads the same positions
from a data file.

Each code settles the lattice (timed: the whole settle, compilation excluded for dem_warp), then
runs a window of `--window` steps on the settled bed (timed: the dense bed users spend their
time on). dem_warp settles once on 2 devices; its 1- and 2-device windows start from that
settled state (positions, velocities, spins and contact springs), interleaved `--repeats`
times. The beds are compared by contacts per particle (pair overlaps / N x 2) and the mean
centre height, both measured on the final positions by the same NumPy function.
Without LIGGGHTS installed the ratios use the figures quoted in issue 14. dem_warp runs both ways
of finding contacts: the every-step grid (`dem_warp`, the method's baseline) and contact
candidates with a skin (`dem_warp list`, neighbor.list = "skin", --skin of the diameter; its own
settle too), with the list's rebuild interval and candidates per particle; and the list with each
pair evaluated by both rows (`dem_warp list full`, neighbor.newton = false: windows only), the A/B
of the half list (dem_warp/half_list.py) on the same bed in the same run.

    python bench/dense_bed.py [--n 20,20,25] [--window 2000] [--skin 0.1] [--save-settled] [--quick]
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import beds as B
import common as C

dw = C.dw

#: Issue 14, LIGGGHTS 3.8 on this 2-core machine, 10k spheres, the whole 25,000-step settle.
QUOTED = {1: 6.6e6, 2: 1.23e7}
#: The beds agree when contacts per particle differ by less than this fraction and the mean
#: centre height by less than HEIGHT_TOL: two codes settling a random packing from the same
#: lattice end in different packings (the dynamics is chaotic), and the spread of loose random
#: packings with mu = 0.5 (solid fraction 0.55-0.60) is ~5 % in height and ~10 % in contacts.
CONTACT_TOL = 0.10
HEIGHT_TOL = 0.05


# ---- LIGGGHTS --------------------------------------------------------------------------------
def liggghts_binary() -> str | None:
    for name in ("liggghts", "lmp_auto", "lmp"):
        path = shutil.which(name)
        if path:
            return path
    return None


LIGGGHTS_MODEL = """neighbor {skin} bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype {E}
fix m2 all property/global poissonsRatio peratomtype {nu}
fix m3 all property/global coefficientRestitution peratomtypepair 1 {e}
fix m4 all property/global coefficientFriction peratomtypepair 1 {mu}
pair_style gran model hertz tangential history
pair_coeff * *
timestep {dt}
fix gravi all gravity 9.81 vector 0.0 0.0 -1.0
fix wx0 all wall/gran model hertz tangential history primitive type 1 xplane 0.0
fix wx1 all wall/gran model hertz tangential history primitive type 1 xplane {x1}
fix wy0 all wall/gran model hertz tangential history primitive type 1 yplane 0.0
fix wy1 all wall/gran model hertz tangential history primitive type 1 yplane {y1}
fix wz0 all wall/gran model hertz tangential history primitive type 1 zplane 0.0
fix integr all nve/sphere
thermo 5000
thermo_modify lost ignore norm no
"""
#: the settle from the lattice; it leaves the settled bed as a restart file and a dump
LIGGGHTS_SETTLE = """# issue 14 settle (written by bench/dense_bed.py)
atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
units si
read_data {data}
""" + LIGGGHTS_MODEL + """run {steps}
write_restart {restart}
write_dump all custom {dump} id x y z radius modify sort id
"""
#: a window on the settled bed (positions, velocities, spins and contact history from the restart)
LIGGGHTS_WINDOW = """# issue 14 window on the settled bed (written by bench/dense_bed.py)
atom_modify map array
read_restart {restart}
newton off
communicate single vel yes
""" + LIGGGHTS_MODEL + """run {steps}
"""


def liggghts_call(binary: str, ranks: int, text: str, name: str, work: Path) -> float:
    """Run one LIGGGHTS input on `ranks` MPI ranks; the loop time it reports (s)."""
    script, log = work / f"in.{name}", work / f"log.{name}"
    script.write_text(text)
    cmd = [binary, "-in", str(script), "-log", str(log), "-echo", "none", "-screen", "none"]
    if ranks > 1:
        root = ["--allow-run-as-root"] if os.geteuid() == 0 else []
        # LIGGGHTS is built against OpenMPI: use its launcher, not another MPI's mpirun on PATH
        mpirun = shutil.which("mpirun.openmpi") or "mpirun"
        cmd = [mpirun, *root, "--oversubscribe", "-np", str(ranks)] + cmd
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=work, env=env)
    out = log.read_text() if log.exists() else ""
    loops = [float(t) for t in re.findall(r"Loop time of ([0-9.eE+-]+) on", out)]
    if done.returncode != 0 or len(loops) != 1:
        raise RuntimeError(f"LIGGGHTS {name} on {ranks} rank(s) failed (rc {done.returncode}, {len(loops)} loop times): "
                           f"{(done.stdout + done.stderr)[-1500:]}\n{out[-1500:]}")
    return loops[0]


class Liggghts:
    """LIGGGHTS on the same particles in the box [0, upper] with the same five walls: settles (np 1
    and 2) and windows on the np-1 settled bed."""

    def __init__(self, binary: str, upper, positions: np.ndarray, work: Path):
        self.binary, self.work = binary, work
        self.data = work / "lattice.data"
        lines = ["issue 14 lattice (bench/dense_bed.py)", "", f"{len(positions)} atoms", "1 atom types", "",
                 f"0.0 {upper[0]} xlo xhi", f"0.0 {upper[1]} ylo yhi", f"0.0 {upper[2]} zlo zhi", "", "Atoms", ""]
        lines += [f"{k + 1} 1 {2 * B.RADIUS} {B.DENSITY} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for k, p in enumerate(positions)]
        self.data.write_text("\n".join(lines) + "\n")
        self.model = dict(skin=0.5 * B.RADIUS, E=B.YOUNGS, nu=B.POISSON, e=B.RESTITUTION, mu=B.FRICTION, dt=B.DT,
                          x1=upper[0], y1=upper[1])

    def settle(self, ranks: int, steps: int) -> dict:
        restart, dump = self.work / f"settled_np{ranks}.restart", self.work / f"settled_np{ranks}.dump"
        t = liggghts_call(self.binary, ranks, LIGGGHTS_SETTLE.format(data=self.data, steps=steps, restart=restart,
                                                                      dump=dump, **self.model), f"settle_np{ranks}",
                          self.work)
        bed = np.loadtxt(dump, skiprows=9, ndmin=2)
        return {"settle_s": t, "n_final": len(bed), "bed": B.metrics(bed[:, 1:4], bed[:, 4])}

    def window(self, ranks: int, steps: int) -> float:
        restart = self.work / "settled_np1.restart"
        return liggghts_call(self.binary, ranks, LIGGGHTS_WINDOW.format(restart=restart, steps=steps, **self.model),
                             f"window_np{ranks}", self.work)


def liggghts_version(binary: str) -> str:
    try:
        with tempfile.TemporaryDirectory() as tmp:  # it writes log.liggghts where it runs
            out = subprocess.run([binary, "-h"], capture_output=True, text=True, timeout=20, cwd=tmp).stdout
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    m = re.search(r"LIGGGHTS \(Version ([^)]*)\)", out) or re.search(r"(LIGGGHTS[^\n]*)", out)
    return m.group(1).strip() if m else "unknown"


# ---- dem_warp --------------------------------------------------------------------------------
def dem_scene(dims, n: int, devices: int, skin: float | None, newton: bool = True):
    """The settle's scene; skin: contact candidates with that skin (None: the every-step grid);
    newton: each listed pair evaluated once (false: by both rows, the full list)."""
    scene = B.scene(B.lattice_box(dims), n, devices)
    return scene if skin is None else scene.with_overrides(
        ["neighbor.list='skin'", f"neighbor.skin={skin}", f"neighbor.newton={str(newton).lower()}"])


def list_stats(sim, steps: int) -> dict:
    """Rebuild interval and candidates per particle of a list run (empty for the grid)."""
    if not sim.model.listed:
        return {}
    per = sim.stats["devices"]
    return {"rebuild_interval": steps / max(1, per[0]["rebuilds"]),
            "candidates_per_particle": float(np.mean([d["candidates_per_particle"] for d in per]))}


def dem_settle(dims, positions, devices: int, settle: int, warm: int, skin: float | None = None):
    """Settle the lattice on `devices` CPU devices; (snapshot, seconds of the steps after `warm`, list stats)."""
    scene = dem_scene(dims, len(positions), devices, skin)
    sim = dw.Simulation(scene, devices=["cpu"] * devices, initial=B.state(positions, True, scene.material.contact_slots))
    sim.step(warm)  # compiles every kernel variant
    t = C.timed_steps(sim, settle - warm, "cpu")
    snap = sim.gather()
    stats = list_stats(sim, settle)
    sim.close()
    return snap, t, stats


def dem_window(dims, snap: dict, devices: int, window: int, warm: int, skin: float | None = None,
               newton: bool = True) -> tuple:
    """(seconds, process CPU seconds, list stats) of `window` steps from the settled snapshot."""
    scene = dem_scene(dims, len(snap["id"]), devices, skin, newton)
    sim = dw.Simulation(scene, devices=["cpu"] * devices, initial=B.as_initial(snap))
    sim.step(warm)
    c0 = time.process_time()
    t = C.timed_steps(sim, window, "cpu")
    cpu = time.process_time() - c0
    stats = list_stats(sim, window + warm)
    sim.close()
    return t, cpu, stats


def relative(a: float, b: float) -> float:
    """a / b - 1; 0 when both are 0 (a bed still falling has no contacts in either code)."""
    return a / b - 1.0 if b else (0.0 if a == b else float("inf"))


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", default="", help="lattice counts nx,ny,nz (default 20,20,25: 10,000 spheres)")
    ap.add_argument("--settle", type=int, default=0, help="settle steps (default 25000)")
    ap.add_argument("--window", type=int, default=0, help="timed steps on the settled bed (default 2000)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of every window")
    ap.add_argument("--no-liggghts", action="store_true", help="skip LIGGGHTS even if installed")
    ap.add_argument("--skin", type=float, default=0.1, help="neighbor.skin of the list rows (fraction of d)")
    ap.add_argument("--save-settled", action="store_true",
                    help="replace results/dense_bed_settled.npz (the bed the GPU rows tile) with this settle's")
    args = ap.parse_args()
    if args.device != "cpu":
        raise SystemExit(f"--device {args.device}: this benchmark is the CPU comparison (gpu_dense.sh is the GPU one)")
    dims = tuple(int(s) for s in args.n.split(",")) if args.n else ((6, 6, 8) if args.quick else (20, 20, 25))
    settle = args.settle or (600 if args.quick else 25000)
    window = args.window or (50 if args.quick else 2000)
    repeats = 1 if args.quick else args.repeats
    warm = 5
    positions = B.lattice(dims)
    n = len(positions)
    binary = None if args.no_liggghts else liggghts_binary()
    res = C.Results(args, "dense_bed", dims=dims, n=n, settle_steps=settle, window_steps=window, dt=B.DT,
                    liggghts=liggghts_version(binary) if binary else None, quoted_liggghts=QUOTED,
                    tolerances={"contacts_per_particle": CONTACT_TOL, "mean_height": HEIGHT_TOL},
                    note="settle: the whole settle from the lattice (dem_warp: compilation excluded); window: "
                         "steps on the settled bed, best of the interleaved repeats; cores: CPU seconds / wall "
                         "seconds of the window (2 = both cores were free)")
    print(f"{n} spheres, settle {settle} steps, window {window} steps, LIGGGHTS: {binary or 'not installed'}")
    rows = {}
    with tempfile.TemporaryDirectory(prefix="dense_bed_") as tmp:
        lig = Liggghts(binary, B.lattice_box(dims), positions, Path(tmp)) if binary else None
        if lig:
            for ranks in (1, 2):
                out = lig.settle(ranks, settle)
                rows[("liggghts", ranks)] = {"code": "liggghts", "procs": ranks, "settle_pss": n * settle / out["settle_s"],
                                            **out, "window_s_all": [], "cores_all": []}
        snap, t_settle, _ = dem_settle(dims, positions, 2, settle, warm)
        bed = B.metrics(snap["position"], snap["radius"])
        if args.save_settled and not args.quick and dims == (20, 20, 25) and settle >= 25000:  # the whole settle
            B.save_settled(snap, B.lattice_box(dims))  # the bed throughput.py and gpu_dense.sh tile
        list_snap, t_list, settle_list = dem_settle(dims, positions, 2, settle, warm, args.skin)
        for code, skin, newton in (("dem_warp", None, True), ("dem_warp list", args.skin, True),
                                   ("dem_warp list full", args.skin, False)):
            for k in (1, 2):
                rows[(code, k)] = {"code": code, "procs": k, "n_final": len(snap["id"]), "window_s_all": [],
                                   "cores_all": [], "skin": skin, "newton": newton}
        rows[("dem_warp", 2)].update(settle_s=t_settle, settle_pss=n * (settle - warm) / t_settle, bed=bed)
        rows[("dem_warp list", 2)].update(settle_s=t_list, settle_pss=n * (settle - warm) / t_list,
                                          bed=B.metrics(list_snap["position"], list_snap["radius"]), settle_list=settle_list)
        for _ in range(repeats):
            for (code, k), row in rows.items():
                if code == "liggghts":
                    c0, t0 = children_cpu(), time.perf_counter()
                    t = lig.window(k, window)
                    cores = (children_cpu() - c0) / (time.perf_counter() - t0)  # the process, start-up included
                else:
                    t, cpu, stats = dem_window(dims, snap, k, window, warm, row["skin"], row["newton"])
                    cores = cpu / t
                    row.update(stats)
                row["window_s_all"].append(t)
                row["cores_all"].append(cores)
    for row in rows.values():
        best = min(row["window_s_all"])
        row.update(window_s=best, window_pss=n * window / best, spread=(max(row["window_s_all"]) - best) / best,
                   cores=row["cores_all"][row["window_s_all"].index(best)])
        res.add(row)
    dem = {k: r for (c, k), r in rows.items() if c == "dem_warp"}
    lst = {k: r for (c, k), r in rows.items() if c == "dem_warp list"}
    full = {k: r for (c, k), r in rows.items() if c == "dem_warp list full"}
    peer = {k: r for (c, k), r in rows.items() if c == "liggghts"}
    summary = {"speedup_2_vs_1": dem[2]["window_pss"] / dem[1]["window_pss"],
               "list_speedup_2_vs_1": lst[2]["window_pss"] / lst[1]["window_pss"]}
    for k in (1, 2):
        summary[f"list_vs_grid_window_{k}dev"] = lst[k]["window_pss"] / dem[k]["window_pss"]
        summary[f"newton_vs_full_list_window_{k}dev"] = lst[k]["window_pss"] / full[k]["window_pss"]
        summary[f"list_ratio_window_vs_quoted_np{k}"] = lst[k]["window_pss"] / QUOTED[k]
        if k in peer:
            summary[f"list_ratio_window_vs_liggghts_np{k}"] = lst[k]["window_pss"] / peer[k]["window_pss"]
    summary["list_ratio_settle_2dev_vs_quoted_np2"] = lst[2]["settle_pss"] / QUOTED[2]
    summary["list_rebuild_interval_window"] = lst[1].get("rebuild_interval")
    summary["list_rebuild_interval_settle"] = rows[("dem_warp list", 2)]["settle_list"].get("rebuild_interval")
    summary["list_candidates_per_particle"] = lst[1].get("candidates_per_particle")
    if peer:
        summary["liggghts_speedup_2_vs_1"] = peer[2]["window_pss"] / peer[1]["window_pss"]
    for k in (1, 2):
        if k in peer:
            summary[f"ratio_window_vs_liggghts_np{k}"] = dem[k]["window_pss"] / peer[k]["window_pss"]
        summary[f"ratio_window_vs_quoted_np{k}"] = dem[k]["window_pss"] / QUOTED[k]
    summary["ratio_settle_2dev_vs_quoted_np2"] = dem[2]["settle_pss"] / QUOTED[2]
    if peer:
        summary["ratio_settle_2dev_vs_liggghts_np2"] = dem[2]["settle_pss"] / peer[2]["settle_pss"]
        pb = peer[1]["bed"]
        summary["contacts_rel_diff"] = relative(bed["contacts_per_particle"], pb["contacts_per_particle"])
        summary["height_rel_diff"] = relative(bed["mean_height"], pb["mean_height"])
        summary["beds_agree"] = bool(abs(summary["contacts_rel_diff"]) < CONTACT_TOL
                                     and abs(summary["height_rel_diff"]) < HEIGHT_TOL)
    res.doc["summary"] = summary
    table_rows = list(rows.values())
    for r in table_rows:
        r["settle Mps/s"] = r["settle_pss"] / 1e6 if "settle_pss" in r else ""
        r["window Mps/s"] = r["window_pss"] / 1e6
        r["spread %"] = 100 * r["spread"]
        b = r.get("bed")
        if b:
            r["contacts/particle"] = b["contacts_per_particle"]
            r["mean z mm"] = b["mean_height"] * 1e3
        r["rebuild every"] = r.get("rebuild_interval", "")
        r["cand/p"] = r.get("candidates_per_particle", "")
    res.doc["table"] = C.table(table_rows, ["code", "procs", "settle Mps/s", "window Mps/s", "spread %", "cores",
                                            "contacts/particle", "mean z mm", "n_final", "rebuild every", "cand/p"],
                               f"dense bed, {n} spheres, {settle} + {window} steps, {res.doc['machine']['cpu']}")
    for k, v in summary.items():
        print(f"{k:36s} {v:.3f}" if isinstance(v, float) else f"{k:36s} {v}")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
