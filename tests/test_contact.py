"""Contact laws against analytic impacts.

Each simulation holds several independent pairs whose contacts begin at different fractions of
a time step (entry phases 0..1), so one run measures both the mean restitution (what a granular
flow with random collision phases sees) and the per-collision scatter.
"""

import math

import numpy as np
import pytest

from conftest import scene

R = 0.005
RHO = 2500.0
K = 1e4
V = 0.1
PHASES = 8


def hooke_pairs(e, steps_per_contact):
    """Run PHASES head-on pairs; returns (restitution per pair, contact time per pair, t_c)."""
    m_eff = 0.5 * RHO * 4 / 3 * math.pi * R**3
    w0 = math.sqrt(K / m_eff)
    zeta = -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2) if e < 1 else 0.0
    t_c = math.pi / (w0 * math.sqrt(1 - zeta**2))  # analytic linear spring-dashpot duration
    dt = t_c / steps_per_contact
    pos, vel = [], []
    for p in range(PHASES):
        half_gap = V * dt * (1.0 + (p + 0.5) / PHASES)  # contact starts after 1 + phase steps
        y = -0.4 + 0.1 * p
        pos += [[-R - half_gap, y, 0.0], [R + half_gap, y, 0.0]]
        vel += [[V, 0, 0], [-V, 0, 0]]
    sc = scene(
        [{"kind": "list", "radius": R, "positions": pos, "velocities": vel}],
        {"model": "hooke", "density": RHO, "stiffness": K, "restitution": e},
        dt=dt,
    )
    import dem_warp as dw

    sim = dw.Simulation(sc)
    gaps = []
    for _ in range(int(2.5 * steps_per_contact)):
        sim.step(1)
        x = sim.gather()["position"].astype(np.float64)
        gaps.append(x[1::2, 0] - x[0::2, 0] - 2 * R)  # negative while in contact
    gaps = np.array(gaps)
    out = sim.gather()["velocity"].astype(np.float64)
    restitution = (out[1::2, 0] - out[0::2, 0]) / (2 * V)
    times = []
    for g in gaps.T:
        inside = np.flatnonzero(g < 0)
        a, b = inside[0], inside[-1]
        t_in = (a - 1) + g[a - 1] / (g[a - 1] - g[a])  # linear interpolation of the crossings
        t_out = b + g[b] / (g[b] - g[b + 1])
        times.append((t_out - t_in) * dt)
    return restitution, np.array(times), t_c


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9, 1.0])
def test_hooke_restitution_and_contact_time(e):
    # Mean restitution within 1 % at ~20 steps per contact and 0.2 % at ~100 (the issue's), and
    # every collision within 1 %: the end-step correction (contact.py) removes the per-phase
    # scatter (it was O(2 zeta w0 dt): 10 % at e = 0.2). Contact time within 1 % (the end steps'
    # spread, (1.6 |ln e| + 0.2) / S^2 (tests/test_entry_phase.py), is 0.74 % at e = 0.2, S = 19.4).
    # Non-integer steps per contact on purpose: at an integer count
    # the exit falls at the entry's phase and the two errors cancel, which would flatter the law.
    for spc, tol in ((19.37, 0.01), (99.37, 0.002)):
        rest, times, t_c = hooke_pairs(e, spc)
        assert abs(rest.mean() - e) / e < tol, (spc, rest)
        assert np.all(np.abs(rest - e) / e < 0.01), (spc, rest)
        assert np.all(np.abs(times - t_c) / t_c < 0.01), (spc, times / t_c)


def hertz_impact(radius, rho, E, nu, v, wall, dt_fraction):
    """Peak overlap, peak force (from the velocity change per step) and contact time."""
    material = {"model": "hertz", "density": rho, "youngs_modulus": E, "poisson_ratio": nu, "restitution": 1.0}
    if wall:
        particles = [{"kind": "list", "radius": radius, "positions": [[0, 0, radius * 1.001]], "velocities": [[0, 0, -v]]}]
        sc = scene(particles, material, lower=(-2 * radius, -2 * radius, 0.0), upper=(2 * radius, 2 * radius, 3 * radius),
                   walls=["z-"], dt_fraction=dt_fraction)
    else:
        gap = radius * 0.001
        particles = [{"kind": "list", "radius": radius, "positions": [[-radius - gap, 0, 0], [radius + gap, 0, 0]],
                      "velocities": [[v, 0, 0], [-v, 0, 0]]}]
        sc = scene(particles, material, lower=(-3 * radius,) * 3, upper=(3 * radius,) * 3, dt_fraction=dt_fraction)
    import dem_warp as dw

    sim = dw.Simulation(sc)
    m = rho * 4 / 3 * math.pi * radius**3
    overlaps, forces = [], []
    prev = sim.gather()["velocity"].astype(np.float64)
    while True:
        sim.step(1)
        s = sim.gather()
        x, vel = s["position"].astype(np.float64), s["velocity"].astype(np.float64)
        overlaps.append(radius - x[0, 2] if wall else 2 * radius - (x[1, 0] - x[0, 0]))
        forces.append(m * np.abs(vel[0] - prev[0]).max() / sim.dt)
        prev = vel
        if len(overlaps) > 3 and overlaps[-1] < 0 and max(overlaps) > 0:
            break
    d = np.array(overlaps)
    inside = np.flatnonzero(d > 0)
    a, b = inside[0], inside[-1]
    t_in = (a - 1) + d[a - 1] / (d[a - 1] - d[a])
    t_out = b + d[b] / (d[b] - d[b + 1])
    return d.max(), max(forces), (t_out - t_in) * sim.dt


def test_hertz_chung_ooi_test1_two_glass_spheres():
    # Chung & Ooi (2011) test 1: glass, E 48 GPa, nu 0.2, rho 2800, R 10 mm, +-10 m/s, e = 1.
    # Published: 0.274 mm, 10.7 kN, 40.3 us. Tolerance 1.5 % (the issue asks 1-2 %); at
    # dt = 0.02 Rayleigh steps the contact spans ~150 steps, so sampling the peak costs < 0.1 %.
    delta, force, t_c = hertz_impact(0.010, 2800.0, 48e9, 0.2, 10.0, wall=False, dt_fraction=0.02)
    assert delta == pytest.approx(0.274e-3, rel=0.015)
    assert force == pytest.approx(10.7e3, rel=0.015)
    assert t_c == pytest.approx(40.3e-6, rel=0.015)


def test_hertz_chung_ooi_test2_sphere_on_rigid_wall():
    # Chung & Ooi (2011) test 2: aluminium alloy sphere (E 70 GPa, nu 0.3, rho 2699, R 0.1 m)
    # at 0.2 m/s on a rigid wall: 49.7 um, 11.4 kN, 732 us, each within 1.5 %.
    delta, force, t_c = hertz_impact(0.1, 2699.0, 70e9, 0.3, 0.2, wall=True, dt_fraction=0.02)
    assert delta == pytest.approx(49.7e-6, rel=0.015)
    assert force == pytest.approx(11.4e3, rel=0.015)
    assert t_c == pytest.approx(732e-6, rel=0.015)
