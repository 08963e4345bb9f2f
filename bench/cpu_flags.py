"""CPU compiler flags: dem_warp's (-O3, fused multiply-adds: dem_warp/_warp.py) against Warp's
defaults (-O2, no fusion across statements) on the settled 10k bed with tangential history.

Each build runs in its own process (Warp reads the flags when a module is created), interleaved
`--repeats` times: `--window` steps from the settled bed (bench/results/dense_bed_settled.npz, which
`python bench/dense_bed.py --save-settled` writes) after a warm-up through a list rebuild, compilation excluded,
on 1 and 2 CPU devices, with contact candidates (the default) and the every-step grid. Accuracy: the largest position difference
between the two builds after the window, in diameters (the same run, different rounding).

    python bench/cpu_flags.py [--window 500] [--repeats 5] [--quick: 1 device, the list, 50 steps]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The builds: dem_warp's settings, and Warp's own (its -O2 and its flags, with clang's default
#: -ffp-contract=on named so that dem_warp does not add its own).
BUILDS = ("dem_warp", "warp_default")
#: contact candidates (the default) and the every-step grid (the method's baseline)
NEIGHBORS = ("skin", "every_step")


def child(build: str, neighbor: str, devices: int, window: int, out: str):
    """One measurement in this process: prints a JSON line, saves the final positions to `out`."""
    import warp as wp

    if build == "warp_default":  # before dem_warp is imported: Warp's settings as it starts
        wp.config.optimization_level = 2
        wp.config.cpu_compiler_flags = f"{wp.config.cpu_compiler_flags or '-march=native'} -ffp-contract=on"
    sys.path.insert(0, str(Path(__file__).parent))
    import beds as B
    import common as C

    with np.load(B.SETTLED) as f:
        pos, upper = f["position"].astype(np.float64), tuple(f["upper"])
    scene = B.scene(upper, len(pos), devices).with_overrides([f"neighbor.list='{neighbor}'"])
    sim = C.dw.Simulation(scene, devices=["cpu"] * devices, initial=B.state(pos, True, scene.material.contact_slots))
    C.warm_up(sim, 20)
    cpu0 = time.process_time()
    seconds = C.timed_steps(sim, window, "cpu")
    cpu = time.process_time() - cpu0
    snap = sim.gather()
    order = np.argsort(snap["id"])
    np.save(out, snap["position"][order])
    print(json.dumps({"build": build, "neighbor": neighbor, "devices": devices, "n": len(pos), "steps": window, "seconds": seconds, "cpu_seconds": cpu,
                      "flags": str(wp.config.cpu_compiler_flags), "opt": wp.config.optimization_level,
                      "particle_steps_per_s": len(pos) * window / seconds}), flush=True)


def main():
    sys.path.insert(0, str(Path(__file__).parent))
    import beds as B
    import common as C

    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--window", type=int, default=0, help="timed steps (default 1000; --quick 50)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--child", nargs=5, metavar=("BUILD", "NEIGHBOR", "DEVICES", "WINDOW", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        b, nb, k, w, out = args.child
        return child(b, nb, int(k), int(w), out)
    window = args.window or (50 if args.quick else 500)
    repeats = 1 if args.quick else args.repeats
    res = C.Results(args, "cpu_flags", window_steps=window, repeats=repeats,
                    note="best of the interleaved repeats (wall and process CPU time apart: CPU time is the work, "
                         "less disturbed by other load on the machine); each build in its own process; max_dx_d: largest "
                         "position difference between the builds after the window, in diameters")
    diameter = 2 * B.RADIUS
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [("skin", 1)] if args.quick else [(nb, k) for nb in NEIGHBORS for k in (1, 2)]
        for neighbor, k in cases:
            best, final = {}, {}
            for r in range(repeats):
                for build in BUILDS:
                    path = os.path.join(tmp, f"{build}_{neighbor}_{k}.npy")
                    done = subprocess.run([sys.executable, __file__, "--child", build, neighbor, str(k), str(window),
                                           path], capture_output=True, text=True)
                    if done.returncode != 0:
                        raise SystemExit(f"cpu_flags: the {build} run ({neighbor}, {k} device(s)) failed:\n"
                                         f"{done.stderr[-3000:]}")
                    m = json.loads(done.stdout.strip().splitlines()[-1])
                    prev = best.setdefault(build, m)
                    prev["seconds"] = min(prev["seconds"], m["seconds"])
                    prev["cpu_seconds"] = min(prev["cpu_seconds"], m["cpu_seconds"])
                    final[build] = np.load(path)
            dx = float(np.abs(final["dem_warp"] - final["warp_default"]).max()) / diameter
            for build, m in best.items():
                base = best["warp_default"]
                row = {"neighbor": neighbor, "devices": k, "build": build, "opt": m["opt"],
                       "ms_per_step": 1e3 * m["seconds"] / window, "cpu_ms_per_step": 1e3 * m["cpu_seconds"] / window,
                       "particle_steps_per_s": m["n"] * window / m["seconds"],
                       "speedup": base["seconds"] / m["seconds"], "cpu_speedup": base["cpu_seconds"] / m["cpu_seconds"],
                       "max_dx_d": dx}
                rows.append(row)
                res.add(row)
    res.doc["table"] = C.table(rows, ["neighbor", "devices", "build", "opt", "ms_per_step", "cpu_ms_per_step",
                                      "particle_steps_per_s", "speedup", "cpu_speedup", "max_dx_d"], f"CPU flags, settled 10k bed, history, {window} steps")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
