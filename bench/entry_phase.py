"""Accuracy per cost of the hooke end-step correction: worst error over entry phases against cost.

Old scheme: the plain discrete-matched spring-dashpot (exact only when a contact starts and ends on a
step), restored in this process by swapping the law functions of contact.py for plain ones. New
scheme: the shipped law (first and last step of a contact land on the continuous pulse; contact.py
module doc). Both in the same run:
  - accuracy: per restitution e and steps per contact S, one simulation of 16 head-on pairs whose
    contacts begin at phases (p + 0.5) / 16 of a step; worst and mean |e_meas / e - 1| and
    |t_c / (pi / w_d) - 1| over the phases (t_c from the free flights' zero crossings).
  - cost: wall seconds per step of a granular gas (hooke, e = 0.5, random velocities, 6 walls:
    every particle collides every few steps, so end steps are frequent), per scheme. Cost of a
    point = S x the step time (wall seconds per contact time).
  - hertz, old (the dashpot on the step's centred velocity at every step) and new (the first and
    last step of a contact on the continuous law), the same pairs against the continuous hertz +
    Tsuji law integrated by RK4 in NumPy (e_reference, tc_reference); cost: the same gas with
    hertz (E 1e7), per scheme, and dense_bed's settled 10k bed (contact candidates, history; it
    needs bench/results/dense_bed_settled.npz, which dense_bed.py --save-settled writes; not in --quick).
  - dt_fraction: S as a function of dt_fraction and e (S = t_c / (f dt_crit), both analytic), and
    per e the largest dt_fraction whose S, and every larger S swept, holds both errors < 1 %.

    python bench/entry_phase.py [--device cpu] [--quick]
"""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

import beds as B
import common as C

dw = C.dw
M = dw.materials
from dem_warp import contact as CT  # noqa: E402
from dem_warp import half_list as HL  # noqa: E402

R, RHO, K, V = 0.005, 2500.0, 1e4, 0.1
E_MOD, NU = 1e7, 0.3  # hertz
PHASES = 16


@wp.func
def plain_hooke_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    """The law before the correction: (k', c') matched to the discrete step, no end steps."""
    w0 = wp.sqrt(k / m_eff)
    theta = w0 * dt * wp.sqrt(1.0 - zeta * zeta)
    rho = wp.exp(theta * ln_e / wp.pi)
    sin_half = wp.sin(0.5 * theta)
    k_step = m_eff * ((1.0 - rho) * (1.0 - rho) + 4.0 * rho * sin_half * sin_half) / (dt * dt)
    return CT.LawCoef(k_step, (1.0 - rho * rho) * m_eff / dt, w0 * m_eff, 0.0, 0.0, 0.0, 0.0, 0.0)


@wp.func
def plain_hooke_normal(delta: float, vn: float, coef: CT.LawCoef, k: float, zeta: float):
    return wp.vec3(coef[0] * delta - coef[1] * vn, k, coef[2])


@wp.func
def plain_hertz_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    c0 = 2.0 * e_star * wp.sqrt(r_eff)
    return CT.LawCoef(c0, wp.sqrt(c0 * m_eff), 0.5 * dt / m_eff, 0.0, 0.0, 0.0, 0.0, 0.0)


@wp.func
def plain_hertz_normal(delta: float, vn: float, coef: CT.LawCoef, k: float, zeta: float):
    """The hertz law before its end steps: the dashpot on the centred velocity at every step."""
    root = wp.sqrt(delta)
    s_n = coef[0] * root
    damp = coef[1] * wp.sqrt(root)
    spring = 0.6666666666666666 * s_n * delta
    dashpot = 1.8257418583505538 * zeta * damp
    v_c = (vn + spring * coef[2]) / (1.0 + dashpot * coef[2])
    return wp.vec3(spring - dashpot * v_c, s_n, damp)


