"""Mass flow of a flat-bottomed mesh silo against Beverloo's law, for D/d = 6, 8, 10.

As scenes/silo.toml, but refilled: d = 5 mm spheres (hooke, mu 0.5, e 0.5) in a mesh tube of
radius 1.25 D + 2 d on a mesh floor (a washer, trimesh's annulus) with a circular orifice of
diameter D, open from the start; an insertion keeps the head up (a cylinder region at the top,
at 1.5 x the predicted rate) and an outlet under the floor removes what falls through. The flow
W is the slope of a least-squares line through the outlet's removed mass from t = t0 to the end
(the outlet's tally, read every 0.01 s); Beverloo: W = C rho_b sqrt(g) (D - k d)^2.5 with
C = 0.58, k = 1.5, rho_b = 0.6 rho. Sizes are GPU sizes (2-9k spheres, 0.8 s: minutes on a GPU,
an hour on this project's 2-core CPU); --quick runs a 0.02 s check of D/d = 6 only.

    python bench/silo_beverloo.py [--device cuda:0] [--ratios 6 8 10] [--duration 0.8] [--quick]
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from common import Results, dw, parser, table

D_GRAIN = 0.005
RHO = 2500.0
C, K = 0.58, 1.5
HEIGHT = 0.12  # fill height: the insertion region's top


def beverloo(orifice: float) -> float:
    return C * 0.6 * RHO * math.sqrt(9.81) * (orifice - K * D_GRAIN) ** 2.5


def scene(ratio: float, folder: Path, duration: float, device: str) -> dw.Scene:
    orifice = ratio * D_GRAIN
    silo = 1.25 * orifice + 2 * D_GRAIN
    floor, wall = folder / f"floor_{ratio:g}.stl", folder / f"wall_{ratio:g}.stl"
    trimesh.creation.annulus(r_min=orifice / 2, r_max=silo, height=0.004, sections=96).export(floor)
    trimesh.creation.annulus(r_min=silo, r_max=silo + 0.002, height=HEIGHT + 0.01, sections=96).export(wall)
    edge = silo + 0.005
    r = D_GRAIN / 2
    return dw.Scene.from_dict({
        "simulation": {"duration": duration, "dt_fraction": 0.15, "gravity": [0, 0, -9.81], "output_every": 1000},
        "domain": {"lower": [-edge, -edge, -0.06], "upper": [edge, edge, HEIGHT + 0.02],
                   "meshes": [{"file": str(floor), "name": "floor", "translate": [0.0, 0.0, -0.002]},
                              {"file": str(wall), "name": "wall", "translate": [0.0, 0.0, (HEIGHT + 0.01) / 2 - 0.002]}]},
        "material": {"model": "hooke", "density": RHO, "stiffness": 1e4, "restitution": 0.5, "friction": 0.5},
        "particles": [{"kind": "random", "radius": r, "lower": [-silo / 1.5, -silo / 1.5, 0.002],
                       "upper": [silo / 1.5, silo / 1.5, HEIGHT], "packing_fraction": 0.3, "seed": 1}],
        "insertions": [{"kind": "cylinder", "center": [0.0, 0.0, HEIGHT - 0.01], "axis": "z",
                        "cylinder_radius": silo - 2 * r, "height": 0.02, "radius": r,
                        "mass_rate": 1.5 * beverloo(orifice), "interval": 0.01, "seed": 2}],
        "outlets": [{"name": "orifice", "kind": "box", "lower": [-edge, -edge, -0.06], "upper": [edge, edge, -0.02]}],
        "devices": {"kind": "cuda" if device.startswith("cuda") else "cpu"},
    })


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--ratios", type=float, nargs="+", default=[6.0, 8.0, 10.0])
    p.add_argument("--duration", type=float, default=0.8)
    p.add_argument("--t0", type=float, default=0.3, help="start of the fit window [s]")
    args = p.parse_args()
    ratios, duration, t0 = ([6.0], 0.02, 0.0) if args.quick else (args.ratios, args.duration, args.t0)
    res = Results(args, "silo_beverloo", duration=duration, t0=t0, C=C, k=K)
    folder = Path(tempfile.mkdtemp(prefix="silo_"))
    for ratio in ratios:
        if res.over_budget():
            break
        sc = scene(ratio, folder, duration, args.device)
        sim = dw.Simulation(sc, devices=[args.device])
        every = max(1, round(0.01 / sim.dt)) if not args.quick else 10
        times, mass = [], []
        while sim.step_count < sc.n_steps:
            sim.step(min(every, sc.n_steps - sim.step_count))
            times.append(sim.time)
            mass.append(sim.lifecycle_totals()["removed"]["orifice"][1])
        t, m = np.array(times), np.array(mass)
        sel = t >= t0
        flow = float(np.polyfit(t[sel], m[sel], 1)[0]) if sel.sum() >= 2 else float("nan")
        predicted = beverloo(ratio * D_GRAIN)
        res.add({"D_over_d": ratio, "orifice_m": ratio * D_GRAIN, "particles_start": sc.n_particles,
                 "present_end": sim.lifecycle_totals()["present"], "removed_kg": float(m[-1]), "flow_kg_s": flow,
                 "beverloo_kg_s": predicted, "ratio_vs_beverloo": flow / predicted, "steps": sim.step_count,
                 "wall_s": sim.wall_time})
    table(res.doc["rows"], ["D_over_d", "particles_start", "present_end", "flow_kg_s", "beverloo_kg_s",
                            "ratio_vs_beverloo", "wall_s"], f"mesh silo against Beverloo ({args.device})")
    print(f"-> {res.path}")


if __name__ == "__main__":
    main()
