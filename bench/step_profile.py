"""Where a step's time goes on one device: each kernel's and copy's device time per step against
the step's wall time, on the settled dense bed tiled to --n particles.

throughput.py gives the step's wall time and host-timed phases. This one asks the device
(wp.timing_begin: CUPTI activity records on CUDA) how long each kernel and memcpy ran within
--steps steps after the warm-up, so that the step splits into work and the time the GPU waits on
the host (the sync of the rebuild criterion's read-back, the Python between launches): the gap
that capturing the step as a CUDA graph or dropping a sync could recover. The wall time per step
is taken over the same steps without the activity timing, before and after (the better of the
two), and the busy share is work / wall. Only CUDA devices report activities; on the CPU the
table has the wall times alone.

    python bench/step_profile.py --device cuda:0 [--n 4000000] [--steps 100] [--cases history_full,...]
"""

from __future__ import annotations

import time
from collections import defaultdict

import beds as B
import common as C

dw = C.dw
wp = C.wp

#: name -> (mu, tangential, neighbor overrides)
CASES = {
    "frictionless_full": (0.0, "viscous", ["neighbor.list='skin'", "neighbor.newton=false"]),
    "friction_full": (0.5, "viscous", ["neighbor.list='skin'", "neighbor.newton=false"]),
    "history_full": (0.5, "history", ["neighbor.list='skin'", "neighbor.newton=false"]),
    "history_half": (0.5, "history", ["neighbor.list='skin'", "neighbor.newton=true"]),
    "frictionless_every_step": (0.0, "viscous", ["neighbor.list='every_step'"]),
    "history_every_step": (0.5, "history", ["neighbor.list='every_step'"]),
}


def chosen_cases(ap, text: str) -> list:
    """The --cases names, each checked against CASES (an unknown one ends the run with its name)."""
    cases = text.split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"--cases: {', '.join(unknown)} not one of {', '.join(CASES)}")
    return cases


def case_simulation(name: str, pos, upper, device: str):
    """CASES[name] on the tiled settled bed (pos, upper) on one device, warmed up through a rebuild."""
    mu, tangential, overrides = CASES[name]
    sc = B.scene(upper, len(pos), 1, friction=mu, tangential=tangential).with_overrides(overrides)
    slots = sc.material.contact_slots if tangential == "history" else 0
    sim = dw.Simulation(sc, devices=[device], initial=B.state(pos, mu > 0, slots))
    C.warm_up(sim, 20)
    return sim


def wall_per_step(sim, steps: int, device: str) -> float:
    C.sync(device)
    t0 = time.perf_counter()
    sim.step(steps)
    C.sync(device)
    return (time.perf_counter() - t0) / steps


def activities(sim, steps: int, device: str) -> dict:
    """{name: (ms per step, launches per step)} of the device activities within `steps` steps."""
    C.sync(device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    sim.step(steps)
    C.sync(device)
    results = wp.timing_end()
    out = defaultdict(lambda: [0.0, 0])
    for r in results:
        out[r.name][0] += r.elapsed / steps
        out[r.name][1] += 1
    return {k: (v[0], v[1] / steps) for k, v in out.items()}


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (tiles of the settled 10k bed; default 4M on CUDA, "
                                                   "10k on the CPU)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--cases", default="frictionless_full,history_full", help=f"comma-separated: {', '.join(CASES)}")
    args = ap.parse_args()
    cuda = args.device.startswith("cuda")
    n = args.n or (4_000_000 if cuda else 10_000)
    cases = chosen_cases(ap, args.cases)
    if args.quick:
        n, args.steps, cases = 10_000, 5, cases[:1]
    tx, ty = B.tiles_for(n)
    pos, upper = B.tiled(tx, ty)
    res = C.Results(args, "step_profile", n=len(pos), steps=args.steps,
                    note="per step: wall ms (no activity timing, best of before/after), device ms of each kernel and "
                         "copy (CUPTI), busy = device ms / wall ms")
    rows = []
    for name in cases:
        if res.over_budget():
            break
        sim = case_simulation(name, pos, upper, args.device)
        wall = wall_per_step(sim, args.steps, args.device)
        acts = activities(sim, args.steps, args.device) if cuda else {}
        wall = min(wall, wall_per_step(sim, args.steps, args.device))
        busy = sum(ms for ms, _ in acts.values())
        row = {"case": name, "N": len(pos), "wall ms": wall * 1e3, "device ms": busy,
               "busy": busy / (wall * 1e3) if acts else float("nan"),
               "Mps/s": len(pos) / wall / 1e6, "rebuilds": sim.devices[0].counts["rebuilds"],
               "activities": {k: {"ms": ms, "per_step": c} for k, (ms, c) in
                              sorted(acts.items(), key=lambda kv: -kv[1][0])}}
        rows.append(row)
        res.add(row)
        print(C.table([row], ["case", "N", "wall ms", "device ms", "busy", "Mps/s"]), flush=True)
        for k, v in list(row["activities"].items())[:12]:
            print(f"  {v['ms']:8.4f} ms  x{v['per_step']:.2f}  {k}")
        sim.close()
        del sim
    res.doc["table"] = C.table(rows, ["case", "N", "wall ms", "device ms", "busy", "Mps/s"],
                               f"step time on {args.device}: wall against device work")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