SHIPPED = (CT.hooke_coefficients, CT.hooke_normal, CT.hertz_coefficients, CT.hertz_normal)
PLAIN = (plain_hooke_coefficients, plain_hooke_normal, plain_hertz_coefficients, plain_hertz_normal)


def use_scheme(name: str):
    """Point contact.py's laws at the old or the new functions; kernels built after this use them."""
    CT.hooke_coefficients, CT.hooke_normal, CT.hertz_coefficients, CT.hertz_normal = SHIPPED if name == "new" else PLAIN
    for factory in (CT.contact_kernel, CT.list_force_kernel, CT.contact_response, CT.law_constants, CT.wall_response,
                    HL.pair_kernel, HL.pair_response):
        factory.cache_clear()


def t_contact(e):
    m_eff = 0.5 * M.sphere_mass(R, RHO)
    return M.hooke_contact_time(K, m_eff, e)


def steps_per_contact(e, dt_fraction):
    m_eff = 0.5 * M.sphere_mass(R, RHO)
    return t_contact(e) / (dt_fraction * M.hooke_critical_dt(K, m_eff, e))


def hertz_reference(e, steps=20000):
    """(e, t_c) of the continuous hertz + Tsuji law for this head-on pair: RK4 in NumPy at a step
    of ~t_c / 4000 (independent of the engine), zero crossings interpolated."""
    m = 0.5 * M.sphere_mass(R, RHO)
    c0 = 2.0 * M.effective_modulus(E_MOD, NU) * math.sqrt(0.5 * R)
    zeta = M.damping_ratio(e)

    def acc(d, rate):  # rate = d delta / dt = -v_n
        if d <= 0:
            return 0.0
        return -(2.0 / 3.0 * c0 * d**1.5 + 2.0 * math.sqrt(5.0 / 6.0) * zeta * math.sqrt(c0 * m) * d**0.25 * rate) / m

    d_max = (15.0 * m * V**2 / (16.0 * M.effective_modulus(E_MOD, NU) * math.sqrt(0.5 * R))) ** 0.4
    h = 2.0 * 2.9432 * d_max / V / steps
    d, r, t = 0.0, V, 0.0
    while True:
        k1 = (r, acc(d, r))
        k2 = (r + 0.5 * h * k1[1], acc(d + 0.5 * h * k1[0], r + 0.5 * h * k1[1]))
        k3 = (r + 0.5 * h * k2[1], acc(d + 0.5 * h * k2[0], r + 0.5 * h * k2[1]))
        k4 = (r + h * k3[1], acc(d + h * k3[0], r + h * k3[1]))
        dn = d + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        rn = r + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if t > 0 and dn <= 0:
            return -rn / V, t + h * d / (d - dn)
        d, r, t = dn, rn, t + h


def pairs(e, S, device, law="hooke", reference=None):
    e_ref, t_c = reference if reference else (e, t_contact(e))
    dt = t_c / S
    pos, vel = [], []
    for p in range(PHASES):
        gap = V * dt * (1.0 + (p + 0.5) / PHASES)
        y = -0.9 + 0.1 * p
        pos += [[-R - gap / 2, y, 0.0], [R + gap / 2, y, 0.0]]  # near the domain centre: fine float32
        vel += [[V / 2, 0, 0], [-V / 2, 0, 0]]
    scene = dw.Scene.from_dict({
        "simulation": {"dt": dt, "force_dt": True, "steps": 1},
        "domain": {"lower": [-1, -1, -0.01], "upper": [1, 1, 0.01]},
        "material": ({"model": "hooke", "density": RHO, "stiffness": K, "restitution": e} if law == "hooke" else
                     {"model": "hertz", "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": e}),
        "particles": [{"kind": "list", "radius": R, "positions": pos, "velocities": vel}],
    })
    sim = dw.Simulation(scene, devices=[device])
    order = np.argsort(sim.gather()["id"])
    gaps = []
    for _ in range(int(2.5 * S) + 3):
        sim.step(1)
        x = sim.gather()["position"].astype(np.float64)[order]
        gaps.append(x[1::2, 0] - x[0::2, 0] - 2 * R)
    v = sim.gather()["velocity"].astype(np.float64)[order]
    sim.close()
    rest = (v[1::2, 0] - v[0::2, 0]) / V
    times = []
    for g in np.array(gaps).T:
        inside = np.flatnonzero(g < 0)
        a, b = inside[0], inside[-1]
        times.append(((b + g[b] / (g[b] - g[b + 1])) - ((a - 1) + g[a - 1] / (g[a - 1] - g[a]))) * dt)
    de, dtc = np.abs(rest / e_ref - 1), np.abs(np.array(times) / t_c - 1)
    return {"e_worst": float(de.max()), "e_mean": float(de.mean()), "tc_worst": float(dtc.max()),
            "tc_mean": float(dtc.mean())}


