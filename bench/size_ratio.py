"""What a size ratio costs: the voxel is the largest diameter, so small spheres see many candidates.

For size ratios R = 2, 3, 5 and two mixtures (bimodal: radii r and R r, half the mass each;
uniform: radii uniform in [r_max / R, r_max]) against monodisperse spheres (R = 1) at the same
particle count N in the same run: a dense random fill (N spheres, `count`, in a walled cube
sized for packing 0.5: dem_warp.generate's fill) falls under gravity with friction. After
warm-up steps, BLOCKS timed blocks of the case alternate with blocks of the monodisperse run,
so that the shared machine's changing load hits both. Reported per case: seconds per
particle-step (whole step; grid, force and integrate phases), the ratio to monodisperse (median
over the blocks, and its range), the candidates each sphere scans (the others in its 27 voxels)
and its near neighbours (gap below a tenth of the smallest radius), both counted in NumPy; and,
for the question of a second grid level, the candidates a two-level grid would scan (spheres
above a split radius in voxels of 2 r_max, the others in voxels of 2 r_split, each pair looked
at from both sides as the force loop does now): a count, not a timing.

    python bench/size_ratio.py [--device cpu] [--quick]
"""

from __future__ import annotations

import math
import time

import numpy as np

import common as C
from dem_warp import generate

dw = C.dw

PACKING = 0.5
R_MAX = 0.004
#: Timed blocks per case, each followed by a block of the monodisperse run.
BLOCKS = 3
#: A uniform mixture this narrow has monodisperse candidates, but no two radii are equal: it
#: isolates what a contact of unequal radii costs (the contact law's per-pair coefficients).
NEAR_MONO = 1.01


def size_table(mixture: str, ratio: float):
    """The block's size keys (None: one radius R_MAX)."""
    if ratio == 1:
        return None
    if mixture == "bimodal":
        return {"distribution": "discrete", "radii": [R_MAX / ratio, R_MAX], "fractions": [0.5, 0.5],
                "fraction_of": "mass"}
    return {"distribution": "uniform", "r_min": R_MAX / ratio, "r_max": R_MAX}


def mean_volume(size) -> float:
    """Expected sphere volume of a size table (analytic, to size the box)."""
    v = lambda r: 4.0 / 3.0 * math.pi * r**3  # noqa: E731
    if size is None:
        return v(R_MAX)
    if size["distribution"] == "discrete":
        w = np.array(size["fractions"]) / np.array(size["radii"]) ** 3  # number weights of mass fractions
        return float(np.sum(w / w.sum() * v(np.array(size["radii"]))))
    a, b = size["r_min"], size["r_max"]
    return 4.0 / 3.0 * math.pi * (b**4 - a**4) / (4 * (b - a))  # E r^3 of a uniform radius


def scene(n: int, size, seed: int = 1):
    return scene_in(n, size, (n * mean_volume(size) / PACKING) ** (1 / 3), seed)


def sampled_volume(size) -> float:
    """Mean sphere volume of a size table over 10^5 draws (any distribution)."""
    spec = R_MAX if size is None else dw.Scene.from_dict({
        "domain": {"lower": [0, 0, 0], "upper": [1, 1, 1]},
        "material": {"model": "hooke", "density": 1.0, "youngs_modulus": 1e7},
        "particles": [{"kind": "random", "lower": [0, 0, 0], "upper": [1, 1, 1], "count": 1, "size": size}]},
    ).particles[0].size
    return float(np.mean(4 / 3 * math.pi * generate.sample_radii(spec, 100_000, np.random.default_rng(0)) ** 3))


def scene_in(n: int | None, size, side: float, seed: int = 1, packing: float | None = None):
    """n spheres of `size` (or as many as fill `packing` of the box) at random in a walled cube of edge `side`,
    on the every-step grid (its 27 voxels of the largest diameter are what the size ratio costs)."""
    block = {"kind": "random", "lower": [0.0, 0.0, 0.0], "upper": [side] * 3, "seed": seed,
             **({"count": n} if packing is None else {"packing_fraction": packing})}
    block.update({"radius": R_MAX} if size is None else {"size": size})
    return dw.Scene.from_dict({
        "simulation": {"dt_fraction": 0.1, "steps": 1, "gravity": [0.0, 0.0, -9.81]},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [side] * 3, "walls": ["x-", "x+", "y-", "y+", "z-", "z+"]},
        "material": {"model": "hooke", "density": 2500.0, "youngs_modulus": 1e7, "restitution": 0.5,
                     "friction": 0.5},
        "particles": [block],
        "neighbor": {"list": "every_step"},
    })


