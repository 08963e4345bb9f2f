"""One-device engine: energy conservation, determinism, the stability monitor, compiled features."""

import glob
import math

import numpy as np
import pytest
import warp as wp

import dem_warp as dw
from conftest import HOOKE, gas_state, scene
from dem_warp.contact import contact_kernel

R = 0.005
BOX = (0.0, 0.15)
ALL_WALLS = ["x-", "x+", "y-", "y+", "z-", "z+"]


def gas_scene(friction=0.0, dt_fraction=0.1, n=216, speed=0.3, **sim):
    x, v = gas_state(n, BOX, R, 3, speed)
    material = {**HOOKE, "friction": friction}
    return scene([{"kind": "list", "radius": R, "positions": x.tolist(), "velocities": v.tolist()}], material,
                 lower=(BOX[0],) * 3, upper=(BOX[1],) * 3, walls=ALL_WALLS, dt_fraction=dt_fraction, **sim)


def total_energy(s, k):
    """Kinetic + elastic energy with the nominal spring k (independent NumPy evaluation)."""
    x, v = s["position"].astype(float), s["velocity"].astype(float)
    m = HOOKE["density"] * 4 / 3 * math.pi * R**3
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    pair = np.clip(2 * R - d, 0, None)
    wall = np.clip(R - np.concatenate([x - BOX[0], BOX[1] - x]), 0, None)
    return 0.5 * m * (v**2).sum() + 0.25 * k * (pair**2).sum() + 0.5 * k * (wall**2).sum()


def test_elastic_box_energy_is_conserved():
    # e = 1, no friction, no gravity, 216 particles in a walled box, 1e4 steps at the default
    # dt_fraction 0.1 (~16 steps per contact). Symplectic Euler has no secular drift; what remains
    # is the step-quantised entry and exit of contacts, a zero-mean walk measured at < 0.1 %.
    # Bound: 0.5 % of the initial energy at every sample.
    sim = dw.Simulation(gas_scene())
    e0 = total_energy(sim.gather(), HOOKE["stiffness"])
    for _ in range(20):
        sim.step(500)
        assert abs(total_energy(sim.gather(), HOOKE["stiffness"]) / e0 - 1) < 5e-3
    assert sim.step_count == 10_000


def test_same_scene_twice_is_bitwise_equal():
    a, b = (dw.Simulation(gas_scene()) for _ in range(2))
    a.step(300)
    b.step(300)
    sa, sb = a.gather(), b.gather()
    assert np.array_equal(sa["position"], sb["position"]) and np.array_equal(sa["velocity"], sb["velocity"])


def test_permuted_input_order_is_bitwise_equal():
    sc = gas_scene()
    p = sc.build_particles()
    n = sc.n_particles
    base = {"x": p["position"].astype(np.float32), "v": p["velocity"].astype(np.float32),
            "id": np.arange(n, dtype=np.int32), "radius": p["radius"].astype(np.float32)}
    perm = np.random.default_rng(5).permutation(n)
    shuffled = {k: v[perm] for k, v in base.items()}
    a, b = dw.Simulation(sc, initial=base), dw.Simulation(sc, initial=shuffled)
    a.step(300)
    b.step(300)
    sa, sb = a.gather(), b.gather()
    assert np.array_equal(sa["position"], sb["position"]) and np.array_equal(sa["velocity"], sb["velocity"])


def test_monitor_stops_a_time_step_above_the_limit():
    # dt = 3 critical steps: the contact oscillation grows by ~x5 per step; the monitor must stop
    # the run before any non-finite value exists, naming what to change.
    sc = gas_scene(dt_fraction=3.0, force_dt=True)
    sim = dw.Simulation(sc)
    with pytest.raises(dw.StabilityError, match="dt_fraction") as err:
        sim.step(2000)
    assert "step" in str(err.value)
    snap = sim.gather()
    assert np.isfinite(snap["position"]).all() and np.isfinite(snap["velocity"]).all()


def test_unforced_dt_above_the_limit_is_refused():
    with pytest.raises(dw.SceneError, match="force_dt"):
        gas_scene(dt_fraction=3.0)


def test_monitor_trips_on_a_particle_faster_than_a_voxel_per_step():
    sc = gas_scene()
    p = sc.build_particles()
    n = sc.n_particles
    v = p["velocity"].astype(np.float32)
    v[17] = [1.5 * 2 * R / sc.dt, 0, 0]  # 1.5 voxels per step
    initial = {"x": p["position"].astype(np.float32), "v": v, "id": np.arange(n, dtype=np.int32),
               "radius": p["radius"].astype(np.float32)}
    # The every-step grid (the method's baseline): its voxel is d, which the speed above counts in.
    sim = dw.Simulation(sc.with_overrides(["devices.strict_courant=true", "neighbor.list='every_step'"]),
                        initial=initial)
    with pytest.raises(dw.StabilityError, match="particle 17 moves 1.5"):
        sim.step(5)


def generated_body(kernel):
    """The generated C++ of a kernel's forward function (after its module is loaded)."""
    m = kernel.module
    m.load(wp.get_device("cpu"))
    (path,) = glob.glob(f"{wp.config.kernel_cache_dir}/{m.get_module_identifier()}/*.cpp")
    src = open(path).read()
    return src[src.index("cpu_kernel_forward"):]


def test_model_no_more_than_the_scene_needs():
    frictionless = dw.Simulation(gas_scene(friction=0.0))
    frictional = dw.Simulation(gas_scene(friction=0.5))
    # without friction no spin per particle: omega and torque are one element, never read (not
    # None, which would slow every CPU kernel that takes them: state.py)
    assert frictionless.devices[0].state.omega.shape == frictionless.devices[0].state.torque.shape == (1,)
    assert "omega" not in frictionless.devices[0].state.carried
    assert frictional.devices[0].state.omega.shape[0] == frictional.devices[0].state.capacity
    assert "angular_velocity" not in frictionless.gather() and "angular_velocity" in frictional.gather()
    plain = generated_body(contact_kernel("hooke", False, False))
    walls = generated_body(contact_kernel("hooke", False, True))
    spin = generated_body(contact_kernel("hooke", True, True))
    # Without friction no cross product (spin) is computed and only the force is stored.
    assert "wp::cross(" not in plain and "wp::cross(" not in walls and "wp::cross(" in spin
    # (with walls, two more stores write the wall load rows, on the steps whose loads are wanted)
    assert walls.count("wp::array_store") == 1 + 2 and spin.count("wp::array_store") == 2 + 2
    # Without walls the wall arrays are never read: their only mention is the signature.
    assert plain.count("var_wall_normal") == 1 and walls.count("var_wall_normal") > 1
