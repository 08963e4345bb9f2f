"""Particle-steps per second against N: dem_warp against Warp's own DEM example, one process.

The Warp example (warp/examples/core/example_dem.py) is timed with its own kernels
(`apply_forces`, `integrate`), its HashGrid rebuilt every step, two ways:
- `warp_example` (the baseline of every ratio): at its interaction range, a HashGrid of side
  d = 2 r queried at 2 r + its 0.0075 cohesion band (the example's apply_forces with the query
  radius as an argument; nothing else changed), the hash sized to the scene so cells do not alias;
- `warp_example_5r`: as shipped, cell 5 r, query 5 r (about 420 candidates per particle).
Two scenes (--scenes):
- `bed` (the headline): a settled dense bed, copies of dense_bed.py's settled 10k bed side by side
  (beds.py; 5-6 contacts per particle), Hertz, e 0.5, Y 1e7, dt 1e-5 s, 5 walls, at rest. The
  example runs the same positions scaled to its radius (x 100) with its y up.
- `lattice`: the example's own jittered 2r lattice falling at 15 m/s (0.1-2 contacts per particle);
  dem_warp runs the same particles (positions, radius, mass, k, gravity, floor, dt), hooke.
Three dem_warp variants: frictionless (no spin), with Coulomb friction mu = 0.5 (spin + torque),
which is the like-for-like one (the example has friction too: viscous k_f = 1 capped by
k_mu |F_n|, and no spin), and with tangential history (12 contact slots per particle); each
with the every-step grid (the method's baseline) and with contact candidates (`_list`,
neighbor.list = "skin", --skin of the largest diameter, each pair evaluated once; `_list_full`,
neighbor.newton = false, by both rows; --neighbor picks which), with the rebuild interval and
candidates per particle of the timed steps.

Also: a per-phase breakdown of one dem_warp step (synchronised after each phase), the radix sort
alone, the device's measured copy bandwidth, the bytes a step moves per particle and the floor
that bandwidth implies.

    python bench/throughput.py [--device cuda:0] [--scenes bed,lattice] [--sizes N,...] [--neighbor every_step,skin]
                               [--skin 0.1] [--quick]
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import warp as wp

import beds as B
import common as C
from dem_warp.io.observables import contact_pairs

dw = C.dw

# ---- Warp's example -------------------------------------------------------------------------
try:  # the CPU machine's wheel has the examples; the GPU machine's copy of Warp does not
    if os.environ.get("BENCH_VENDORED_EXAMPLE"):
        raise ImportError("vendored copy requested")
    from warp.examples.core import example_dem as _ex

    EX_APPLY, EX_INTEGRATE, EX_SOURCE = _ex.apply_forces, _ex.integrate, "warp.examples.core.example_dem"
except Exception:  # noqa: BLE001
    _ex = None
    EX_SOURCE = "bench/throughput.py: verbatim copy of warp 1.19 examples/core/example_dem.py kernels"

#: each --neighbor mode: (row label suffix, neighbor.list, neighbor.newton)
MODES = {"every_step": ("", "every_step", True), "skin": ("_list", "skin", True),
         "skin_full": ("_list_full", "skin", False)}


@wp.func
def contact_force(n: wp.vec3, v: wp.vec3, c: float, k_n: float, k_d: float, k_f: float, k_mu: float):
    vn = wp.dot(n, v)
    jn = c * k_n
    jd = min(vn, 0.0) * k_d
    fn = jn + jd
    vt = v - n * vn
    vs = wp.length(vt)
    if vs > 0.0:
        vt = vt / vs
    ft = wp.min(vs * k_f, k_mu * wp.abs(fn))
    return -n * fn - vt * ft


@wp.kernel
def EX_APPLY_RANGE(grid: wp.uint64, particle_x: wp.array[wp.vec3], particle_v: wp.array[wp.vec3],
                   particle_f: wp.array[wp.vec3], radius: float, query: float, k_contact: float, k_damp: float,
                   k_friction: float, k_mu: float):
    """The example's apply_forces with the query radius an argument (there: radius * 5.0)."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    x = particle_x[i]
    v = particle_v[i]
    f = wp.vec3()
    n = wp.vec3(0.0, 1.0, 0.0)
    c = wp.dot(n, x)
    cohesion_ground = 0.02
    cohesion_particle = 0.0075
    if c < cohesion_ground:
        f = f + contact_force(n, v, c, k_contact, k_damp, 100.0, 0.5)
    neighbors = wp.hash_grid_query(grid, x, query)
    for index in neighbors:
        if index != i:
            n = x - particle_x[index]
            d = wp.length(n)
            err = d - radius * 2.0
            if err <= cohesion_particle:
                n = n / d
                vrel = v - particle_v[index]
                f = f + contact_force(n, vrel, err, k_contact, k_damp, k_friction, k_mu)
    particle_f[i] = f


