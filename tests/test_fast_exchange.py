"""Fast particles across narrow slabs: every particle reaches the slab it lands in.

On a step with Courant number C >= 1 the simulation sends each slab's owned run to every slab
within ceil(C) + 1 columns, so neither selection's assumption (no particle moves a voxel per
step) is needed; the census stops a run that loses or duplicates a particle anyway (guard off).
The reference for each case is the same state stepped on one device: bitwise equal, since the
(cell, id) sort makes every sum independent of the decomposition.
"""

import warnings

import numpy as np
import pytest

import conftest
import dem_warp as dw
from conftest import HOOKE

R = 0.005
D = 2 * R
COLUMNS = 40
STEPS = 4


def scene(*args, **kwargs):
    """conftest's scene on the every-step grid (the method's baseline): the splits and speeds here
    are written in its voxel columns (voxel = d); test_neighbor_list runs these lanes with a skin."""
    return conftest.scene(*args, **kwargs).with_overrides(["neighbor.list='every_step'"])


def lanes_state(seed, courant_max):
    """Particles along x in their own (y, z) lanes of a 40-column box, some at up to
    `courant_max` voxels per step, plus touching pairs moving together slowly (contacts that
    straddle split planes). Starts in columns 13..27: after STEPS steps at Courant <= 3 every
    particle is still inside the domain (no face is crossed)."""
    rng = np.random.default_rng(seed)
    pos, vel = [], []
    dt = 2e-4
    for ly in range(5):
        for lz in range(5):
            y, z = 0.006 + 0.012 * ly, 0.006 + 0.012 * lz
            x = rng.uniform(13, 27) * D
            if (ly + lz) % 4 == 0:  # a slow pair 1 % of R apart that collides in the first step
                v = rng.uniform(-0.5, 0.5) * D / dt
                pos += [[x, y, z], [x + 2.01 * R, y, z]]
                vel += [[v + 0.5, 0, 0], [v - 0.5, 0, 0]]
            else:
                pos.append([x, y, z])
                vel.append([rng.uniform(-1, 1) * courant_max * D / dt, 0, 0])
    sc = scene([{"kind": "list", "radius": R, "positions": pos, "velocities": vel}], {**HOOKE, "restitution": 0.8},
               lower=(0, 0, 0), upper=(COLUMNS * D, 0.06, 0.06), dt=dt, force_dt=True, max_overlap=1.0)
    return sc


def run(sc, splits=None, selection="grid", rebalance_every=0, courant_guard=True, steps=STEPS):
    k = 1 if splits is None else len(splits) - 1
    sim = dw.Simulation(sc.with_overrides([f"devices.count={k}"]), selection=selection, splits=splits,
                        rebalance_every=rebalance_every, courant_guard=courant_guard)
    try:
        sim.step(steps)
        return sim.gather(), sim.stats
    finally:
        sim.close()


def assert_same(a, b, what):
    assert np.array_equal(a["id"], b["id"]), what
    for key in ("position", "velocity"):
        assert np.array_equal(a[key], b[key]), (what, key)


@pytest.mark.parametrize("selection", ["grid", "prefix"])
def test_the_issues_fast_particle_across_narrow_slabs(selection):
    # The issue's case: splits (0, 10, 12, 14, 40), one particle at 4.5 voxels per step (dt
    # forced) from column 8 towards the right: it lands in the 40-column slab, past two 2-column
    # slabs. It was lost with both selections; now every slab within reach gets it.
    dt = 2e-4
    x = [[8.5 * D, 0.03, 0.03], [30.5 * D, 0.03, 0.03]]
    sc = scene([{"kind": "list", "radius": R, "positions": x, "velocities": [[4.5 * D / dt, 0, 0], [0, 0, 0]]}],
               HOOKE, lower=(0, 0, 0), upper=(COLUMNS * D, 0.06, 0.06), dt=dt, force_dt=True)
    one, _ = run(sc, steps=1)
    many, stats = run(sc, splits=(0, 10, 12, 14, 40), selection=selection, steps=1)
    assert_same(one, many, selection)
    assert stats["fallbacks"] == 1 and stats["max_courant"] == pytest.approx(4.5, rel=1e-5)


