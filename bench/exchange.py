"""Selection + transfer cost per step: grid-column selection against the prefix-sum baseline.

The baseline runs at its best: one flag kernel, two scans and two compactions enqueued right
after integration, its two counts read back with the monitor (the sync every step has), no
sync of its own. The headline is the whole step's time, prefix over grid, in the same run.

K = 2, 4, 8 slabs of a lattice gas (n particles per slab, cube-shaped slabs, random velocities,
max Courant about 0.009, walled box). For each (K, n) both selections run the same scene; the
phases of each step are timed by wrapping Simulation._map (synchronised per phase on CUDA, where
the K partitions share one GPU). Reported per step: select and transfer time (summed over the
partitions on one GPU; wall time of the thread pool on CPU), particles and bytes received, how
many more the grid's two-column send moves than the exact (prefix) set, and the exchange share
of the step.

--scene bed: the scene users run instead, the settled dense bed with friction history (beds.py,
tiled to n per slab, K = 2 and 4 slabs along x) with contact candidates (the exchange at a rebuild,
every 66-200 steps in bench/README's runs, a ghost refresh between), both selections, over 200 steps; and the same
bed on one device in the same run (`step_ratio_vs_one`: what partitioning costs). The phases' share
("share %") syncs after each phase, so on CUDA it counts a round trip per slab and phase that the
step itself may overlap; "step share %" counts the ghost refresh in step time instead: the same
run with the refresh skipped (without_refresh), uninstrumented and alternated, subtracted from the
run with it, plus select and receive (the rebuilds' sends, from the phase timer).

    python bench/exchange.py [--device cuda:0] [--quick] [--scene gas|bed]
"""

from __future__ import annotations

import warp as wp

import beds as B
import common as C

dw = C.dw


class ReceiveTimer(C.PhaseTimer):
    """PhaseTimer with the transfer phase's two parts apart: receive (the copies of the neighbours'
    send sets, at a rebuild with contact candidates) and refresh (the ghost refresh between)."""

    PHASES = {**C.PhaseTimer.PHASES, "receive": "receive", "refresh_ghosts": "refresh"}


def without_refresh(sim):
    """sim with the ghost refresh between list rebuilds skipped (the ghosts keep the values of the
    last build; timing only: its forces at the slab edges are not the run's): the step that the
    refresh's marginal cost is measured against."""
    sim._refresh_ghosts = lambda early=False: None
    sim._refresh_in_thread = lambda d: None
    return sim


def refresh_cost(scene, initial, k, device, selection, warm, steps, repeats=2) -> dict:
    """The ghost refresh's cost in step time, uninstrumented: the same run with and without it
    (without_refresh), alternated `repeats` times, best of each; the rebuilds of each (equal counts
    keep the two windows' work the same but for the refresh)."""
    sims = {}
    for variant in ("with", "without"):
        sim = dw.Simulation(scene, devices=C.devices_for(device, k), selection=selection, initial=initial)
        sims[variant] = without_refresh(sim) if variant == "without" else sim
        C.warm_up(sim, warm)
    times = {v: [] for v in sims}
    rebuilds = {v: sim.devices[0].counts["rebuilds"] for v, sim in sims.items()}
    for _ in range(repeats):
        for v, sim in sims.items():
            times[v].append(C.timed_steps(sim, steps, device) / steps)
    out = {f"step_{v}_refresh_s": min(t) for v, t in times.items()}
    out.update({f"rebuilds_{v}_refresh": sims[v].devices[0].counts["rebuilds"] - rebuilds[v] for v in sims})
    for sim in sims.values():
        sim.close()
    return out


