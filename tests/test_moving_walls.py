"""Moving wall planes (a belt, a vibrating floor) and wall loads, against analytic answers, a NumPy
contact-force reference and the momentum balance; K devices and restart bitwise.

Two scenes (one kernel variant each, plus the loads variant of the second): `belt` (one sphere on a
floor moving along itself, hooke with history friction) and `shaker` (spheres dropped in a box onto
a vibrating floor plane, frictionless hertz, two devices possible)."""

import math

import numpy as np
import pytest

import dem_warp as dw
from hertz_law import hertz_step_force
from dem_warp.state import GATHERED

R = 0.01
RHO = 2500.0
MASS = RHO * 4.0 / 3.0 * math.pi * R ** 3
G = 9.81
K = 1.0e4
U = 0.1  # belt speed
E, NU = 1.0e7, 0.3  # the shaker's hertz material
MU = 0.5


def belt_scene(speed=U, mu=MU):
    return dw.Scene.from_dict({
        "simulation": {"gravity": [0, 0, -G], "duration": 0.08, "dt_fraction": 0.05},
        "domain": {"lower": [-0.2, -0.05, -0.02], "upper": [0.2, 0.05, 0.08],
                   "planes": [{"point": [0, 0, 0], "normal": [0, 0, 1], "velocity": [speed, 0, 0]}]},
        "material": {"model": "hooke", "density": RHO, "stiffness": K, "restitution": 0.5, "friction": mu,
                     "tangential": "history"},
        # resting at the static overlap m g / k: the normal force is m g from the first step
        "particles": [{"kind": "list", "radius": R, "positions": [[0.0, 0.0, R - MASS * G / K]]}],
        "devices": {"kind": "cpu"},
    })


def test_sphere_on_a_belt_slips_at_the_coulomb_limit_then_rolls_at_two_sevenths():
    """A sphere at rest on a floor that moves at U: friction mu m g accelerates it (a = mu g) and spins
    it until its contact point moves with the belt; then (no slip, I = 2/5 m r^2) v = 2 U / 7 and
    v - r w_y = U. The spring's stick oscillation is damped; 1 % covers what is left of it."""
    sim = dw.Simulation(belt_scene())
    t_slip = (2.0 * U / 7.0) / (MU * G)  # 0.0117 s
    sim.step(int(0.5 * t_slip / sim.dt))
    half = sim.gather()
    assert half["velocity"][0, 0] == pytest.approx(MU * G * sim.time, rel=0.02)  # slipping: a = mu g (dt rounding)
    sim.step(int(0.07 / sim.dt))
    end = sim.gather()
    v, w = end["velocity"][0], end["angular_velocity"][0]
    assert v[0] == pytest.approx(2.0 * U / 7.0, rel=0.01)
    assert v[0] - R * w[1] == pytest.approx(U, rel=0.01)  # the contact point moves with the belt
    assert abs(v[1]) < 1e-6 and abs(v[2]) < 1e-3


def shaker_scene(devices=1, amplitude=0.002, frequency=10.0, selection="grid", neighbor="every_step"):
    return dw.Scene.from_dict({
        "neighbor": {"list": neighbor},
        "simulation": {"gravity": [0, 0, -G], "dt_fraction": 0.1, "duration": 0.2},
        "domain": {"lower": [0, 0, 0], "upper": [0.2, 0.07, 0.2], "walls": ["x-", "x+", "y-", "y+", "z-"],
                   "planes": [{"point": [0, 0, 0.01], "normal": [0, 0, 1], "load_point": [0.1, 0.035, 0.0],
                               "amplitude": [0, 0, amplitude], "frequency": frequency}]},
        "material": {"model": "hertz", "density": RHO, "youngs_modulus": E, "poisson_ratio": NU, "restitution": 0.5},
        "particles": [{"kind": "lattice", "radius": R, "lower": [0.012, 0.011, 0.04], "upper": [0.188, 0.059, 0.15],
                       "count": [7, 2, 4], "spacing": 0.023, "jitter": 0.1, "seed": 4}],
        "devices": {"kind": "cpu", "count": devices, "selection": selection},
    })


