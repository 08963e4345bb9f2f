"""Stability map: where the time step or the Courant number breaks a method, and whether it is caught.

Part 1, dt / dt_critical from 0.05 to 3 (both laws): a dense settling bed (touching lattice,
gravity, walled box, e = 0.5). Each run is stepped in chunks of 7 steps and gathered after
every chunk. Outcome:
  stable     finite, and no particle faster than 2 sqrt(2 g H) + v0 (a physical bound)
  detected   dw.StabilityError raised (which check: non-finite / overlap / courant)
  undetected finite but faster than the physical bound, and no error (energy was created)
  blown_up   a non-finite value reached the gathered state without an error (monitor failure)
Part 2, Courant number 0.2 to 2: rows of particles moving along x at up to C voxels per step
(no contacts), 4 slabs; particles lost (missing ids), duplicated, or misplaced (position differs
from a one-device run), and missed deliveries (after each step's exchange, particles whose column
is in a device's keep window that the device does not hold: missing ghosts or lost migrants) by grid selection with the guard off, by prefix selection, and by grid
selection with the guard on (fallbacks counted).

    python bench/stability.py [--device cpu] [--quick]
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

import common as C

dw = C.dw
M = dw.materials

R, RHO, E_MOD, NU, G = 0.01, 2500.0, 1e7, 0.3, 9.81


def bed(law, frac, dims):
    s = 2.0 * R
    ext = [n * s for n in dims]
    ext[2] *= 1.5
    scene = dw.Scene.from_dict({
        "simulation": {"dt_fraction": frac, "force_dt": True, "steps": 1, "gravity": [0, 0, -G]},
        "domain": {"lower": [0, 0, 0], "upper": ext, "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "material": {"model": law, "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": 0.5},
        "particles": [{"kind": "lattice", "radius": R, "lower": [0, 0, 0], "upper": ext, "count": list(dims),
                       "spacing": s}],
    })
    return scene, ext


def run_dt(law, frac, dims, steps, device, v0=0.05):
    scene, ext = bed(law, frac, dims)
    p = scene.build_particles()
    n = len(p["radius"])
    rng = np.random.default_rng(5)
    initial = {"x": np.asarray(p["position"], np.float32), "v": rng.uniform(-v0, v0, (n, 3)).astype(np.float32),
               "id": np.arange(n, dtype=np.int32), "radius": np.full(n, R, np.float32)}
    sim = dw.Simulation(scene, devices=[device], initial=initial)
    bound = 2 * math.sqrt(2 * G * ext[2]) + v0 * math.sqrt(3)
    out = {"law": law, "dt_ratio": frac, "dt": scene.dt, "critical_dt": scene.critical_dt, "N": n,
           "speed_bound": bound, "outcome": "stable", "detail": "", "steps_run": 0}
    done = 0
    vmax = 0.0
    try:
        while done < steps:
            k = min(7, steps - done)
            sim.step(k)
            done += k
            g = sim.gather()
            if not (np.isfinite(g["position"]).all() and np.isfinite(g["velocity"]).all()):
                out["outcome"], out["detail"] = "blown_up", f"non-finite state gathered after step {sim.step_count}"
                break
            vmax = max(vmax, float(np.linalg.norm(g["velocity"], axis=1).max()))
    except dw.StabilityError as exc:
        msg = str(exc)
        kind = "non-finite" if "non-finite" in msg else "overlap" if "overlap" in msg else "courant" if "voxels per step" in msg else "other"
        out["outcome"], out["detail"] = "detected", f"{kind}: {msg[:160]}"
    out["steps_run"] = sim.step_count
    out["max_speed"] = vmax
    out["max_courant"] = sim.counters["max_courant"]
    if out["outcome"] == "stable" and vmax > bound:
        out["outcome"], out["detail"] = "undetected", f"max speed {vmax:.3g} > physical bound {bound:.3g} m/s"
    sim.close()
    return out


def rows_scene(c, nx, ny, nz):
    """Particles on a lattice (x pitch 2.5 r, y/z pitch 3 r), every (y, z) row at one speed in
    [0.5, 1] * C voxels per step along +x: no two particles ever touch."""
    ext_x = nx * 2.5 * R
    upper = [ext_x * 3.2, ny * 3 * R + R, nz * 3 * R + R]
    scene = dw.Scene.from_dict({
        "simulation": {"dt": 1e-4, "steps": 1, "force_dt": True},
        "domain": {"lower": [0, 0, 0], "upper": upper},
        "material": {"model": "hooke", "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": 0.5},
        "particles": [{"kind": "lattice", "radius": R, "lower": [0, 0, 0], "upper": [nx * 3 * R + R, upper[1], upper[2]],
                       "count": [nx, ny, nz], "spacing": 3 * R}],
    })
    p = scene.build_particles()
    n = len(p["radius"])
    x = np.asarray(p["position"], np.float32).copy()
    x[:, 0] = R + (np.arange(n) % nx) * 2.5 * R  # x pitch 2.5 r (rows never collide: one speed per row)
    row = np.arange(n) // nx
    speed = (0.5 + 0.5 * np.random.default_rng(7).random(row.max() + 1))[row] * c * scene.voxel_size / scene.dt
    v = np.zeros((n, 3), np.float32)
    v[:, 0] = speed
    return scene, {"x": x, "v": v, "id": np.arange(n, dtype=np.int32), "radius": np.full(n, R, np.float32)}


def window_misses(sim) -> int:
    """Particles a device needs after this step's exchange (column in its keep window, as its next
    grid build will see them) but does not hold: a missing ghost or a lost migrant."""
    from dem_warp.device import LIVE, OWNED_END, OWNED_START

    g = sim.gather()
    cols = sim.model.columns_of(g["position"])
    missed = 0
    for d in sim.devices:
        d.read_back()
        b = d.host_bounds
        with d.scoped():
            held = [d.state.id[int(b[OWNED_START]):int(b[OWNED_END])].numpy()]
            if d.n > b[LIVE]:
                held.append(d.state.id[int(b[LIVE]):d.n].numpy())
        lo, hi = d.window
        need = g["id"][(cols >= lo) & (cols <= hi)]
        missed += int(np.setdiff1d(need, np.concatenate(held)).size)
    return missed


def run_courant(c, dims, steps, device, k=4):
    scene, initial = rows_scene(c, *dims)
    ref = dw.Simulation(scene, devices=[device], initial=initial)
    ref.step(steps)
    gr = ref.gather()
    ref.close()
    n = scene.n_particles
    out = []
    for label, sel, guard in (("grid, guard off", "grid", False), ("prefix", "prefix", True), ("grid, guard on", "grid", True)):
        sim = dw.Simulation(scene, devices=C.devices_for(device, k), selection=sel, courant_guard=guard, initial=initial)
        err = ""
        missed = 0
        try:
            for _ in range(steps):
                sim.step(1)
                missed += window_misses(sim)
        except dw.StabilityError as exc:
            err = str(exc)[:160]
        g = sim.gather()
        ids, counts = np.unique(g["id"], return_counts=True)
        lost = n - len(ids)
        dup = int(np.sum(counts - 1))
        # misplaced: present once, but not where the one-device run has it
        once = ids[counts == 1]
        first = {int(i): j for j, i in enumerate(g["id"])}
        xs = np.array([g["position"][first[int(i)]] for i in once]) if len(once) else np.zeros((0, 3))
        misplaced = int(np.sum(np.linalg.norm(xs - gr["position"][once], axis=1) > 1e-4 * scene.voxel_size)) if len(once) else 0
        out.append({"courant": c, "method": label, "N": n, "K": k, "steps": steps, "lost": int(lost), "duplicated": dup,
                    "misplaced": misplaced, "ghost_misses": missed, "fallbacks": sim.counters["fallbacks"], "max_courant": sim.counters["max_courant"],
                    "error": err})
        sim.close()
    return out


def main():
    ap = C.parser(__doc__.splitlines()[0])
    args = ap.parse_args()
    wp.init()
    if args.quick:
        fracs, dims, steps = [0.1, 1.0, 3.0], (5, 5, 5), 30
        cs, cdims, csteps = [0.5, 1.5], (20, 3, 3), 6
    else:
        cuda = wp.get_device(args.device).is_cuda
        fracs = [0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.85, 1.0, 1.15, 1.3, 1.5, 1.75, 2.0, 2.5, 3.0]
        dims, steps = ((8, 8, 8), 350) if cuda else ((10, 10, 10), 700)
        cs = [0.2, 0.4, 0.6, 0.8, 0.9, 0.99, 1.01, 1.1, 1.25, 1.5, 1.75, 2.0, 2.5]
        cdims, csteps = (48, 8, 8), 12
    res = C.Results(args, "stability", dt_ratios=fracs, courants=cs)
    rows_dt, rows_c = [], []
    for law in ("hooke", "hertz"):
        for f in fracs:
            if res.over_budget():
                break
            r = run_dt(law, f, dims, steps, args.device)
            r["part"] = "dt"
            res.add(r)
            rows_dt.append(r)
            print(f"{law} dt/dt_c={f}: {r['outcome']} {r['detail'][:90]}", flush=True)
    for c in cs:
        if res.over_budget():
            break
        for r in run_courant(c, cdims, csteps, args.device):
            r["part"] = "courant"
            res.add(r)
            rows_c.append(r)
    t1 = C.table(rows_dt, ["law", "dt_ratio", "outcome", "steps_run", "max_speed", "speed_bound", "max_courant", "detail"],
                 f"stability vs dt on {args.device}")
    t2 = C.table(rows_c, ["courant", "method", "N", "lost", "duplicated", "misplaced", "ghost_misses", "fallbacks", "max_courant", "error"],
                 f"particles lost / misplaced vs Courant number ({cdims} rows, 4 slabs) on {args.device}")
    res.doc["table"] = t1 + "\n\n" + t2
    failures = [r for r in rows_dt if r["outcome"] in ("blown_up", "undetected")]
    res.doc["monitor_failures"] = len(failures)
    res.save()
    plot(res, rows_dt, rows_c)
    print(f"monitor failures (blown up or undetected): {len(failures)}")
    print(f"wrote {res.path}")


def plot(res, rows_dt, rows_c):
    plt = C.plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5))
    colors = {"stable": "tab:green", "detected": "tab:orange", "undetected": "tab:purple", "blown_up": "tab:red"}
    laws = ["hooke", "hertz"]
    for r in rows_dt:
        a.scatter(r["dt_ratio"], laws.index(r["law"]), s=140, marker="s", color=colors[r["outcome"]])
    for o, c in colors.items():
        a.scatter([], [], marker="s", color=c, label=o)
    a.set_xscale("log")
    a.set_yticks(range(len(laws)))
    a.set_yticklabels(laws)
    a.set_ylim(-0.7, len(laws) - 0.3)
    a.axvline(1.0, color="gray", ls=":")
    a.set_xlabel("dt / dt_critical (hooke: symplectic-Euler limit; hertz: Rayleigh step)")
    a.set_title("settling bed: stable / detected / undetected / blown up")
    a.legend(fontsize=8, loc="upper left")
    for m, style in (("grid, guard off", "o-"), ("prefix", "s--"), ("grid, guard on", "^-")):
        rs = [r for r in rows_c if r["method"] == m]
        if rs:
            b.plot([r["courant"] for r in rs], [r["lost"] + r["duplicated"] + r["misplaced"] for r in rs], style,
                   label=f"{m}: lost + duplicated + misplaced")
            b.plot([r["courant"] for r in rs], [r["ghost_misses"] for r in rs], style[0] + ":", alpha=0.6,
                   label=f"{m}: missed deliveries (summed over steps)")
    gon = [r for r in rows_c if r["method"] == "grid, guard on"]
    if gon:
        b.plot([r["courant"] for r in gon], [r["fallbacks"] for r in gon], ":", color="gray", label="guard on: fallbacks (steps)")
    b.axvline(1.0, color="gray", ls=":")
    b.set_yscale("symlog", linthresh=1)
    b.set_ylim(bottom=0)
    b.set_xlabel("Courant number max |v| dt / d")
    b.set_ylabel("particles wrong vs one device")
    b.set_title("exchange correctness vs Courant number (4 slabs)")
    b.legend(fontsize=8)
    fig.suptitle(res.doc["machine"]["device_name"])
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)


if __name__ == "__main__":
    main()
