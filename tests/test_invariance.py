"""Decomposition invariance: K devices give bitwise the same trajectory as one.

Sorting by (cell, id) fixes every force sum's order, ghosts are exact copies, and ownership is
decided by integer voxel columns, so no floating-point value may depend on the device count,
the selection method or where the split planes are.
"""

import numpy as np
import pytest

import dem_warp as dw
from conftest import dam_break

STEPS = 800
CHUNK = 50


def run(sim):
    """Advance STEPS; returns the final gather and (leftward, rightward) slab crossings seen."""
    cols = sim.model.columns_of
    owner = lambda s: np.searchsorted(np.array(sim.decomposition.splits), cols(s["position"]), side="right")
    prev, left, right = owner(sim.gather()), 0, 0
    for _ in range(STEPS // CHUNK):
        sim.step(CHUNK)
        now = owner(sim.gather())
        left, right, prev = left + (now < prev).sum(), right + (now > prev).sum(), now
    return sim.gather(), left, right


@pytest.fixture(scope="module")
def reference():
    return run(dw.Simulation(dam_break(1, twin=True)))[0]


@pytest.mark.parametrize("devices", [2, 3, 4])
@pytest.mark.parametrize("selection", ["grid", "prefix"])
@pytest.mark.parametrize("rebalance_every", [0, 50])
def test_k_devices_equal_one(reference, devices, selection, rebalance_every):
    sim = dw.Simulation(dam_break(devices, selection, rebalance_every, twin=True))
    got, left, right = run(sim)
    assert np.array_equal(got["id"], reference["id"])
    for key in ("position", "velocity", "angular_velocity"):
        assert np.array_equal(got[key], reference[key]), key
    # The run must exercise the exchange: particles migrated; with three or more slabs both
    # collapsing columns reach a plane, so particles cross in both directions.
    assert sum(d["migrated"] for d in sim.stats["devices"]) > 0
    if devices > 2:
        assert left > 0 and right > 0
    assert sim.stats["rebalances"] == (STEPS // rebalance_every if rebalance_every else 0)
