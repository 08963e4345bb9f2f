"""float32 positions far from the origin: the devices hold positions relative to the domain
centre, so a scene steps the same wherever it lies; a domain too large to resolve its particles
is refused at load.
"""

import math

import numpy as np
import pytest

import dem_warp as dw
from conftest import scene
from dem_warp.model import PrecisionError

R = 0.001
HERTZ = {"model": "hertz", "density": 2500.0, "youngs_modulus": 1e8, "poisson_ratio": 0.3, "restitution": 0.5}


def impact(offset):
    """Head-on Hertz e = 0.5 impact of two spheres, the whole scene shifted by `offset`:
    returns (restitution, contact time, dt)."""
    o = np.asarray(offset, np.float64)
    v = 0.5
    gap = 0.05 * R
    pos = np.array([[-R - gap, 0, 0], [R + gap, 0, 0]]) + o
    sc = scene([{"kind": "list", "radius": R, "positions": pos.tolist(), "velocities": [[v, 0, 0], [-v, 0, 0]]}],
               HERTZ, lower=tuple(o - 4 * R), upper=tuple(o + 4 * R), dt_fraction=0.05)
    sim = dw.Simulation(sc)
    steps_in, t = 0, 0
    while True:
        sim.step(1)
        t += 1
        s = sim.gather()
        x = s["position"]
        if np.linalg.norm(x[1] - x[0]) < 2 * R:
            steps_in += 1
        elif steps_in:
            break
        assert t < 10_000
    vel = s["velocity"].astype(np.float64)
    return (vel[1, 0] - vel[0, 0]) / (2 * v), steps_in * sim.dt, sim.dt


def test_impact_is_the_same_far_from_the_origin():
    # The reference runs at the origin. Shifted scenes differ only by the float64 -> float32
    # rounding of the initial positions relative to the domain centre, which is below 1e-7 R:
    # restitution within 1e-4 (the issue saw 0.491 vs 0.4989 at x = 10 m, a 1.6 % error) and the
    # contact lasting the same number of steps (+-1 for a rounding at the entry or exit step).
    e0, t0, dt = impact((0, 0, 0))
    # Tsuji's dashpot rebounds close to, not exactly at, e (README): within 2 % of 0.5
    assert e0 == pytest.approx(0.5, rel=0.02)
    for axis in range(3):
        for distance in (10.0, 100.0, 1000.0):
            offset = [0.0, 0.0, 0.0]
            offset[axis] = distance
            e, t, _ = impact(offset)
            assert abs(e - e0) < 1e-4, (axis, distance, e, e0)
            assert abs(t - t0) <= 1.01 * dt, (axis, distance, t, t0)


def test_slow_spheres_move_at_100_m():
    # The case: at x = 100 m a float32 position has a spacing of 7.6e-6 m, more than
    # v dt, so the spheres did not move in 1000 steps. Relative to the domain centre they move
    # v t to float32 rounding of the local frame (spacing 1e-9 m at 0.01 m; 1000 steps: 1e-6 m).
    x0 = np.array([[100.0, 0.0, 0.0], [100.01, 0.0, 0.0]])
    sc = scene([{"kind": "list", "radius": R, "positions": x0.tolist(), "velocities": [[0.1, 0, 0], [0.1, 0, 0]]}],
               HERTZ, lower=(99.98, -0.01, -0.01), upper=(100.04, 0.01, 0.01), dt_fraction=0.1)
    sim = dw.Simulation(sc)
    sim.step(1000)
    moved = sim.gather()["position"][:, 0] - x0[:, 0]
    assert moved.dtype == np.float64
    np.testing.assert_allclose(moved, 0.1 * sim.time, rtol=1e-3)


def test_domain_too_large_for_float32_is_refused():
    # 1 mm spheres in a 2 km box: at 1 km from the centre float32 positions are 6.1e-5 m apart,
    # coarser than 1e-4 r = 1e-7 m (model.RADIUS_RESOLUTION): refused with the reason and the fix.
    sc = scene([{"kind": "list", "radius": R, "positions": [[0, 0, 0]]}], HERTZ, lower=(-1000,) * 3, upper=(1000,) * 3)
    with pytest.raises(PrecisionError, match=r"the domain spans 2000 m.*6.1e-05 m apart.*0.0001 of the smallest radius"):
        dw.Simulation(sc)
    # v dt: the radius is resolved (1e-4 r = 5e-6 m), the fastest expected step is not
    fast_fall = scene([{"kind": "list", "radius": 0.05, "positions": [[0, 0, 0]]}], HERTZ, lower=(-50,) * 3,
                      upper=(50,) * 3, gravity=(0, 0, -9.81), dt=1e-7)
    # free fall over 100 m: 44 m/s x 1e-7 s = 4.4e-6 m a step; at 50 m the spacing is 3.8e-6 m
    with pytest.raises(PrecisionError, match=r"of the step v dt = 44.3 m/s x 1e-07 s"):
        dw.Simulation(fast_fall)
    assert math.isclose(float(np.spacing(np.float32(50.0))), 3.81e-6, rel_tol=1e-2)
