"""The neighbour grid finds every contact: per-particle contact forces equal an O(N^2) NumPy sum.

A missed or doubled pair changes a particle's force by a whole contact force, so comparing the
force of every particle against brute force checks the pair set exactly. Particles start at
rest with overlaps, so the first step's force is F = m v1 / dt (no damping, no gravity, e = 1).
"""

import math

import numpy as np
import pytest

import dem_warp as dw
from conftest import HOOKE, scene

R = 0.01


def brute_force(x, r, k):
    d = x[:, None, :] - x[None, :, :]
    dist = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(dist, np.inf)
    delta = r[:, None] + r[None, :] - dist
    touching = delta > 0
    n = np.where(touching[..., None], d / np.where(touching, dist, 1)[..., None], 0)
    return (k * np.where(touching, delta, 0)[..., None] * n).sum(axis=1), touching.sum() // 2


def engine_forces(x, r, lower, upper):
    sc = scene([{"kind": "list", "radius": R, "positions": [list(lower + R)]}], HOOKE,
               lower=tuple(lower), upper=tuple(upper), dt=1e-6, max_overlap=1.0)
    n = len(x)
    initial = {"x": x.astype(np.float32), "v": np.zeros((n, 3), np.float32),
               "id": np.arange(n, dtype=np.int32), "radius": r.astype(np.float32)}
    sim = dw.Simulation(sc, initial=initial)
    sim.step(1)
    s = sim.gather()
    assert np.array_equal(s["id"], np.arange(n))
    m = HOOKE["density"] * 4 / 3 * math.pi * s["radius"].astype(np.float64) ** 3
    return s["velocity"].astype(np.float64) * (m / sim.dt)[:, None]


def thin(x, r):
    """Drop particles until no overlap exceeds 0.9 of the smaller radius (the monitor's limit is 1)."""
    keep = []
    for i in range(len(x)):
        if keep:
            k = np.array(keep)
            dist = np.linalg.norm(x[k] - x[i], axis=1)
            if np.any(r[k] + r[i] - dist > 0.9 * np.minimum(r[k], r[i])):
                continue
        keep.append(i)
    return x[keep], r[keep]


def configurations():
    rng = np.random.default_rng(7)
    # random and dense: many overlaps, radii from 0.5 R to R (polydisperse)
    yield "random", *thin(rng.uniform(-0.1, 0.1, (900, 3)), rng.uniform(0.5 * R, R, 900)), (-0.1, 0.1)
    # clustered: a few tight blobs, many particles per voxel
    centres = rng.uniform(-0.2, 0.2, (5, 3))
    x = (centres[:, None, :] + rng.normal(scale=0.6 * R, size=(5, 80, 3))).reshape(-1, 3)
    yield "clustered", *thin(x, np.full(len(x), R)), (-0.25, 0.25)
    # entirely at negative coordinates, far from the origin (wp.HashGrid lost neighbours there)
    yield "negative", *thin(rng.uniform(-3.1, -2.9, (600, 3)), np.full(600, R)), (-3.2, -2.8)
    # sparse pairs and triples in a huge domain (5e8 voxels, the largest float32 resolves for
    # this radius: model.check_precision): memory must not scale with its volume
    seeds = rng.uniform(-7, 7, (30, 3))
    x = np.concatenate([seeds, seeds + [1.5 * R, 0, 0], seeds + [0, -1.7 * R, 0.3 * R]])
    yield "sparse-huge", x, np.full(len(x), R), (-8, 8)


@pytest.mark.parametrize("name,x,r,box", list(configurations()), ids=lambda v: v if isinstance(v, str) else "")
def test_contact_forces_match_brute_force(name, x, r, box):
    lower, upper = np.full(3, box[0], float), np.full(3, box[1], float)
    ref, pairs = brute_force(x.astype(np.float32).astype(np.float64), r.astype(np.float32).astype(np.float64), HOOKE["stiffness"])
    assert pairs > 20, "the configuration must contain contacts"
    got = engine_forces(x, r, lower, upper)
    # float32 engine vs float64 reference: positions carry ~1e-7 relative error, i.e. an overlap
    # error of ~1e-7 * |x|; bound each force component by k times that plus a 1e-4 relative term.
    tol = HOOKE["stiffness"] * 4e-7 * np.abs(x).max() + 1e-4 * np.abs(ref).max()
    assert np.abs(got - ref).max() < tol, name


def test_huge_domain_allocates_per_particle_not_per_voxel():
    # 90 particles in a domain of 728^3 voxels (the voxel d (1 + skin), the default skin 0.1 d:
    # 16 m / 22 mm, rounded up): every device array is sized by the particle count.
    sc = scene([{"kind": "list", "radius": R, "positions": [[0, 0, 0]]}], HOOKE, lower=(-8,) * 3, upper=(8,) * 3, dt=1e-6)
    initial = {"x": np.zeros((90, 3), np.float32), "v": np.zeros((90, 3), np.float32),
               "id": np.arange(90, dtype=np.int32), "radius": np.full(90, R, np.float32)}
    initial["x"][:, 0] = np.linspace(-7.5, 7.5, 90)
    sim = dw.Simulation(sc, initial=initial)
    d = sim.devices[0]
    assert sim.model.grid.dims[0] == 728
    sizes = [a.size for a in (d.state.x, d.spare.x, d.keys, d.order)]
    assert max(sizes) < 1000


def test_cell_table_and_binary_search_agree_bitwise(monkeypatch):
    # The dense cell-start table and the binary search must visit the same neighbours in the
    # same order: one device searching vs three devices with tables, bitwise equal.
    import dem_warp.grid as grid
    from conftest import dam_break

    monkeypatch.setattr(grid, "DENSE_CELLS", 0)
    sparse = dw.Simulation(dam_break(1, twin=True))
    assert not sparse.model.grid.dense
    sparse.step(300)
    monkeypatch.setattr(grid, "DENSE_CELLS", 10**9)
    dense = dw.Simulation(dam_break(3, rebalance_every=50, twin=True))
    assert dense.model.grid.dense
    dense.step(300)
    a, b = sparse.gather(), dense.gather()
    for key in ("position", "velocity", "angular_velocity"):
        assert np.array_equal(a[key], b[key]), key
