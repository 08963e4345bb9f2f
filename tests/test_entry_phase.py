"""Every entry phase: the end-step corrections of hooke and hertz at 10 steps per contact
(contact.py module doc).

One simulation per restitution holds 16 head-on pairs and 16 spheres falling (no gravity) onto a
z- wall; the contact of each begins at its own fraction of a step (phases (p + 0.5) / 16), and
five more pairs and spheres begin exactly on a step (placed touching, or a gap of one or two steps' travel,
off the domain centre so that float32 rounds their overlaps either way: that start was corrected
twice or never, 21 % off). The wall spheres have half a pair's reduced mass (radius R / 2^(1/3)),
so pair and wall contacts last the same number of steps. The answers are analytic: e itself and
t_c = pi / (w0 sqrt(1 - zeta^2)).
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
# (gap in steps' travel, pair centre x): a spread of phases near the domain centre, and starts on a step
# (each start on a step was 2.6 to 36 % off before the first overlap's window moved to (0.05, 1.05] steps)
STARTS = [(1.0 + (p + 0.5) / PHASES, 0.0) for p in range(PHASES)] + [
    (0.0, -0.037), (1.0, -0.037), (0.0, 0.0071), (1.0, -0.0061), (2.0, -0.019)]


def run(e, steps_per_contact):
    """(restitution, contact time) of each pair and each wall sphere, and the analytic t_c."""
    m_eff = 0.5 * RHO * 4 / 3 * math.pi * R**3
    zeta = -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2) if e < 1 else 0.0
    t_c = math.pi / (math.sqrt(K / m_eff) * math.sqrt(1 - zeta**2))
    dt = t_c / steps_per_contact
    pos, vel, wall_pos, wall_vel = [], [], [], []
    for p, (steps, x) in enumerate(STARTS):
        gap = V * dt * steps  # the contact begins `steps` steps in
        y = -0.95 + 0.08 * p
        pos += [[x - R - gap / 2, y, 0.006], [x + R + gap / 2, y, 0.006]]
        vel += [[V / 2, 0, 0], [-V / 2, 0, 0]]
        wall_pos.append([0.5, y, R_WALL + gap])
        wall_vel.append([0, 0, -V])
    n = len(STARTS)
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
    for k in range(int(2.5 * steps_per_contact) + 1):  # gaps[k]: after k steps
        if k:
            sim.step(1)
        x = sim.gather()["position"].astype(np.float64)[order]
        pair = x[1:2 * n:2, 0] - x[0:2 * n:2, 0] - 2 * R
        wall = x[2 * n:, 2] - R_WALL
        gaps.append(np.concatenate([pair, wall]))  # negative while in contact
    v = sim.gather()["velocity"].astype(np.float64)[order]
    sim.close()
    rest = np.concatenate([(v[1:2 * n:2, 0] - v[0:2 * n:2, 0]) / V, v[2 * n:, 2] / V])
    times = []
    for g in np.array(gaps).T:
        inside = np.flatnonzero(g < 0)
        a, b = inside[0], inside[-1]
        t_in = (a - 1) + g[a - 1] / (g[a - 1] - g[a])  # the free flights' zero crossings (0 if touching)
        t_out = b + g[b] / (g[b] - g[b + 1])
        times.append((t_out - t_in) * dt)
    return rest, np.array(times), t_c


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9])
def test_hooke_every_entry_phase_at_10_steps(e):
    rest, times, t_c = run(e, STEPS_PER_CONTACT)
    # restitution: the end steps aim at the exact outgoing speed (the NumPy map of the same update
    # gives 1e-12; float32 leaves <= 2e-4 at the domain centre and 8.4e-4 at x = -0.037, where a
    # position's ulp is 1.5e-4 of the peak overlap); uncorrected, the scatter was 18 % at e = 0.2
    assert np.all(np.abs(rest / e - 1) < 1e-3), rest / e
    # contact time: the 1 % where the dashpot allows it. The first overlap is a straight
    # line's (no dashpot yet) while the pulse has already bent by sigma tau^2 (sigma = zeta w0,
    # tau the time since contact); a correction in the one step that knows tau can fix the speed
    # or the start, not both, so contacts spread by ~sigma dt^2 / t_c = |ln e| / S^2 about the
    # centre (1.5 % at e = 0.2, S = 10.3). Bound: (1.6 |ln e| + 0.2) / S^2 (the 0.2: the
    # spring's curvature, (w dt)^2 dt / 6), and 1 % for e >= 0.5 (0.84 % measured at 0.5; 2.56 % at 0.2).
    S = STEPS_PER_CONTACT
    bound = 0.01 if e >= 0.5 else (1.6 * abs(math.log(e)) + 0.2) / S**2
    assert np.all(np.abs(times / t_c - 1) < bound), times / t_c


E_MOD, NU = 1e7, 0.3


def hertz_reference(e):
    """(e, t_c) of the continuous hertz + Tsuji law for the pairs below: RK4 in NumPy at ~t_c / 4000."""
    m = 0.5 * RHO * 4 / 3 * math.pi * R**3
    e_star = E_MOD / (2 * (1 - NU**2))
    c0 = 2 * e_star * math.sqrt(0.5 * R)
    lg = math.log(e)
    zeta = -lg / math.sqrt(math.pi**2 + lg**2)

    def acc(d, rate):
        return 0.0 if d <= 0 else -(2 / 3 * c0 * d**1.5 + 2 * math.sqrt(5 / 6) * zeta * math.sqrt(c0 * m) * d**0.25 * rate) / m

    d_max = (15 * m * V**2 / (16 * e_star * math.sqrt(0.5 * R))) ** 0.4
    h = 2 * 2.9432 * d_max / V / 8000
    d, r, t = 0.0, V, 0.0
    while True:
        k1 = (r, acc(d, r))
        k2 = (r + 0.5 * h * k1[1], acc(d + 0.5 * h * k1[0], r + 0.5 * h * k1[1]))
        k3 = (r + 0.5 * h * k2[1], acc(d + 0.5 * h * k2[0], r + 0.5 * h * k2[1]))
        k4 = (r + h * k3[1], acc(d + h * k3[0], r + h * k3[1]))
        dn = d + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        rn = r + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if t > 0 and dn <= 0:
            return -rn / V, t + h * d / (d - dn)
        d, r, t = dn, rn, t + h


def hertz_pairs(e, dt, t_c):
    """(restitution, contact time) of hertz pairs at the STARTS, one simulation of 2.5 t_c."""
    pos, vel = [], []
    for p, (steps, x) in enumerate(STARTS):
        gap = V * dt * steps
        y = -0.95 + 0.08 * p
        pos += [[x - R - gap / 2, y, 0.006], [x + R + gap / 2, y, 0.006]]
        vel += [[V / 2, 0, 0], [-V / 2, 0, 0]]
    sc = scene([{"kind": "list", "radius": R, "positions": pos, "velocities": vel}],
               {"model": "hertz", "density": RHO, "youngs_modulus": E_MOD, "poisson_ratio": NU, "restitution": e},
               lower=(-1, -1, 0), upper=(1, 1, 0.012), dt=dt)
    import dem_warp as dw

    sim = dw.Simulation(sc)
    order = np.argsort(sim.gather()["id"])
    gaps = []
    for k in range(int(2.5 * t_c / dt) + 1):  # gaps[k]: after k steps
        if k:
            sim.step(1)
        x = sim.gather()["position"].astype(np.float64)[order]
        gaps.append(x[1::2, 0] - x[0::2, 0] - 2 * R)
    v = sim.gather()["velocity"].astype(np.float64)[order]
    sim.close()
    rest = (v[1::2, 0] - v[0::2, 0]) / V
    times = []
    for g in np.array(gaps).T:
        inside = np.flatnonzero(g < 0)
        a, b = inside[0], inside[-1]
        times.append(((b + g[b] / (g[b] - g[b + 1])) - ((a - 1) + g[a - 1] / (g[a - 1] - g[a]))) * dt)
    return rest, np.array(times)


@pytest.mark.parametrize("e, steps", [(0.5, 10.3), (0.9, 10.3), (0.5, 12.7), (0.2, 19.9)])
def test_hertz_every_entry_phase_at_10_steps(e, steps):
    """Hertz against the continuous law, over the same starts as hooke (16 phases and 5 starts on
    a step). The first step puts the contact on the continuous trajectory of speed |v_n| / K that
    passes the first (straight-line) overlap, the last one leaves at K x that trajectory's speed
    at zero overlap (contact.py module doc). Rebound, measured worst: 0.66 % at e = 0.5 and 10.3
    steps per contact, 0.26 % at e = 0.9, 0.50 % at e = 0.5 and 12.7 (2.8 % before K: one phase
    left a sliver of overlap for a step), 0.57 % at e = 0.2 and 19.9 (3.7 % before K; the plain
    centred law: 3.5 %, 0.54 %, 3.3 %, 5.4 %); the residual is the centred law's error between the
    end steps, which the exit step reads from the last two overlaps; bound 1 %, the issue's
    target. Contact time, measured worst: 0.81 %, 0.48 %, 0.41 %, 0.47 % (the slower entry's
    longer contact offsets the lead of the trajectory through the first overlap, which begins
    before the contact did); bound 1 %."""
    e_ref, t_c = hertz_reference(e)
    rest, times = hertz_pairs(e, t_c / steps, t_c)
    assert np.all(np.abs(rest / e_ref - 1) < 0.01), rest / e_ref
    assert np.all(np.abs(times / t_c - 1) < 0.01), times / t_c


@pytest.mark.parametrize("e, steps", [(0.01, 5.8), (0.05, 5.2)])
def test_hertz_strong_damping_at_few_steps_stays_bounded(e, steps):
    """Where the end steps fail: with e of 0.01 - 0.1 and a contact of 5-6 steps (elastic estimate
    2.9432 delta_max / v), their one-step integrations lose a strongly damped contact and rebound it
    at 8 x (e = 0.05) to 40 x (e = 0.01) e in a NumPy map of the law; the law keeps them off below
    e = 0.15 (contact.HERTZ_RESTITUTION_MIN), and the centred law scatters by up to 39 % over phases
    at these step counts (same map). Bound: within 50 % of the continuous law's rebound."""
    e_ref, t_c = hertz_reference(e)
    m = 0.5 * RHO * 4 / 3 * math.pi * R**3
    e_star = E_MOD / (2 * (1 - NU**2))
    d_max = (15 * m * V**2 / (16 * e_star * math.sqrt(0.5 * R))) ** 0.4
    rest, _ = hertz_pairs(e, 2.9432 * d_max / V / steps, t_c)
    assert np.all(np.abs(rest / e_ref - 1) < 0.5), rest / e_ref


def test_end_steps_in_their_own_launch(monkeypatch):
    """contact.PASSES' split (what a GPU device runs: a pass with the plain law that queues the
    rows where a contact is due an end step, then those rows again with the end steps, from the
    same double-buffered springs), forced on the CPU: hertz at e = 0.5 and 10.3 steps per contact
    within the one-pass test's bounds (the plain centred law: 3.5 %). Hooke's end steps under the
    split are test_neighbor_list's (K devices bitwise one, the one pass to round-off)."""
    import dem_warp.device

    monkeypatch.setattr(dem_warp.device, "splits_end_steps", lambda device: True)
    e_ref, t_c = hertz_reference(0.5)
    rest, times = hertz_pairs(0.5, t_c / 10.3, t_c)
    assert np.all(np.abs(rest / e_ref - 1) < 0.01), rest / e_ref
    assert np.all(np.abs(times / t_c - 1) < 0.01), times / t_c