def gas_step_times(device, dims, steps, rounds=15, bidisperse=False, law="hooke"):
    """Wall seconds per step of a hooke gas in a walled box (e = 0.5, random velocities), per
    scheme: both simulations built first, then timed in alternation, best of `rounds` each (the
    machine is shared; alternation exposes both to the same load). bidisperse: every other
    sphere 0.8 R, so half the pairs compute their own coefficients per contact."""
    s = 2.4 * R
    ext = [n * s + 2 * R for n in dims]
    scene = dw.Scene.from_dict({
        "simulation": {"dt_fraction": 0.1, "steps": 1},
        "domain": {"lower": [0, 0, 0], "upper": ext, "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "material": ({"model": "hooke", "density": RHO, "stiffness": K, "restitution": 0.5} if law == "hooke" else
                     {"model": "hertz", "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": 0.5}),
        "particles": [{"kind": "lattice", "radius": R, "lower": [0, 0, 0], "upper": ext, "count": list(dims), "spacing": s}],
    })
    p = scene.build_particles()
    n = len(p["radius"])
    rng = np.random.default_rng(3)
    initial = {"x": np.asarray(p["position"], np.float32), "v": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
               "id": np.arange(n, dtype=np.int32), "radius": np.full(n, R, np.float32)}
    if bidisperse:
        initial["radius"][1::2] = 0.8 * R
    sims = {}
    for scheme in ("old", "new"):
        use_scheme(scheme)
        sims[scheme] = dw.Simulation(scene, devices=[device], initial=initial)
        sims[scheme].step(20)  # compile, and let collisions start
    best = {k: math.inf for k in sims}
    for _ in range(rounds):
        for scheme, sim in sims.items():
            C.sync(device)
            t0 = time.perf_counter()
            sim.step(steps)
            C.sync(device)
            best[scheme] = min(best[scheme], (time.perf_counter() - t0) / steps)
    for sim in sims.values():
        sim.close()
    return best, n


def bed_step_times(device, steps, rounds=8, skin=0.1):
    """Wall seconds per step of dense_bed's settled 10k bed (hertz, e 0.5, mu 0.5 with history,
    contact candidates with a skin of 0.1 d; the bed users run: few contacts begin or end), per
    hertz scheme: both built from the settled positions at rest, warmed through a rebuild cycle
    and 1000 steps, then timed in alternation, best of `rounds`."""
    pos, upper = B.tiled(1, 1)
    sims = {}
    for scheme in ("old", "new"):
        use_scheme(scheme)
        scene = B.scene(upper, len(pos)).with_overrides(["neighbor.list='skin'", f"neighbor.skin={skin}"])
        sims[scheme] = dw.Simulation(scene, devices=[device], initial=B.state(pos, True, scene.material.contact_slots))
        C.warm_up(sims[scheme])
        sims[scheme].step(1000)  # the saved bed starts at rest and settles again for a few hundred steps
    best = {k: math.inf for k in sims}
    for _ in range(rounds):
        for scheme, sim in sims.items():
            best[scheme] = min(best[scheme], C.timed_steps(sim, steps, device) / steps)
    for sim in sims.values():
        sim.close()
    return best, len(pos)