if _ex is None:

    @wp.kernel
    def EX_APPLY(grid: wp.uint64, particle_x: wp.array[wp.vec3], particle_v: wp.array[wp.vec3],
                 particle_f: wp.array[wp.vec3], radius: float, k_contact: float, k_damp: float,
                 k_friction: float, k_mu: float):
        tid = wp.tid()
        i = wp.hash_grid_point_id(grid, tid)
        x = particle_x[i]
        v = particle_v[i]
        f = wp.vec3()
        n = wp.vec3(0.0, 1.0, 0.0)
        c = wp.dot(n, x)
        cohesion_ground = 0.02
        cohesion_particle = 0.0075
        if c < cohesion_ground:
            f = f + contact_force(n, v, c, k_contact, k_damp, 100.0, 0.5)
        neighbors = wp.hash_grid_query(grid, x, radius * 5.0)
        for index in neighbors:
            if index != i:
                n = x - particle_x[index]
                d = wp.length(n)
                err = d - radius * 2.0
                if err <= cohesion_particle:
                    n = n / d
                    vrel = v - particle_v[index]
                    f = f + contact_force(n, vrel, err, k_contact, k_damp, k_friction, k_mu)
        particle_f[i] = f

    @wp.kernel
    def EX_INTEGRATE(x: wp.array[wp.vec3], v: wp.array[wp.vec3], f: wp.array[wp.vec3], gravity: wp.vec3,
                     dt: float, inv_mass: float):
        tid = wp.tid()
        v_new = v[tid] + f[tid] * inv_mass * dt + gravity * dt
        x_new = x[tid] + v_new * dt
        v[tid] = v_new
        x[tid] = x_new


EX = dict(radius=0.1, k_contact=8000.0, k_damp=2.0, k_friction=1.0, k_mu=100000.0, inv_mass=64.0,
          dt=1.0 / 60.0 / 64.0, gravity=(0.0, -9.8, 0.0), velocity=(0.0, 0.0, 15.0), lower=(0.0, 0.5, 0.0))

DIMS = {16384: (16, 64, 16), 65536: (32, 64, 32), 262144: (64, 64, 64), 1048576: (64, 256, 64),
        4194304: (128, 256, 128)}


def example_points(dim_x, dim_y, dim_z, lower=EX["lower"], radius=EX["radius"], jitter=0.1):
    """Example.particle_grid, verbatim."""
    rng = np.random.default_rng(42)
    points = np.meshgrid(np.linspace(0, dim_x, dim_x), np.linspace(0, dim_y, dim_y), np.linspace(0, dim_z, dim_z))
    points_t = np.array((points[0], points[1], points[2])).T * radius * 2.0 + np.array(lower)
    points_t = points_t + rng.random(size=points_t.shape) * radius * jitter
    return points_t.reshape((-1, 3))


COHESION = 0.0075  # the example's cohesion_particle: pairs interact up to a gap of this


class WarpExample:
    """The example's step on given points: `at_range` queries 2 r + COHESION in a hash of side 2 r
    (sized to the points' extent, at most 1024 cells an axis, so cells do not alias); otherwise
    as shipped: HashGrid(128, 128, 128), cell 5 r, query 5 r."""

    def __init__(self, points, velocity, device, at_range: bool):
        self.device, self.at_range = device, at_range
        self.x = wp.array(points, dtype=wp.vec3, device=device)
        self.v = wp.array(velocity, dtype=wp.vec3, device=device)
        self.f = wp.zeros_like(self.v)
        r = EX["radius"]
        self.cell = 2.0 * r if at_range else 5.0 * r
        if at_range:
            extent = points.max(axis=0) - points.min(axis=0)
            dims = [int(min(1024, np.ceil(e / self.cell) + 3)) for e in extent]
        else:
            dims = [128, 128, 128]
        self.grid = wp.HashGrid(*dims, device=device)
        self.n = len(points)
        self.times = {"grid": 0.0, "force": 0.0, "integrate": 0.0}

    def step(self, phases=False):
        e, d = EX, self.device
        t0 = time.perf_counter()
        self.grid.build(self.x, self.cell)
        if phases:
            C.sync(d)
            t1 = time.perf_counter()
        if self.at_range:
            wp.launch(EX_APPLY_RANGE, dim=self.n, inputs=[self.grid.id, self.x, self.v, self.f, e["radius"],
                                                          2.0 * e["radius"] + COHESION, e["k_contact"], e["k_damp"],
                                                          e["k_friction"], e["k_mu"]], device=d)
        else:
            wp.launch(EX_APPLY, dim=self.n, inputs=[self.grid.id, self.x, self.v, self.f, e["radius"], e["k_contact"],
                                                    e["k_damp"], e["k_friction"], e["k_mu"]], device=d)
        if phases:
            C.sync(d)
            t2 = time.perf_counter()
        wp.launch(EX_INTEGRATE, dim=self.n, inputs=[self.x, self.v, self.f, e["gravity"], e["dt"], e["inv_mass"]],
                  device=d)
        if phases:
            C.sync(d)
            t3 = time.perf_counter()
            self.times["grid"] += t1 - t0
            self.times["force"] += t2 - t1
            self.times["integrate"] += t3 - t2


