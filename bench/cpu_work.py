"""CPU work of a step by phase, 1 device against 2, on the settled 10k bed: why 2 CPU devices
fall short of 2x.

Thread CPU time per phase (so other processes on the machine matter less than in wall time), with
the 2-device run done serially in the main thread (its thread pool removed: the same work, no
threads), repeated `--repeats` times. Then the host cost of a step alone: process CPU time per step
of a 64-particle scene (the kernels do next to nothing), 1 device, 2 serially, 2 with the pool.
`bound_2dev_speedup` = 1-device CPU / (2-device CPU / 2 + its serial part): what 2 devices could
reach on two free cores with this work.

    python bench/cpu_work.py [--steps 200] [--quick]
"""

from __future__ import annotations

import time

import numpy as np

import beds as B
import common as C

dw = C.dw
PHASES = ("build_grid", "compute_forces", "integrate", "read_back", "select", "receive")


def phase_work(pos, upper, k: int, steps: int) -> dict:
    sc = B.scene(upper, len(pos), k)
    sim = dw.Simulation(sc, devices=["cpu"] * k, initial=B.state(pos, True, sc.material.contact_slots))
    if sim._pool is not None:  # the same work, serially in this thread
        sim._pool.shutdown()
        sim._pool = None
    sim.step(10)
    acc = dict.fromkeys(PHASES, 0.0)
    for d in sim.devices:
        for m in PHASES:
            def timed(*a, _orig=getattr(d, m), _m=m, **kw):
                c0 = time.thread_time()
                out = _orig(*a, **kw)
                acc[_m] += time.thread_time() - c0
                return out
            setattr(d, m, timed)  # the instance attribute shadows the method
    c0 = time.thread_time()
    sim.step(steps)
    total = (time.thread_time() - c0) / steps
    stats = sim.stats["devices"]
    sim.close()
    row = {"K": k, "cpu_s_per_step": total, **{f"{m}_s": v / steps for m, v in acc.items()},
           "ghosts": [s["ghosts"] for s in stats], "owned": [s["owned"] for s in stats]}
    row["serial_s"] = total - sum(v / steps for v in acc.values())  # judge, exchange: the main thread's own
    return row


def host_cost(k: int, pool: bool, steps: int) -> float:
    """Process CPU seconds per step of a 64-particle settle scene on k devices (the kernels do next
    to nothing, so this is the host's work), with or without the device thread pool."""
    dims = (4, 4, 4)
    sc = B.scene(B.lattice_box(dims), 64, k)
    sim = dw.Simulation(sc, devices=["cpu"] * k, initial=B.state(B.lattice(dims), True, sc.material.contact_slots))
    if not pool and sim._pool is not None:
        sim._pool.shutdown()
        sim._pool = None
    sim.step(20)
    best = float("inf")
    for _ in range(3):
        c0 = time.process_time()
        sim.step(steps)
        best = min(best, (time.process_time() - c0) / steps)
    sim.close()
    return best


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=0, help="steps per measurement (default 200)")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    steps = args.steps or (10 if args.quick else 200)
    repeats = 1 if args.quick else args.repeats
    with np.load(B.SETTLED) as f:
        pos, upper = f["position"].astype(np.float64), f["upper"]
    res = C.Results(args, "cpu_work", n=len(pos), steps=steps)
    rows = []
    for _ in range(repeats):
        for k in (1, 2):
            row = phase_work(pos, upper, k, steps)
            res.add(row)
            rows.append(row)
    host = {"1": host_cost(1, False, 10 * steps), "2 serial": host_cost(2, False, 10 * steps),
            "2 pool": host_cost(2, True, 10 * steps)}
    one = min(r["cpu_s_per_step"] for r in rows if r["K"] == 1)
    two = [r for r in rows if r["K"] == 2]
    two_best = min(two, key=lambda r: r["cpu_s_per_step"])
    res.doc["summary"] = {
        "host_s_per_step": host, "extra_cpu_2dev": two_best["cpu_s_per_step"] / one - 1.0,
        "bound_2dev_speedup": one / (two_best["cpu_s_per_step"] / 2 + two_best["serial_s"]),
    }
    for r in rows:
        r["CPU ms/step"] = r["cpu_s_per_step"] * 1e3
        for m in PHASES + ("serial",):
            r[m] = r[f"{m}_s"] * 1e3
    res.doc["table"] = C.table(rows, ["K", "CPU ms/step", *PHASES, "serial", "ghosts"],
                               f"CPU ms per step by phase, settled {len(pos)} bed, K = 2 serial")
    s = res.doc["summary"]
    print("host CPU per step (64 particles): " + ", ".join(f"{k} device(s) {v * 1e3:.3f} ms" for k, v in host.items())
          + f"; "
          f"2 devices do {100 * s['extra_cpu_2dev']:.0f} % more CPU work; bound on two free cores "
          f"{s['bound_2dev_speedup']:.2f}x")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