def run_case(scene, initial, k, device, selection, warm, steps, listed=False, marginal=False):
    if listed:
        scene = scene.with_overrides(["neighbor.list='skin'"])
    sim = dw.Simulation(scene, devices=C.devices_for(device, k), selection=selection, initial=initial)
    C.warm_up(sim, warm)
    # uninstrumented step time
    t_plain = C.timed_steps(sim, steps, device) / steps
    r0, b0 = C.exchange_counts(sim)
    f0 = sim.counters["fallbacks"]
    rebuilds = sim.devices[0].counts["rebuilds"]
    pt = ReceiveTimer(sim, device)
    pt.run(steps)
    rebuilds = sim.devices[0].counts["rebuilds"] - rebuilds
    pt.detach()
    r1, b1 = C.exchange_counts(sim)
    ph = pt.per_step()
    receive = ph.pop("receive")
    ph["transfer"] = receive + ph.pop("refresh")
    out = {
        "selection": selection + ("+list" if listed else ""), "K": k, "N": scene.n_particles, "n_per_device": scene.n_particles // k,
        "steps": steps, "step_s": t_plain, "phases_s": ph,
        "select_s": ph["select"], "transfer_s": ph["transfer"], "exchange_s": ph["select"] + ph["transfer"],
        "exchange_share": (ph["select"] + ph["transfer"]) / ph["total"],
        "received_per_step": (r1 - r0) / steps, "bytes_per_step": (b1 - b0) / steps,
        "fallbacks": sim.counters["fallbacks"] - f0, "max_courant": sim.counters["max_courant"],
        "owned": [d["owned"] for d in sim.stats["devices"]],
        **({"rebuild_interval": steps / max(1, rebuilds)} if listed else {}),
    }
    sim.close()
    if marginal:  # the refresh in step time, and the exchange's share with it
        out.update(refresh_cost(scene, initial, k, device, selection, warm, steps))
        refresh = max(0.0, out["step_with_refresh_s"] - out["step_without_refresh_s"])
        out["refresh_marginal_s"] = refresh
        out["receive_s"] = receive
        out["exchange_step_share"] = (ph["select"] + receive + refresh) / out["step_with_refresh_s"]
    return out


