"""CPU work of a step by phase, 1 device against 2, on the settled 10k bed: why 2 CPU devices
fall short of 2x.

Thread CPU time per phase (so other processes on the machine matter less than in wall time), with
the 2-device run done serially in the main thread (its thread pool removed: the same work, no
threads), repeated `--repeats` times. Then the host cost of a step alone: process CPU time per step
of a 64-particle scene (the kernels do next to nothing), 1 device, 2 serially, 2 with the pool.
`bound_2dev_speedup` = 1-device CPU / (2-device CPU / 2 + its serial part): what 2 devices could
reach on two free cores with this work. Also: the contact slots' gather (state.move_slots_kernel,
one thread per slot) against one thread per particle looping its slots, on the bed's sort order;
and candidates per particle: dem_warp's 27 voxels against LIGGGHTS' half neighbour list on the
same bed (its log's "Ave neighs/atom", when LIGGGHTS is installed).

    python bench/cpu_work.py [--steps 200] [--quick]
"""

from __future__ import annotations

import re
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import warp as wp

import beds as B
import common as C
import dense_bed as D
from dem_warp.state import move_slots_kernel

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


@wp.kernel(enable_backward=False)
def gather_slots_per_particle(index: wp.array[wp.int32], width: int, hist_id: wp.array[wp.int32],
                              hist_xi: wp.array[wp.vec3], hist_id_out: wp.array[wp.int32],
                              hist_xi_out: wp.array[wp.vec3]):
    """The alternative layout of the work: one thread per particle copies its `width` slots."""
    i = wp.tid()
    s = index[i] * width
    d = i * width
    for k in range(width):
        hist_id_out[d + k] = hist_id[s + k]
        hist_xi_out[d + k] = hist_xi[s + k]


def slot_gather(pos, slots: int = 12, reps: int = 30) -> dict:
    """CPU seconds (best of reps) of gathering every particle's slots in the bed's cell order."""
    n = len(pos)
    order = np.lexsort(np.floor(pos / (2 * B.RADIUS)).astype(np.int64).T[::-1]).astype(np.int32)
    rng = np.random.default_rng(0)
    index = wp.array(order, device="cpu")
    hid = wp.array(rng.integers(-1, n, n * slots).astype(np.int32), device="cpu")
    hxi = wp.array(rng.random((n * slots, 3)), dtype=wp.vec3, device="cpu")
    outs = [(wp.zeros_like(hid), wp.zeros_like(hxi)) for _ in range(2)]
    calls = {
        "per_slot": lambda: wp.launch(move_slots_kernel("gather"), dim=n * slots,
                                      inputs=[index, None, 0, 0, slots, hid, hxi], outputs=list(outs[0]), device="cpu"),
        "per_particle": lambda: wp.launch(gather_slots_per_particle, dim=n, inputs=[index, slots, hid, hxi],
                                          outputs=list(outs[1]), device="cpu"),
    }
    best = {}
    for name, fn in calls.items():
        fn()
        best[name] = float("inf")
        for _ in range(reps):
            c0 = time.thread_time()
            fn()
            best[name] = min(best[name], time.thread_time() - c0)
    assert (outs[0][0].numpy() == outs[1][0].numpy()).all() and (outs[0][1].numpy() == outs[1][1].numpy()).all()
    return best


def candidates(pos, upper) -> dict:
    """Candidates per particle: dem_warp's 27 voxels (each pair seen from both sides) and, with
    LIGGGHTS installed, its half neighbour list (skin as in dense_bed.py) on the same bed."""
    vox = B.scene(upper, len(pos), 1).voxel_size
    cells = Counter(map(tuple, np.floor(pos / vox).astype(np.int64)))
    near = sum(cells.get((a + i, b + j, c + k), 0) for (a, b, c), m in cells.items()
               for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) for _ in range(m))
    out = {"dem_warp_27_voxels": (near - len(pos)) / len(pos)}
    binary = D.liggghts_binary()
    if binary:
        with tempfile.TemporaryDirectory() as tmp:
            lig = D.Liggghts(binary, upper, pos, Path(tmp))
            text = D.LIGGGHTS_SETTLE.format(data=lig.data, steps=1, restart=Path(tmp) / "r", dump=Path(tmp) / "d",
                                            **lig.model)
            D.liggghts_call(binary, 1, text, "neighbours", Path(tmp))
            m = re.search(r"Ave neighs/atom = ([0-9.eE+-]+)", (Path(tmp) / "log.neighbours").read_text())
            out["liggghts_half_list"] = float(m.group(1))
    return out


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
    gather = slot_gather(pos)
    res.doc["summary"] = {
        "slot_gather_cpu_s": gather, "candidates_per_particle": candidates(pos, upper),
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
    print(f"slot gather of {len(pos)} x 12 slots: one thread per slot {gather['per_slot'] * 1e3:.3f} ms, "
          f"one per particle {gather['per_particle'] * 1e3:.3f} ms of CPU; candidates per particle: "
          + ", ".join(f"{k} {v:.2f}" for k, v in s["candidates_per_particle"].items()))
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