def hertz_wall_force(g, sim, point, normal, surface_velocity):
    """NumPy reference of a frictionless hertz contact with a rigid wall (tests/hertz_law.py, from
    contact.py's doc): E* = E / (1 - nu^2), R* = r, m* = m. (n, 3) force on each particle."""
    r = g["radius"].astype(np.float64)
    m = RHO * 4.0 / 3.0 * np.pi * r ** 3
    h = (g["position"] - point) @ normal
    delta = np.maximum(r - h, 0.0)
    vn = (g["velocity"] - surface_velocity) @ normal
    fn = np.array([hertz_step_force(d, v, mi, ri, E / (1.0 - NU ** 2), 0.5, sim.dt) if d > 0 else 0.0
                   for d, v, mi, ri in zip(delta, vn, m, r)])
    return fn[:, None] * normal[None]


@pytest.mark.parametrize("neighbor", ["every_step", "skin"])
def test_vibrating_floor_loads_match_a_numpy_reference_and_the_momentum_balance(neighbor):
    """At a step with contacts on the moving floor: (1) the floor's force and torque (about its
    load point) equal a NumPy brute force of the hertz law with the floor's analytic position and
    velocity at that time; (2) all walls' forces add up to minus what the particles' momentum change
    says the walls did: sum m dv/dt - M g (pair forces cancel)."""
    sc = shaker_scene(neighbor=neighbor)
    sim = dw.Simulation(sc)
    amplitude, f = 0.002, 10.0
    sim.step(int(0.25 / sim.dt))  # spheres have landed on the vibrating floor
    floor = len(sc.domain.walls)  # planes follow the box faces
    normal = np.array([0.0, 0.0, 1.0])
    before = sim.gather()
    t = sim.time
    offset = amplitude * math.sin(2 * math.pi * f * t)
    speed = amplitude * 2 * math.pi * f * math.cos(2 * math.pi * f * t)
    point = np.array([0, 0, 0.01 + offset])
    f_particles = hertz_wall_force(before, sim, point, normal, np.array([0, 0, speed]))
    sim.want_loads(sim.step_count + 1)
    sim.step(1)
    after = sim.gather()
    loads = sim.wall_loads()
    assert np.count_nonzero(f_particles[:, 2]) >= 3  # a real test: several spheres on the floor
    ref_force = -f_particles.sum(0)
    contact_points = before["position"] - before["radius"][:, None] * normal
    ref_torque = np.cross(contact_points - np.array([0.1, 0.035, 0.0]), -f_particles).sum(0)
    # the engine's overlaps come from float32 positions (the floor's too): 2 float32 spacings at 0.1 m
    # per contact, times the stiffness S_n; float32 sums: 1e-6 of the force; lever arms < 0.15 m
    s_max = 2.0 * E / (1.0 - NU ** 2) * math.sqrt(R * 0.05 * R)  # S_n at 5 % overlap
    atol = (np.count_nonzero(f_particles[:, 2]) * s_max * 2 * float(np.spacing(np.float32(0.1)))
            + 1e-6 * np.abs(f_particles).sum())
    assert np.allclose(loads["force"][floor], ref_force, rtol=0, atol=atol)
    assert np.allclose(loads["torque"][floor], ref_torque, rtol=0, atol=0.15 * atol)
    m = RHO * 4.0 / 3.0 * np.pi * before["radius"].astype(np.float64) ** 3
    dv = after["velocity"].astype(np.float64) - before["velocity"]
    on_particles = (m[:, None] * dv / sim.dt).sum(0) - m.sum() * np.array([0, 0, -G])
    total = loads["force"].sum(0)
    assert np.allclose(-total, on_particles, rtol=0, atol=1e-3 * np.abs(on_particles).max())


def test_resting_bed_on_a_still_floor_weighs_its_weight():
    """The floor's force of a settled bed equals its weight (the side walls carry no vertical load
    without friction). Frictionless spheres settle slowly: at 2 s the kinetic energy is ~1e-6 of
    m g h and the floor force within 3e-4 of the weight (measured), so 1e-3. Sideways the walls
    push back on the bed's pressure, and what is left over is the bed's own horizontal momentum
    change in that step (pair forces cancel), to 1e-3 of the weight (float32 sums of ~1e3 contacts
    are good to 1e-6 of the side loads; the rest is the velocities' float32 rounding over dt)."""
    sc = shaker_scene(amplitude=0.0)
    sim = dw.Simulation(sc)
    sim.step(int(2.0 / sim.dt))
    before = sim.gather()
    sim.want_loads(sim.step_count + 1)
    sim.step(1)
    loads = sim.wall_loads()
    dv = sim.gather()["velocity"].astype(np.float64) - before["velocity"]
    weight = before["radius"].size * MASS * G
    assert loads["force"][len(sc.domain.walls)][2] == pytest.approx(-weight, rel=1e-3)
    side = loads["force"][:2 * 2, :2]  # x-, x+, y-, y+ push back on the bed's sideways pressure ...
    assert np.abs(side).max() > 0.01 * weight
    on_bed = MASS * dv[:, :2].sum(0) / sim.dt  # ... in balance with the bed's own sideways momentum change
    assert np.abs(loads["force"][:, :2].sum(0) + on_bed).max() < 1e-3 * weight


