"""Shared scene builders. Tests reuse a few feature sets (law, friction, walls) so that Warp
compiles few kernel variants."""

import numpy as np
import pytest

import dem_warp as dw


def scene(particles, material, lower=(-1, -1, -1), upper=(1, 1, 1), walls=(), gravity=(0, 0, 0), **sim):
    return dw.Scene.from_dict({
        "simulation": {"gravity": list(gravity), **sim},
        "domain": {"lower": list(lower), "upper": list(upper), "walls": list(walls)},
        "material": material,
        "particles": particles,
        "devices": {"kind": "cpu"},  # results are compared: stay on the CPU where a GPU exists ("auto")
    })


HOOKE = {"model": "hooke", "density": 2500.0, "stiffness": 1e4, "restitution": 1.0}


def gas_state(n, box, radius, seed, speed):
    """n non-overlapping particles in a cubic box with random velocities (NumPy, independent)."""
    rng = np.random.default_rng(seed)
    per = int(np.ceil(n ** (1 / 3)))
    spacing = (box[1] - box[0]) / per
    assert spacing > 2.2 * radius
    g = np.stack(np.meshgrid(*[np.arange(per)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    x = box[0] + (g + 0.5) * spacing + rng.uniform(-0.05, 0.05, (n, 3)) * spacing
    v = rng.normal(size=(n, 3)) * speed
    return x, v


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def dam_break(devices=1, selection="grid", rebalance_every=0, radius=0.004, width=0.08, height=0.16, twin=False,
              tangential="viscous"):
    """A frictional granular column at the left of a long walled box, collapsing along x.

    twin: a second column at the right end collapses the other way, so that particles cross the
    split planes in both directions.
    """
    n = [int(width / (2.2 * radius)), int(0.032 / (2.2 * radius)), int(height / (2.2 * radius))]
    block = {"kind": "lattice", "radius": radius, "lower": [0, 0, 0], "upper": [width, 0.032, height],
             "count": n, "spacing": 2.2 * radius, "jitter": 0.05, "seed": 2}
    blocks = [block] + ([{**block, "lower": [0.4 - width, 0, 0], "upper": [0.4, 0.032, height], "seed": 3}] if twin else [])
    return dw.Scene.from_dict({
        "simulation": {"dt_fraction": 0.1, "gravity": [0, 0, -9.81]},
        "domain": {"lower": [0, 0, 0], "upper": [0.4, 0.032, 0.2], "walls": ["x-", "x+", "y-", "y+", "z-"]},
        "material": {"model": "hooke", "density": 2500.0, "stiffness": 500.0, "restitution": 0.5, "friction": 0.3,
                     "tangential": tangential},
        "particles": blocks,
        "devices": {"count": devices, "kind": "cpu", "selection": selection, "rebalance_every": rebalance_every},
    })
