"""What a register cap on the first force launch does to the step, on the dense bed (CUDA).

The first ("plain") launch of the full list holds 79 registers per thread frictionless, 97 with
friction and 123 with history (bench/end_steps.py): at 256 threads a block that is 3, 2 and 2
blocks per SM (24, 16, 16 resident warps) for a kernel that waits on gathered partners. A cap
(contact.list_force_kernel's max_registers, CUDA's __maxnreg__) buys occupancy at the price of
spills. This times the whole step of each case on the settled bed tiled to --n particles for each
cap in --caps (0: the compiler's choice, -1: contact.PLAIN_REGISTERS), the simulations of one case
side by side in one process and alternated --repeats times (best taken), and checks that each
cap's positions equal the first cap's bitwise after the same steps: a cap changes where values
live, not the arithmetic. The every-step grid's plain launch (contact_kernel) is capped likewise.

    python bench/registers.py --device cuda:0 [--n 4000000] [--caps 0,64,80] [--cases frictionless_full,...]
"""

from __future__ import annotations

import numpy as np

import beds as B
import common as C
import end_steps as ES
import step_profile as SP
from dem_warp import contact as CT
from dem_warp import device as D

dw = C.dw
wp = C.wp


def capped(cap: int) -> dict:
    """device.py's force kernel factories with the "plain" launch's cap set to `cap` (0: none)."""
    def listed(*a, **k):
        passes = a[7] if len(a) > 7 else k.get("passes", "one")
        return CT.list_force_kernel(*a, **k, max_registers=cap if passes == "plain" else -1)

    def grid(*a, **k):
        return CT.contact_kernel(*a, **k, max_registers=cap if k.get("passes") == "plain" else -1)
    return {"list_force_kernel": listed, "contact_kernel": grid}


def use(factories: dict):
    for name, factory in factories.items():
        setattr(D, name, factory)


def plain_registers(sim, cap: int, device: str) -> dict:
    """Registers and local bytes of the capped plain kernel this simulation launches."""
    m = sim.model
    if m.listed:
        law, friction, walls, slots, rolling, _, tables, periodic, _ = m.features
        kernel = CT.list_force_kernel(law, friction, walls, slots, rolling, tables, periodic, "plain", cap)
    else:
        kernel = CT.contact_kernel(*m.features, passes="plain", max_registers=cap)
    return ES.cuda_attributes(kernel.module.get_kernel_hooks(kernel, wp.get_device(device)))


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (default 4M on CUDA, 10k on the CPU)")
    ap.add_argument("--caps", default="0,64,80", help="comma-separated register caps (0: none)")
    ap.add_argument("--cases", default="frictionless_full,friction_full,history_full",
                    help=f"comma-separated: {', '.join(SP.CASES)}")
    ap.add_argument("--steps", type=int, default=100, help="steps per timed batch")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cuda = args.device.startswith("cuda")
    n = args.n or (4_000_000 if cuda else 10_000)
    if args.quick:  # one case, two caps: the script runs (a CPU ignores the cap)
        n, args.steps, args.repeats = 10_000, 5, 1
        args.caps, args.cases = args.caps.split(",")[0] + ",64", args.cases.split(",")[0]
    caps = [int(c) for c in args.caps.split(",")]
    pos, upper = B.tiled(*B.tiles_for(n))
    res = C.Results(args, "registers", n=len(pos), caps=caps, steps=args.steps, repeats=args.repeats,
                    note="ms per step (best of the repeats) with the plain launch capped at `cap` registers (0: none, "
                         "-1: contact.PLAIN_REGISTERS); speedup: the first cap's step over this one's; bitwise: "
                         "positions equal the first cap's run's")
    factories = {name: getattr(D, name) for name in capped(0)}
    rows = []
    try:
        for case in SP.chosen_cases(ap, args.cases):
            sims = {}
            for cap in caps:
                use(capped(cap))
                sims[cap] = SP.case_simulation(case, pos, upper, args.device)
            times = {cap: [] for cap in caps}
            for _ in range(args.repeats):
                for cap, sim in sims.items():
                    use(capped(cap))
                    times[cap].append(SP.wall_per_step(sim, args.steps, args.device))
            x0 = sims[caps[0]].gather()["position"]
            for cap, sim in sims.items():
                best = min(times[cap])
                row = {"case": case, "N": len(pos), "cap": cap, "ms/step": best * 1e3,
                       "Mps/s": len(pos) / best / 1e6, "speedup": min(times[caps[0]]) / best,
                       "bitwise": bool(np.array_equal(sim.gather()["position"], x0)), "times_s": times[cap]}
                if cuda:
                    row.update(plain_registers(sim, cap, args.device))
                rows.append(row)
                res.add(row)
            res.save()
            for sim in sims.values():
                sim.close()
            print([{k: v for k, v in r.items() if k != "times_s"} for r in rows[-len(caps):]], flush=True)
    finally:
        use(factories)
    cols = ["case", "N", "cap", "ms/step", "Mps/s", "speedup", "bitwise"] + (["registers", "local_bytes"] if cuda else [])
    res.doc["table"] = C.table(rows, cols, f"plain launch capped at `cap` registers, on {args.device}")
    res.save()
    print(res.doc["table"])
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
