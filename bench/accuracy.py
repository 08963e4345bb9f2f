"""The speed-accuracy chart: error against cost for each contact law, steps per contact 5..200.

One integrator (symplectic Euler), two laws (hooke, hertz). Per law and steps-per-contact S
(dt = t_c / S, forced past the stability limit where needed):
  - two-sphere head-on impact, relative speed 1 m/s, no gravity: restitution and contact time
    against the analytic values (hooke, e = 0.5: e and pi / omega_d; hertz, e = 1: e = 1 and
    t_c = 2.9432 delta_max / v). The first contact can begin anywhere within a step: the initial
    gap is phi * v * dt for several phases phi; mean and worst error over the phases. Contact start
    and end are the interpolated zero crossings of the gap.
  - energy error of an elastic box (e = 1, no friction, no gravity, 6 walls, a few hundred
    particles, random velocities) over 30 contact times: max |E - E0| / E0 and the final drift,
    E = kinetic + elastic energy of every overlap (the law's own potential).
  - oblique impacts (Chung & Ooi 2011 test 4: alumina sphere, 3.9 m/s, e = 0.98, mu = 0.092, on a
    rigid wall, hertz) at 17 angles, for each tangential law (viscous, history): the largest
    error of the rebound tangential velocity and spin against the analytic gross-sliding limits
    over the angles above the transition (tan theta > 3.5 mu (1 + e)).
Cost = wall seconds per simulated second of the box run at that dt (its own measurement).
The default dt (dt_fraction = 0.1 of the engine's critical step) is added to each sweep and
marked; the recommended dt_fraction is the largest whose errors (and those of every smaller dt
swept) are below --tolerance, for the phase-mean and for the worst-phase errors.

    python bench/accuracy.py [--device cuda:0] [--quick] [--tolerance 0.01]
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

import common as C

dw = C.dw
M = dw.materials

R, RHO, E_MOD, NU = 0.01, 2500.0, 1e7, 0.3
V_IMPACT = 1.0
LAWS = {"hooke": 0.5, "hertz": 1.0}  # law -> restitution of the two-sphere impact
HERTZ_TC = 2.9432  # t_c = 2.9432 delta_max / v for an elastic Hertz impact


def material(law, e):
    return {"model": law, "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": e}


def contact_time(law, e, v_rel, r=R):
    """Analytic contact time of two equal spheres at relative speed v_rel."""
    m_eff = 0.5 * M.sphere_mass(r, RHO)
    if law == "hooke":
        k = M.hooke_stiffness_from_modulus(E_MOD, NU, r)
        return M.hooke_contact_time(k, m_eff, e)
    e_star, r_eff = M.effective_modulus(E_MOD, NU), 0.5 * r
    d_max = (15.0 * m_eff * v_rel**2 / (16.0 * e_star * math.sqrt(r_eff))) ** 0.4
    return HERTZ_TC * d_max / v_rel


def critical_dt(law, e, r=R):
    return M.critical_time_step(dw.scene.Material(**material(law, e)), r)


# ---- two-sphere impact -----------------------------------------------------------------------
def impact(law, e, dt, phase, device):
    gap = phase * V_IMPACT * dt
    c = 0.1
    x1, x2 = c - R - gap / 2, c + R + gap / 2
    scene = dw.Scene.from_dict({
        "simulation": {"dt": dt, "force_dt": True, "steps": 1, "max_overlap": 0.9},
        "domain": {"lower": [0, 0, 0], "upper": [0.2, 0.06, 0.06]},
        "material": material(law, e),
        "particles": [{"kind": "list", "radius": R, "positions": [[x1, 0.03, 0.03], [x2, 0.03, 0.03]],
                       "velocities": [[V_IMPACT / 2, 0, 0], [-V_IMPACT / 2, 0, 0]]}],
    })
    sim = dw.Simulation(scene, devices=[device])
    t_c = contact_time(law, e, V_IMPACT)
    max_steps = int(3 * t_c / dt) + 10
    s_prev, t_start, t_end, after = gap, None, None, 0
    for k in range(1, max_steps + 1):
        sim.step(1)
        g = sim.gather()
        s = float(g["position"][1, 0] - g["position"][0, 0]) - 2 * R
        if t_start is None and s < 0:
            t_start = (k - 1 + s_prev / (s_prev - s)) * dt
        elif t_start is not None and t_end is None and s >= 0:
            t_end = (k - 1 + (-s_prev) / (s - s_prev)) * dt
        if t_end is not None:
            after += 1
            if after >= 2:
                break
        s_prev = s
    v = g["velocity"]
    sim.close()
    e_meas = float(v[1, 0] - v[0, 0]) / V_IMPACT
    tc_meas = (t_end - t_start) if (t_start is not None and t_end is not None) else float("nan")
    return e_meas, tc_meas


# ---- elastic box -----------------------------------------------------------------------------
BOX_DIMS = (7, 7, 7)
BOX_V0 = 0.5


def box_scene(law, dt, dims):
    s = 2.4 * R
    ext = [n * s + 2 * R for n in dims]
    return dw.Scene.from_dict({
        "simulation": {"dt": dt, "force_dt": True, "steps": 1, "max_overlap": 0.9},
        "domain": {"lower": [0, 0, 0], "upper": ext, "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "material": material(law, 1.0),
        "particles": [{"kind": "lattice", "radius": R, "lower": [0, 0, 0], "upper": ext, "count": list(dims),
                       "spacing": s}],
    })


def energy(scene, g):
    """Kinetic + elastic energy of every particle-particle and particle-wall overlap."""
    law = scene.material.model
    x, v, r = g["position"].astype(np.float64), g["velocity"].astype(np.float64), g["radius"].astype(np.float64)
    m = RHO * 4.0 / 3.0 * math.pi * r**3
    ke = 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
    d = np.sqrt(np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=2))
    iu = np.triu_indices(len(r), 1)
    rs = (r[:, None] + r[None, :])[iu]
    delta = np.maximum(rs - d[iu], 0.0)
    lo, hi = np.array(scene.domain.lower), np.array(scene.domain.upper)
    dw_ = np.concatenate([np.maximum(r[:, None] - (x - lo), 0.0), np.maximum(r[:, None] - (hi - x), 0.0)], axis=1)
    rw = np.repeat(r[:, None], 6, axis=1)
    if law == "hooke":
        k = M.hooke_stiffness_from_modulus(E_MOD, NU, scene.radius_min)
        pe = 0.5 * k * (np.sum(delta**2) + np.sum(dw_**2))
    else:
        rij = (r[:, None] * r[None, :])[iu] / rs
        ep, ew = M.effective_modulus(E_MOD, NU), M.effective_modulus(E_MOD, NU, wall=True)
        pe = 8.0 / 15.0 * (ep * np.sum(np.sqrt(rij) * delta**2.5) + ew * np.sum(np.sqrt(rw) * dw_**2.5))
    return ke + float(pe)


def box_run(law, dt, t_c, device, dims, contacts):
    scene = box_scene(law, dt, dims)
    p = scene.build_particles()
    n = len(p["radius"])
    rng = np.random.default_rng(3)
    initial = {"x": np.asarray(p["position"], np.float32),
               "v": rng.uniform(-BOX_V0, BOX_V0, size=(n, 3)).astype(np.float32),
               "id": np.arange(n, dtype=np.int32), "radius": np.full(n, R, np.float32)}
    sim = dw.Simulation(scene, devices=[device], initial=initial)
    e0 = energy(scene, sim.gather())
    steps = int(round(contacts * t_c / dt))
    samples = 40
    chunk = max(1, steps // samples)
    errs, done = [], 0
    sim.step(1)  # compile / first launch outside the timing
    done += 1
    sim.wall_time = 0.0
    while done < steps:
        k = min(chunk, steps - done)
        C.sync(device)
        sim.step(k)
        C.sync(device)
        done += k
        errs.append((energy(scene, sim.gather()) - e0) / e0)
    wall = sim.wall_time
    sim.close()
    return {"energy_max_error": float(np.max(np.abs(errs))), "energy_drift": float(errs[-1]),
            "cost_s_per_sim_s": wall / ((steps - 1) * dt), "steps": steps, "N": n,
            "particle_steps_per_s": n * (steps - 1) / wall}


OBLIQUE = {"radius": 2.5e-3, "speed": 3.9, "mu": 0.092, "e": 0.98, "E": 3.8e11, "nu": 0.23, "rho": 4000.0}


def oblique_error(tangential: str, steps_per_contact: float, device) -> dict:
    """Chung & Ooi test 4 at dt = t_c / S: worst sliding-regime error of v_t'/v_t and omega R / v_t."""
    o = OBLIQUE
    r, v, mu, e = o["radius"], o["speed"], o["mu"], o["e"]
    m = o["rho"] * 4 / 3 * math.pi * r**3
    e_star = M.effective_modulus(o["E"], o["nu"], wall=True)
    delta = (15 * m * v * v / (16 * e_star * math.sqrt(r))) ** 0.4
    dt = HERTZ_TC * delta / v / steps_per_contact
    angles = np.radians(np.linspace(5, 85, 17))
    scene = dw.Scene.from_dict({
        "simulation": {"dt": dt, "force_dt": True, "max_overlap": 1.0},
        "domain": {"lower": [-0.01, -0.01, 0], "upper": [0.35, 0.01, 0.02], "walls": ["z-"]},
        "material": {"model": "hertz", "density": o["rho"], "youngs_modulus": o["E"], "poisson_ratio": o["nu"],
                     "restitution": e, "friction": mu, "tangential": tangential},
        "particles": [{"kind": "list", "radius": r, "positions": [[0.02 * k, 0.0, r * 1.0005] for k in range(17)],
                       "velocities": [[v * math.sin(a), 0.0, -v * math.cos(a)] for a in angles]}],
    })
    sim = dw.Simulation(scene, devices=[device])
    for _ in range(int(20 * steps_per_contact) + 20):
        sim.step(1)
        s = sim.gather()
        if (s["position"][:, 2] > r * 1.001).all() and (s["velocity"][:, 2] > 0).all():
            break
    v_t0 = v * np.sin(angles)
    sliding = np.tan(angles) > 3.5 * mu * (1 + e)
    limit = mu * (1 + e) / np.tan(angles[sliding])
    vt_err = np.abs(s["velocity"][sliding, 0] / v_t0[sliding] - (1 - limit))
    spin_err = np.abs(s["angular_velocity"][sliding, 1] * r / v_t0[sliding] - 2.5 * limit)
    return {"tangential": tangential, "steps_per_contact": steps_per_contact, "dt": dt,
            "oblique_vt_error": float(vt_err.max()), "oblique_spin_error": float(spin_err.max())}


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--tolerance", type=float, default=0.01, help="error bound of the recommended dt")
    args = ap.parse_args()
    wp.init()
    if args.quick:
        spcs, phases, dims, contacts = [5, 20, 100], [0.0, 0.5], (4, 4, 4), 5
    else:
        # geometric 5..200; interior points are non-integers on purpose (see README: integer S resonates)
        spcs = [float(5 * 40 ** (i / 10)) for i in range(11)]
        phases, dims, contacts = [0.0, 0.2, 0.4, 0.6, 0.8], BOX_DIMS, 30
    res = C.Results(args, "accuracy", steps_per_contact=spcs, phases=phases, box_dims=dims, box_contact_times=contacts,
                    impact_speed=V_IMPACT, laws={k: {"restitution_impact": v} for k, v in LAWS.items()},
                    tolerance=args.tolerance)
    rows = []
    for law, e in LAWS.items():
        tc_imp = contact_time(law, e, V_IMPACT)
        tc_box = contact_time(law, 1.0, 2 * BOX_V0)  # typical relative speed of the box
        dtc_imp, dtc_box = critical_dt(law, e), critical_dt(law, 1.0)
        spc_default = tc_imp / (0.1 * dtc_imp)
        res.doc["laws"][law].update(contact_time_impact=tc_imp, contact_time_box=tc_box, critical_dt_impact=dtc_imp,
                                    critical_dt_box=dtc_box, default_steps_per_contact=spc_default)
        for spc in sorted(set(spcs) | {spc_default}):
            if res.over_budget():
                break
            dt = tc_imp / spc
            es, ts = [], []
            for ph in phases:
                e_m, t_m = impact(law, e, dt, ph, args.device)
                es.append(abs(e_m - e) / e)
                ts.append(abs(t_m - tc_imp) / tc_imp)
            box = box_run(law, tc_box / spc, tc_box, args.device, dims, contacts)
            row = {"law": law, "steps_per_contact": spc, "default": spc == spc_default, "dt": dt,
                   "dt_fraction": dt / dtc_imp, "restitution_error_mean": float(np.mean(es)),
                   "restitution_error_worst": float(np.max(es)), "contact_time_error_mean": float(np.nanmean(ts)),
                   "contact_time_error_worst": float(np.nanmax(ts)), "box_dt": tc_box / spc,
                   "box_dt_fraction": tc_box / spc / dtc_box, **box}
            row["worst_error"] = max(row["restitution_error_worst"], row["contact_time_error_worst"], row["energy_max_error"])
            res.add(row)
            rows.append(row)
            print(f"{law} S={spc:.4g}: e err {row['restitution_error_mean']:.2e} (worst {row['restitution_error_worst']:.2e}), "
                  f"t_c err {row['contact_time_error_mean']:.2e}, energy {row['energy_max_error']:.2e}, "
                  f"cost {row['cost_s_per_sim_s']:.3g} s/s", flush=True)
    # recommendation: the largest dt whose error, and that of every smaller dt swept, is within the
    # tolerance (the hooke restitution error is not monotonic in S, so "first point below" is not enough)
    rec = {}
    for stat, keys in (("mean", ("restitution_error_mean", "contact_time_error_mean", "energy_max_error")),
                       ("worst", ("restitution_error_worst", "contact_time_error_worst", "energy_max_error"))):
        for law in LAWS:
            rs = sorted([r for r in rows if r["law"] == law], key=lambda r: -r["steps_per_contact"])  # small dt first
            best = None
            for r in rs:
                if max(r[k] for k in keys) > args.tolerance:
                    break
                best = r
            if best is not None:
                rec.setdefault(stat, {})[law] = {
                    "steps_per_contact": best["steps_per_contact"], "dt_fraction": best["dt_fraction"],
                    "box_dt_fraction": best["box_dt_fraction"], "error": max(best[k] for k in keys)}
    res.doc["oblique"] = [oblique_error(t, spc, args.device) for t in ("viscous", "history")
                          for spc in ([5, 20] if args.quick else [5, 10, 20, 50, 100])]
    for o in res.doc["oblique"]:
        print(f"oblique {o['tangential']} S={o['steps_per_contact']:g}: v_t err {o['oblique_vt_error']:.2e}, "
              f"spin err {o['oblique_spin_error']:.2e}", flush=True)
    res.doc["recommended"] = rec
    res.doc["recommended_dt_fraction"] = {
        stat: min((min(v["dt_fraction"], v["box_dt_fraction"]) for v in laws.values()), default=None)
        for stat, laws in rec.items()}
    for r in rows:
        r["S"] = r["steps_per_contact"]
        r["e err"] = r["restitution_error_mean"]
        r["e worst"] = r["restitution_error_worst"]
        r["tc err"] = r["contact_time_error_mean"]
        r["tc worst"] = r["contact_time_error_worst"]
        r["E err"] = r["energy_max_error"]
        r["E drift"] = r["energy_drift"]
        r["cost s/s"] = r["cost_s_per_sim_s"]
        r["dflt"] = "*" if r["default"] else ""
    res.doc["table"] = C.table(rows, ["law", "S", "dflt", "dt_fraction", "e err", "e worst", "tc err", "tc worst",
                                      "E err", "E drift", "cost s/s"],
                               f"accuracy on {args.device} ({res.doc['machine']['device_name']})")
    print("recommended (errors <= %g at this and every smaller dt swept):" % args.tolerance, res.doc["recommended_dt_fraction"], rec)
    res.save()
    plot(res, rows)
    print(f"wrote {res.path}")