def box_counts(query: np.ndarray, members: np.ndarray, origin: np.ndarray, cell: float, m: int) -> np.ndarray:
    """For each query point, the members in the (2m+1)^3 cells of width `cell` around its cell
    (a summed-area table of the members' cell histogram)."""
    if len(members) == 0:
        return np.zeros(len(query), dtype=np.int64)
    cq = np.floor((query - origin) / cell).astype(np.int64)
    cm = np.floor((members - origin) / cell).astype(np.int64)
    dims = np.maximum(cq.max(axis=0), cm.max(axis=0)) + 1
    hist = np.zeros(tuple(dims + 2 * m + 1), dtype=np.int64)
    np.add.at(hist, tuple((cm + m + 1).T), 1)
    sat = hist.cumsum(0).cumsum(1).cumsum(2)
    lo, hi = cq + 1 - 1, cq + 1 + 2 * m  # inclusive cell range [c - m, c + m], shifted by m + 1
    total = 0
    for corner in range(8):
        pick = [(hi, lo)[(corner >> a) & 1][:, a] for a in range(3)]
        total = total + (-1) ** bin(corner).count("1") * sat[tuple(pick)]
    return total


def candidates(pos, rad) -> dict:
    """Candidates per sphere, one level (voxel 2 r_max) and two levels (split at the smallest
    radius for a bimodal mixture, else at the geometric mean of the range), and near neighbours."""
    origin = pos.min(axis=0) - 1e-9
    r_min, r_max = float(rad.min()), float(rad.max())
    one = box_counts(pos, pos, origin, 2 * r_max, 1) - 1
    out = {"candidates_per_particle": float(one.mean())}
    i, _ = generate.candidate_pairs(pos, rad, 0.1 * r_min)
    out["neighbours_per_particle"] = 2 * len(i) / len(rad)
    if r_max > r_min * (1 + 1e-9):
        split = r_min if len(np.unique(rad)) == 2 else math.sqrt(r_min * r_max)
        small, large = pos[rad <= split], pos[rad > split]
        reach = math.ceil((r_max + split) / (2 * split))  # fine cells a large sphere's small partners span
        two = (np.sum(box_counts(small, small, origin, 2 * split, 1) - 1)
               + np.sum(box_counts(small, large, origin, 2 * r_max, 1))
               + np.sum(box_counts(large, large, origin, 2 * r_max, 1) - 1)
               + np.sum(box_counts(large, small, origin, 2 * split, reach)))
        out.update(two_level_split=split, two_level_candidates_per_particle=float(two / len(rad)),
                   candidates_ratio_one_over_two=float(one.mean() / (two / len(rad))))
    return out


def build(n, mixture, ratio, device, warm):
    """The case's row (fill, packing, candidates) and its warmed-up simulation."""
    size = size_table(mixture, ratio)
    t0 = time.perf_counter()
    s = scene(n, size)
    p = s.build_particles()
    fill_s = time.perf_counter() - t0
    row = {"mixture": mixture if ratio != 1 else "mono", "ratio": ratio, "N": s.n_particles, "fill_s": fill_s,
           "packing": float(np.sum(4 / 3 * math.pi * p["radius"] ** 3)) / s.domain.upper[0] ** 3,
           "radius_min": s.radius_min, "radius_max": s.radius_max, "dt": s.dt, **candidates(p["position"], p["radius"])}
    sim = dw.Simulation(s, devices=[device])
    sim.step(warm)
    return row, sim


def time_block(sim, steps, device) -> dict:
    """Seconds per particle-step of `steps` steps: the whole step and its grid / force / integrate phases."""
    before = dict(sim.devices[0].times)
    wall = C.timed_steps(sim, steps, device)
    after = sim.devices[0].times
    ps = sim.scene.n_particles * steps
    return {"step": wall / ps, **{k: (after[k] - before.get(k, 0.0)) / ps for k in ("grid", "force", "integrate")}}


#: --fills: the packing fractions tried, in order, until the first that the fill refuses.
LADDER = (0.50, 0.55, 0.58, 0.60, 0.62, 0.64, 0.66, 0.68, 0.70)
FILL_SIZES = {
    "mono": None,
    "bimodal R=2": size_table("bimodal", 2), "bimodal R=5": size_table("bimodal", 5),
    "uniform R=2": size_table("uniform", 2),
    "lognormal": {"distribution": "lognormal", "mean": 0.003, "std": 0.001, "r_min": 0.0015, "r_max": 0.006},
}


