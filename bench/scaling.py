"""Strong scaling: one scene on 1, 2, 4 devices, with and without exchange time (Harada Fig. 7.14).

CPU: K partitions on "cpu", one thread each (this machine's core count bounds the speedup).
CUDA: K partitions of one GPU (cuda:0, one stream each): there the "speedup" is below 1 and
1 - T_1/T_K is the cost of partitioning (more launches, ghosts, exchange, host syncs).
Step times are uninstrumented (synchronised at the ends); the exchange share comes from a
second, phase-timed run of the same simulation, and "without exchange" subtracts that share.

--scene bed: the scene users run instead, the settled dense bed with friction history (beds.py,
tiled to 10k and 50k spheres on the CPU, issue 14's sizes; 1M and 4M on CUDA) with contact
candidates, on 1 and 2 devices.

    python bench/scaling.py [--device cuda:0] [--quick] [--scene gas|bed]
"""

from __future__ import annotations

import os

import warp as wp

import beds as B
import common as C

dw = C.dw


def gas_cases(args, cuda: bool) -> tuple:
    """([(N, simulation for k devices, steps)], ks): the walled lattice gas on the every-step grid."""
    if args.quick:
        sizes, steps = [(24, 12, 12)], 3
    elif cuda:
        sizes, steps = [(160, 80, 80), (256, 128, 128)], 20
    else:
        sizes, steps = [(96, 32, 32)], 10

    def case(dims):
        scene, initial = C.gas_scene(dims, 1)

        def make(k):
            sim = dw.Simulation(scene, devices=C.devices_for(args.device, k), initial=initial)
            sim.step(3)
            return sim
        return scene.n_particles, make, steps
    return [case(dims) for dims in sizes], [1, 2, 4]


def bed_cases(args, cuda: bool) -> tuple:
    """The settled bed with history and contact candidates, tiled to each size; steps such that a
    window is about a second of CPU (a rebuild cycle is 70-200 steps)."""
    if args.quick:
        sizes = [(10_000, 5)]
    elif cuda:
        sizes = [(1_000_000, 200), (4_000_000, 200)]
    else:
        sizes = [(10_000, 300), (50_000, 60)]

    def case(n, steps):
        pos, upper = B.tiled(*B.tiles_for(n))

        def make(k):
            sc = B.scene(upper, len(pos), k).with_overrides(["neighbor.list='skin'"])
            sim = dw.Simulation(sc, devices=C.devices_for(args.device, k),
                                initial=B.state(pos, True, sc.material.contact_slots))
            C.warm_up(sim, 20)
            return sim
        return len(pos), make, steps
    return [case(n, steps) for n, steps in sizes], [1, 2]


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds (best is kept)")
    ap.add_argument("--scene", default="gas", choices=("gas", "bed"),
                    help="gas: the walled lattice gas (default); bed: the settled dense bed with history and the list")
    args = ap.parse_args()
    wp.init()
    cuda = wp.get_device(args.device).is_cuda
    cases, ks = (bed_cases if args.scene == "bed" else gas_cases)(args, cuda)
    res = C.Results(args, "scaling" + ("_bed" if args.scene == "bed" else ""), K=ks, cores=os.cpu_count(),
                    scene=args.scene)
    rows = []
    for n, make, steps in cases:
        if res.over_budget():
            break
        sims = {k: make(k) for k in ks}
        # interleaved repeats, best of each: the CPU machine is shared, so take the least-disturbed
        best = {k: float("inf") for k in ks}
        for _ in range(args.repeats):
            for k in ks:
                best[k] = min(best[k], C.timed_steps(sims[k], steps, args.device) / steps)
        base = best[1]
        for k in ks:
            sim, t = sims[k], best[k]
            pt = C.PhaseTimer(sim, args.device)
            pt.run(steps)
            pt.detach()
            ph = pt.per_step()
            share = (ph["select"] + ph["transfer"]) / ph["total"]
            t_noex = t * (1 - share)
            row = {"N": n, "K": k, "steps": steps, "repeats": args.repeats, "step_s": t,
                   "exchange_share": share, "step_without_exchange_s": t_noex, "speedup": base / t,
                   "speedup_without_exchange": base / t_noex,
                   "efficiency": base / t / k, "partition_cost": t / base - 1.0, "phases_s": ph,
                   "particle_steps_per_s": n / t,
                   "ghosts": sum(d["ghosts"] for d in sim.stats["devices"]),
                   "owned": [d["owned"] for d in sim.stats["devices"]],
                   "fallbacks": sim.counters["fallbacks"], "load_average": list(os.getloadavg())}
            sim.close()
            res.add(row)
            rows.append(row)
            print(f"N={row['N']} K={k}: {t * 1e3:.2f} ms/step speedup {row['speedup']:.2f} "
                  f"(without exchange {row['speedup_without_exchange']:.2f})", flush=True)
        del sims
    for r in rows:
        r["ms/step"] = r["step_s"] * 1e3
        r["exch %"] = 100 * r["exchange_share"]
        r["ms w/o exch"] = r["step_without_exchange_s"] * 1e3
    cols = ["N", "K", "ms/step", "exch %", "ms w/o exch", "speedup", "speedup_without_exchange", "efficiency", "ghosts"]
    if cuda:
        cols.append("partition_cost")
    res.doc["table"] = C.table(rows, cols, f"strong scaling on {args.device} ({res.doc['machine']['device_name']}, "
                                           f"{os.cpu_count()} CPU cores)")
    res.save()
    plot(res, rows, ks)
    print(f"wrote {res.path}")


def plot(res, rows, ks):
    plt = C.plt()
    fig, a = plt.subplots(figsize=(6, 4.5))
    for n in sorted({r["N"] for r in rows}):
        rs = [r for r in rows if r["N"] == n]
        a.plot([r["K"] for r in rs], [r["speedup"] for r in rs], "o-", label=f"N={n}, total")
        a.plot([r["K"] for r in rs], [r["speedup_without_exchange"] for r in rs], "s--", label=f"N={n}, without exchange")
    a.plot(ks, ks, ":", color="gray", label="ideal")
    a.set_xlabel("devices (partitions)")
    a.set_ylabel("speedup T1 / TK")
    a.set_xticks(ks)
    a.grid(True, alpha=0.3)
    a.legend(fontsize=8)
    a.set_title(f"strong scaling, {res.doc['machine']['device_name']} ({res.doc['machine']['cpu_count']} cores)")
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)


if __name__ == "__main__":
    main()