def test_empty_slabs_with_prefix_selection_equal_one_device():
    # The issue's case 4: 75 particles and splits (0, 10, 20, 30, 40): the slabs at both ends are
    # empty, which crashed prefix selection (no buffers were allocated for n = 0).
    rng = np.random.default_rng(5)
    x = np.stack([rng.uniform(21, 29, 75) * D, rng.uniform(0.006, 0.054, 75), rng.uniform(0.006, 0.054, 75)], 1)
    x = x[np.argsort(x[:, 0])]
    keep = [0]
    for i in range(1, 75):  # drop overlapping draws (the dilute gas has no resting contacts)
        if np.min(np.linalg.norm(x[keep] - x[i], axis=1)) > 2.2 * R:
            keep.append(i)
    sc = scene([{"kind": "list", "radius": R, "positions": x[keep].tolist(),
                 "velocities": (rng.normal(size=(len(keep), 3)) * 0.02).tolist()}], HOOKE,
               lower=(0, 0, 0), upper=(COLUMNS * D, 0.06, 0.06), walls=["y-", "y+", "z-", "z+"])
    one, _ = run(sc, steps=30)
    many, stats = run(sc, splits=(0, 10, 20, 30, 40), selection="prefix", steps=30)
    assert_same(one, many, "prefix, empty slabs")
    assert stats["devices"][0]["owned"] == 0 and stats["devices"][3]["owned"] == 0


@pytest.mark.parametrize("courant", [1.5, 3.0])
@pytest.mark.parametrize("selection", ["grid", "prefix"])
def test_one_and_two_column_slabs_at_courant_up_to_3(courant, selection):
    sc = lanes_state(7, courant)
    one, _ = run(sc)
    for splits in [(0, 19, 20, 40), (0, 18, 20, 21, 40), (0, 17, 18, 19, 20, 40)]:  # 1- and 2-column slabs
        many, stats = run(sc, splits=splits, selection=selection)
        assert_same(one, many, (courant, selection, splits))
        assert stats["fallbacks"] == STEPS  # every step had C >= 1 and was sent within reach


def random_splits(rng, k):
    """k slabs of at least one column over COLUMNS columns, narrow ones near the middle."""
    inner = rng.choice(np.arange(12, 29), size=k - 1, replace=False)
    return (0, *sorted(int(c) for c in inner), COLUMNS)


def test_seeded_sweep_every_case_equals_one_device_or_stops_with_the_census():
    # 240 cases (20 states x 12 decompositions): random splits (1-column slabs included),
    # K = 2..4, speeds up to Courant 3, both selections, rebalancing every 1-3 steps or never,
    # the guard mostly on. With the guard on each case must equal one device bitwise. With it off
    # (a mode for measuring the method's own failure) a case equals one device, or stops with
    # the census's ParticleLossError, or warns (RuntimeWarning) that ghosts may be missed: never
    # a particle lost, and never a wrong result without a word.
    rng = np.random.default_rng(2026)
    outcomes = {"equal": 0, "stopped": 0, "warned": 0}
    for state in range(20):
        sc = lanes_state(100 + state, rng.uniform(0.3, 3.0))
        one, _ = run(sc)
        for _ in range(12):
            k = int(rng.integers(2, 5))
            guard = bool(rng.random() < 0.85)
            case = dict(splits=random_splits(rng, k), selection=str(rng.choice(["grid", "prefix"])),
                        rebalance_every=int(rng.choice([0, 0, 1, 2, 3])), courant_guard=guard)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    many, _ = run(sc, **case)
                except dw.StabilityError as e:
                    assert not guard and "are expected" in str(e) and "missing ids" in str(e), (case, str(e))
                    outcomes["stopped"] += 1
                    continue
            warned = [w for w in caught if "courant_guard off" in str(w.message)]
            if guard or not warned:
                assert not warned
                assert_same(one, many, case)
                outcomes["equal"] += 1
            else:
                outcomes["warned"] += 1
    assert sum(outcomes.values()) == 240
    assert outcomes["equal"] > 180  # the guard is on in ~85 % of the cases: those must all be equal
