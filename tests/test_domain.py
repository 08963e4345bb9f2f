"""Split planes: balanced from the column histogram, refused when too narrow, and rebalanced."""

import itertools

import numpy as np
import pytest

import dem_warp as dw
from conftest import dam_break
from dem_warp.domain import MIN_SLAB_COLUMNS, Decomposition


def best_max_load(counts, k):
    """Brute force over every admissible set of planes: the smallest possible largest slab."""
    n = len(counts)
    cum = np.concatenate([[0], np.cumsum(counts)])
    best = np.inf
    for planes in itertools.combinations(range(1, n), k - 1):
        s = (0, *planes, n)
        if min(np.diff(s)) < MIN_SLAB_COLUMNS:
            continue
        best = min(best, max(cum[s[i + 1]] - cum[s[i]] for i in range(k)))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_balanced_splits_are_within_one_column_of_the_best(seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 40, 14) * (rng.random(14) < 0.8)
    for k in (2, 3, 4):
        d = Decomposition.balanced(counts, k)
        assert d.splits[0] == 0 and d.splits[-1] == len(counts)
        assert min(np.diff(d.splits)) >= MIN_SLAB_COLUMNS
        loads = [counts[a:b].sum() for a, b in zip(d.splits, d.splits[1:])]
        # "as even as one-column granularity allows": at most one column above the optimum
        assert max(loads) <= best_max_load(counts, k) + counts.max()


def test_too_many_devices_for_the_domain_is_refused():
    with pytest.raises(dw.SceneError, match="devices.count"):
        dam_break(26)  # 50 columns hold at most 25 slabs of two columns
    with pytest.raises(ValueError, match="voxel columns"):
        Decomposition.balanced(np.ones(7), 4)


def test_rebalancing_keeps_a_dam_break_even():
    # A column collapses to the right across four slabs. Planes start balanced; without
    # rebalancing the slabs the flow enters fill up. Limit 1.15 (the issue's): reachable once
    # the spreading flow has thinned the columns to < 15 % of a slab's share.
    # Pinned to the every-step grid: the limit is one of column granularity, and a column of the
    # list's voxel d (1 + skin) holds 53 particles here (44 % of a slab's share; the best split
    # at step 1200 then reaches 1.152), one of d fewer.
    imbalance = {}
    for every in (0, 25):
        sim = dw.Simulation(dam_break(4, rebalance_every=every).with_overrides(['neighbor.list="every_step"']))
        sim.step(1200)
        owned = [d["owned"] for d in sim.stats["devices"]]
        assert sum(owned) == sim.model.n_particles
        imbalance[every] = max(owned) / np.mean(owned)
    assert imbalance[25] <= 1.15
    assert imbalance[0] > 1.25