def example_restitution() -> float:
    """e of the example's dashpot (k_d = 2 on m* = m/2, k = 8000): exp(-pi z / sqrt(1 - z^2))."""
    m_eff = 0.5 / EX["inv_mass"]
    z = EX["k_damp"] / (2.0 * math.sqrt(EX["k_contact"] * m_eff))
    return math.exp(-math.pi * z / math.sqrt(1.0 - z * z))


def lattice_scene(dims, points, friction: float, tangential: str = "viscous"):
    r = EX["radius"]
    hi = points.max(axis=0)
    m = 1.0 / EX["inv_mass"]
    upper = [float(hi[0] + 1.0), float(hi[1] + 1.0), float(hi[2] + 4.0)]
    d = {
        "simulation": {"dt": EX["dt"], "gravity": list(EX["gravity"]), "steps": 1},
        "domain": {"lower": [-1.0, 0.0, -1.0], "upper": upper, "walls": ["y-"]},
        "material": {"model": "hooke", "density": m / (4.0 / 3.0 * math.pi * r**3), "stiffness": EX["k_contact"],
                     "restitution": example_restitution(), "friction": friction, "tangential": tangential},
        # the block only fixes N, the radius and the id width; the positions are the example's
        "particles": [{"kind": "lattice", "radius": r, "lower": [0.0, 0.5, 0.0], "upper": upper,
                       "count": list(dims), "spacing": 2 * r}],
    }
    scene = dw.Scene.from_dict(d)
    n = len(points)
    initial = {"x": points.astype(np.float32), "v": np.tile(np.float32(EX["velocity"]), (n, 1)),
               "id": np.arange(n, dtype=np.int32), "radius": np.full(n, r, np.float32)}
    if friction > 0:
        initial["omega"] = np.zeros((n, 3), np.float32)
    slots = scene.material.contact_slots
    if tangential == "history":
        initial["hist_id"] = np.full((n, slots), -1, np.int32)
        initial["hist_xi"] = np.zeros((n, slots, 3), np.float32)
    return scene, initial


def bytes_per_particle(key_bits: int, friction: bool, slots: int = 0) -> dict:
    """DRAM bytes one dem_warp step must move per particle, if every neighbour read hits cache.

    keys: read x, id; write key, order.  sort: CUB onesweep LSD, 8-bit digits: a histogram pass
    reading the keys, then per pass read + write (int64 key, int32 value).  gather: read order,
    read + write the carried fields (history: + slots x (partner int32 + spring vec3)).
    contact: read own x, v, r (+omega), key; write f (+torque); history: read the slots, write
    the next step's slots.  integrate: read x, v, f, r (+omega, torque); write x, v (+omega).
    """
    hist = slots * (4 + 12)
    carried = 32 + (12 if friction else 0) + hist
    passes = math.ceil((key_bits + 1) / 8)
    b = {
        "keys": 12 + 4 + 8 + 4,
        "sort": 8 + passes * 2 * (8 + 4),
        "gather": 4 + 2 * carried,
        "contact": 12 + 12 + 4 + 8 + 12 + (24 if friction else 0) + 2 * hist,
        "integrate": 12 + 12 + 12 + 4 + 24 + (12 + 12 + 12 if friction else 0),
    }
    b["total"] = sum(b.values())
    b["sort_passes"] = passes
    b["history"] = 4 * hist  # of the total: the slots gathered (read + write) and read + written by contact
    return b