def bed_rows(args, res, cuda: bool) -> list:
    """--scene bed: the settled bed with history, n per slab, K slabs, both selections with the list,
    against the same bed on one device."""
    ks, steps = ([2], 20) if args.quick else ([2, 4], 200)
    n = 1_000_000 if cuda and not args.quick else 5_000
    rows = []
    for k in ks:
        if res.over_budget():
            print("budget reached: skipping the rest")
            break
        pos, upper = B.tiled(*B.tiles_for(k * n))
        scene = B.scene(upper, len(pos), k)
        initial = B.state(pos, True, scene.material.contact_slots)
        one = run_case(B.scene(upper, len(pos), 1), initial, 1, args.device, "grid", 20, steps, listed=True)
        for sel in ("grid", "prefix"):
            row = run_case(scene, initial, k, args.device, sel, 20, steps, listed=True, marginal=True)
            row["step_ratio_vs_one"] = one["step_s"] / row["step_s"]
            row["one_device_step_s"] = one["step_s"]
            res.add(row)
            rows.append(row)
            print(f"bed K={k} n={n} {sel}+list: step {row['step_s'] * 1e3:.3f} ms (one device "
                  f"{one['step_s'] * 1e3:.3f}), share {row['exchange_share']:.3f}, rebuild every "
                  f"{row['rebuild_interval']:.0f}", flush=True)
        g, p = rows[-2], rows[-1]
        for row in (g, p):
            row["step_ratio_prefix_over_grid"] = p["step_s"] / g["step_s"]
            row["exchange_ratio_prefix_over_grid"] = p["exchange_s"] / g["exchange_s"] if g["exchange_s"] else float("inf")
    return rows


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--scene", default="gas", choices=("gas", "bed"),
                    help="gas: the walled lattice gas (default); bed: the settled dense bed with history")
    args = ap.parse_args()
    wp.init()
    cuda = wp.get_device(args.device).is_cuda
    if args.scene == "bed":
        res = C.Results(args, "exchange_bed", scene="bed")
        rows = bed_rows(args, res, cuda)
        for r in rows:
            r.update({"step ms": r["step_s"] * 1e3, "one device ms": r["one_device_step_s"] * 1e3,
                      "select us": r["select_s"] * 1e6, "transfer us": r["transfer_s"] * 1e6,
                      "share %": 100 * r["exchange_share"], "rebuild every": r["rebuild_interval"],
                      "refresh us (step)": r["refresh_marginal_s"] * 1e6, "step share %": 100 * r["exchange_step_share"],
                      "rebuilds with/without": f"{r['rebuilds_with_refresh']}/{r['rebuilds_without_refresh']}"})
        res.doc["table"] = C.table(rows, ["K", "n_per_device", "selection", "step ms", "one device ms",
                                          "step_ratio_vs_one", "select us", "transfer us", "share %",
                                          "refresh us (step)", "step share %", "rebuilds with/without",
                                          "step_ratio_prefix_over_grid", "rebuild every", "fallbacks"],
                                   f"exchange on the settled bed with history, {args.device} "
                                   f"({res.doc['machine']['device_name']})")
        res.save()
        print(res.doc["table"])
        print(f"wrote {res.path}")
        return
    if args.quick:
        ks, ns, steps = [2, 4], [2000], 3
    elif cuda:
        ks, ns, steps = [2, 4, 8], [10_000, 100_000, 1_000_000], 20
    else:
        ks, ns, steps = [2, 4, 8], [10_000, 100_000], 20  # several rebuild cycles of the list rows
    res = C.Results(args, "exchange", K=ks, n_per_device=ns)
    rows = []
    for n in ns:
        m = max(4, round(n ** (1 / 3)))
        for k in ks:
            if res.over_budget():
                print("budget reached: skipping the rest")
                break
            scene, initial = C.gas_scene((k * m, m, m), k)
            pair = {}
            for sel in ("grid", "prefix"):
                row = run_case(scene, initial, k, args.device, sel, 3, steps)
                pair[sel] = row
            g, p = pair["grid"], pair["prefix"]
            # contact candidates: the exchange (grid columns) only at a rebuild, a ghost refresh between
            listed = run_case(scene, initial, k, args.device, "grid", 3, steps, listed=True)
            listed["step_ratio_grid_over_list"] = g["step_s"] / listed["step_s"]
            res.add(listed)
            rows.append(listed)
            for row in (g, p):
                row["select_ratio_prefix_over_grid"] = p["select_s"] / g["select_s"] if g["select_s"] else float("inf")
                row["exchange_ratio_prefix_over_grid"] = p["exchange_s"] / g["exchange_s"] if g["exchange_s"] else float("inf")
                row["step_ratio_prefix_over_grid"] = p["step_s"] / g["step_s"]
                row["extra_sent_vs_exact"] = g["received_per_step"] - p["received_per_step"]
                row["sent_ratio_vs_exact"] = g["received_per_step"] / p["received_per_step"] if p["received_per_step"] else float("inf")
                res.add(row)
                rows.append(row)
            print(f"K={k} n={n}: step grid {g['step_s'] * 1e3:.3f} ms, prefix {p['step_s'] * 1e3:.3f} ms "
                  f"(x{p['step_s'] / g['step_s']:.3f}); select grid {g['select_s'] * 1e6:.1f} us, prefix "
                  f"{p['select_s'] * 1e6:.1f} us; share grid {g['exchange_share']:.3f} prefix {p['exchange_share']:.3f}"
                  f"; list: step {listed['step_s'] * 1e3:.3f} ms, share {listed['exchange_share']:.3f}",
                  flush=True)
    for r in rows:
        r["select us"] = r["select_s"] * 1e6
        r["transfer us"] = r["transfer_s"] * 1e6
        r["step ms"] = r["step_s"] * 1e3
        r["KB/step"] = r["bytes_per_step"] / 1e3
        r["share %"] = 100 * r["exchange_share"]
        r["prefix/grid sel"] = r.get("select_ratio_prefix_over_grid", "")
        r["prefix/grid exch"] = r.get("exchange_ratio_prefix_over_grid", "")
        r["prefix/grid step"] = r.get("step_ratio_prefix_over_grid", "")
        r["grid/list step"] = r.get("step_ratio_grid_over_list", "")
        r["rebuild every"] = r.get("rebuild_interval", "")
    res.doc["table"] = C.table(rows, ["K", "n_per_device", "selection", "step ms", "select us", "transfer us",
                                      "share %", "received_per_step", "KB/step", "sent_ratio_vs_exact",
                                      "prefix/grid sel", "prefix/grid exch", "prefix/grid step", "grid/list step",
                                      "rebuild every", "fallbacks"],
                               f"exchange on {args.device} ({res.doc['machine']['device_name']})")
    res.save()
    plot(res, rows, ks)
    print(f"wrote {res.path}")


def plot(res, rows, ks):
    plt = C.plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    for k, c in zip(ks, ("C0", "C1", "C2", "C3")):
        for sel, style in (("grid", "o-"), ("prefix", "s--"), ("grid+list", "^:")):
            rs = [r for r in rows if r["K"] == k and r["selection"] == sel]
            if not rs:
                continue
            x = [r["n_per_device"] for r in rs]
            axes[0].plot(x, [r["select_s"] * 1e6 for r in rs], style, color=c, label=f"{sel} K={k}")
            axes[1].plot(x, [r["exchange_share"] * 100 for r in rs], style, color=c, label=f"{sel} K={k}")
            axes[2].plot(x, [r["bytes_per_step"] / 1e6 for r in rs], style, color=c, label=f"{sel} K={k}")
    axes[0].set_ylabel("selection time per step [us]")
    axes[1].set_ylabel("select + transfer, % of step")
    axes[1].axhline(5, color="gray", ls=":")
    axes[2].set_ylabel("MB received per step (all devices)")
    for a in axes:
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("particles per device")
        a.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"exchange: grid vs prefix selection, {res.doc['machine']['device_name']}")
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)


if __name__ == "__main__":
    main()