def main():
    ap = C.parser(__doc__.splitlines()[0])
    args = ap.parse_args()
    wp.init()
    if args.quick:
        es, spcs, dims, steps = [0.5], [8.3, 19.9], (4, 4, 4), 10
    else:
        es = [0.2, 0.5, 0.9, 1.0]
        spcs = [6.1, 8.3, 10.3, 12.7, 15.1, 19.9, 25.3, 31.6]  # non-integer (integers flatter the old scheme)
        dims, steps = (12, 12, 12), 50
    res = C.Results(args, "entry_phase", restitutions=es, steps_per_contact=spcs, phases=PHASES, gas_dims=dims)
    cost, n = gas_step_times(args.device, dims, steps)
    cost_bi, _ = gas_step_times(args.device, dims, steps, bidisperse=True)
    res.doc["step_time_s_bidisperse"] = cost_bi
    res.doc["step_time_ratio_new_over_old_bidisperse"] = cost_bi["new"] / cost_bi["old"]
    print(f"bidisperse gas: step {cost_bi['old'] * 1e3:.3f} ms old, {cost_bi['new'] * 1e3:.3f} ms new "
          f"({cost_bi['new'] / cost_bi['old']:.3f}x)", flush=True)
    cost_hz, _ = gas_step_times(args.device, dims, steps, law="hertz")
    res.doc["step_time_s_hertz"] = cost_hz
    res.doc["step_time_ratio_new_over_old_hertz"] = cost_hz["new"] / cost_hz["old"]
    print(f"hertz gas: step {cost_hz['old'] * 1e3:.3f} ms old, {cost_hz['new'] * 1e3:.3f} ms new "
          f"({cost_hz['new'] / cost_hz['old']:.3f}x)", flush=True)
    if not args.quick:
        cost_bed, n_bed = bed_step_times(args.device, 200)
        res.doc["step_time_s_hertz_bed"] = cost_bed
        res.doc["step_time_ratio_new_over_old_hertz_bed"] = cost_bed["new"] / cost_bed["old"]
        print(f"settled hertz bed of {n_bed}: step {cost_bed['old'] * 1e3:.3f} ms old, {cost_bed['new'] * 1e3:.3f} ms new "
              f"({cost_bed['new'] / cost_bed['old']:.3f}x)", flush=True)
    res.doc["step_time_s"] = cost
    res.doc["gas_particles"] = n
    res.doc["step_time_ratio_new_over_old"] = cost["new"] / cost["old"]
    print(f"gas of {n}: step {cost['old'] * 1e3:.3f} ms old, {cost['new'] * 1e3:.3f} ms new "
          f"({cost['new'] / cost['old']:.3f}x)", flush=True)
    rows = []
    for scheme in ("old", "new"):
        use_scheme(scheme)
        for e in es:
            for S in spcs:
                if res.over_budget():
                    break
                r = {"scheme": scheme, "e": e, "S": S, **pairs(e, S, args.device)}
                r["worst"] = max(r["e_worst"], r["tc_worst"])
                r["cost_s_per_contact"] = S * cost[scheme]
                res.add(r)
                rows.append(r)
                print(f"{scheme} e={e} S={S}: e worst {r['e_worst']:.2e}, t_c worst {r['tc_worst']:.2e}", flush=True)
    refs = {e: hertz_reference(e) for e in es}
    for scheme in ("old", "new"):  # hertz against the continuous law (RK4); old: no end steps
        use_scheme(scheme)
        for e in es:
            for S in spcs:
                if res.over_budget():
                    break
                r = {"scheme": f"hertz {scheme}", "e": e, "S": S, "e_reference": refs[e][0], "tc_reference": refs[e][1],
                     **pairs(e, S, args.device, "hertz", refs[e])}
                r["worst"] = max(r["e_worst"], r["tc_worst"])
                r["cost_s_per_contact"] = S * cost_hz[scheme]
                res.add(r)
                rows.append(r)
                print(f"hertz {scheme} e={e} S={S}: e worst {r['e_worst']:.2e}, t_c worst {r['tc_worst']:.2e}", flush=True)
    use_scheme("new")
    # the largest dt_fraction per e: the smallest swept S from which on every larger S holds 1 %
    rec = {}
    for e in es:
        ok = [r for r in rows if r["scheme"] == "new" and r["e"] == e]
        ok.sort(key=lambda r: -r["S"])
        best = None
        for r in ok:
            if r["worst"] >= 0.01:
                break
            best = r["S"]
        if best is not None:
            f = steps_per_contact(e, 1.0) / best
            rec[str(e)] = {"steps_per_contact": best, "dt_fraction": f}
    res.doc["largest_dt_fraction_within_1pct"] = rec
    res.doc["steps_per_contact_at_dt_fraction"] = {str(e): {str(f): steps_per_contact(e, f) for f in (0.1, 0.15, 0.2)}
                                                   for e in es}
    res.doc["table"] = C.table(rows, ["scheme", "e", "S", "e_worst", "e_mean", "tc_worst", "tc_mean", "cost_s_per_contact"],
                               f"hooke worst error over {PHASES} entry phases on {args.device} "
                               f"({res.doc['machine']['device_name']}); gas step old {cost['old'] * 1e3:.3f} ms, "
                               f"new {cost['new'] * 1e3:.3f} ms")
    print(res.doc["table"])
    print("largest dt_fraction with both errors < 1 % (this S and every larger one swept):", rec)
    res.save()
    plot(res, rows, es)
    print(f"wrote {res.path}")


