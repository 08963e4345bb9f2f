"""What several materials cost: one material against two, per particle-step, in one run.

A lattice bed of N frictional hooke spheres (a touching lattice, then pressed together by 0.25 %
about its first sphere so that every lattice neighbour is in contact; under gravity, walled box,
a fixed dt) is stepped as:
- "one": the single [material] (the one-material kernels);
- "two_halves": [[materials]] glass-like (2500 kg/m^3, k 1e5) in the left half, steel-like
  (7800, k 3e5) in the right, steel box walls: the table kernels, where most contacts are of
  one material (a partner of the particle's own material and radius reuses its coefficients);
- "two_layers": the same two materials in alternating horizontal layers, so every vertical
  contact is between the two (its pair row read and its coefficients computed per contact);
- "before" (with --before DIR): "one" with the dem_warp found in DIR (e.g. the commit before
  the materials work, from `git archive REV dem_warp | tar -x -C DIR`).
Each case runs in its own process (the cases cannot share one: "before" is another dem_warp),
warm-up steps first, then one timed block; the cases take turns, BLOCKS rounds, so the shared
machine's load changes hit all of them. Reported: seconds per particle-step per block, the
median and range over the blocks, and each case's median over "one"'s.

    python bench/materials.py [--device cpu] [--quick] [--before DIR]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

R = 0.002
SPACING = 2 * R  # the scene's lattice touches; PRESS makes the contacts
PRESS = 0.9975  # positions scaled by this about the first centre: 0.25 % overlap per neighbour
DT = 5e-6
BLOCKS = 5
GLASS = {"density": 2500.0, "stiffness": 1e5, "restitution": 0.5, "friction": 0.3}
STEEL = {"density": 7800.0, "stiffness": 3e5, "restitution": 0.4, "friction": 0.2}


def scene_dict(case: str, dims: tuple) -> dict:
    nx, ny, nz = dims
    upper = [nx * SPACING + 0.002, ny * SPACING + 0.002, nz * SPACING + 0.01]
    d = {"simulation": {"dt": DT, "gravity": [0, 0, -9.81], "steps": 10},
         "domain": {"lower": [0, 0, 0], "upper": upper, "walls": ["x-", "x+", "y-", "y+", "z-"]},
         "devices": {"kind": "cpu"}}

    def block(x0, x1, z0, z1, material=None):
        b = {"kind": "lattice", "radius": R, "spacing": SPACING, "count": [x1 - x0, ny, z1 - z0],
             "lower": [0.001 + x0 * SPACING, 0.001, z0 * SPACING],
             "upper": [0.001 + x1 * SPACING + 2 * R - SPACING, 0.001 + ny * SPACING + 2 * R - SPACING,
                       z1 * SPACING + 2 * R - SPACING]}
        return {**b, "material": material} if material else b

    if case in ("one", "before"):
        d["material"] = {"model": "hooke", **GLASS}
        d["particles"] = [block(0, nx, 0, nz)]
        return d
    d["contact"] = {"model": "hooke"}
    d["materials"] = [{"name": "glass", **GLASS}, {"name": "steel", **STEEL}]
    d["domain"]["wall_material"] = "steel"
    if case == "two_halves":
        d["particles"] = [block(0, nx // 2, 0, nz, "glass"), block(nx // 2, nx, 0, nz, "steel")]
    else:
        d["particles"] = [block(0, nx, z, z + 1, ("glass", "steel")[z % 2]) for z in range(nz)]
    return d


def worker(case: str, dims: tuple, device: str, warm: int, steps: int):
    """One timed block of one case (run in a child process); prints a JSON row."""
    import time

    import warp as wp

    wp.config.quiet = True
    import dem_warp as dw

    import numpy as np

    scene = dw.Scene.from_dict(scene_dict(case, dims))
    p = scene.build_particles()
    x = np.asarray(p["position"], np.float64)
    n = len(x)
    initial = {"x": x[0] + (x - x[0]) * PRESS, "v": np.zeros((n, 3), np.float32), "id": np.arange(n, dtype=np.int32),
               "radius": np.asarray(p["radius"], np.float32), "omega": np.zeros((n, 3), np.float32)}
    if case not in ("one", "before"):
        initial["material"] = scene.particle_materials
    sim = dw.Simulation(scene, devices=[device], initial=initial)
    sim.step(warm)
    wp.synchronize_device(device)
    before = dict(sim.devices[0].times)
    t0 = time.perf_counter()
    sim.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    ps = scene.n_particles * steps
    after = sim.devices[0].times
    from dem_warp.io.observables import contact_pairs

    g = sim.gather()
    i, j, _ = contact_pairs(g["position"], g["radius"])
    mats = initial.get("material", np.zeros(n, np.int32))[g["id"]]
    print(json.dumps({"case": case, "N": scene.n_particles, "features": list(sim.model.features),
                      "dem_warp": str(Path(dw.__file__).parent), "s_per_particle_step": wall / ps,
                      "pair_contacts_per_sphere": 2 * len(i) / n,
                      "cross_material_share": float(np.mean(mats[i] != mats[j])) if len(i) else 0.0,
                      **{f"{k}_s_per_particle_step": (after[k] - before.get(k, 0.0)) / ps
                         for k in ("grid", "force", "integrate")}}))


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        case, dims, device, warm, steps = sys.argv[2], tuple(json.loads(sys.argv[3])), sys.argv[4], *map(int, sys.argv[5:7])
        return worker(case, dims, device, warm, steps)
    import numpy as np

    import common as C

    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--before", default="", help="a folder holding an older dem_warp package to time as 'before'")
    ap.add_argument("--cases", default="one,two_halves,two_layers", help="comma-separated (before is added with --before)")
    ap.add_argument("--blocks", type=int, default=BLOCKS, help="rounds of one block per case")
    args = ap.parse_args()
    dims, warm, steps, blocks = ((12, 6, 6), 2, 2, 2) if args.quick else ((40, 15, 20), 20, 100, args.blocks)
    cases = args.cases.split(",") + (["before"] if args.before else [])
    res = C.Results(args, "materials" + ("" if args.cases == "one,two_halves,two_layers" else "_" + "_".join(cases)),
                    lattice=dims, dt=DT, spacing_over_diameter=SPACING / (2 * R), blocks=blocks,
                    warm_steps=warm, steps_per_block=steps, before=args.before or None)
    root = Path(__file__).resolve().parent.parent
    times = {c: [] for c in cases}
    for b in range(blocks):
        for case in cases:
            env = dict(os.environ, PYTHONPATH=os.path.abspath(args.before) if case == "before" else str(root))
            out = subprocess.run([sys.executable, __file__, "--worker", case, json.dumps(dims), args.device, str(warm),
                                  str(steps)], capture_output=True, text=True, env=env, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row["block"] = b
            res.add(row)
            times[case].append(row["s_per_particle_step"])
            print(f"block {b} {case:10s} {row['s_per_particle_step']:.3e} s/particle-step ({row['dem_warp']})",
                  flush=True)
    one = float(np.median(times["one"]))
    summary = [{"case": c, "median_s_per_particle_step": float(np.median(t)), "min": float(min(t)),
                "max": float(max(t)), "over_one": float(np.median(t)) / one} for c, t in times.items()]
    res.doc["summary"] = summary
    res.save()
    C.table(summary, ["case", "median_s_per_particle_step", "min", "max", "over_one"],
            f"N = {int(np.prod(dims))}, {args.device}, {blocks} blocks of {steps} steps per case")
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