def bytes_per_particle_list(friction: bool, candidates: float, history: bool, rebuild: dict, interval: float) -> dict:
    """The same for a step from the contact candidates (neighbour.py), between rebuilds: the force
    kernel reads own x, v, r (+omega), the count and `candidates` entries (int32; history: + the
    spring vec3, read and written) and writes f (+torque); integrate also reads x_build. A rebuild
    (the grid's keys, sort, gather, then the list: its entries and x_build written) is amortised
    over the rebuild interval."""
    hist = 24 * candidates if history else 0.0
    b = {
        "contact": 12 + 12 + 4 + (12 if friction else 0) + 4 + 4 * candidates + hist + 12 + (12 if friction else 0),
        "integrate": 12 + 12 + 12 + 4 + 24 + (12 + 12 + 12 if friction else 0) + 12,
        "rebuild": (rebuild["keys"] + rebuild["sort"] + rebuild["gather"] + 4 * candidates + hist / 2 + 12) / interval,
    }
    b["total"] = sum(b.values())
    b["history"] = hist
    return b


def choose_steps(step_fn, device, target_s, lo=3, hi=200):
    C.sync(device)
    t0 = time.perf_counter()
    step_fn(1)
    C.sync(device)
    one = time.perf_counter() - t0
    return int(min(hi, max(lo, target_s / max(one, 1e-6))))


def time_dem(sim, device, target_s):
    sim.step(2)  # compile + first grows
    n = choose_steps(sim.step, device, target_s)
    return C.timed_steps(sim, n, device) / n, n


def dem_phases(sim, device, steps, interval: float = 1.0):
    """Per-phase time of a one-device step, synchronised after each phase. With contact
    candidates "grid" is a rebuild (grid and list) over the rebuild interval of the timed run."""
    d = sim.devices[0]
    t = {"grid": 0.0, "force": 0.0, "integrate": 0.0}
    listed = sim.model.listed
    rebuild = (lambda: (d.pack_springs(), d.build_grid(), d.build_list())) if listed else d.build_grid
    for _ in range(steps):
        with d.scoped():
            for name, fn in (("grid", rebuild), ("force", d.compute_forces), ("integrate", d.integrate)):
                C.sync(device)
                t0 = time.perf_counter()
                fn()
                C.sync(device)
                t[name] += time.perf_counter() - t0
    # the radix sort alone, on a copy of this device's keys
    n = d.n
    keys, order = wp.clone(d.keys), wp.clone(d.order)
    end_bit = sim.model.grid.key_bits + 1
    wp.utils.radix_sort_pairs(keys, order, n, end_bit=end_bit)
    C.sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        wp.utils.radix_sort_pairs(keys, order, n, end_bit=end_bit)
    C.sync(device)
    t["sort (in grid)"] = time.perf_counter() - t0
    t["grid"] /= interval
    return {k: v / steps for k, v in t.items()}


def default_sizes(scene: str, cuda: bool, quick: bool) -> list:
    if scene == "bed":
        return [10000] if quick else ([1000000, 4000000] if cuda else [20000, 60000])
    return [16384] if quick else ([65536, 262144, 1048576, 4194304] if cuda else [16384, 65536])


def build_case(scene: str, n: int) -> dict:
    """Points and velocities for the example, and a maker of dem_warp's (scene, initial)."""
    if scene == "bed":
        tx, ty = B.tiles_for(n)
        pos, upper = B.tiled(tx, ty)
        n_real = len(pos)
        ex_points = pos[:, [0, 2, 1]] * (EX["radius"] / B.RADIUS)  # the example's y is up; its radius
        ex_velocity = np.zeros_like(ex_points)

        def dem(mu, tangential):
            sc = B.scene(upper, n_real, 1, friction=mu, tangential=tangential)
            return sc, B.state(pos, mu > 0, sc.material.contact_slots if tangential == "history" else 0)

        return {"N": n_real, "ex_points": ex_points, "ex_velocity": ex_velocity, "dem": dem, "tiles": [tx, ty],
                "contacts_per_particle": B.tiled_contacts_per_particle(tx, ty)}
    dims = DIMS.get(n) or C.lattice_dims(n, (1, 2, 1))
    points = example_points(*dims)
    cpp = 2.0 * len(contact_pairs(points, np.full(len(points), EX["radius"]))[0]) / len(points) if len(points) <= 300000 \
        else None
    return {"N": len(points), "ex_points": points, "ex_velocity": np.tile(EX["velocity"], (len(points), 1)),
            "dem": lambda mu, tangential: lattice_scene(dims, points, mu, tangential), "contacts_per_particle": cpp}