def plot(res, rows, es):
    plt = C.plt()
    fig, a = plt.subplots(figsize=(6.5, 4.8))
    for e, c in zip(es, ("C0", "C1", "C2", "C3")):
        for scheme, style in (("old", "x:"), ("new", "o-")):
            rs = sorted([r for r in rows if r["scheme"] == scheme and r["e"] == e], key=lambda r: r["S"])
            a.plot([r["cost_s_per_contact"] for r in rs], [max(r["worst"], 1e-6) for r in rs], style, color=c,
                   label=f"e = {e}, {scheme}")
    a.axhline(0.01, color="gray", ls="--", lw=0.8)
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel(f"cost: wall s per contact time (S x step time of a {res.doc['gas_particles']}-particle gas)")
    a.set_ylabel("worst over 16 entry phases of |e err|, |t_c err|")
    a.set_title(f"hooke, old (plain matched) vs new (end steps on the pulse)\n{res.doc['machine']['device_name']}",
                fontsize=9)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)
    fig, a = plt.subplots(figsize=(6.5, 4.8))
    for e, c in zip(es, ("C0", "C1", "C2", "C3")):
        for scheme, style in (("hertz old", "x:"), ("hertz new", "o-")):
            rs = sorted([r for r in rows if r["scheme"] == scheme and r["e"] == e], key=lambda r: r["S"])
            cost = [r["cost_s_per_contact"] for r in rs]
            a.plot(cost, [max(r["e_worst"], 1e-6) for r in rs], style, color=c, label=f"e = {e}, {scheme}: e")
            a.plot(cost, [max(r["tc_worst"], 1e-6) for r in rs], style, color=c, alpha=0.4,
                   label=f"e = {e}, {scheme}: t_c")
    a.axhline(0.01, color="gray", ls="--", lw=0.8)
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel(f"cost: wall s per contact time (S x step time of a {res.doc['gas_particles']}-particle hertz gas)")
    a.set_ylabel("worst over 16 entry phases (vs RK4 of the continuous law)")
    a.set_title(f"hertz, old (centred dashpot) vs new (end steps on the continuous law)\n{res.doc['machine']['device_name']}",
                fontsize=9)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(res.png("_hertz"))
    plt.close(fig)


if __name__ == "__main__":
    main()
