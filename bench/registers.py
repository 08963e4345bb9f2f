"""What a register cap on the first force launch, and when the full list reads a candidate's
partner, do to the step, on the dense bed (CUDA).

The first ("plain") launch of the full list holds 79 registers per thread frictionless, 97 with
friction and 123 with history (bench/end_steps.py): at 256 threads a block that is 3, 2 and 2
blocks per SM (24, 16, 16 resident warps) for a kernel that waits on gathered partners. A cap
(contact.list_force_kernel's max_registers, CUDA's __maxnreg__) buys occupancy at the price of
spills. This times the whole step of each case on the settled bed tiled to --n particles for each
cap in --caps (0: the compiler's choice, -1: contact.PLAIN_REGISTERS), the simulations of one case
side by side in one process and alternated --repeats times (best taken), and checks that each
cap's positions equal the first cap's bitwise after the same steps: a cap changes where values
live, not the arithmetic. The every-step grid's plain launch (contact_kernel) is capped likewise.
With --gathers each cap runs with each of the full list's partner reads (contact.GATHERS): those
change which code the compiler contracts into fused multiply-adds, so on CUDA their positions part
from the first variant's at the last bit and then by the bed's chaos (max_dx/r: the largest
difference over the smallest radius; bitwise on the CPU).

    python bench/registers.py --device cuda:0 [--n 4000000] [--caps 0,64,80] [--gathers auto,lazy,eager]
                              [--cases frictionless_full,...]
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


def capped(cap: int, gathers: str = "auto") -> dict:
    """device.py's force kernel factories with the "plain" launch's cap set to `cap` (0: none) and
    the full list's partner reads at `gathers` (contact.GATHERS; "auto": the device's choice,
    contact.list_gathers) in every launch."""
    def listed(*a, **k):
        passes = a[7] if len(a) > 7 else k.get("passes", "one")
        if gathers != "auto":
            k["gathers"] = gathers
        return CT.list_force_kernel(*a, **k, max_registers=cap if passes == "plain" else -1)

    def grid(*a, **k):
        return CT.contact_kernel(*a, **k, max_registers=cap if k.get("passes") == "plain" else -1)
    return {"list_force_kernel": listed, "contact_kernel": grid}


def use(factories: dict):
    for name, factory in factories.items():
        setattr(D, name, factory)


def plain_registers(sim, cap: int, gathers: str, device: str) -> dict:
    """Registers and local bytes of the capped plain kernel this simulation launches."""
    m = sim.model
    if m.listed:
        law, friction, walls, slots, rolling, _, tables, periodic, _ = m.features
        if gathers == "auto":
            gathers = CT.list_gathers(wp.get_device(device).is_cuda, friction and slots > 0)
        kernel = CT.list_force_kernel(law, friction, walls, slots, rolling, tables, periodic, "plain", cap, gathers,
                                      D.fuses_integration(m))
    else:
        kernel = CT.contact_kernel(*m.features, passes="plain", max_registers=cap)
    return ES.cuda_attributes(kernel.module.get_kernel_hooks(kernel, wp.get_device(device)))


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (default 4M on CUDA, 10k on the CPU)")
    ap.add_argument("--caps", default="0,64,80", help="comma-separated register caps (0: none)")
    ap.add_argument("--gathers", default="auto",
                    help=f"comma-separated partner reads of the full list ({', '.join(CT.GATHERS)}, or auto: "
                         "contact.list_gathers'), each with every cap")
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
    variants = [(cap, g) for g in args.gathers.split(",") for cap in caps]
    pos, upper = B.tiled(*B.tiles_for(n))
    res = C.Results(args, "registers", n=len(pos), caps=caps, gathers=args.gathers.split(","), steps=args.steps, repeats=args.repeats,
                    note="ms per step (best of the repeats) with the plain launch capped at `cap` registers (0: none, "
                         "-1: contact.PLAIN_REGISTERS) and the full list's partners read at `gathers`; speedup: the "
                         "first variant's step over this one's; bitwise: positions equal the first variant's run's")
    factories = {name: getattr(D, name) for name in capped(0)}
    rows = []
    try:
        for case in SP.chosen_cases(ap, args.cases):
            sims = {}
            for cap, g in variants:
                use(capped(cap, g))
                sims[cap, g] = SP.case_simulation(case, pos, upper, args.device)
            times = {v: [] for v in variants}
            for _ in range(args.repeats):
                for (cap, g), sim in sims.items():
                    use(capped(cap, g))
                    times[cap, g].append(SP.wall_per_step(sim, args.steps, args.device))
            first = sims[variants[0]].gather()
            x0, r0 = first["position"], float(np.min(first["radius"]))
            for (cap, g), sim in sims.items():
                x = sim.gather()["position"]
                best = min(times[cap, g])
                row = {"case": case, "N": len(pos), "cap": cap, "gathers": g, "ms/step": best * 1e3,
                       "Mps/s": len(pos) / best / 1e6, "speedup": min(times[variants[0]]) / best,
                       "bitwise": bool(np.array_equal(x, x0)), "max_dx/r": float(np.max(np.abs(x - x0))) / r0,
                       "times_s": times[cap, g]}
                if cuda:
                    row.update(plain_registers(sim, cap, g, args.device))
                rows.append(row)
                res.add(row)
            res.save()
            for sim in sims.values():
                sim.close()
            print([{k: v for k, v in r.items() if k != "times_s"} for r in rows[-len(variants):]], flush=True)
    finally:
        use(factories)
    cols = ["case", "N", "cap", "gathers", "ms/step", "Mps/s", "speedup", "bitwise", "max_dx/r"] + (["registers", "local_bytes"] if cuda else [])
    res.doc["table"] = C.table(rows, cols, f"plain launch capped at `cap` registers, partners read at `gathers`, on {args.device}")
    res.save()
    print(res.doc["table"])
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