def time_example(case, device, target, at_range: bool) -> dict:
    ex = WarpExample(case["ex_points"], case["ex_velocity"], device, at_range)
    ex.step()  # compiles
    steps = choose_steps(lambda k: [ex.step() for _ in range(k)], device, target)
    C.sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        ex.step()
    C.sync(device)
    t_ex = (time.perf_counter() - t0) / steps
    ph_steps = max(2, min(steps, 10))
    for _ in range(ph_steps):
        ex.step(phases=True)
    return {"steps": steps, "s_per_step": t_ex, "phases_s": {k: v / ph_steps for k, v in ex.times.items()}}


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="", help="comma-separated N for every scene (default: by device and scene)")
    ap.add_argument("--scenes", default="bed,lattice", help="comma-separated: bed (settled dense bed), lattice")
    ap.add_argument("--neighbor", default="every_step,skin", help="comma-separated neighbor.list modes to time "
                    "(every_step, skin; skin_full: the list with neighbor.newton = false)")
    ap.add_argument("--skin", type=float, default=0.1, help="neighbor.skin of the skin rows (fraction of d)")
    args = ap.parse_args()
    unknown = set(args.neighbor.split(",")) - set(MODES)
    if unknown:
        ap.error(f"--neighbor {args.neighbor}: {', '.join(sorted(unknown))} not one of {', '.join(MODES)}")
    wp.init()
    cuda = wp.get_device(args.device).is_cuda
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        if s not in ("bed", "lattice"):
            raise SystemExit(f"--scenes {args.scenes}: {s!r} is not one of bed, lattice")
    target = 0.1 if args.quick else (0.4 if cuda else 1.5)
    bw = C.measure_copy_bandwidth(args.device, (1 << 28) if cuda else (1 << 26))
    name = "throughput" if sorted(scenes) == ["bed", "lattice"] else "throughput_" + "_".join(scenes)
    res = C.Results(args, name, example_source=EX_SOURCE, scenes=scenes, copy_bandwidth_Bps=bw,
                    example_restitution=example_restitution(),
                    note="ratio_vs_example: against the example at its interaction range (2 r + 0.0075, cell 2 r); "
                         "ratio_vs_example_5r: against the example as shipped (cell and query 5 r)")
    print(f"device {args.device} ({res.doc['machine']['device_name']}), copy bandwidth {bw / 1e9:.1f} GB/s (read+write)")
    rows = []
    for scene in scenes:
        sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else default_sizes(scene, cuda, args.quick)
        for n in sizes:
            if res.over_budget():
                print(f"budget reached: skipping {scene} N >= {n}")
                break
            case = build_case(scene, n)
            n_real = case["N"]
            common = {"scene": scene, "N": n_real, "contacts_per_particle": case["contacts_per_particle"]}
            ex_rows = {}
            for label, at_range in (("warp_example", True), ("warp_example_5r", False)):
                ex_rows[label] = {**common, "method": label, **time_example(case, args.device, target, at_range)}
            t_ex, t_5r = ex_rows["warp_example"]["s_per_step"], ex_rows["warp_example_5r"]["s_per_step"]
            for row in ex_rows.values():
                row.update(particle_steps_per_s=n_real / row["s_per_step"], ratio_vs_example=t_ex / row["s_per_step"],
                           ratio_vs_example_5r=t_5r / row["s_per_step"])
                res.add(row)
                rows.append(row)
            variants = [(label + MODES[mode][0], mu, tangential, mode)
                        for label, mu, tangential in (("dem_warp_frictionless", 0.0, "viscous"),
                                                      ("dem_warp_friction", 0.5, "viscous"),
                                                      ("dem_warp_history", 0.5, "history"))
                        for mode in args.neighbor.split(",")]
            for label, mu, tangential, mode in variants:
                sc, initial = case["dem"](mu, tangential)
                _, listing_mode, newton = MODES[mode]
                sc = sc.with_overrides([f"neighbor.list='{listing_mode}'", f"neighbor.skin={args.skin}",
                                        f"neighbor.newton={str(newton).lower()}"])
                sim = dw.Simulation(sc, devices=[args.device], initial=initial)
                d = sim.devices[0]
                C.warm_up(sim)
                r0, s0 = d.counts["rebuilds"], sim.step_count
                t_step, k = time_dem(sim, args.device, target)
                listing = {}
                bpp = bytes_per_particle(sim.model.grid.key_bits, mu > 0, sim.model.slots)
                if sim.model.listed:
                    steps_run = sim.step_count - s0
                    interval = steps_run / max(1, d.counts["rebuilds"] - r0)
                    cands = d.lists.mean_count(int(d.host_bounds[0]), int(d.host_bounds[1]))
                    listing = {"skin": args.skin, "rebuild_interval": interval, "candidates_per_particle": cands}
                    bpp = bytes_per_particle_list(mu > 0, cands, tangential == "history", bpp, interval)
                phases = dem_phases(sim, args.device, max(2, min(k, 10)), listing.get("rebuild_interval", 1.0))
                floor = n_real * bpp["total"] / bw
                row = {**common, "method": label, "steps": k, "s_per_step": t_step,
                       "particle_steps_per_s": n_real / t_step, "ratio_vs_example": t_ex / t_step,
                       "ratio_vs_example_5r": t_5r / t_step, "law": sim.model.law,
                       "phases_s": phases, "bytes_per_particle_step": bpp, "bandwidth_floor_s": floor,
                       "floor_particle_steps_per_s": n_real / floor, "x_above_floor": t_step / floor,
                       "key_bits": sim.model.grid.key_bits, "max_courant": sim.counters["max_courant"],
                       "ghosts": sim.stats["devices"][0]["ghosts"], **listing}
                res.add(row)
                rows.append(row)
                sim.close()
                del sim
    for r in rows:
        r["ms/step"] = r["s_per_step"] * 1e3
        r["Mps/s"] = r["particle_steps_per_s"] / 1e6
        r["c/p"] = r["contacts_per_particle"] if r["contacts_per_particle"] is not None else ""
        ph = r["phases_s"]
        r["phases ms (grid/force/int)"] = "/".join(f"{ph[k] * 1e3:.3g}" for k in ("grid", "force", "integrate"))
        if "sort (in grid)" in ph:
            r["sort ms"] = ph["sort (in grid)"] * 1e3
        if "bytes_per_particle_step" in r:
            r["B/p"] = r["bytes_per_particle_step"]["total"]
            r["floor Mps/s"] = r["floor_particle_steps_per_s"] / 1e6
        r["rebuild every"] = r.get("rebuild_interval", "")
        r["cand/p"] = r.get("candidates_per_particle", "")
    res.doc["table"] = C.table(rows, ["scene", "N", "c/p", "method", "steps", "ms/step", "Mps/s", "ratio_vs_example",
                                      "ratio_vs_example_5r", "phases ms (grid/force/int)", "sort ms", "B/p",
                                      "floor Mps/s", "x_above_floor", "rebuild every", "cand/p"],
                               f"throughput on {args.device} ({res.doc['machine']['device_name']})")
    res.save()
    plot(res, rows)
    print(f"wrote {res.path}")


