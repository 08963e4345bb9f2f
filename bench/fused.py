"""The step with the force launches integrating their own rows (device.fuses_integration) against
the force launch writing f and torque for integrate_kernel's launch of its own, on the settled bed.

Fused, the full list's rows move from the sum in registers into double-buffered x, v, omega (the
"ends" pass moves the rows it does again), and the half list's second launch moves its rows in
place; apart, integrate_kernel reads x, v, omega, f, torque, radius, id and x_build back and writes
x, v, omega again. For each case the two simulations run side by side in one process, alternated
--repeats times (best taken), over the same steps after the same warm-up through a rebuild, and
their positions are compared after the same steps (the same arithmetic: bitwise on the CPU).

    python bench/fused.py --device cuda:0 [--n 4000000] [--cases history_full,...]
"""

from __future__ import annotations

import numpy as np

import beds as B
import common as C
import step_profile as SP
from dem_warp import device as D

VARIANTS = ("fused", "apart")


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (default 4M on CUDA, 10k on the CPU)")
    ap.add_argument("--cases", default="",
                    help=f"comma-separated: {', '.join(SP.CASES)} (default: the full list's three on CUDA, "
                         "history with the half and the full list on the CPU)")
    ap.add_argument("--steps", type=int, default=100, help="steps per timed batch")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cuda = args.device.startswith("cuda")
    n = args.n or (4_000_000 if cuda else 10_000)
    cases = args.cases or ("frictionless_full,friction_full,history_full" if cuda else "history_half,history_full")
    if args.quick:  # one case, a few steps: the script runs
        n, args.steps, args.repeats, cases = 2_000, 5, 1, cases.split(",")[0]
    pos, upper = B.tiled(*B.tiles_for(n))
    res = C.Results(args, "fused", n=len(pos), steps=args.steps, repeats=args.repeats,
                    note="ms per step (best of the repeats); speedup: apart's step over fused's; bitwise: fused's "
                         "positions equal apart's after the same steps; max_dx/r: their largest difference over the "
                         "smallest radius")
    rows = []
    try:
        for case in SP.chosen_cases(ap, cases):
            sims = {}
            for variant in VARIANTS:
                D.FUSE_INTEGRATION = variant == "fused"  # read when each Device is made
                sims[variant] = SP.case_simulation(case, pos, upper, args.device)
                assert sims[variant].devices[0].fused == (variant == "fused")
            times = {v: [] for v in VARIANTS}
            for _ in range(args.repeats):
                for variant, sim in sims.items():
                    times[variant].append(SP.wall_per_step(sim, args.steps, args.device))
            got = {v: sim.gather() for v, sim in sims.items()}
            x0, r0 = got["apart"]["position"], float(np.min(got["apart"]["radius"]))
            for variant in VARIANTS:
                x, best = got[variant]["position"], min(times[variant])
                row = {"case": case, "N": len(pos), "integration": variant, "ms/step": best * 1e3,
                       "Mps/s": len(pos) / best / 1e6, "speedup": min(times["apart"]) / best,
                       "bitwise": bool(np.array_equal(x, x0)), "max_dx/r": float(np.max(np.abs(x - x0))) / r0,
                       "times_s": times[variant]}
                rows.append(row)
                res.add(row)
            res.save()
            for sim in sims.values():
                sim.close()
            print([{k: v for k, v in r.items() if k != "times_s"} for r in rows[-len(VARIANTS):]], flush=True)
    finally:
        D.FUSE_INTEGRATION = True
    cols = ["case", "N", "integration", "ms/step", "Mps/s", "speedup", "bitwise", "max_dx/r"]
    res.doc["table"] = C.table(rows, cols, f"force launches that integrate against a launch of its own, on {args.device}")
    res.save()
    print(res.doc["table"])
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
