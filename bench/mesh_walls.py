"""What mesh walls cost per particle-step: a rotating mesh drum against the same spheres in a box
of planes, in one run.

The same lattice of N frictional hooke spheres (radius 2 mm, 0.1 % apart: a bed's candidates,
filling the lower half of the drum's cross-section as a box, under gravity; its lowest corners on
the drum) is stepped as:
- "box": inside the six faces of the domain box (plane walls, contact.py);
- "drum": inside a mesh drum (scenes/meshes' kind: an annulus tube, 128 sections, axis y) turning
  at Froude number 0.01, between the planes y- and y+: the mesh kernel (mesh_contact.py) runs after
  the pair kernel, and the drum's points are moved and its BVH refitted every step;
- "mesh_box": the box's six faces as a static triangulated mesh (12 * 4^2 triangles) instead
  of planes: the mesh query's own cost on the same contacts as "box".
Warm-up steps first (compiles, first landing), then BLOCKS rounds in which each case steps one
timed block; reported per case: the median seconds per particle-step over the blocks, and its
ratio against "box" measured in the same run.

    python bench/mesh_walls.py [--device cpu|cuda:0] [--sizes 4000 16000] [--quick]
"""

from __future__ import annotations

import math
import statistics
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from common import Results, dw, parser, table, timed_steps

R = 0.002
SPACING = 2.002 * R  # a lattice of spheres 0.1 % apart: every neighbour is a candidate, as in a bed
BLOCKS = 5


def geometry(n: int) -> dict:
    """The lattice (nx = 2 nz, ny = nz) and the drum radius that holds it in its lower half."""
    nz = max(2, round((n / 2) ** (1 / 3)))
    dims = (2 * nz, nz, nz)
    half = dims[0] * SPACING / 2
    drum = half * math.sqrt(2) + 2 * R  # the lattice's lower corners inside the drum
    length = dims[1] * SPACING + 2 * R
    return {"dims": dims, "half": half, "drum": drum, "length": length, "n": int(np.prod(dims))}


def scene(case: str, g: dict, folder: Path, device: str) -> dw.Scene:
    d, length = g["drum"], g["length"]
    edge = d + 0.004
    dom = {"lower": [-edge, -length / 2, -edge], "upper": [edge, length / 2, edge]}
    if case == "box":
        dom["walls"] = ["x-", "x+", "y-", "y+", "z-", "z+"]
    elif case == "drum":
        path = folder / "drum.stl"
        trimesh.creation.annulus(r_min=d, r_max=d + 0.003, height=length, sections=128).export(path)
        dom["walls"] = ["y-", "y+"]
        dom["meshes"] = [{"file": str(path), "name": "drum", "rotate": [90.0, 0.0, 0.0], "axis": [0.0, 1.0, 0.0],
                          "point": [0.0, 0.0, 0.0], "angular_velocity": math.sqrt(0.01 * 9.81 / d)}]
    else:
        path = folder / "box.stl"
        trimesh.creation.box(extents=(2 * edge, length, 2 * edge)).subdivide().subdivide().export(path)
        dom["meshes"] = [{"file": str(path), "name": "box"}]
    nx, ny, nz = g["dims"]
    block = {"kind": "lattice", "radius": R, "spacing": SPACING, "count": [nx, ny, nz], "jitter": 0.0, "seed": 1,
             "lower": [-g["half"], -length / 2 + R / 2, -g["half"]],
             "upper": [g["half"], length / 2 - R / 2, -g["half"] + nz * SPACING]}
    return dw.Scene.from_dict({
        "simulation": {"dt": 2e-5, "gravity": [0, 0, -9.81], "steps": 10, "force_dt": False},
        "domain": dom,
        "material": {"model": "hooke", "density": 2500.0, "stiffness": 1e3, "restitution": 0.5, "friction": 0.5},
        "particles": [block],
        "devices": {"kind": "cuda" if device.startswith("cuda") else "cpu"},
    })


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[4000, 16000])
    p.add_argument("--steps", type=int, default=100, help="steps per timed block")
    args = p.parse_args()
    sizes, steps, warm = ([500], 10, 10) if args.quick else (args.sizes, args.steps, 200)
    res = Results(args, "mesh_walls", steps_per_block=steps, blocks=BLOCKS, warmup_steps=warm)
    folder = Path(tempfile.mkdtemp(prefix="mesh_walls_"))
    cases = ("box", "drum", "mesh_box")
    for n in sizes:
        if res.over_budget():
            break
        g = geometry(n)
        sims = {c: dw.Simulation(scene(c, g, folder, args.device), devices=[args.device]) for c in cases}
        for sim in sims.values():
            sim.step(warm)
        times = {c: [] for c in cases}
        for _ in range(BLOCKS):  # the cases take turns: the shared machine's load hits all of them
            for c, sim in sims.items():
                times[c].append(timed_steps(sim, steps, args.device) / (steps * g["n"]))
        base = statistics.median(times["box"])
        for c in cases:
            med = statistics.median(times[c])
            res.add({"N": g["n"], "case": c, "s_per_particle_step": med, "min": min(times[c]), "max": max(times[c]),
                     "ratio_vs_box": med / base, "particle_steps_per_s": 1.0 / med,
                     "triangles": len(sims[c].model.meshes.faces) if sims[c].model.meshes is not None else 0})
    table(res.doc["rows"], ["N", "case", "triangles", "particle_steps_per_s", "ratio_vs_box", "min", "max"],
          f"mesh walls against planes ({args.device}; median of {BLOCKS} blocks of {steps} steps)")
    print(f"-> {res.path}")


if __name__ == "__main__":
    main()