def plot(res, rows):
    plt = C.plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    colors = {"warp_example": "k", "warp_example_5r": "gray", "dem_warp_frictionless": "C0", "dem_warp_friction": "C1",
              "dem_warp_history": "C2", "dem_warp_frictionless_list": "C3", "dem_warp_friction_list": "C4",
              "dem_warp_history_list": "C5", "dem_warp_frictionless_list_full": "C6",
              "dem_warp_friction_list_full": "C7", "dem_warp_history_list_full": "C8"}
    for scene, style in (("bed", "o-"), ("lattice", "s--")):
        for m, color in colors.items():
            rs = [r for r in rows if r["method"] == m and r["scene"] == scene]
            if rs:
                a.plot([r["N"] for r in rs], [r["particle_steps_per_s"] for r in rs], style, color=color,
                       label=f"{m} ({scene})")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("particles N")
    a.set_ylabel("particle-steps / s")
    a.set_title(f"throughput, {res.doc['machine']['device_name']}")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7)
    head = [r for r in rows if r["scene"] == rows[0]["scene"]]
    big = max(r["N"] for r in head)
    rs = [r for r in head if r["N"] == big]
    names = [r["method"].replace("dem_warp_", "dw ").replace("warp_example", "example") for r in rs]
    bottom = np.zeros(len(rs))
    for ph in ("grid", "force", "integrate"):
        vals = np.array([r["phases_s"][ph] * 1e3 for r in rs])
        b.bar(names, vals, bottom=bottom, label=ph)
        bottom += vals
    b.set_ylabel("ms per step (synchronised per phase)")
    b.set_title(f"phases, {rows[0]['scene']} at N = {big}")
    b.legend()
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)


if __name__ == "__main__":
    main()
