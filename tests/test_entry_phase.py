"""Every entry phase at 10 steps per contact: the hooke end-step correction (contact.py module doc).

One simulation per restitution holds 16 head-on pairs and 16 spheres falling (no gravity) onto a
z- wall; the contact of each begins at its own fraction of a step (phases (p + 0.5) / 16). The wall
spheres have half a pair's reduced mass (radius R / 2^(1/3)), so pair and wall contacts last the
same number of steps. The answers are analytic: e itself and t_c = pi / (w0 sqrt(1 - zeta^2)).
"""

import math

import numpy as np
import pytest

from conftest import scene

R = 0.005
R_WALL = R / 2 ** (1 / 3)  # m = m_pair / 2 = the pair's m*
RHO = 2500.0
K = 1e4
V = 0.1
PHASES = 16
STEPS_PER_CONTACT = 10.3  # not an integer: at an integer count entry and exit errors cancel


def run(e, steps_per_contact):
    """(restitution, contact time) of each pair and each wall sphere, and the analytic t_c."""
    m_eff = 0.5 * RHO * 4 / 3 * math.pi * R**3
    zeta = -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2) if e < 1 else 0.0
    t_c = math.pi / (math.sqrt(K / m_eff) * math.sqrt(1 - zeta**2))
    dt = t_c / steps_per_contact
    pos, vel, wall_pos, wall_vel = [], [], [], []
    for p in range(PHASES):
        gap = V * dt * (1.0 + (p + 0.5) / PHASES)  # the contact begins 1 + phase steps in
        y = -0.9 + 0.1 * p
        pos += [[-R - gap / 2, y, 0.006], [R + gap / 2, y, 0.006]]
        vel += [[V / 2, 0, 0], [-V / 2, 0, 0]]
        wall_pos.append([0.5, y, R_WALL + gap])
        wall_vel.append([0, 0, -V])
    sc = scene(
        [{"kind": "list", "radius": R, "positions": pos, "velocities": vel},
         {"kind": "list", "radius": R_WALL, "positions": wall_pos, "velocities": wall_vel}],
        {"model": "hooke", "density": RHO, "stiffness": K, "restitution": e},
        lower=(-1, -1, 0), upper=(1, 1, 0.012), walls=["z-"], dt=dt,
        # the device keeps positions in float32 about the domain centre: contacts near it (x, z ~ 0)
        # see overlaps to 1e-4 of a step's travel
    )
    import dem_warp as dw

    sim = dw.Simulation(sc)
    order = np.argsort(sim.gather()["id"])
    gaps = []
    for _ in range(int(2.5 * steps_per_contact)):
        sim.step(1)
        x = sim.gather()["position"].astype(np.float64)[order]
        pair = x[1:2 * PHASES:2, 0] - x[0:2 * PHASES:2, 0] - 2 * R
        wall = x[2 * PHASES:, 2] - R_WALL
        gaps.append(np.concatenate([pair, wall]))  # negative while in contact
    v = sim.gather()["velocity"].astype(np.float64)[order]
    sim.close()
    rest = np.concatenate([(v[1:2 * PHASES:2, 0] - v[0:2 * PHASES:2, 0]) / V, v[2 * PHASES:, 2] / V])
    times = []
    for g in np.array(gaps).T:
        inside = np.flatnonzero(g < 0)
        a, b = inside[0], inside[-1]
        t_in = (a - 1) + g[a - 1] / (g[a - 1] - g[a])  # the free flights' zero crossings
        t_out = b + g[b] / (g[b] - g[b + 1])
        times.append((t_out - t_in) * dt)
    return rest, np.array(times), t_c


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9])
def test_hooke_every_entry_phase_at_10_steps(e):
    rest, times, t_c = run(e, STEPS_PER_CONTACT)
    # restitution: the end steps aim at the exact outgoing speed (the NumPy map of the same update
    # gives 1e-12; float32 leaves <= 2e-4); uncorrected, the scatter was 18 % at e = 0.2
    assert np.all(np.abs(rest / e - 1) < 1e-3), rest / e
    # contact time: the 1 % where the dashpot allows it. The first overlap is a straight
    # line's (no dashpot yet) while the pulse has already bent by sigma tau^2 (sigma = zeta w0,
    # tau the time since contact); a correction in the one step that knows tau can fix the speed
    # or the start, not both, so contacts spread by ~sigma dt^2 / t_c = |ln e| / S^2 about the
    # centre (1.5 % at e = 0.2, S = 10.3). Bound: (1.6 |ln e| + 0.2) / S^2 (the 0.2: the
    # spring's curvature, (w dt)^2 dt / 6), and 1 % for e >= 0.5 (0.73 % measured at 0.5).
    S = STEPS_PER_CONTACT
    bound = 0.01 if e >= 0.5 else (1.6 * abs(math.log(e)) + 0.2) / S**2
    assert np.all(np.abs(times / t_c - 1) < bound), times / t_c
