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
