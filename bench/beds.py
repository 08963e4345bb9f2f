"""The dense bed of the benchmarks: issue 14's settle (material, lattice, box, scene) and larger
beds tiled from its settled state.

dense_bed.py settles 10,000 spheres and, with --save-settled, saves the settled bed to
results/dense_bed_settled.npz; `tiled` lays copies of it side by side in x and y (each copy keeps its walls' clearance, so no two
copies overlap), which gives a settled bed of any multiple of 10,000 with the same contacts per
particle, cheaply: throughput.py and gpu_dense.py time every method on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import common as C
from dem_warp.io.observables import contact_pairs
from dem_warp.state import GATHERED

dw = C.dw

#: The settle of issue 14.
RADIUS = 1e-3
DENSITY = 2500.0
YOUNGS = 1e7
POISSON = 0.3
RESTITUTION = 0.5
FRICTION = 0.5
DT = 1e-5
GRAVITY = (0.0, 0.0, -9.81)
SPACING = 2.2e-3  # lattice pitch: 10 % gaps, so nothing overlaps at the start
JITTER = 0.1  # of the radius, uniform per axis
WALLS = ("x-", "x+", "y-", "y+", "z-")
SETTLED = Path(__file__).resolve().parent / "results" / "dense_bed_settled.npz"


def lattice(dims, seed: int = 1) -> np.ndarray:
    """dims[0] x dims[1] x dims[2] centres at pitch SPACING from (r + gap, r + gap, r + gap),
    each moved by a uniform jitter of +-JITTER r per axis (seeded)."""
    gap = SPACING / 2 - RADIUS
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in dims], indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    pos = RADIUS + gap + idx * SPACING + rng.uniform(-JITTER * RADIUS, JITTER * RADIUS, size=idx.shape)
    return pos.astype(np.float64)


def lattice_box(dims) -> tuple:
    """Box upper corner of a lattice: its footprint in x, y; twice its height in z (no lid)."""
    return (dims[0] * SPACING, dims[1] * SPACING, 2.0 * dims[2] * SPACING)


def scene(upper, n: int, devices: int = 1, friction: float = FRICTION, tangential: str = "history",
          law: str = "hertz"):
    """The settle's Scene in the box [0, upper] for n spheres (the positions come as `initial`), on
    the every-step grid (the baseline these scripts time; contact candidates by override)."""
    d = {
        "simulation": {"dt": DT, "gravity": list(GRAVITY), "steps": 1},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [float(u) for u in upper], "walls": list(WALLS)},
        "material": {"model": law, "density": DENSITY, "youngs_modulus": YOUNGS, "poisson_ratio": POISSON,
                     "restitution": RESTITUTION, "friction": friction, "tangential": tangential},
        # the block fixes N, the radius and the id width; the positions come as the initial state
        "particles": [{"kind": "lattice", "radius": RADIUS, "lower": [0.0, 0.0, 0.0],
                       "upper": [float(u) for u in upper], "count": int(n), "spacing": 2.0 * RADIUS}],
        "devices": {"count": devices},
        "neighbor": {"list": "every_step"},
    }
    return dw.Scene.from_dict(d)


def state(positions: np.ndarray, rotation: bool, slots: int) -> dict:
    """An initial state at rest: positions, zero velocities (and spins, empty contact slots)."""
    n = len(positions)
    s = {"x": positions.astype(np.float32), "v": np.zeros((n, 3), np.float32), "id": np.arange(n, dtype=np.int32),
         "radius": np.full(n, RADIUS, np.float32)}
    if rotation:
        s["omega"] = np.zeros((n, 3), np.float32)
    if slots:
        s["hist_id"] = np.full((n, slots), -1, np.int32)
        s["hist_xi"] = np.zeros((n, slots, 3), np.float32)
    return s


def as_initial(snap: dict) -> dict:
    """A gathered snapshot (public names) as a Simulation's initial state (array names)."""
    return {k: snap[g] for k, g in GATHERED.items() if g in snap}


def metrics(position: np.ndarray, radius: np.ndarray) -> dict:
    """Contacts per particle (pair overlaps x 2 / N), mean centre height, bed top, max overlap / r."""
    i, _, overlap = contact_pairs(position, radius)
    n = len(radius)
    return {"contacts_per_particle": 2.0 * len(i) / n, "mean_height": float(np.mean(position[:, 2])),
            "max_height": float(np.max(position[:, 2] + radius)),
            "max_overlap_ratio": float(overlap.max() / RADIUS) if len(overlap) else 0.0}


def save_settled(snap: dict, upper, path: Path = SETTLED):
    np.savez_compressed(path, position=snap["position"].astype(np.float32), upper=np.asarray(upper, np.float64))


def tiled(tiles_x: int, tiles_y: int, path: Path = SETTLED) -> tuple:
    """(positions, box upper) of tiles_x x tiles_y copies of the settled bed side by side."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no settled bed; run `python bench/dense_bed.py` first (it writes it)")
    with np.load(path) as f:
        pos, upper = f["position"].astype(np.float64), f["upper"]
    shifts = [(ix * upper[0], iy * upper[1], 0.0) for ix in range(tiles_x) for iy in range(tiles_y)]
    out = np.concatenate([pos + np.array(s) for s in shifts])
    return out, (tiles_x * upper[0], tiles_y * upper[1], upper[2])


def tiles_for(n: int) -> tuple:
    """The near-square tiling of the 10k bed closest to n particles (at least one tile)."""
    with np.load(SETTLED) as f:
        per = len(f["position"])
    t = max(1, round(n / per))
    tx = int(np.floor(np.sqrt(t)))
    while t % tx:
        tx -= 1
    return tx, t // tx


def tiled_contacts_per_particle(tiles_x: int, tiles_y: int) -> float:
    """Contacts per particle of the tiled bed, exactly, from four small tilings: contacts inside a
    tile (c0), across an x seam, a y seam and a diagonal corner, each counted where it occurs."""
    c = {}
    for t in ((1, 1), (2, 1), (1, 2), (2, 2)):
        pos, _ = tiled(*t)
        c[t] = len(contact_pairs(pos, np.full(len(pos), RADIUS))[0])
    c0 = c[(1, 1)]
    cx, cy = c[(2, 1)] - 2 * c0, c[(1, 2)] - 2 * c0
    cd = c[(2, 2)] - 4 * c0 - 2 * cx - 2 * cy
    pairs = tiles_x * tiles_y * c0 + (tiles_x - 1) * tiles_y * cx + tiles_x * (tiles_y - 1) * cy
    pairs += (tiles_x - 1) * (tiles_y - 1) * cd
    n = len(tiled(1, 1)[0]) * tiles_x * tiles_y
    return 2.0 * pairs / n
