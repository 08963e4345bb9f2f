"""What the end steps of contacts cost the list force kernels on the dense bed, CPU or GPU.

The first and last step of a hertz contact follow the continuous law (contact.hertz_entry /
hertz_exit: RK4 integrations a few hundred flops long). Only a contact that takes one computes
it, but on a GPU the code's registers lower every warp's occupancy. This times each force kernel
(the half list's first launch, the full list's one launch, the every-step grid's) on the settled
bed tiled to --n particles with the arguments a Simulation launches it with: with the end steps inline ("one"),
split into a pass over the rows none of whose contacts is due one and a pass over the queued rest
("split", contact.PASSES: what a GPU device runs; "plain" its first launch alone, "ends ms" the
difference), and with the centred law at every step ("no end steps":
bench/entry_phase.py's old scheme, the floor), alternated `--repeats` times with the springs
restored before each batch. On CUDA it also reads each kernel's registers and local bytes
per thread (cuFuncGetAttribute). Also counted on the bed as the kernels see it: the pair contacts
in an end step by contact.hertz_normal's conditions (share of contacts, and of groups of 32
consecutive rows, a warp, that hold one; from the list's rows), and the rows the split queued.

    python bench/end_steps.py [--n 4000000] [--launches 20] [--repeats 3] [--quick]
"""

from __future__ import annotations

import ctypes
import time

import numpy as np

import beds as B
import common as C
import entry_phase as EP
from dem_warp import device as D
from dem_warp import half_list as HL
from dem_warp import contact as CT

dw = C.dw
wp = C.wp

#: (label, mu, tangential, neighbor settings): the half list, the full list and the every-step grid
CASES = (("frictionless, half list", 0.0, "viscous", ("skin", True)),
         ("history, half list", 0.5, "history", ("skin", True)),
         ("frictionless, full list", 0.0, "viscous", ("skin", False)),
         ("history, full list", 0.5, "history", ("skin", False)),
         ("frictionless, every-step grid", 0.0, "viscous", ("every_step", True)),
         ("history, every-step grid", 0.5, "history", ("every_step", True)))


def cuda_attributes(hooks) -> dict:
    """Registers and local bytes per thread of a CUDA kernel (its hooks: a recorded launch's, or
    Module.get_kernel_hooks')."""
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return {}
    handle = hooks.forward
    handle = ctypes.c_void_p(getattr(handle, "value", handle))
    out = {}
    for name, attr in (("registers", 4), ("local_bytes", 3)):
        value = ctypes.c_int(0)
        if cuda.cuFuncGetAttribute(ctypes.byref(value), attr, handle) == 0:
            out[name] = value.value
    return out