@pytest.mark.parametrize("selection, neighbor", [("grid", "every_step"), ("prefix", "every_step"), ("grid", "skin")])
def test_moving_walls_two_devices_and_restart_are_bitwise(selection, neighbor):
    """With contact candidates the floor's own displacement since the build also triggers a rebuild
    (else a sphere resting on a rising floor would lose it as a candidate)."""
    steps = int(0.15 / shaker_scene().dt)
    one = dw.Simulation(shaker_scene(1, neighbor=neighbor))
    one.step(steps)
    two = dw.Simulation(shaker_scene(2, selection=selection, neighbor=neighbor))
    two.step(steps // 2)
    snap = two.gather()
    again = dw.Simulation(shaker_scene(2, selection=selection, neighbor=neighbor), step=steps // 2,
                          splits=two.decomposition.splits, initial={k: snap[v] for k, v in GATHERED.items() if v in snap})
    two.step(steps - steps // 2)
    again.step(steps - steps // 2)
    a, b, c = one.gather(), two.gather(), again.gather()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
        assert np.array_equal(a[key], c[key]), key


def test_candidates_follow_a_moving_floor_as_the_every_step_grid_does():
    """The floor rises 4 mm per cycle, far more than skin / 2 (1 mm): the list mode's trajectory
    equals the every-step grid's to float32 round-off (summation order differs: 1e-6 m, 1e-4 m/s)."""
    steps = int(0.15 / shaker_scene().dt)
    a, b = dw.Simulation(shaker_scene()), dw.Simulation(shaker_scene(neighbor="skin"))
    a.step(steps)
    b.step(steps)
    ga, gb = a.gather(), b.gather()
    assert np.abs(ga["position"] - gb["position"]).max() < 1e-6
    assert np.abs(ga["velocity"] - gb["velocity"]).max() < 1e-4
    assert b.stats["devices"][0]["rebuilds"] > steps / 200  # the floor's motion forced rebuilds


@pytest.mark.parametrize("neighbor", ["every_step", "skin"])
def test_a_piston_hits_a_sphere_at_rest(neighbor):
    """A floor rising at u towards a free sphere at rest (no gravity) 10 skins away: it must not pass
    through (with contact candidates the sphere never moves, so only the wall's own displacement
    since the build makes the rebuild that lists it), and the sphere leaves at (1 + e) u, e = 0.5
    (an infinitely heavy wall; the discrete-matched hooke contact: 1 %)."""
    u = 0.05
    sc = belt_scene().with_overrides([f"neighbor.list={neighbor!r}".replace("'", '"'), "simulation.gravity=[0,0,0]",
                                      "domain.planes[0].velocity=[0.0,0.0,0.05]", "material.friction=0.0",
                                      "particles[0].positions=[[0.0,0.0,0.014]]"])
    sim = dw.Simulation(sc)
    sim.step(int(0.1 / sim.dt))  # the 4 mm gap closes at 0.08 s; the contact lasts ~3 ms
    v = sim.gather()["velocity"][0]
    assert v[2] == pytest.approx(1.5 * u, rel=0.01)


def test_vibration_needs_a_frequency():
    with pytest.raises(dw.SceneError, match=r"planes\[0\]\.frequency.*must be > 0"):
        dw.Scene.from_dict({**shaker_scene().to_dict(), "domain": {
            "lower": [0, 0, 0], "upper": [0.2, 0.06, 0.2],
            "planes": [{"point": [0, 0, 0.01], "normal": [0, 0, 1], "amplitude": [0, 0, 0.001]}]}})