def fills(args):
    """The densest packing fraction the random fill reaches (LADDER steps) for each of FILL_SIZES:
    packing_fraction given, in a walled cube sized for about N spheres at that fraction."""
    n = 300 if args.quick else 4000
    res = C.Results(args, "fill_packing", N=n, ladder=LADDER)
    for name, size in FILL_SIZES.items():
        reached, tried = None, []
        for phi in LADDER[: 2 if args.quick else None]:
            side = (n * sampled_volume(size) / phi) ** (1 / 3)
            t0 = time.perf_counter()
            try:
                p = scene_in(None, size, side, packing=phi).build_particles()
                ok = True
            except dw.SceneError as e:
                ok, p = False, None
                tried.append({"packing_fraction": phi, "ok": False, "fill_s": time.perf_counter() - t0,
                              "error": str(e)})
                break
            got = float(np.sum(4 / 3 * math.pi * p["radius"] ** 3)) / side**3
            tried.append({"packing_fraction": phi, "ok": ok, "reached": got, "N": len(p["radius"]),
                          "fill_s": time.perf_counter() - t0,
                          "box_over_largest_diameter": side / (2 * float(p["radius"].max()))})
            reached = got
        res.add({"size": name, "N": n, "densest_reached": reached, "tries": tried})
        print(f"{name}: densest {reached}, " + ", ".join(f"{t['packing_fraction']}: {'ok' if t['ok'] else 'refused'} "
                                                          f"{t['fill_s']:.1f} s" for t in tried), flush=True)
    print(f"wrote {res.path}")


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--fills", action="store_true", help="measure the densest random fill instead")
    args = ap.parse_args()
    if args.fills:
        return fills(args)
    if args.quick:
        n, ratios, mixtures, warm, steps = 1500, [1, 2], ["bimodal"], 1, 1
    else:
        n, ratios, mixtures, warm, steps = 20_000, [1, 2, 3, 5], ["bimodal", "uniform"], 3, 7
    res = C.Results(args, "size_ratio", N=n, ratios=ratios, mixtures=mixtures, packing=PACKING, blocks=BLOCKS,
                    steps_per_block=steps)
    mono, mono_sim = build(n, "mono", 1, args.device, warm)
    rows = [mono]
    for mixture in mixtures:
        for ratio in [r for r in ratios if r != 1] + ([NEAR_MONO] if mixture == "uniform" and not args.quick else []):
            if res.over_budget():
                print("budget reached: skipping the rest")
                break
            row, sim = build(n, mixture, ratio, args.device, warm)
            # alternate blocks of the case and of monodisperse, so that a change of the machine's load
            # hits both; the ratio is the median over the blocks, its spread the min and max
            pairs = [(time_block(sim, steps, args.device), time_block(mono_sim, steps, args.device))
                     for _ in range(BLOCKS)]
            sim.close()
            for k in ("step", "grid", "force", "integrate"):
                row[f"{k}_s_per_particle_step"] = float(np.median([c[k] for c, _ in pairs]))
                mono.setdefault(f"{k}_samples", []).extend(m[k] for _, m in pairs)
            for k in ("step", "force"):
                ratios_k = [c[k] / m[k] for c, m in pairs]
                row[f"{k}_ratio_vs_mono"] = float(np.median(ratios_k))
                row[f"{k}_ratio_range"] = [float(min(ratios_k)), float(max(ratios_k))]
            row["candidates_ratio_vs_mono"] = row["candidates_per_particle"] / mono["candidates_per_particle"]
            row["steps"] = steps * BLOCKS
            rows.append(row)
            for k in ("step", "grid", "force", "integrate"):
                mono[f"{k}_s_per_particle_step"] = float(np.median(mono[f"{k}_samples"]))
            mono.update(step_ratio_vs_mono=1.0, force_ratio_vs_mono=1.0, candidates_ratio_vs_mono=1.0)
            res.doc["rows"] = rows
            res.save()
            print(f"{row['mixture']} R={ratio}: {row['step_s_per_particle_step'] * 1e9:.0f} ns per particle-step "
                  f"(x{row['step_ratio_vs_mono']:.2f} mono, {row['step_ratio_range']}), "
                  f"{row['candidates_per_particle']:.1f} candidates, fill {row['fill_s']:.1f} s", flush=True)
    mono_sim.close()
    for r in rows:
        r["step ns"] = r["step_s_per_particle_step"] * 1e9
        r["force ns"] = r["force_s_per_particle_step"] * 1e9
        r["grid ns"] = r["grid_s_per_particle_step"] * 1e9
        r["x mono step"] = r["step_ratio_vs_mono"]
        r["x mono force"] = r["force_ratio_vs_mono"]
        r["candidates"] = r["candidates_per_particle"]
        r["neighbours"] = r["neighbours_per_particle"]
        r["2-level cand."] = r.get("two_level_candidates_per_particle", float("nan"))
        r["1/2-level"] = r.get("candidates_ratio_one_over_two", float("nan"))
    res.doc["table"] = C.table(rows, ["mixture", "ratio", "N", "packing", "fill_s", "step ns", "force ns", "grid ns",
                                      "x mono step", "x mono force", "candidates", "neighbours", "2-level cand.",
                                      "1/2-level"], f"size ratio on {args.device} ({res.doc['machine']['device_name']})")
    res.save()
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