def plot(res, rows):
    plt = C.plt()
    panels = [("restitution_error_mean", "restitution_error_worst", "restitution |e - e_a| / e_a"),
              ("contact_time_error_mean", "contact_time_error_worst", "contact time |t - t_a| / t_a"),
              ("energy_max_error", "energy_drift", "elastic box energy error max |E - E0| / E0")]
    for i, (key, key2, title) in enumerate(panels):
        fig, a = plt.subplots(figsize=(6.5, 4.8))
        for law, c in zip(LAWS, ("C0", "C1")):
            rs = sorted([r for r in rows if r["law"] == law], key=lambda r: r["steps_per_contact"])
            x = [r["cost_s_per_sim_s"] for r in rs]
            a.plot(x, [max(r[key], 1e-9) for r in rs], "o-", color=c, label=f"{law} ({'mean' if 'mean' in key else 'max'})")
            y2 = [max(abs(r[key2]), 1e-9) for r in rs]
            a.plot(x, y2, "x:", color=c, label=f"{law} ({'worst phase' if 'worst' in key2 else '|final drift|'})")
            for r in rs:
                if r["steps_per_contact"] in (5, 20, 200):
                    a.annotate(f"S={r['steps_per_contact']:.0f}", (r["cost_s_per_sim_s"], max(r[key], 1e-9)), fontsize=7)
                if r["default"]:
                    a.plot([r["cost_s_per_sim_s"]], [max(r[key], 1e-9)], "*", ms=16, color=c,
                           label=f"{law} default dt (S={r['steps_per_contact']:.1f})")
        a.axhline(res.doc["tolerance"], color="gray", ls="--", lw=0.8)
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("cost: wall s per simulated s (elastic box, %d particles)" % rows[0]["N"])
        a.set_ylabel("relative error")
        a.set_title(f"{title}\nsymplectic Euler, {res.doc['machine']['device_name']}", fontsize=9)
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(res.png(["_restitution", "_contact_time", "_energy"][i]))
        plt.close(fig)
    fig, a = plt.subplots(figsize=(6.5, 4.8))
    for law, c in (("viscous", "C2"), ("history", "C3")):
        rs = [o for o in res.doc["oblique"] if o["tangential"] == law]
        x = [o["steps_per_contact"] for o in rs]
        a.plot(x, [max(o["oblique_vt_error"], 1e-9) for o in rs], "o-", color=c, label=f"{law}: rebound v_t")
        a.plot(x, [max(o["oblique_spin_error"], 1e-9) for o in rs], "x:", color=c, label=f"{law}: rebound spin")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("steps per (normal) contact")
    a.set_ylabel("max error against the sliding limits")
    a.set_title(f"oblique impacts (Chung & Ooi test 4), hertz\n{res.doc['machine']['device_name']}", fontsize=9)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(res.png("_oblique"))
    plt.close(fig)


if __name__ == "__main__":
    main()