def end_step_census(sim) -> dict:
    """Pair contacts in their first or last step by hertz_normal's conditions (float64 NumPy on the
    device's state): their share of the contacts, and of groups of 32 consecutive rows (a warp)
    that hold at least one."""
    d = sim.devices[0]
    lo, hi = int(d.host_bounds[0]), int(d.host_bounds[1])
    x, v, r = (a.numpy().astype(np.float64) for a in (d.state.x, d.state.v, d.state.radius))
    cand, count = d.lists.cand.numpy(), d.lists.count.numpy()
    rs, cs = d.lists.strides
    m = sim.model
    dt = m.dt
    rho = m.contact.density
    e = float(np.exp(m.contact.log_restitution))
    rows, cols = [], []
    for k in range(int(count[lo:hi].max())):
        i = np.arange(lo, hi)[count[lo:hi] > k]
        c = cand[i * rs + k * cs]
        keep = c >= 0
        rows.append(i[keep])
        cols.append(c[keep])
    i, j = np.concatenate(rows), np.concatenate(cols)
    d_ij = x[i] - x[j]
    dist = np.linalg.norm(d_ij, axis=1)
    delta = r[i] + r[j] - dist
    touching = (delta > 0) & (dist > 0)
    i, j, d_ij, dist, delta = i[touching], j[touching], d_ij[touching], dist[touching], delta[touching]
    n = d_ij / dist[:, None]
    vn = np.einsum("ij,ij->i", v[i] - v[j], n)
    mass = 4.0 / 3.0 * np.pi * r ** 3 * rho
    m_eff = mass[i] * mass[j] / (mass[i] + mass[j])
    r_eff = r[i] * r[j] / (r[i] + r[j])
    e_star = m.contact.modulus_pair
    spring = 4.0 / 3.0 * e_star * np.sqrt(r_eff) * delta ** 1.5
    entry = (vn < 0) & (delta <= -vn * dt * (1.0 + CT.ENTRY_LAG))
    exit_ = (vn > 0) & (delta <= (vn + spring * dt / m_eff) * dt)
    ends = entry | exit_
    warps = np.zeros((hi - lo + 31) // 32, bool)
    np.logical_or.at(warps, (i[ends] - lo) // 32, True)
    return {"contacts": int(len(i)), "end_steps": int(ends.sum()), "entry": int(entry.sum()), "exit": int(exit_.sum()),
            "end_share": float(ends.mean()) if len(i) else 0.0, "warps_with_one": float(warps.mean()),
            "restitution": e}


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=0, help="particles (tiles of the settled 10k bed; default 4M on CUDA, "
                                                   "10k on the CPU)")
    ap.add_argument("--launches", type=int, default=0, help="launches per timed batch (default 20 CUDA, 10 CPU)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cuda = args.device.startswith("cuda")
    n = args.n or (4_000_000 if cuda else 10_000)
    if args.quick:
        n, args.repeats = 10_000, 1
    launches = args.launches or (20 if cuda else 10)
    tx, ty = B.tiles_for(n)
    pos, upper = B.tiled(tx, ty)
    res = C.Results(args, "end_steps", n=len(pos), launches=launches, repeats=args.repeats,
                    note="ms per launch of the force kernel (best of the repeats); plain: the same kernel with the "
                         "centred law at every step (no end steps); end_share: pair contacts in an end step; "
                         "warps_with_one: groups of 32 rows holding one")
    made, built = {}, []
    replay = D.Device._replay

    def spy(self, key, make):
        if key not in self._recorded:
            made[key] = make()
        return replay(self, key, make)

    factories = {"pair_kernel": D.pair_kernel, "list_force_kernel": D.list_force_kernel}
    splits = D.splits_end_steps

    def recorder(name):
        def build(*a, **k):
            built.append((name, a, k))
            return factories[name](*a, **k)
        return build

    D.Device._replay = spy
    D.pair_kernel, D.list_force_kernel = recorder("pair_kernel"), recorder("list_force_kernel")
    D.splits_end_steps = lambda device: True  # the split's buffers (queue, second springs) on any device
    rows = []
    try:
        for label, mu, tangential, (listing, newton) in CASES:
            if args.quick and not (newton and listing == "skin"):
                continue
            made.clear()
            built.clear()
            sc = B.scene(upper, len(pos), 1, friction=mu, tangential=tangential).with_overrides(
                [f"neighbor.list='{listing}'", f"neighbor.newton={str(newton).lower()}"])
            slots = sc.material.contact_slots if tangential == "history" else 0
            sim = dw.Simulation(sc, devices=[args.device], initial=B.state(pos, mu > 0, slots))
            d = sim.devices[0]
            C.warm_up(sim, 20)
            if listing == "skin":
                census = end_step_census(sim)
                # the arguments of the first recorded "plain" launch (the same for all three passes)
                _, dim, inputs, outputs = next(v for k, v in made.items() if k[:2] == ("force", "plain"))
                name, fa, fk = built[-1]
                factory = HL.pair_kernel if name == "pair_kernel" else CT.list_force_kernel
                xi = d.lists.xi

                def kernel(p):
                    return factory(*fa[:7], p, **fk)
            else:  # the grid's kernel reads the slots (hist_xi) and writes the next ones: nothing to restore
                census = {}
                dim, (inputs, outputs), xi = d.n, d._contact_args(), d.state.hist_xi

                def kernel(p):
                    return CT.contact_kernel(*sim.model.features, passes=p)
            kernels = {p: kernel(p) for p in CT.PASSES}
            EP.use_scheme("old")
            kernels["no end steps"] = kernel("one")
            EP.use_scheme("new")
            cmds = {k: wp.launch(kern, dim=dim, inputs=inputs, outputs=outputs, record_cmd=True)
                    for k, kern in kernels.items()}
            count = d.end_count
            batches = {"one": [cmds["one"]], "split": [count.zero_, cmds["plain"], cmds["ends"]],
                       "no end steps": [cmds["no end steps"]], "plain": [count.zero_, cmds["plain"]]}
            saved = wp.clone(xi)
            for batch in batches.values():  # load and run once each
                wp.copy(xi, saved)
                for call in batch:
                    getattr(call, "launch", call)()
            queued = int(count.numpy()[0])
            C.sync(args.device)
            times = {k: [] for k in batches}
            for _ in range(args.repeats):
                for key, batch in batches.items():
                    wp.copy(xi, saved)
                    C.sync(args.device)
                    t0 = time.perf_counter()
                    for _ in range(launches):
                        for call in batch:
                            getattr(call, "launch", call)()
                    C.sync(args.device)
                    times[key].append((time.perf_counter() - t0) / launches)
            wp.copy(xi, saved)
            best = {k: min(t) for k, t in times.items()}
            row = {"case": label, "N": len(pos), **{f"{k} ms": t * 1e3 for k, t in best.items()},
                   "one/split": best["one"] / best["split"], "split/no end steps": best["split"] / best["no end steps"],
                   "ends ms": (best["split"] - best["plain"]) * 1e3,
                   "queued_rows": queued, "times_s": times, **census}
            if cuda:
                for key in kernels:
                    for a, value in cuda_attributes(cmds[key].hooks).items():
                        row[f"{key} {a}"] = value
            rows.append(row)
            res.add(row)
            res.save()  # a GPU call cut short keeps what it measured
            print({k: v for k, v in row.items() if k != "times_s"}, flush=True)
            sim.close()
            del sim
    finally:
        D.Device._replay = replay
        D.pair_kernel, D.list_force_kernel = factories["pair_kernel"], factories["list_force_kernel"]
        D.splits_end_steps = splits
    cols = ["case", "N", "one ms", "split ms", "no end steps ms", "one/split", "split/no end steps", "plain ms",
            "ends ms", "queued_rows", "end_share", "warps_with_one"]
    if cuda:
        cols += [c for c in rows[0] if c.endswith("registers") or c.endswith("local_bytes")]
    res.doc["table"] = C.table(rows, cols, f"force launches: end steps inline (one), in their own launch "
                                           f"(split: contact.PASSES), none (the centred law) on {args.device}")
    res.save()
    print(f"wrote {res.path}")

if __name__ == "__main__":
    main()
