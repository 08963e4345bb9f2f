"""The half list (neighbor.newton = true: each pair evaluated once, dem_warp/half_list.py) against
the full list (newton = false: each pair evaluated by both rows) on the settled 10k bed with
tangential history (bench/results/dense_bed_settled.npz, the bed dense_bed.py settles), 1 and 2 CPU
devices, in one process: every case is built and warmed up through a list rebuild first
(compilation excluded), then `--window` steps of each are timed in alternation, `--repeats`
times; best of the repeats, wall and process CPU time apart (CPU time is the work, less disturbed
by other load on this shared machine). Accuracy: the largest position difference between the two
after the window, in diameters (the same run, other summation order).

    python bench/half_list.py [--window 500] [--repeats 7] [--quick: 1 device, 50 steps, 1 repeat]
"""

from __future__ import annotations

import time

import numpy as np

import beds as B
import common as C


def case(pos, upper, newton: bool, devices: int):
    scene = B.scene(upper, len(pos), devices).with_overrides(
        ["neighbor.list='skin'", f"neighbor.newton={str(newton).lower()}"])
    sim = C.dw.Simulation(scene, devices=["cpu"] * devices, initial=B.state(pos, True, scene.material.contact_slots))
    C.warm_up(sim, 20)
    return sim


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--window", type=int, default=0, help="timed steps per repeat (default 500; --quick 50)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    if args.device != "cpu":
        raise SystemExit(f"--device {args.device}: this is the CPU A/B (throughput.py --neighbor skin,skin_full "
                         "times both on a GPU)")
    window = args.window or (50 if args.quick else 500)
    repeats = 1 if args.quick else args.repeats
    with np.load(B.SETTLED) as f:
        pos, upper = f["position"].astype(np.float64), tuple(f["upper"])
    res = C.Results(args, "half_list", window_steps=window, repeats=repeats, n=len(pos),
                    note="best of the interleaved repeats; speedup: full list time / half list time (wall and "
                         "process CPU); max_dx_d: largest position difference between the two after the window, "
                         "in diameters")
    devices = (1,) if args.quick else (1, 2)
    sims = {(newton, k): case(pos, upper, newton, k) for k in devices for newton in (True, False)}
    wall = {key: [] for key in sims}
    cpu = {key: [] for key in sims}
    for _ in range(repeats):
        for key, sim in sims.items():
            c0 = time.process_time()
            wall[key].append(C.timed_steps(sim, window, "cpu"))
            cpu[key].append(time.process_time() - c0)
    rows = []
    diameter = 2 * B.RADIUS
    for k in devices:
        x = {}
        for newton in (True, False):
            g = sims[(newton, k)].gather()
            x[newton] = g["position"][np.argsort(g["id"])].astype(np.float64)
        dx = float(np.abs(x[True] - x[False]).max()) / diameter
        for newton in (True, False):
            w, c = min(wall[(newton, k)]), min(cpu[(newton, k)])
            row = {"devices": k, "list": "half (newton)" if newton else "full", "ms_per_step": 1e3 * w / window,
                   "cpu_ms_per_step": 1e3 * c / window, "particle_steps_per_s": len(pos) * window / w,
                   "speedup": min(wall[(False, k)]) / w, "cpu_speedup": min(cpu[(False, k)]) / c,
                   "spread": (max(wall[(newton, k)]) - w) / w, "max_dx_d": dx,
                   "window_s_all": wall[(newton, k)], "cpu_s_all": cpu[(newton, k)]}
            rows.append(row)
            res.add(row)
    for sim in sims.values():
        sim.close()
    res.doc["table"] = C.table(rows, ["devices", "list", "ms_per_step", "cpu_ms_per_step", "particle_steps_per_s",
                                      "speedup", "cpu_speedup", "spread", "max_dx_d"],
                               f"half list vs full list, settled {len(pos)} bed, history, {window} steps x {repeats}")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
