"""Correctness on the GPU: K partitions of one CUDA device give bitwise the same trajectory as
one partition (both selections, rebalancing with array growth, tangential history, fast
particles across 1- and 2-column slabs at Courant up to 3), as the CPU tests assert; and with
contact candidates (neighbor.list = "skin": slot-major rows, the rebuild flag read every step)
the same, plus another skin (other rebuild steps) bitwise and the every-step grid to round-off;
and periodic x on a ring of K partitions (domain.py) as one partition, both ways of finding contacts."""

import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import common as C
import dem_warp as dw

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from conftest import dam_break  # noqa: E402
from test_fast_exchange import lanes_state  # noqa: E402
from test_periodic import ring_beds  # noqa: E402


def check(res, rows: list, case: str, reference: dict, make_sim, steps: int, selection: str, extra=None):
    """One row: the simulation make_sim() builds, run `steps`, against the reference gather, bitwise;
    extra(sim, gathered) adds the case's own columns."""
    t0 = time.perf_counter()
    sim = make_sim()
    sim.step(steps)
    b = sim.gather()
    stats = sim.stats
    row = {"case": case, "partitions": len(sim.devices), "selection": selection,
           "bitwise_equal": all(np.array_equal(reference[key], b[key]) for key in reference),
           "migrated": sum(d["migrated"] for d in stats["devices"]),
           "grows": sum(d["grows"] for d in stats["devices"]), "fallbacks": stats["fallbacks"],
           "s": time.perf_counter() - t0, **(extra(sim, b) if extra else {})}
    rows.append(row)
    res.add(row)


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--ring-only", action="store_true", help="only the periodic-x ring cases")
    args = ap.parse_args()
    wp.init()
    res = C.Results(args, "gpu_checks")
    rows = []
    # --quick (the bench smoke test on the CPU): few steps, 2 partitions, one case of each kind
    steps, ring_steps, partitions = (40, 30, (2,)) if args.quick else (400, 300, (2, 4))
    every_step = lambda sc: sc.with_overrides(["neighbor.list='every_step'"])  # the method's baseline
    if not args.ring_only:
        for tangential in ("viscous", "history"):
            ref = dw.Simulation(every_step(dam_break(1, twin=True, tangential=tangential)), devices=[args.device])
            ref.step(steps)
            a = ref.gather()
            for k in partitions:
                for selection in ("grid", "prefix"):
                    check(res, rows, f"dam break, {tangential}", a, lambda: dw.Simulation(every_step(dam_break(
                        k, selection, rebalance_every=50, twin=True, tangential=tangential)), devices=[args.device] * k),
                        steps, selection)
        listed = lambda sc, skin=0.1: sc.with_overrides(["neighbor.list='skin'", f"neighbor.skin={skin}"])
        ref = dw.Simulation(listed(dam_break(1, twin=True, tangential="history")), devices=[args.device])
        ref.step(steps)
        a = ref.gather()
        grid = dw.Simulation(every_step(dam_break(1, twin=True, tangential="history")), devices=[args.device])
        grid.step(steps)
        g = grid.gather()
        cases = [(k, selection, 0.1) for k in partitions for selection in ("grid", "prefix")] + [(1, "grid", 0.3)]
        for k, selection, skin in cases:
            check(res, rows, f"dam break, history, candidate list (skin {skin})", a,
                  lambda: dw.Simulation(listed(dam_break(k, selection, rebalance_every=50, twin=True,
                                                         tangential="history"), skin), devices=[args.device] * k),
                  steps, selection, lambda sim, b: {"rebuilds": sim.stats["devices"][0]["rebuilds"],
                                                    "vs_every_step_max_dx": float(np.abs(b["position"] - g["position"]).max())})
        for courant in (1.5, 3.0)[:1 if args.quick else 2]:  # every step sent within reach; slabs of 1 and 2 columns
            sc = lanes_state(7, courant)
            ref = dw.Simulation(sc, devices=[args.device])
            ref.step(4)
            a = ref.gather()
            for splits in [(0, 19, 20, 40), (0, 18, 20, 21, 40), (0, 17, 18, 19, 20, 40)]:
                for selection in ("grid", "prefix"):
                    k = len(splits) - 1
                    check(res, rows, f"fast lanes C<={courant}, splits {splits}", a,
                          lambda: dw.Simulation(sc.with_overrides([f"devices.count={k}"]), devices=[args.device] * k,
                                                selection=selection, splits=splits), 4, selection)
    for listed_ring in (False, True):  # periodic x: the slabs form a ring
        ref = dw.Simulation(ring_beds(listed=listed_ring), devices=[args.device])
        ref.step(ring_steps)
        a = ref.gather()
        for k, selection, rebalance in ((2, "grid", 0), (3, "prefix", 50), (4, "grid", 40))[:1 if args.quick else 3]:
            check(res, rows, "ring, periodic x, history" + (", candidate list" if listed_ring else ""), a,
                  lambda: dw.Simulation(ring_beds(k, selection, rebalance, listed_ring), devices=[args.device] * k),
                  ring_steps, selection)
    res.doc["table"] = C.table(rows, list(rows[0]), f"K partitions on {args.device} == 1 partition")
    res.save()
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
