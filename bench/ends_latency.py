"""What bounds the end steps' own launch (contact.PASSES' "ends" pass) on the dense bed: its time
with the whole queue, half of it, one warp's rows, one row, and the whole queue sorted by row.

The "ends" pass does 0.2-1.4 % of the rows but took 0.25-1.2 ms at 4M on an H200
(bench/end_steps.py), a fifth of the force phase. If one row alone takes about as long as the
whole queue, the launch is bound by one warp's latency (the hertz end steps' RK4 chains, one after
another where a warp's rows are due them at different candidates); if the time grows with the
rows, by throughput. Each timing replays the recorded launch of a running Simulation (the
arguments it steps with) --launches times, best of --repeats; the queue is the one its last
"plain" pass wrote, cut or reordered on the host.

    python bench/ends_latency.py --device cuda:0 [--n 4000000] [--cases history_full,...]
"""

from __future__ import annotations

import time

import numpy as np

import beds as B
import common as C
from dem_warp import device as D
from step_profile import CASES, case_simulation, chosen_cases

wp = C.wp



def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (default 4M on CUDA, 10k on the CPU)")
    ap.add_argument("--cases", default="frictionless_full,history_full", help=f"comma-separated: {', '.join(CASES)}")
    ap.add_argument("--launches", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cuda = args.device.startswith("cuda")
    n = args.n or (4_000_000 if cuda else 10_000)
    cases = chosen_cases(ap, args.cases)
    if args.quick:  # the half list: the bench smoke test's end_steps.py compiles its passes already
        n, args.launches, args.repeats, cases = 10_000, 2, 1, ["history_half"]
    tx, ty = B.tiles_for(n)
    pos, upper = B.tiled(tx, ty)
    res = C.Results(args, "ends_latency", n=len(pos), launches=args.launches,
                    note="ms per launch of the ends pass with the queue as named (best of the repeats)")
    splits = D.splits_end_steps
    D.splits_end_steps = lambda device: True
    launches = []
    real_launch = wp.launch

    def spy(kernel, *a, **k):  # the every-step grid's launches are not recorded: keep the last ones
        launches.append((kernel, a, k))
        del launches[:-8]
        return real_launch(kernel, *a, **k)

    rows = []
    try:
        for name in cases:
            sim = case_simulation(name, pos, upper, args.device)
            d = sim.devices[0]
            if sim.model.listed:
                sim.step(1)
                key = next(k for k in d._recorded if k[:2] == ("force", "plain"))
                plain, ends = d._recorded[key], d._recorded[("force", "ends", *key[2:])]
            else:
                D.wp.launch = spy
                sim.step(1)
                D.wp.launch = real_launch
                found = {}
                for kernel, a, k in launches:
                    if "contact_forces" in kernel.key or "contact_kernel" in kernel.key:
                        found["plain" if "plain" not in found else "ends"] = real_launch(kernel, *a, **k,
                                                                                         record_cmd=True)
                plain, ends = found["plain"], found["ends"]
            count = d.end_count
            count.zero_()
            plain.launch()
            queued = int(count.numpy()[0])
            rows_q = d.end_rows.numpy()[:queued].copy()
            masks_q = d.end_masks.numpy()[:queued].copy()  # (the full list's: each queued row's due entries)

            def timed(k, order=None):
                if order is not None:  # a permutation of the queue: each row keeps its mask
                    d.end_rows.assign(np.concatenate([rows_q[order], d.end_rows.numpy()[len(order):]]))
                    d.end_masks.assign(np.concatenate([masks_q[order], d.end_masks.numpy()[len(order):]]))
                count.assign(np.array([k], np.int32))
                best = float("inf")
                for _ in range(args.repeats):
                    C.sync(args.device)
                    t0 = time.perf_counter()
                    for _ in range(args.launches):
                        ends.launch()
                    C.sync(args.device)
                    best = min(best, (time.perf_counter() - t0) / args.launches)
                return best * 1e3

            row = {"case": name, "N": len(pos), "queued": queued,
                   "all ms": timed(queued), "half ms": timed(queued // 2), "32 rows ms": timed(min(32, queued)),
                   "1 row ms": timed(min(1, queued)), "none ms": timed(0),
                   "all sorted ms": timed(queued, np.argsort(rows_q, kind="stable"))}
            rows.append(row)
            res.add(row)
            print(C.table([row], list(row)), flush=True)
            sim.close()
            del sim
    finally:
        D.splits_end_steps = splits
        D.wp.launch = real_launch
    res.doc["table"] = C.table(rows, list(rows[0]) if rows else [], f"ends pass on {args.device}")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
