"""Contact laws (pair style) and the force kernel, built per feature set.

Normal laws, with n pointing from j to i, overlap delta > 0 and v_n = (v_i - v_j) . n:
- hooke: F_n = k' delta - c' v_n, the linear spring-dashpot with k = m* w0^2 and
  c = 2 zeta sqrt(k m*), where (k', c') are the values for which the *discrete* contact (one
  symplectic-Euler step is a linear map with rotation theta and contraction rho) follows the
  continuous pulse: theta = w_d dt, rho = e^(theta/pi), c' = (1 - rho^2) m*/dt,
  k' = m* ((1 - rho)^2 + 4 rho sin^2(theta/2)) / dt^2 (k' -> k and c' -> c as dt -> 0). The map's
  overlaps are then samples of a damped sinusoid G (G(t + t_c) = -e G(t) exactly), but a contact
  starts and ends inside a step: the incoming and outgoing lines are chords of G over steps at
  different phases, so the plain map rebounds with e C(b) / C(a) (C: a chord's slope over G's
  slope at its zero): up to 18 % off at e = 0.2 and 10 steps per contact, and exact only when
  the step count is an integer. So the first and the last step of a contact are corrected, from
  what the step sees (no state): the first (approaching, 0.05 |v_n| dt < delta <= 1.05 |v_n| dt:
  the steps since the contact began tau = delta / |v_n| ago were straight lines) gets the force
  that puts the next overlap on the pulse of slope |v_n| / K at its zero that passes through this
  overlap. A smaller first overlap gets no force, and the correction one step later: with the
  window at (0, dt] a contact that begins on a step (spheres placed touching, or a gap of n
  |v_n| dt) was decided by float32 rounding, corrected twice or never (21 % off at e = 0.5 and 7
  steps per contact); a window's edge at 0.05 is decided with a margin, since the first
  correction slows the approach (tests/test_entry_phase.py);
  the last (separating, and the plain step would leave) gets the force that makes the outgoing
  speed K x the slope at the zero of the pulse through this and the last overlap. So e holds for
  every entry phase (float32 leaves ~1e-4). K = max(1, e^(sigma dt) sin(w dt) / (w dt)), sigma =
  zeta w0, is the smallest factor with which the last step always leaves (a smaller one leaves
  a sliver of overlap for one more, wrong, step). What cannot be had with one step per end is
  the start as well: the first overlap is a straight line's while the pulse has already bent
  (no dashpot acted before the step), so contact times spread by ~ sigma dt^2 (|ln e| / S^2 of
  t_c at S steps per contact; the pulse is lengthened by half the spread, hooke_coefficients, so
  they centre on pi / w_d): within 0.84 % for e >= 0.5 at 10 steps per contact, 2.6 % at e = 0.2
  (tests/test_entry_phase.py). The correction is off (the plain matched law) below 6 steps per
  contact or where the dashpot decays by more than 0.2 per step (END_STEPS_MIN, END_DECAY_MAX);
  there a contact that begins on a step meets the whole dashpot at zero overlap (+32 % at e = 0.5
  and 5 steps per contact, bench/accuracy.py).
  The dashpot may pull at the very end of a contact; keeping that tension is what makes the
  rebound equal e.
- hertz: F_n = 4/3 E* sqrt(R* delta) delta - 2 sqrt(5/6) zeta sqrt(S_n m*) v_c with
  S_n = 2 E* sqrt(R* delta) (the Tsuji / LIGGGHTS dashpot, zeta = -beta). The v_n a step sees
  is the velocity that moved the spheres over the last step, half a step old; the dashpot takes
  the velocity now, v_c = v_n + F_n dt / (2 m*) (the mean of the velocities before and after the
  step), so its error is second order in dt (with v_n it was first order: contact times 1.9 %
  short at e = 0.5 and 20 steps per contact). Between its ends that is all; the first and the
  last step of a contact, where the dashpot's delta^(1/4) changes fastest, follow the continuous
  law instead (RK4 in time over the step, and in s = delta^(1/4) from or to zero overlap, where
  d/dt is singular and d/ds is not): the first (approaching, the same (0.05, 1.05] window as
  hooke) puts the next overlap where the contact that met at |v_n| / K and passes this overlap
  is a step later; the last (separating, and the plain step would leave) finds the rate now of
  the contact through the last overlap and this one (two chord iterations of a step back; like
  hooke's exit, it takes the last step's motion as this contact's alone), and leaves at K x that
  contact's speed w at zero overlap, or, if it does not leave within the step, puts the next
  overlap on it. K is hooke's idea for the Tsuji dashpot, whose pull near zero overlap makes a
  contact's exit speed smaller than its mean speed over its last step: a step that left at w
  could not leave, and the next one read the sliver of overlap left as a contact of its own
  (2.8 % off at e = 0.5 and 12.7 steps per contact, 8.9 % at e = 0.2 and 10.3). K(w) =
  max(1, 1.002 x that mean speed / w) (hertz_lead: from zero overlap back over one step), so the
  last step always leaves; since the Tsuji law's e does not depend on the impact speed, the
  contact entered at |v_n| / K leaves at e |v_n| / K, the exit finds K from that w, and the
  rebound is e |v_n| again; the entry solves K = K(e |v_n| / K) by two fixed-point passes. The
  rebound then holds within 0.66 % for every entry phase at e = 0.5 and 10 steps per contact
  (0.26 % at 0.9, 1.5 % at 0.2; 3.5 %, 0.54 % and 11.9 % without end steps), and contact times
  within 0.81 % at e = 0.5 (the slower entry lasts K^(1/5) longer, which offsets the lead of the
  trajectory through the first, straight-line, overlap; tests/test_entry_phase.py,
  bench/entry_phase.py). Off where an elastic contact at
  the entry speed (|v_n|, or |v_n| / e at the exit) lasts fewer than HERTZ_STEPS_MIN steps, below
  e = HERTZ_RESTITUTION_MIN (0.15: stronger damping can make the one-step integrations lose the
  contact near that step count), and without a dashpot (e = 1), where the centred law alone keeps
  the rebound within 0.18 % from 8.3 steps per contact (0.78 % at 6.1) and the end steps would
  not improve it.
End steps on a GPU: only 0.1-0.3 % of a dense bed's contacts take one, but compiled into the
force kernel their registers slow every warp 2-2.4x (bench/end_steps.py, H100). So on GPU devices
the force kernels (the list's and the every-step grid's) run as two launches (PASSES): the
centred law on every row with a cheap test of each contact (*_ends_due), queueing the rows where
one is due, then those rows again with the end steps from the same springs (double-buffered),
which overwrites the first launch's results for them: the same forces as one pass. The CPU
keeps one pass (device.splits_end_steps).
Tangential (only compiled when mu > 0), on the relative velocity v_t at the contact point
(spin included), with the matching torque -r_i n x F_t:
- "viscous" (default): history-free regularised Coulomb friction,
  F_t = -min(2 zeta_t sqrt(k_eff m*) |v_t|, mu |F_n|) v_t / |v_t|. It reproduces sliding, rolling
  and spin-up, but not sticking: a tangential load below mu F_n creeps at the speed that
  balances the viscous term, so static piles slowly slump.
- "history": a tangential spring per contact (Mindlin / LIGGGHTS tangential_history). Each
  particle keeps, per contact, the partner's id and the spring displacement xi. Each step:
  xi is rotated into the current tangent plane (projected, length kept), xi += v_t dt,
  F_t = -k_t xi - g_t v_t; if |F_t| > mu |F_n| the contact slides: F_t is scaled to mu |F_n| and xi set
  to what gives that force, xi = -(F_t + g_t v_t) / k_t (LAMMPS gran/hooke/history, LIGGGHTS), so no
  step exceeds the Coulomb limit, not even at the onset of a slip when the dashpot is large. k_t = 8 G* sqrt(R* delta) (hertz) or
  tangential_stiffness_ratio * k (hooke); g_t = 2 sqrt(5/6) zeta sqrt(k_t m*) (hertz) or
  2 zeta sqrt(k_t m*) (hooke). Wall contacts use slots too (partner -2 - wall index).
Rolling resistance (only when material.rolling_friction mu_r > 0): a constant torque
-mu_r R* |F_n| w_rel / |w_rel| against the relative spin (it can chatter about w_rel = 0).

Walls are planes (box faces are planes too), optionally bounded to a box: the same laws with
m* = m, R* = r and the rigid-wall E*, acting on particles whose centre is in front of the
plane, along the line to the nearest point of the bounded plane (so edges act as rims). A centre
that passed behind a plane during the last step (across its bounded part; see crossed_plane) is
not let go: it gets the overlap r - h >= r along the plane normal, and the monitor's CROSSED slot
stops the run naming it, so no particle ends up behind a wall unnoticed.
The factory compiles only the features a model has: no friction code or spin arrays for
frictionless models, no wall loop without walls, no slots without history, and no material
tables with one material. With several materials (`tables`) each particle carries a material
index; its density, and every constant of a contact (k, zeta, ln e, E*, mu, G*, mu_r), come
from a row of the pair table [m_i * n + m_j] or the wall table [m_i * n_walls + w] that
materials.ContactTables precomputed on the host. A partner of the same material and radius
reuses the particle's own row and coefficients, so a pair of identical materials computes
exactly what one material does.
"""

from __future__ import annotations

import functools
import warp as wp

from .grid import cell_key, cell_of, gallop, lower_bound

FOUR_THIRDS_PI = 4.18879020478639
#: a path that meets a bounded wall plane this close to its bounds (fraction of r) crossed it:
#: the crossing point is float32 arithmetic, and a miss this small is no gap a sphere passes
CROSSING_TOLERANCE = 1e-3
#: no particle may move more than this many of its radii in a step while it is within
#: WALL_REACH_STEPS such steps of a wall contact (the monitor then stops the run). Below one
#: radius a centre out of contact (h >= r) cannot get behind a plane in one step, so the only
#: way behind is through a contact, which pushes it out or is caught by crossed_plane; a pass
#: through the reach of a bounded plane's rim between two samples hides a rim overlap of at most
#: r (1 - sqrt(1 - s^2 / 4)) = 0.13 r at s = 1; a larger first overlap is seen by the overlap
#: check. Fast particles far from walls are the exchange's business (the Courant number).
WALL_STEP_LIMIT = 1.0
#: two steps: the last sample before a contact starts lies within one step of it, and a second
#: one covers a speed that grew during that step (a collision)
WALL_REACH_STEPS = 2.0
#: a row of the material tables (materials.ROW, padded to materials.ROW_WIDTH), and its fields
TableRow = wp.types.vector(length=8, dtype=wp.float32)
K_N, ZETA, LN_E, MODULUS, MU, SHEAR, MU_R = range(7)


@wp.func
def sphere_mass(r: float, density: float):
    return density * FOUR_THIRDS_PI * r * r * r


#: a normal law's per-contact coefficients (hooke_coefficients: what its end steps need too;
#: hertz_coefficients: the first six), one type for both so the contact funcs are law-generic
LawCoef = wp.types.vector(length=8, dtype=wp.float32)
#: the end-step correction needs this many steps per contact (w dt <= pi / 6) and a dashpot that
#: decays by at most this much per step (sigma dt <= 0.2, e >= 0.2 at 8 steps per contact):
#: beyond, the first step's Newton solve can lose its root, and the plain discrete-matched law runs
END_STEPS_MIN = 6.0
END_DECAY_MAX = 0.2
#: hertz's end steps run where an elastic contact at the entry speed lasts this many steps (below,
#: at e = 0.2, the one-step integrations from the first overlap lose more than they correct)
HERTZ_STEPS_MIN = 5.0
#: and where e is at least this: with stronger damping (e 0.01 - 0.1) at 5-6 steps per contact the
#: end steps' integrations lose the contact and can rebound it at up to 40 x e (NumPy map of the law)
HERTZ_RESTITUTION_MIN = 0.15
#: hertz's K: the last step must leave with room for float32 (K = this x the mean speed over the
#: contact's last step / its exit speed)
HERTZ_LEAD_MARGIN = 1.002
ENTRY_LAG = 0.05  # a contact first seen at an overlap <= ENTRY_LAG |v_n| dt is corrected one step later


@wp.func
def unit_pulse(x: float, sigma: float, w: float):
    """The overlap a time x after a linear spring-dashpot contact began, per unit entry speed."""
    return wp.exp(-sigma * x) * wp.sin(w * x) / w


@wp.func
def pulse_start(target: float, sigma: float, w: float):
    """x with unit_pulse(x) = target, or the pulse's peak where it stays below target (a heavily
    damped contact first corrected 1.05 steps in). Newton from x = target rises monotonically to the
    root: the pulse is concave up to its peak and rises with slope <= 1."""
    peak = wp.atan2(w, sigma) / w
    x = wp.min(target, peak)
    for _ in range(4):
        decay = wp.exp(-sigma * x)
        rate = decay * (wp.cos(w * x) - sigma * wp.sin(w * x) / w)
        if rate > 0.0:
            x = wp.min(x - (decay * wp.sin(w * x) / w - target) / rate, peak)
    return x


@wp.func
def entry_lead(tau: float, scale: float, sigma: float, w: float):
    """How much older than tau the pulse the entry step puts a contact on is (one Newton step of
    unit_pulse(tau + lead) = K tau)."""
    decay = wp.exp(-sigma * tau)
    s = wp.sin(w * tau)
    return (scale * tau - decay * s / w) / (decay * (wp.cos(w * tau) - sigma * s / w))


@wp.func
def hooke_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    """(k', c', sqrt(k m*), dt, m*, sigma, w, K) of the discrete-matched spring-dashpot for one
    (m*, R*) (module doc); K = 0: no end-step correction. sigma and w are the pulse's decay rate
    and frequency, lengthened by half the end steps' spread so that contact times centre on
    pi / w_d: the first overlap is a straight line's, which starts the pulse `entry_lead`
    sooner, over the first overlap's window (0.05, 1.05] steps, and the exit line through the last
    overlap crosses zero up to `late` before the pulse (at half or all of a step)."""
    w0 = wp.sqrt(k / m_eff)
    w = w0 * wp.sqrt(1.0 - zeta * zeta)
    theta = w * dt
    fit = theta <= wp.pi / END_STEPS_MIN and zeta * w0 * dt <= END_DECAY_MAX
    if fit:
        sigma = zeta * w0
        grow = wp.exp(sigma * dt)
        s1 = wp.sin(theta)
        c1 = wp.cos(theta)
        scale = wp.max(1.0, grow * s1 / theta)
        early = entry_lead((1.0 + ENTRY_LAG) * dt, scale, sigma, w) + entry_lead(ENTRY_LAG * dt, scale, sigma, w)
        rev_half = wp.sqrt(grow * 0.5 * (1.0 - c1)) / w
        late = wp.min(0.0, wp.min(rev_half / scale - 0.5 * dt, grow * s1 / (w * scale) - dt))
        theta = wp.pi * dt / (wp.pi / w + 0.5 * (early - late))
    rho = wp.exp(theta * ln_e / wp.pi)
    sin_half = wp.sin(0.5 * theta)
    k_step = m_eff * ((1.0 - rho) * (1.0 - rho) + 4.0 * rho * sin_half * sin_half) / (dt * dt)
    c_step = (1.0 - rho * rho) * m_eff / dt
    scale = float(0.0)
    if fit:  # K of the lengthened pulse: e^(sigma dt) sin(w dt) / (w dt), with e^(-sigma dt) = rho
        scale = wp.max(1.0, 2.0 * sin_half * wp.sqrt(1.0 - sin_half * sin_half) / (theta * rho))
    return LawCoef(k_step, c_step, w0 * m_eff, dt, m_eff, -theta * ln_e / (wp.pi * dt), theta / dt, scale)


@wp.func
def hooke_entry(delta: float, speed: float, law: LawCoef):
    """F_n of a contact's first corrected step. It began tau = delta / speed ago, 0.05 to
    1.05 steps (the steps since were straight lines: no force); the force puts the next overlap on the pulse of speed speed / K
    at its zero that passes through this overlap."""
    dt = law[3]
    sigma = law[5]
    w = law[6]
    scale = law[7]
    start = pulse_start(scale * delta / speed, sigma, w)  # the pulse's age now
    d_next = speed / scale * unit_pulse(start + dt, sigma, w)
    return law[4] * (speed - (d_next - delta) / dt) / dt


@wp.func
def hooke_exit(delta: float, vn: float, law: LawCoef):
    """F_n of a contact's last step (separating; the next overlap would be <= 0). The pulse
    through this overlap and the last one (delta + vn dt) crosses zero within the step; the
    force makes the outgoing speed K x the pulse's speed there."""
    dt = law[3]
    sigma = law[5]
    w = law[6]
    s = wp.sin(w * dt)
    p = (delta + vn * dt) * wp.exp(-sigma * dt) - delta * wp.cos(w * dt)
    phase = wp.atan2(delta * s, p)  # w x the time left to the pulse's zero
    amplitude = wp.sqrt(delta * s * delta * s + p * p) / s
    v_out = law[7] * amplitude * w * wp.exp(-sigma * phase / w)
    return law[4] * (v_out - vn) / dt


@wp.func
def hooke_plain(delta: float, vn: float, coef: LawCoef, k: float, zeta: float):
    """hooke_normal away from a contact's first and last step (PASSES' "plain" pass)."""
    return wp.vec3(coef[0] * delta - coef[1] * vn, k, coef[2])


@wp.func
def hooke_ends_at(delta: float, vn: float, fn: float, coef: LawCoef):
    """Whether this step of a hooke contact whose plain force is fn is its first (approaching,
    the first overlap within ENTRY_LAG + 1 steps' travel) or its last (separating, and the plain
    step would leave) corrected step."""
    due = False
    if coef[7] > 0.0:
        dt = coef[3]
        if vn < 0.0:
            due = delta <= -vn * dt * (1.0 + ENTRY_LAG)
        elif vn > 0.0:
            due = delta <= (vn + fn * dt / coef[4]) * dt
    return due


@wp.func
def hooke_ends_due(delta: float, vn: float, coef: LawCoef, zeta: float):
    """hooke_ends_at with the plain force (PASSES' "plain" pass)."""
    return hooke_ends_at(delta, vn, coef[0] * delta - coef[1] * vn, coef)


@wp.func
def hooke_normal(delta: float, vn: float, coef: LawCoef, k: float, zeta: float):
    """(F_n, k_eff, sqrt(k_eff m*)) of the linear spring-dashpot from its coefficients, the
    first and last step of a contact corrected for where within the step it begins and ends."""
    fn = coef[0] * delta - coef[1] * vn
    if hooke_ends_at(delta, vn, fn, coef):
        if vn < 0.0:
            fn = float(0.0)
            if delta > -vn * coef[3] * ENTRY_LAG:
                fn = hooke_entry(delta, -vn, coef)
        else:
            fn = hooke_exit(delta, vn, coef)
    return wp.vec3(fn, k, coef[2])


@wp.func
def hertz_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    """(2 E* sqrt(R*), sqrt(2 E* sqrt(R*) m*), dt / (2 m*), dt, m*, e): S_n = c0 sqrt(delta),
    sqrt(S_n m*) = c1 delta^(1/4), the half step of the dashpot's centred velocity, and what the
    end steps need (e: a contact's entry speed from its exit speed)."""
    c0 = 2.0 * e_star * wp.sqrt(r_eff)
    return LawCoef(c0, wp.sqrt(c0 * m_eff), 0.5 * dt / m_eff, dt, m_eff, wp.exp(ln_e), 0.0, 0.0)


@wp.func
def hertz_resolved(speed: float, dt: float, spring: float, m_eff: float):
    """Whether an elastic hertz contact entered at speed lasts HERTZ_STEPS_MIN steps or more:
    t_c = 2.9432 delta_max / speed, delta_max = (5 m* speed^2 / (4 k))^(2/5)."""
    peak = wp.pow(1.25 * m_eff * speed * speed / spring, 0.4)
    return 2.9432 * peak >= HERTZ_STEPS_MIN * speed * dt


@wp.func
def hertz_rate(delta: float, u: float, spring: float, dashpot: float, m_eff: float):
    """d^2 delta / dt^2 of the continuous law at overlap delta and approach rate u (no force apart)."""
    d = wp.max(delta, 0.0)
    return -(spring * d * wp.sqrt(d) + dashpot * wp.sqrt(wp.sqrt(d)) * u) / m_eff


@wp.func
def hertz_advance(delta: float, u: float, span: float, spring: float, dashpot: float, m_eff: float):
    """(overlap, approach rate) of the continuous law a time span later (RK4, 4 steps; span < 0 goes back)."""
    h = 0.25 * span
    for _ in range(4):
        a1 = hertz_rate(delta, u, spring, dashpot, m_eff)
        u2 = u + 0.5 * h * a1
        a2 = hertz_rate(delta + 0.5 * h * u, u2, spring, dashpot, m_eff)
        u3 = u + 0.5 * h * a2
        a3 = hertz_rate(delta + 0.5 * h * u2, u3, spring, dashpot, m_eff)
        u4 = u + h * a3
        a4 = hertz_rate(delta + h * u3, u4, spring, dashpot, m_eff)
        delta = delta + h / 6.0 * (u + 2.0 * u2 + 2.0 * u3 + u4)
        u = u + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return wp.vec2(delta, u)


@wp.func
def hertz_slope(s: float, u: float, spring: float, dashpot: float, m_eff: float):
    """du/ds of the continuous law along s = delta^(1/4) (smooth at delta = 0, where d/dt is not)."""
    s3 = s * s * s
    return -4.0 * s3 * (spring * s3 * s3 + dashpot * s * u) / (m_eff * u)


@wp.func
def hertz_speed_at(s_from: float, s_to: float, u: float, steps: int, spring: float, dashpot: float, m_eff: float):
    """Approach rate at overlap s_to^4 of the contact moving at u at overlap s_from^4 (RK4 in s;
    u keeps its sign: approaching u > 0 inwards, separating u < 0 outwards)."""
    h = (s_to - s_from) / float(steps)
    s = s_from
    for _ in range(steps):
        k1 = hertz_slope(s, u, spring, dashpot, m_eff)
        k2 = hertz_slope(s + 0.5 * h, u + 0.5 * h * k1, spring, dashpot, m_eff)
        k3 = hertz_slope(s + 0.5 * h, u + 0.5 * h * k2, spring, dashpot, m_eff)
        k4 = hertz_slope(s + h, u + h * k3, spring, dashpot, m_eff)
        u = u + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        s = s + h
    return u


@wp.func
def hertz_lead(w: float, dt: float, spring: float, dashpot: float, m_eff: float):
    """K of the contact that leaves at speed w: max(1, HERTZ_LEAD_MARGIN x its mean speed over
    its last step / w), so that a last step at K w always leaves. Back from zero overlap in
    s = delta^(1/4) (RK4, 2 steps), with the time since the exit, d tau / ds = 4 s^3 / w; two
    secant passes bring the span to dt (it starts at a straight line's w dt)."""
    s_end = wp.sqrt(wp.sqrt(w * dt))
    ratio = float(1.0)
    for _ in range(2):
        h = 0.5 * s_end
        s = float(0.0)
        u = -w  # separating
        tau = float(0.0)
        for _ in range(2):
            k1 = hertz_slope(s, u, spring, dashpot, m_eff)
            u2 = u + 0.5 * h * k1
            k2 = hertz_slope(s + 0.5 * h, u2, spring, dashpot, m_eff)
            u3 = u + 0.5 * h * k2
            k3 = hertz_slope(s + 0.5 * h, u3, spring, dashpot, m_eff)
            u4 = u + h * k3
            k4 = hertz_slope(s + h, u4, spring, dashpot, m_eff)
            sm = s + 0.5 * h
            se = s + h
            tau = tau - h / 6.0 * 4.0 * (s * s * s / u + 2.0 * sm * sm * sm / u2 + 2.0 * sm * sm * sm / u3
                                         + se * se * se / u4)
            u = u + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            s = se
        ratio = s_end * s_end * s_end * s_end / (w * tau)
        s_end = s_end * wp.sqrt(wp.sqrt(dt / tau))
    return wp.max(1.0, HERTZ_LEAD_MARGIN * ratio)


@wp.func(inline=False)  # a contact's first / last step only: out of the per-pair loop
def hertz_entry(delta: float, speed: float, e: float, dt: float, k_hz: float, g_hz: float, m_eff: float):
    """F_n of a contact's first corrected step: the next overlap where the contact that met at
    speed / K and passes delta now is a step later; K = hertz_lead of that contact's exit speed
    e speed / K (two fixed-point passes), the K its last step will find."""
    lead = float(1.0)
    for _ in range(2):
        lead = hertz_lead(e * speed / lead, dt, k_hz, g_hz, m_eff)
    u_now = hertz_speed_at(0.0, wp.sqrt(wp.sqrt(delta)), speed / lead, 8, k_hz, g_hz, m_eff)
    ahead = hertz_advance(delta, u_now, dt, k_hz, g_hz, m_eff)
    return m_eff * (speed - (ahead[0] - delta) / dt) / dt


@wp.func(inline=False)  # a contact's first / last step only: out of the per-pair loop
def hertz_exit(delta: float, vn: float, v_c: float, fn: float, slope: float, dt: float, k_hz: float, g_hz: float,
               m_eff: float):
    """F_n of a contact's last step (separating, and the plain step (force fn, centred velocity v_c)
    would leave): the contact through the last overlap and this one, its rate now found by two
    chord iterations of a step back; out at K x its speed w at zero overlap (K = hertz_lead(w))
    if it leaves within the step, else the next overlap on it. fn where that contact is not
    separating."""
    last = delta + vn * dt
    u = -v_c
    for _ in range(2):
        u = u + (hertz_advance(delta, u, -dt, k_hz, g_hz, m_eff)[0] - last) / slope
    ahead = hertz_advance(delta, u, dt, k_hz, g_hz, m_eff)
    if u < 0.0 and ahead[0] <= 0.0:
        w = -hertz_speed_at(wp.sqrt(wp.sqrt(delta)), 0.0, u, 4, k_hz, g_hz, m_eff)
        fn = m_eff * (hertz_lead(w, dt, k_hz, g_hz, m_eff) * w - vn) / dt
    elif u < 0.0:
        fn = m_eff * (-vn - (ahead[0] - delta) / dt) / dt
    return fn


@wp.func
def hertz_centred(delta: float, vn: float, coef: LawCoef, zeta: float):
    """(F_n, S_n, sqrt(S_n m*), v_c, dashpot) of the Hertz spring (2/3 S_n delta) with the Tsuji
    dashpot, which acts on the velocity at the step's time, v_c = v_n + F_n dt / (2 m*) (module
    doc), solved in closed form: the force is linear in v_c."""
    root = wp.sqrt(delta)
    s_n = coef[0] * root
    damp = coef[1] * wp.sqrt(root)
    spring = 0.6666666666666666 * s_n * delta
    dashpot = 1.8257418583505538 * zeta * damp
    v_c = (vn + spring * coef[2]) / (1.0 + dashpot * coef[2])
    return spring - dashpot * v_c, s_n, damp, v_c, dashpot


@wp.func
def hertz_plain(delta: float, vn: float, coef: LawCoef, k: float, zeta: float):
    """hertz_normal away from a contact's first and last step (PASSES' "plain" pass)."""
    fn, s_n, damp, v_c, dashpot = hertz_centred(delta, vn, coef, zeta)
    return wp.vec3(fn, s_n, damp)


@wp.func
def hertz_ends_at(delta: float, vn: float, fn: float, coef: LawCoef):
    """Whether this step of a hertz contact whose centred force is fn may be its first or last
    corrected step: hooke's conditions, with a dashpot (e < 1) and e >= HERTZ_RESTITUTION_MIN;
    hertz_normal then checks that the contact is resolved."""
    due = False
    if coef[5] < 1.0 and coef[5] >= HERTZ_RESTITUTION_MIN:  # e: no end steps without a dashpot
        dt = coef[3]
        if vn < 0.0:
            due = delta <= -vn * dt * (1.0 + ENTRY_LAG)
        elif vn > 0.0:
            due = delta <= (vn + fn * dt / coef[4]) * dt
    return due


@wp.func
def hertz_ends_due(delta: float, vn: float, coef: LawCoef, zeta: float):
    """hertz_ends_at with the centred force (PASSES' "plain" pass; a superset of hertz_normal's
    end steps: the second pass decides)."""
    fn, s_n, damp, v_c, dashpot = hertz_centred(delta, vn, coef, zeta)
    return hertz_ends_at(delta, vn, fn, coef)


@wp.func
def hertz_normal(delta: float, vn: float, coef: LawCoef, k: float, zeta: float):
    """(F_n, S_n, sqrt(S_n m*)) of hertz_centred, except that the first and the last step of a
    contact follow the continuous law (module doc; not for e = 1 or e < HERTZ_RESTITUTION_MIN)."""
    fn, s_n, damp, v_c, dashpot = hertz_centred(delta, vn, coef, zeta)
    if hertz_ends_at(delta, vn, fn, coef):
        dt = coef[3]
        m_eff = coef[4]
        k_hz = 0.6666666666666666 * coef[0]
        g_hz = 1.8257418583505538 * zeta * coef[1]
        if vn < 0.0:
            if hertz_resolved(-vn, dt, k_hz, m_eff):
                fn = float(0.0)
                if delta > -vn * dt * ENTRY_LAG:
                    fn = hertz_entry(delta, -vn, coef[5], dt, k_hz, g_hz, m_eff)
        elif hertz_resolved(vn / coef[5], dt, k_hz, m_eff):
            fn = hertz_exit(delta, vn, v_c, fn, dt * (1.0 + dashpot * coef[2]), dt, k_hz, g_hz, m_eff)
    return wp.vec3(fn, s_n, damp)


@wp.func
def coulomb_friction(vrel: wp.vec3, n: wp.vec3, fn: float, damp: float, mu: float, zeta_t: float):
    """Regularised Coulomb force opposing the tangential slip velocity; damp = sqrt(k_eff m*)."""
    vt = vrel - n * wp.dot(vrel, n)
    vs = wp.length(vt)
    ft = wp.vec3()
    if vs > 0.0:
        mag = wp.min(2.0 * zeta_t * damp * vs, mu * wp.abs(fn))
        ft = vt * (-mag / vs)
    return ft


@wp.func
def history_friction(xi_old: wp.vec3, vrel: wp.vec3, n: wp.vec3, fn: float, kt: float, gt: float, mu: float, dt: float):
    """(F_t, new xi) of the tangential spring-dashpot with a Coulomb cap (module doc)."""
    vt = vrel - n * wp.dot(vrel, n)
    xi = xi_old - n * wp.dot(xi_old, n)
    new_len2 = wp.dot(xi, xi)
    if new_len2 > 0.0:
        xi = xi * wp.sqrt(wp.dot(xi_old, xi_old) / new_len2)
    xi = xi + vt * dt
    ft = xi * (-kt) - vt * gt
    cap = mu * wp.abs(fn)
    ft_len2 = wp.dot(ft, ft)
    if ft_len2 > cap * cap:  # sliding: the whole force (spring and dashpot) at the Coulomb limit
        ft = ft * (cap / wp.sqrt(ft_len2))
        xi = (ft + vt * gt) * (-1.0 / kt)
    return ft, xi


@wp.func
def hooke_tangential_constants(shear: float, modulus: float, ratio: float, zeta: float):
    """(k_t / k_eff, g_t / sqrt(k_eff m*)) of hooke: k_t = ratio k, g_t = 2 zeta sqrt(k_t m*)."""
    return wp.vec2(ratio, 2.0 * zeta * wp.sqrt(ratio))


@wp.func
def hertz_tangential_constants(shear: float, modulus: float, ratio: float, zeta: float):
    """The same for Mindlin's k_t = 8 G* sqrt(R* delta) = 4 G*/E* S_n and
    g_t = 2 sqrt(5/6) zeta sqrt(k_t m*)."""
    c = 4.0 * shear / modulus
    return wp.vec2(c, 1.8257418583505538 * zeta * wp.sqrt(c))


@wp.func
def tangential_spring(fk: wp.vec3, ct: wp.vec2):
    """(k_t, g_t) of a contact from its normal law's (F_n, k_eff, sqrt(k_eff m*))."""
    return wp.vec2(ct[0] * fk[1], ct[1] * fk[2])


@wp.func
def rolling_torque(w_rel: wp.vec3, fn: float, r_eff: float, mu_r: float):
    w = wp.length(w_rel)
    t = wp.vec3()
    if w > 0.0:
        t = w_rel * (-mu_r * r_eff * wp.abs(fn) / w)
    return t


@wp.func
def crossed_plane(x: wp.vec3, v: wp.vec3, dt: float, h: float, n: wp.vec3, lo: wp.vec3, hi: wp.vec3, tol: float):
    """Whether a centre now behind a wall plane (h <= 0) crossed its bounded part during the last
    step. Symplectic Euler moved it in a straight line from exactly x - v dt, where its height
    was h - (v . n) dt; if that was in front, the path met the plane at x + v dt h / (h_prev - h),
    which must lie within [lo, hi] (in the plane: the normal part of the miss is rounding)."""
    h_prev = h - wp.dot(v, n) * dt
    crossed = False
    if h_prev > 0.0:
        xc = x + v * (dt * h / (h_prev - h))
        miss = xc - wp.min(wp.max(xc, lo), hi)
        miss = miss - n * wp.dot(miss, n)
        crossed = wp.length(miss) <= tol
    return crossed


@wp.func
def minimum_image(d: float, length: float):
    """The nearest periodic image of a coordinate difference |d| < length (wrapped positions)."""
    if d > 0.5 * length:
        return d - length
    if d < -0.5 * length:
        return d + length
    return d


@functools.cache
def minimum_image_of(periodic: tuple):
    """image(d, period): a centre difference with the minimum image taken on the wrapped axes."""
    wrap_x = "x" in periodic
    wrap_y = "y" in periodic
    wrap_z = "z" in periodic

    @wp.func
    def image(d: wp.vec3, period: wp.vec3):
        if wp.static(wrap_x):
            d = wp.vec3(minimum_image(d[0], period[0]), d[1], d[2])
        if wp.static(wrap_y):
            d = wp.vec3(d[0], minimum_image(d[1], period[1]), d[2])
        if wp.static(wrap_z):
            d = wp.vec3(d[0], d[1], minimum_image(d[2], period[2]))
        return d

    return image


def normal_law(law: str, ends: bool = True):
    """The law's F_n func (looked up when a kernel is built: bench/entry_phase.py swaps them);
    ends = False: without the end steps (PASSES' "plain" pass)."""
    if law == "hooke":
        return hooke_normal if ends else hooke_plain
    return hertz_normal if ends else hertz_plain


@functools.cache
def contact_response(law: str, friction: bool, history: bool, rolling: bool, ends: bool = True):
    """The part of every contact after its geometry (pair, plane, and mesh contacts later):
    normal law -> tangential law (viscous or history) -> rolling -> force and torque on i.

    respond(fi, ti, n, delta, vn, vc, w_rel, ri, r_eff, coef, k, zeta, mu, mu_r, ct, zeta_t, xi_old, dt)
    returns (fi, ti, xi): the force and torque sums with this contact added (in the order the
    sums have always been taken, so results do not change), and the new tangential spring
    (history; zero otherwise). n: unit normal towards i; delta: overlap; vn: normal relative
    velocity of the centres; vc: relative velocity at the contact point (spin included; read with
    friction); w_rel: relative spin (rolling); ri: i's lever arm; (r_eff, coef, k, zeta, mu,
    mu_r, ct): the contact's constants (pair_constants / wall_constants); xi_old: its spring.
    ends = False: the normal law without its end steps (PASSES' "plain" pass)."""
    normal = normal_law(law, ends)
    respond_given = response_given(friction, history, rolling)

    @wp.func
    def respond(fi: wp.vec3, ti: wp.vec3, n: wp.vec3, delta: float, vn: float, vc: wp.vec3, w_rel: wp.vec3,
                ri: float, r_eff: float, coef: LawCoef, k: float, zeta: float, mu: float, mu_r: float, ct: wp.vec2,
                zeta_t: float, xi_old: wp.vec3, dt: float):
        fk = normal(delta, vn, coef, k, zeta)
        return respond_given(fi, ti, n, fk, vc, w_rel, ri, r_eff, mu, mu_r, ct, zeta_t, xi_old, dt)

    return respond


@functools.cache
def response_given(friction: bool, history: bool, rolling: bool):
    """contact_response after its normal law: respond_given(fi, ti, n, fk, vc, w_rel, ri, r_eff, mu,
    mu_r, ct, zeta_t, xi_old, dt) -> (fi, ti, xi), fk = (F_n, k_eff, sqrt(k_eff m*)) the normal
    law's (list_force_kernel's "ends" pass gives the end steps' fk computed apart)."""
    viscous = friction and not history

    @wp.func
    def respond_given(fi: wp.vec3, ti: wp.vec3, n: wp.vec3, fk: wp.vec3, vc: wp.vec3, w_rel: wp.vec3, ri: float,
                      r_eff: float, mu: float, mu_r: float, ct: wp.vec2, zeta_t: float, xi_old: wp.vec3, dt: float):
        fi = fi + n * fk[0]
        xi = wp.vec3()
        if wp.static(friction):
            ft = wp.vec3()
            if wp.static(viscous):
                ft = coulomb_friction(vc, n, fk[0], fk[2], mu, zeta_t)
            if wp.static(history):
                kg = tangential_spring(fk, ct)
                ft, xi = history_friction(xi_old, vc, n, fk[0], kg[0], kg[1], mu, dt)
            fi = fi + ft
            ti = ti + wp.cross(n * (-ri), ft)
            if wp.static(rolling):
                ti = ti + rolling_torque(w_rel, fk[0], r_eff, mu_r)
        return fi, ti, xi

    return respond_given


@functools.cache
def law_constants(law: str, tables: bool):
    """The constants of a particle (with itself), of a pair, and of a particle and a wall.

    own(...) -> (own_law, mat_i, mi, coef_same, ct_same): the particle's row and mass, and the
    coefficients of a partner of the same material and radius (every pair of a monodisperse
    bed: computed once per particle, not once per contact).
    pair(...) -> (m_eff, r_eff, coef, k, zeta, mu, mu_r, ct) of particle i and partner j.
    wall(...) -> (coef, k, zeta, mu, mu_r, ct) of particle i and wall w."""
    coefficients = hooke_coefficients if law == "hooke" else hertz_coefficients
    tangential_constants = hooke_tangential_constants if law == "hooke" else hertz_tangential_constants

    @wp.func
    def own(i: int, ri: float, material: wp.array[wp.int32], n_materials: int, densities: wp.array[wp.float32],
            pair_table: wp.array[TableRow], density: float, stiffness: float, zeta: float, ln_e: float,
            modulus_pair: float, mu: float, shear_pair: float, mu_r: float, kt_ratio: float, dt: float):
        own_law = TableRow(stiffness, zeta, ln_e, modulus_pair, mu, shear_pair, mu_r, 0.0)
        mat_i = int(0)
        mi = float(0.0)
        if wp.static(tables):
            mat_i = material[i]
            own_law = pair_table[mat_i * n_materials + mat_i]
            mi = sphere_mass(ri, densities[mat_i])
        else:
            mi = sphere_mass(ri, density)
        coef_same = coefficients(0.5 * mi, 0.5 * ri, own_law[MODULUS], own_law[K_N], own_law[ZETA], own_law[LN_E], dt)
        ct_same = tangential_constants(own_law[SHEAR], own_law[MODULUS], kt_ratio, own_law[ZETA])
        return own_law, mat_i, mi, coef_same, ct_same

    @wp.func
    def pair(own_law: TableRow, mat_i: int, mi: float, ri: float, coef_same: LawCoef, ct_same: wp.vec2,
             j: int, rj: float, rsum: float, material: wp.array[wp.int32], n_materials: int,
             densities: wp.array[wp.float32], pair_table: wp.array[TableRow], density: float, stiffness: float,
             zeta: float, ln_e: float, modulus_pair: float, kt_ratio: float, dt: float):
        m_eff = 0.5 * mi
        r_eff = 0.5 * ri
        coef = coef_same
        k_c = own_law[K_N]
        zeta_c = own_law[ZETA]
        mu_c = own_law[MU]
        mu_r_c = own_law[MU_R]
        ct_c = ct_same
        if wp.static(tables):
            mat_j = material[j]
            if mat_j != mat_i or rj != ri:
                pair_row = pair_table[mat_i * n_materials + mat_j]
                mj = sphere_mass(rj, densities[mat_j])
                if mj != mi:
                    m_eff = mi * mj / (mi + mj)
                if rj != ri:
                    r_eff = ri * rj / rsum
                k_c = pair_row[K_N]
                zeta_c = pair_row[ZETA]
                mu_c = pair_row[MU]
                mu_r_c = pair_row[MU_R]
                coef = coefficients(m_eff, r_eff, pair_row[MODULUS], k_c, zeta_c, pair_row[LN_E], dt)
                ct_c = tangential_constants(pair_row[SHEAR], pair_row[MODULUS], kt_ratio, zeta_c)
        else:
            if rj != ri:
                mj = sphere_mass(rj, density)
                m_eff = mi * mj / (mi + mj)
                r_eff = ri * rj / rsum
                coef = coefficients(m_eff, r_eff, modulus_pair, stiffness, zeta, ln_e, dt)
        return m_eff, r_eff, coef, k_c, zeta_c, mu_c, mu_r_c, ct_c

    @wp.func
    def wall(mat_i: int, mi: float, ri: float, w: int, n_walls: int, wall_table: wp.array[TableRow],
             stiffness: float, zeta: float, ln_e: float, modulus_wall: float, mu: float, shear_wall: float,
             mu_r: float, kt_ratio: float, dt: float):
        wall_law = TableRow(stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, 0.0)
        if wp.static(tables):
            wall_law = wall_table[mat_i * n_walls + w]
        coef = coefficients(mi, ri, wall_law[MODULUS], wall_law[K_N], wall_law[ZETA], wall_law[LN_E], dt)
        ct = tangential_constants(wall_law[SHEAR], wall_law[MODULUS], kt_ratio, wall_law[ZETA])
        return coef, wall_law[K_N], wall_law[ZETA], wall_law[MU], wall_law[MU_R], ct

    return own, pair, wall


@functools.cache
def wall_geometry():
    """overlap(...) -> (delta, n) of particle i and wall w (delta 0: no contact); a centre that
    crossed the plane within the step (crossed_plane) gets delta = r - h >= r and is written to
    the monitor's CROSSED slots. too_fast(...) marks a particle moving more than WALL_STEP_LIMIT
    radii per step within WALL_REACH_STEPS such steps of the wall (reach > 0: only then);
    too_fast_any(...) checks it against every wall (the candidate lists: rare, so all of them)."""
    from .integrate import CROSSED, CROSSED_STEP, CROSSED_WALL, WALL_STEP, WALL_STEP_ID

    @wp.func
    def overlap(xi_pos: wp.vec3, vi: wp.vec3, ri: float, dt: float, w: int, wall_point: wp.array[wp.vec3],
                wall_normal: wp.array[wp.vec3], wall_lo: wp.array[wp.vec3], wall_hi: wp.array[wp.vec3], pid_i: int,
                monitor: wp.array[wp.float32]):
        plane_n = wall_normal[w]
        h = wp.dot(xi_pos - wall_point[w], plane_n)
        nw = plane_n
        delta = float(0.0)
        if h > 0.0 and h < ri:
            # nearest point of the (bounded) plane: its edges and corners act like rims
            q = wp.min(wp.max(xi_pos - plane_n * h, wall_lo[w]), wall_hi[w])
            gap = xi_pos - q
            dist = wp.length(gap)
            if dist < ri and dist > 0.0:
                nw = gap / dist
                delta = ri - dist
        elif h <= 0.0:
            if crossed_plane(xi_pos, vi, dt, h, plane_n, wall_lo[w], wall_hi[w], CROSSING_TOLERANCE * ri):
                delta = ri - h  # >= r: pushed back out, and the monitor stops the run
                wp.atomic_max(monitor, CROSSED, float(pid_i) + 1.0)
                wp.atomic_max(monitor, CROSSED_WALL, float(w) + 1.0)
                wp.atomic_max(monitor, CROSSED_STEP, wp.length(vi) * dt / ri)
        return delta, nw

    @wp.func
    def too_fast(xi_pos: wp.vec3, ri: float, reach: float, step_r: float, w: int, wall_point: wp.array[wp.vec3],
                 wall_normal: wp.array[wp.vec3], wall_lo: wp.array[wp.vec3], wall_hi: wp.array[wp.vec3], pid_i: int,
                 monitor: wp.array[wp.float32]):
        plane_n = wall_normal[w]
        h = wp.dot(xi_pos - wall_point[w], plane_n)
        if h > 0.0 and h < ri + reach:
            q = wp.min(wp.max(xi_pos - plane_n * h, wall_lo[w]), wall_hi[w])
            if wp.length(xi_pos - q) < ri + reach:
                wp.atomic_max(monitor, WALL_STEP, step_r)
                wp.atomic_max(monitor, WALL_STEP_ID, float(pid_i) + 1.0)

    @wp.func
    def too_fast_any(xi_pos: wp.vec3, vi: wp.vec3, ri: float, dt: float, pid_i: int, wall_point: wp.array[wp.vec3],
                     wall_normal: wp.array[wp.vec3], wall_lo: wp.array[wp.vec3], wall_hi: wp.array[wp.vec3],
                     wall_velocity: wp.array[wp.vec3], monitor: wp.array[wp.float32]):
        limit = WALL_STEP_LIMIT * ri / dt  # squared below: the sqrt only for a particle that is too fast
        for w in range(wall_point.shape[0]):
            vw = vi - wall_velocity[w]
            if wp.dot(vw, vw) > limit * limit:
                step_r = wp.length(vw) * dt / ri
                too_fast(xi_pos, ri, WALL_REACH_STEPS * step_r * ri, step_r, w, wall_point, wall_normal, wall_lo,
                         wall_hi, pid_i, monitor)

    return overlap, too_fast, too_fast_any


@functools.cache
def wall_response(law: str, friction: bool, history: bool, rolling: bool, tables: bool, ends: bool = True):
    """respond(...) -> (fi, ti, xi, f_wall, t_wall): a wall contact of overlap delta and normal nw
    added to particle i's sums (contact_response with the wall's constants, vw the particle's
    velocity relative to the wall's surface); with loads != 0 also the force the particle puts on
    the wall and its torque about the wall's load point p (zero otherwise), from the same contact
    evaluated apart, so the particle's sums stay exactly those of a step without loads. loads is a
    launch argument, not a kernel variant: the frame steps that want loads run the same kernel.
    ends: as contact_response's."""
    respond = contact_response(law, friction, history, rolling, ends)
    _, _, wall_constants = law_constants(law, tables)

    @wp.func
    def wall_respond(fi: wp.vec3, ti: wp.vec3, xi_pos: wp.vec3, nw: wp.vec3, delta: float, vw: wp.vec3, wi: wp.vec3,
                     ri: float, mat_i: int, mi: float, w: int, n_walls: int, wall_table: wp.array[TableRow],
                     stiffness: float, zeta: float, ln_e: float, modulus_wall: float, mu: float, shear_wall: float,
                     mu_r: float, kt_ratio: float, zeta_t: float, xi_old: wp.vec3, dt: float, p: wp.vec3,
                     loads: int):
        coef, k_w, zeta_w, mu_w, mu_r_w, ct_w = wall_constants(
            mat_i, mi, ri, w, n_walls, wall_table, stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r,
            kt_ratio, dt)
        vc = vw
        if wp.static(friction):
            vc = vw - wp.cross(wi * ri, nw)
        vn = wp.dot(vw, nw)
        fi, ti, xi_new = respond(fi, ti, nw, delta, vn, vc, wi, ri, ri, coef, k_w, zeta_w, mu_w, mu_r_w, ct_w,
                                 zeta_t, xi_old, dt)
        f_wall = wp.vec3()
        t_wall = wp.vec3()
        if loads != 0:
            fc, tc, unused = respond(wp.vec3(), wp.vec3(), nw, delta, vn, vc, wi, ri, ri, coef, k_w, zeta_w, mu_w,
                                     mu_r_w, ct_w, zeta_t, xi_old, dt)
            lever = nw * (-ri)
            f_wall = -fc  # at the contact point, and the rolling torque's reaction
            t_wall = wp.cross(xi_pos + lever - p, f_wall) - (tc - wp.cross(lever, fc))
        return fi, ti, xi_new, f_wall, t_wall

    return wall_respond


@wp.func
def insert_candidate(cand: wp.array[wp.int32], pid: wp.array[wp.int32], base: int, stride: int, count: int, cap: int,
                     j: int):
    """Insert array index j into a candidate row kept in partner-id order (insertion sort: a row
    holds ~10 entries); returns the new count, which counts past cap (stores only within it)."""
    if count < cap:
        key = pid[j]
        k = count
        while k > 0:
            prev = cand[base + (k - 1) * stride]
            if pid[prev] < key:
                break
            cand[base + k * stride] = prev
            k -= 1
        cand[base + k * stride] = j
    return count + 1


#: How a force kernel meets the end steps of contacts: "one" pass with them inline; or
#: "plain", every row with the law without them, queueing (end_rows) the rows where a contact is
#: due one (the law's *_ends_due), then "ends", the queued rows again as "one" does them, reading
#: the same springs (double-buffered: neighbour.CandidateList, State.hist_*_next) and overwriting what "plain" wrote
#: for them. On a GPU the end steps' registers slowed every warp's contacts 2-2.4x
#: (bench/end_steps.py); in their own launch they cost only the rows that take them.
PASSES = ("one", "plain", "ends")


def ends_due_of(law: str):
    """due(delta, vn, coef, zeta) -> whether the law may take an end step (the "plain" pass)."""
    return hooke_ends_due if law == "hooke" else hertz_ends_due


@functools.cache
def wall_ends_due(law: str, tables: bool):
    """due(vw, nw, delta, ...) -> whether a wall contact may take an end step (PASSES' "plain"
    pass): the law's *_ends_due with the wall's constants."""
    _, _, wall_constants = law_constants(law, tables)
    ends_due = ends_due_of(law)

    @wp.func
    def due(vw: wp.vec3, nw: wp.vec3, delta: float, mat_i: int, mi: float, ri: float, w: int, n_walls: int,
            wall_table: wp.array[TableRow], stiffness: float, zeta: float, ln_e: float, modulus_wall: float,
            mu: float, shear_wall: float, mu_r: float, kt_ratio: float, dt: float):
        coef, k_w, zeta_w, mu_w, mu_r_w, ct_w = wall_constants(mat_i, mi, ri, w, n_walls, wall_table, stiffness, zeta,
                                                               ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, dt)
        return ends_due(delta, wp.dot(vw, nw), coef, zeta_w)

    return due


@wp.func
def end_step_row(passes: int, tid: int, end_rows: wp.array[wp.int32], end_count: wp.array[wp.int32]):
    """The row thread tid works on: tid itself, or in the "ends" pass (passes 2) the tid-th queued
    row (-1: none)."""
    i = tid
    if passes == 2:
        i = -1
        if tid < end_count[0]:
            i = end_rows[tid]
    return i


@wp.func
def queue_end_step_row(i: int, end_rows: wp.array[wp.int32], end_count: wp.array[wp.int32]):
    """The "plain" pass leaves row i to the "ends" pass."""
    end_rows[wp.atomic_add(end_count, 0, 1)] = i


def build_features(friction: bool, walls: bool, slots: int, dense: bool, periodic: tuple, ring: bool) -> tuple:
    """contact_kernel's features for the list build (build=True) of a model: the build reads the
    springs (history: friction and slots) and the geometry, but no law, constant or spin, so every
    law, material table and rolling setting shares one module (CI compiled 50 build variants for 19
    force variants before)."""
    history = friction and slots > 0
    return ("hooke", history, walls, slots if history else 0, False, dense, False, periodic, ring)


@functools.cache
def contact_kernel(law: str, friction: bool, walls: bool, slots: int = 0, rolling: bool = False, dense: bool = False,
                   tables: bool = False, periodic: tuple = (), ring: bool = False, build: bool = False,
                   passes: str = "one", max_registers: int = -1):
    """The contact_forces kernel for one feature set (cached: one module per variant).

    dense: the grid also has a cell-start table over the device's window (a count per cell and
    an exclusive scan), so a row of three cells is two table reads instead of a search.
    tables: several materials: the constants come from the pair and wall tables (module doc);
    the scalar constants are then unused.
    periodic: the axes ("x", "y", "z") that wrap (grid.GridSpec.build): neighbour columns, rows
    and cells wrap and pair distances use the minimum image. A wrapped y row is searched afresh
    (rows are then out of key order); periodic z adds, per row, one run for the cell across the z
    faces; periodic x wraps the columns of one slab that holds them all (simulation.py).
    ring: periodic x over several slabs (domain.py): the columns are not wrapped, the slab's ghosts
    from across the wrap sit in the unwrapped columns -1 and n (grid.unwrapped_column), and pair
    distances still take the minimum image in x.
    build: instead of forces, the same search writes each owned particle's contact candidates
    (neighbour.py): every particle within r_i + r_j + skin in partner-id order, then every wall
    whose plane is nearer than r_i + skin (-2 - w, in wall order); each candidate's spring comes
    from the particle's slots (zero for a new one), and x_build records where the list was built.
    wall_velocity (a launch argument, zeros for walls at rest): each wall's surface velocity
    (walls.py places moving walls each step); a wall contact takes the particle's velocity relative
    to it, in the laws and in the crossing check. An argument, not a variant: a still and a moving
    box share one kernel (one load per wall candidate).
    loads (a launch argument): not 0 on steps whose loads are wanted: also write each owned
    particle's force on each wall it touches, and its torque about the wall's load point, to
    load_force / load_torque[w * load_stride + i] (rows zeroed before), for walls.sum_loads.
    passes: PASSES (end_rows, end_count: its queue), as list_force_kernel's; the "ends" pass reads
    the same slots (hist_id, hist_xi) and overwrites the row's f, torque and next slots.
    max_registers: as list_force_kernel's.
    """
    if build:  # one module per distinct build, whatever the law
        features = build_features(friction, walls, slots, dense, periodic, ring)
        if (law, friction, walls, slots, rolling, dense, tables, periodic, ring) != features:
            return contact_kernel(*features, build=True)
    wrap_x = "x" in periodic and not ring
    wrap_y = "y" in periodic
    wrap_z = "z" in periodic
    first_column = -1 if ring else 0  # the padding columns hold the ring's ghosts (grid.py)
    parts = 2 if wrap_z else 1  # runs per (x, y) row: the z window, and (wrap_z) the cell across the z faces
    from .integrate import LIST_NEEDED, SLOTS_NEEDED  # monitor slots (integrate.py imports this module)

    history = friction and slots > 0
    rolling = friction and rolling
    ends = passes != "plain"
    pass_code = PASSES.index(passes)
    respond = contact_response(law, friction, history, rolling, ends)
    own_constants, pair_constants, _ = law_constants(law, tables)
    wall_overlap, wall_too_fast, _ = wall_geometry()
    wall_respond = wall_response(law, friction, history, rolling, tables, ends)
    image = minimum_image_of(periodic)
    ends_due = ends_due_of(law)
    wall_due = wall_ends_due(law, tables)
    SlotIds = wp.types.vector(length=max(slots, 1), dtype=wp.int32)

    cap = plain_register_cap("grid", law, friction, history, rolling, tables, periodic, passes, max_registers)

    @wp.kernel(enable_backward=False, module="unique", cuda_max_registers=cap)
    def contact_forces(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        pid: wp.array[wp.int32],
        keys: wp.array[wp.int64],
        bounds: wp.array[wp.int32],
        cell_start: wp.array[wp.int32],
        window_lo: int,
        lower: wp.vec3,
        inv_voxel: float,
        dims: wp.vec3i,
        shift_x: int,
        shift_y: int,
        density: float,
        stiffness: float,
        zeta: float,
        ln_e: float,
        dt: float,
        modulus_pair: float,
        modulus_wall: float,
        mu: float,
        zeta_t: float,
        shear_pair: float,
        shear_wall: float,
        kt_ratio: float,
        mu_r: float,
        wall_point: wp.array[wp.vec3],
        wall_normal: wp.array[wp.vec3],
        wall_lo: wp.array[wp.vec3],
        wall_hi: wp.array[wp.vec3],
        material: wp.array[wp.int32],
        n_materials: int,
        densities: wp.array[wp.float32],
        pair_table: wp.array[TableRow],
        wall_table: wp.array[TableRow],
        period: wp.vec3,
        wall_velocity: wp.array[wp.vec3],
        load_point: wp.array[wp.vec3],
        load_stride: int,
        loads: int,
        hist_id: wp.array[wp.int32],
        hist_xi: wp.array[wp.vec3],
        skin: float,
        row_stride: int,
        col_stride: int,
        cap: int,
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        hist_id_next: wp.array[wp.int32],
        hist_xi_next: wp.array[wp.vec3],
        cand: wp.array[wp.int32],
        cand_count: wp.array[wp.int32],
        cand_xi: wp.array[wp.vec3],
        x_build: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
        load_force: wp.array[wp.vec3],
        load_torque: wp.array[wp.vec3],
        end_rows: wp.array[wp.int32],
        end_count: wp.array[wp.int32],
    ):
        i = end_step_row(wp.static(pass_code), wp.tid(), end_rows, end_count)
        if i < bounds[0] or i >= bounds[1]:
            return
        live = bounds[2]
        due = bool(False)
        xi_pos = x[i]
        vi = v[i]
        ri = radius[i]
        own_law, mat_i, mi, coef_same, ct_same = own_constants(
            i, ri, material, n_materials, densities, pair_table, density, stiffness, zeta, ln_e, modulus_pair, mu,
            shear_pair, mu_r, kt_ratio, dt)
        wi = wp.vec3()
        if wp.static(friction):
            wi = omega[i]
        fi = wp.vec3()
        ti = wp.vec3()
        max_overlap = float(0.0)
        base = i * slots
        used = int(0)
        row = i * row_stride  # build: this particle's candidate row
        own = SlotIds()
        if wp.static(history):
            for k in range(slots):
                own[k] = hist_id[base + k]
        c = cell_of(xi_pos, lower, inv_voxel, dims)
        z0 = wp.max(c[2] - 1, 0)
        z1 = wp.min(c[2] + 1, dims[2] - 1)
        for dx in range(-1, 2):
            cx = c[0] + dx
            if wp.static(wrap_x):
                cx = (cx + dims[0]) % dims[0]
            if cx >= wp.static(first_column) and cx < dims[0] - wp.static(first_column):
                j = int(-1)  # the three (x, y) rows of a column are searched in key order
                for run in range(wp.static(3 * parts)):
                    cy = c[1] + run - 1
                    za = z0
                    zb = z1
                    if wp.static(wrap_z):
                        cy = c[1] + run // 2 - 1
                    if wp.static(wrap_y):
                        cy = (cy + dims[1]) % dims[1]
                        j = int(-1)
                    if wp.static(wrap_z):
                        if run % 2 == 1:  # the cell across the z faces (none for an inner cell)
                            if c[2] == 0:
                                za = dims[2] - 1
                                zb = za
                                j = int(-1)
                            elif c[2] == dims[2] - 1:
                                za = 0
                                zb = 0
                                j = int(-1)
                            else:
                                cy = -1
                    if cy >= 0 and cy < dims[1]:
                        j_end = live
                        key_end = cell_key(cx, cy, zb, shift_x, shift_y) + wp.int64(1)
                        if wp.static(dense):
                            cells = ((cx - window_lo) * dims[1] + cy) * dims[2]
                            j = cell_start[cells + za]
                            j_end = cell_start[cells + zb + 1]
                        else:
                            key_begin = cell_key(cx, cy, za, shift_x, shift_y)
                            if j < 0:
                                j = lower_bound(keys, 0, live, key_begin)
                            else:
                                j = gallop(keys, j, live, key_begin)
                        while j < j_end:
                            if wp.static(not dense):
                                if keys[j] >= key_end:
                                    break
                            if j != i:
                                d = image(xi_pos - x[j], period)
                                rj = radius[j]
                                rsum = ri + rj
                                dist2 = wp.dot(d, d)
                                if wp.static(build):
                                    reach = rsum + skin
                                    if dist2 < reach * reach:
                                        used = insert_candidate(cand, pid, row, col_stride, used, cap, j)
                                if wp.static(not build) and dist2 < rsum * rsum and dist2 > 0.0:
                                    dist = wp.sqrt(dist2)
                                    n = d / dist
                                    delta = rsum - dist
                                    m_eff, r_eff, coef, k_c, zeta_c, mu_c, mu_r_c, ct_c = pair_constants(
                                        own_law, mat_i, mi, ri, coef_same, ct_same, j, rj, rsum, material,
                                        n_materials, densities, pair_table, density, stiffness, zeta, ln_e,
                                        modulus_pair, kt_ratio, dt)
                                    vrel = vi - v[j]
                                    vc = vrel
                                    w_rel = wi
                                    if wp.static(friction):
                                        wj = omega[j]
                                        vc = vrel - wp.cross(wi * ri + wj * rj, n)
                                        w_rel = wi - wj
                                    xi_old = wp.vec3()
                                    partner = int(0)
                                    if wp.static(history):
                                        partner = pid[j]
                                        for k in range(slots):  # a constant bound: unrolled, own in registers
                                            if own[k] == partner:
                                                xi_old = hist_xi[base + k]
                                    vn = wp.dot(vrel, n)
                                    if wp.static(passes == "plain"):  # first: nothing of it lives through the law
                                        due = due or ends_due(delta, vn, coef, zeta_c)
                                    fi, ti, xi_new = respond(fi, ti, n, delta, vn, vc, w_rel, ri, r_eff, coef, k_c,
                                                             zeta_c, mu_c, mu_r_c, ct_c, zeta_t, xi_old, dt)
                                    if wp.static(history):
                                        if used < slots:
                                            hist_id_next[base + used] = partner
                                            hist_xi_next[base + used] = xi_new
                                        used += 1
                                    max_overlap = wp.max(max_overlap, delta / wp.min(ri, rj))
                            j += 1
        if wp.static(walls):
            if wp.static(build):
                for w in range(wall_point.shape[0]):
                    if wp.dot(xi_pos - wall_point[w], wall_normal[w]) < ri + skin:
                        if used < cap:
                            cand[row + used * col_stride] = -2 - w
                        used += 1
            else:
                for w in range(wall_point.shape[0]):
                    vw = vi - wall_velocity[w]  # the particle's velocity relative to the wall's surface
                    step_r = wp.length(vw) * dt / ri
                    if step_r > WALL_STEP_LIMIT:  # how far in front of a contact a step is checked: only then
                        wall_too_fast(xi_pos, ri, WALL_REACH_STEPS * step_r * ri, step_r, w, wall_point, wall_normal,
                                      wall_lo, wall_hi, pid[i], monitor)
                    delta, nw = wall_overlap(xi_pos, vw, ri, dt, w, wall_point, wall_normal, wall_lo, wall_hi, pid[i],
                                             monitor)
                    if delta > 0.0:
                        xi_old = wp.vec3()
                        if wp.static(history):
                            for k in range(slots):
                                if own[k] == -2 - w:
                                    xi_old = hist_xi[base + k]
                        if wp.static(passes == "plain"):
                            due = due or wall_due(vw, nw, delta, mat_i, mi, ri, w, wall_point.shape[0], wall_table,
                                                  stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio,
                                                  dt)
                        fi, ti, xi_new, f_wall, t_wall = wall_respond(
                            fi, ti, xi_pos, nw, delta, vw, wi, ri, mat_i, mi, w, wall_point.shape[0], wall_table,
                            stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, zeta_t, xi_old, dt,
                            load_point[w], loads)
                        if loads != 0:
                            load_force[w * load_stride + i] = f_wall
                            load_torque[w * load_stride + i] = t_wall
                        if wp.static(history):
                            if used < slots:
                                hist_id_next[base + used] = -2 - w
                                hist_xi_next[base + used] = xi_new
                            used += 1
                        max_overlap = wp.max(max_overlap, delta / ri)
        if wp.static(build):
            x_build[i] = xi_pos
            cand_count[i] = wp.min(used, cap)
            if used > cap:
                wp.atomic_max(monitor, LIST_NEEDED, float(used))
            if wp.static(history):  # each candidate's spring from the slots the sort carried here
                for k in range(wp.min(used, cap)):
                    e = cand[row + k * col_stride]
                    partner = -1
                    if e >= 0:
                        partner = pid[e]
                    else:
                        partner = e
                    xi_old = wp.vec3()
                    for s in range(slots):
                        if own[s] == partner:
                            xi_old = hist_xi[base + s]
                    cand_xi[row + k * col_stride] = xi_old
            return
        if wp.static(passes == "plain"):
            if due:  # the "ends" pass does this row again, from the same slots
                queue_end_step_row(i, end_rows, end_count)
        f[i] = fi
        if wp.static(friction):
            torque[i] = ti
        if wp.static(history):
            for k in range(used, slots):
                hist_id_next[base + k] = -1
                hist_xi_next[base + k] = wp.vec3()
            if used > slots:
                wp.atomic_max(monitor, SLOTS_NEEDED, float(used))
        # Read before the atomic: after the first few particles almost none need one.
        if max_overlap > monitor[1]:
            wp.atomic_max(monitor, 1, max_overlap)

    return contact_forces


#: CUDA register caps per thread of the "plain" force launch, by (kernel, law, friction, history), for
#: the variants bench/registers.py measured on the 4M bed (H100, results/registers_h100.json): with
#: more warps resident the partners' gathers hide better than the spills cost. With history, 128
#: keeps two blocks of 256 threads per SM: the first launch had 123 and, once it kept its due entries'
#: mask for the "ends" pass, went past 128 and ran 1.39 -> 2.51 ms (1 block; step_profile_h100_ends_*.json);
#: lower caps lose (registers_h100.json). Others keep the compiler's choice.
PLAIN_REGISTERS = {("list", "hertz", False, False): 64, ("list", "hertz", True, False): 64, ("list", "hertz", True, True): 128}


def plain_register_cap(kernel: str, law: str, friction: bool, history: bool, rolling: bool, tables: bool,
                       periodic: tuple, passes: str, max_registers: int = -1):
    """The register cap of one force kernel variant (None: no cap): max_registers when >= 0 (0 for
    none), else PLAIN_REGISTERS's for a plain pass without rolling, tables or periodic axes."""
    if max_registers >= 0:
        return max_registers or None
    if passes != "plain" or rolling or tables or periodic:
        return None
    return PLAIN_REGISTERS.get((kernel, law, friction, history))


#: When list_force_kernel reads a candidate's partner (its docstring): on CUDA the first launch waits
#: on these gathers (bench/README.md, Nsight Compute: latency-bound).
GATHERS = ("lazy", "eager")


def list_gathers(cuda: bool, history: bool) -> str:
    """The full list's partner reads (GATHERS) for a device: "eager" on CUDA with history, where one
    round trip per candidate instead of two made the 4M bed's step 1.076-1.079x faster (H100,
    bench/registers.py --gathers, results/registers_h100_gathers_hist*.json); "lazy" elsewhere: at the
    64-register cap frictionless and with friction eager gained nothing (0.99-1.00x), and on the CPU
    it was 0.86-0.97x."""
    return "eager" if cuda and history else "lazy"

#: list_force_kernel's "plain" pass marks a queued row's due entries in a mask (end_masks): bit k for
#: entry k < MASK_ENTRIES, bit MASK_ENTRIES for any due entry further on (the "ends" pass tests those again)
MASK_ENTRIES = 30


@wp.func
def due_bit(k: int):
    """Entry k's bit of a row's due mask (MASK_ENTRIES)."""
    return 1 << wp.min(k, MASK_ENTRIES)


@wp.func
def nth_due(mask: int, m: int):
    """The entry of the m-th (from 0) set bit of a due mask below MASK_ENTRIES (row order)."""
    k = int(-1)
    seen = int(0)
    for b in range(MASK_ENTRIES):
        if (mask >> b) & 1 != 0:
            if seen == m:
                k = b
            seen += 1
    return k



@functools.cache
def list_force_kernel(law: str, friction: bool, walls: bool, slots: int = 0, rolling: bool = False,
                      tables: bool = False, periodic: tuple = (), passes: str = "one", max_registers: int = -1,
                      gathers: str = "lazy", integrate: bool = False):
    """Forces from the contact candidates (neighbour.py) instead of the grid: for each owned i,
    its row of candidates in partner-id order (so the force sum does not depend on when the list
    was built, nor on the array order), each a pair or a wall with the laws of contact_kernel;
    with history the spring lives in the candidate's own entry, read and written in place (only
    thread i touches row i; a candidate out of contact gets zero, as a slot that is dropped).
    wall_velocity, loads: as in contact_kernel. passes: PASSES (end_rows, end_count: its queue);
    the springs are read from cand_xi and written to xi_out (the same array in one pass).
    max_registers: a CUDA register cap per thread (0: the compiler's choice; -1: plain_register_cap's).
    gathers: when a candidate's partner is read (GATHERS): "lazy" reads its velocity, spin and spring
    only once the pair touches (two dependent round trips per candidate); "eager" reads them with
    its position, touching or not (one). The arithmetic is the same: bitwise equal on the CPU; on
    CUDA the compiler contracts it into fused multiply-adds differently (1 ulp of a position after
    21 steps on the 4M bed).
    integrate: each row also moves its particle (integrate.advance_func) from the sum in registers,
    into x_out, v_out, omega_out (not x, v, omega: the other rows, and the "ends" pass, still read
    the step's start there), instead of writing f and torque for a launch of its own; a row the
    "plain" pass queues moves in the "ends" pass.

    The "plain" pass sums every row with the plain law and, for a row it queues, writes that sum
    (f, torque) and a mask of the entries due an end step (end_masks, MASK_ENTRIES). The "ends"
    pass then corrects only those entries, the m-th of every row of a warp at once: each adds its
    end-step response less its plain one to the row's sum, and writes its spring again. Redoing
    the whole row (a scan for the due entries, then the sum again) was most of that launch: a queued
    row's latency is its dependent partner reads, at 12.5 % occupancy. Inline, each row's end steps
    ran where its due contact sat in the row: a warp ran one RK4 chain per distinct position, and
    that launch took 0.30-0.41 ms of a 1.6-2.0 ms step at 4M (bench/ends_latency.py,
    bench/end_steps.py, H200). The sum's order differs from the one pass (round-off)."""
    history = friction and slots > 0
    rolling = friction and rolling
    from .integrate import SLOTS_NEEDED, advance_func

    if gathers not in GATHERS:
        raise ValueError(f"gathers {gathers!r}: one of {', '.join(GATHERS)}")
    eager = gathers != "lazy"
    pass_code = PASSES.index(passes)
    respond = contact_response(law, friction, history, rolling, passes == "one")
    respond_given = response_given(friction, history, rolling)
    normal = normal_law(law, True)
    plain_normal = normal_law(law, False)
    own_constants, pair_constants, _ = law_constants(law, tables)
    wall_overlap, _, wall_too_fast_any = wall_geometry()
    wall_respond = wall_response(law, friction, history, rolling, tables, passes == "one")
    wall_respond_ends = wall_response(law, friction, history, rolling, tables, True)
    image = minimum_image_of(periodic)
    ends_due = ends_due_of(law)
    wall_due = wall_ends_due(law, tables)
    advance = advance_func(friction, periodic, True)

    @wp.func
    def correct_entry(k: int, test: bool, fi: wp.vec3, ti: wp.vec3, i: int, row: int, col_stride: int,
                      xi_pos: wp.vec3, vi: wp.vec3, wi: wp.vec3, ri: float, mi: float, mat_i: int, own_law: TableRow,
                      coef_same: LawCoef, ct_same: wp.vec2, cand: wp.array[wp.int32], cand_xi: wp.array[wp.vec3],
                      xi_out: wp.array[wp.vec3], x: wp.array[wp.vec3], v: wp.array[wp.vec3],
                      omega: wp.array[wp.vec3], radius: wp.array[wp.float32], pid: wp.array[wp.int32],
                      period: wp.vec3, material: wp.array[wp.int32], n_materials: int,
                      densities: wp.array[wp.float32], pair_table: wp.array[TableRow],
                      wall_table: wp.array[TableRow], density: float, stiffness: float, zeta: float, ln_e: float,
                      modulus_pair: float, modulus_wall: float, mu: float, shear_wall: float, mu_r: float,
                      kt_ratio: float, zeta_t: float, dt: float, wall_point: wp.array[wp.vec3],
                      wall_normal: wp.array[wp.vec3], wall_lo: wp.array[wp.vec3], wall_hi: wp.array[wp.vec3],
                      wall_velocity: wp.array[wp.vec3], load_point: wp.array[wp.vec3], load_stride: int, loads: int,
                      load_force: wp.array[wp.vec3], load_torque: wp.array[wp.vec3],
                      monitor: wp.array[wp.float32]):
        """The "ends" pass on row i's entry k: (fi, ti) with its end-step response in place of its
        plain one, and its spring written again (test: only if it is due; else it is, by its mask)."""
        e = row + k * col_stride
        c = cand[e]
        xi_old = wp.vec3()
        if wp.static(history):
            xi_old = cand_xi[e]
        if c >= 0:
            d = image(xi_pos - x[c], period)
            rj = radius[c]
            rsum = ri + rj
            dist2 = wp.dot(d, d)
            if dist2 < rsum * rsum and dist2 > 0.0:
                dist = wp.sqrt(dist2)
                n = d / dist
                delta = rsum - dist
                m_eff, r_eff, coef, k_c, zeta_c, mu_c, mu_r_c, ct_c = pair_constants(
                    own_law, mat_i, mi, ri, coef_same, ct_same, c, rj, rsum, material, n_materials, densities,
                    pair_table, density, stiffness, zeta, ln_e, modulus_pair, kt_ratio, dt)
                vrel = vi - v[c]
                vc = vrel
                w_rel = wi
                if wp.static(friction):
                    wj = omega[c]
                    vc = vrel - wp.cross(wi * ri + wj * rj, n)
                    w_rel = wi - wj
                vn = wp.dot(vrel, n)
                if not test or ends_due(delta, vn, coef, zeta_c):
                    f1, t1, xi1 = respond_given(wp.vec3(), wp.vec3(), n, normal(delta, vn, coef, k_c, zeta_c), vc,
                                                w_rel, ri, r_eff, mu_c, mu_r_c, ct_c, zeta_t, xi_old, dt)
                    f0, t0, xi0 = respond_given(wp.vec3(), wp.vec3(), n, plain_normal(delta, vn, coef, k_c, zeta_c),
                                                vc, w_rel, ri, r_eff, mu_c, mu_r_c, ct_c, zeta_t, xi_old, dt)
                    fi = fi + (f1 - f0)
                    ti = ti + (t1 - t0)
                    if wp.static(history):
                        xi_out[e] = xi1
        elif wp.static(walls):
            w = -2 - c
            vw = vi - wall_velocity[w]
            n_walls = wall_point.shape[0]
            delta, nw = wall_overlap(xi_pos, vw, ri, dt, w, wall_point, wall_normal, wall_lo, wall_hi, pid[i], monitor)
            if delta > 0.0:
                if not test or wall_due(vw, nw, delta, mat_i, mi, ri, w, n_walls, wall_table, stiffness, zeta, ln_e,
                                        modulus_wall, mu, shear_wall, mu_r, kt_ratio, dt):
                    f1, t1, xi1, f_wall, t_wall = wall_respond_ends(
                        wp.vec3(), wp.vec3(), xi_pos, nw, delta, vw, wi, ri, mat_i, mi, w, n_walls, wall_table,
                        stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, zeta_t, xi_old, dt,
                        load_point[w], loads)
                    f0, t0, xi0, f_plain, t_plain = wall_respond(
                        wp.vec3(), wp.vec3(), xi_pos, nw, delta, vw, wi, ri, mat_i, mi, w, n_walls, wall_table,
                        stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, zeta_t, xi_old, dt,
                        load_point[w], 0)
                    fi = fi + (f1 - f0)
                    ti = ti + (t1 - t0)
                    if loads != 0:
                        load_force[w * load_stride + i] = f_wall
                        load_torque[w * load_stride + i] = t_wall
                    if wp.static(history):
                        xi_out[e] = xi1
        return fi, ti

    cap = plain_register_cap("list", law, friction, history, rolling, tables, periodic, passes, max_registers)

    @wp.kernel(enable_backward=False, module="unique", cuda_max_registers=cap)
    def list_forces(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        pid: wp.array[wp.int32],
        bounds: wp.array[wp.int32],
        density: float,
        stiffness: float,
        zeta: float,
        ln_e: float,
        dt: float,
        modulus_pair: float,
        modulus_wall: float,
        mu: float,
        zeta_t: float,
        shear_pair: float,
        shear_wall: float,
        kt_ratio: float,
        mu_r: float,
        wall_point: wp.array[wp.vec3],
        wall_normal: wp.array[wp.vec3],
        wall_lo: wp.array[wp.vec3],
        wall_hi: wp.array[wp.vec3],
        material: wp.array[wp.int32],
        n_materials: int,
        densities: wp.array[wp.float32],
        pair_table: wp.array[TableRow],
        wall_table: wp.array[TableRow],
        period: wp.vec3,
        wall_velocity: wp.array[wp.vec3],
        load_point: wp.array[wp.vec3],
        load_stride: int,
        loads: int,
        cand: wp.array[wp.int32],
        cand_count: wp.array[wp.int32],
        row_stride: int,
        col_stride: int,
        slots_cap: int,
        cand_xi: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
        load_force: wp.array[wp.vec3],
        load_torque: wp.array[wp.vec3],
        end_rows: wp.array[wp.int32],
        end_count: wp.array[wp.int32],
        xi_out: wp.array[wp.vec3],
        gravity: wp.vec3,
        dt_over_voxel: float,
        box_lo: wp.vec3,
        box_hi: wp.vec3,
        wrap_lo: wp.vec3,
        x_build: wp.array[wp.vec3],
        x_out: wp.array[wp.vec3],
        v_out: wp.array[wp.vec3],
        omega_out: wp.array[wp.vec3],
        end_masks: wp.array[wp.int32],
    ):
        i = end_step_row(wp.static(pass_code), wp.tid(), end_rows, end_count)
        if i < bounds[0] or i >= bounds[1]:
            return
        xi_pos = x[i]
        vi = v[i]
        ri = radius[i]
        own_law, mat_i, mi, coef_same, ct_same = own_constants(
            i, ri, material, n_materials, densities, pair_table, density, stiffness, zeta, ln_e, modulus_pair, mu,
            shear_pair, mu_r, kt_ratio, dt)
        row = i * row_stride
        due = bool(False)
        wi = wp.vec3()
        if wp.static(friction):
            wi = omega[i]
        fi = wp.vec3()
        ti = wp.vec3()
        max_overlap = float(0.0)
        used = int(0)
        if wp.static(walls):
            wall_too_fast_any(xi_pos, vi, ri, dt, pid[i], wall_point, wall_normal, wall_lo, wall_hi, wall_velocity,
                              monitor)
        mask = int(0)  # the "plain" pass's due entries (due_bit)
        if wp.static(passes == "ends"):  # the plain sum, corrected at the entries the mask marks
            mask = end_masks[wp.tid()]
            fi = f[i]
            if wp.static(friction):
                ti = torque[i]
            n_due = int(0)
            for k in range(wp.min(cand_count[i], MASK_ENTRIES)):
                n_due += (mask >> k) & 1
            for m in range(n_due):  # the m-th of every row of a warp at once
                fi, ti = correct_entry(
                    nth_due(mask, m), False, fi, ti, i, row, col_stride, xi_pos, vi, wi, ri, mi, mat_i, own_law,
                    coef_same, ct_same, cand, cand_xi, xi_out, x, v, omega, radius, pid, period, material, n_materials,
                    densities, pair_table, wall_table, density, stiffness, zeta, ln_e, modulus_pair, modulus_wall, mu,
                    shear_wall, mu_r, kt_ratio, zeta_t, dt, wall_point, wall_normal, wall_lo, wall_hi, wall_velocity,
                    load_point, load_stride, loads, load_force, load_torque, monitor)
            if (mask >> MASK_ENTRIES) & 1 != 0:  # due entries past the mask's: each tested again
                for k in range(MASK_ENTRIES, cand_count[i]):
                    fi, ti = correct_entry(
                        k, True, fi, ti, i, row, col_stride, xi_pos, vi, wi, ri, mi, mat_i, own_law, coef_same,
                        ct_same, cand, cand_xi, xi_out, x, v, omega, radius, pid, period, material, n_materials,
                        densities, pair_table, wall_table, density, stiffness, zeta, ln_e, modulus_pair, modulus_wall,
                        mu, shear_wall, mu_r, kt_ratio, zeta_t, dt, wall_point, wall_normal, wall_lo, wall_hi,
                        wall_velocity, load_point, load_stride, loads, load_force, load_torque, monitor)
        if wp.static(passes != "ends"):  # the row's sum (the "ends" pass takes the "plain" pass's)
            for k in range(cand_count[i]):
                e = row + k * col_stride
                c = cand[e]
                xc = wp.vec3()  # the partner's position, radius, velocity and spin, and the entry's spring
                rj = float(0.0)
                vj = wp.vec3()
                wj = wp.vec3()
                xi_e = wp.vec3()
                if wp.static(eager):  # all at once, touching or not (a wall entry, c < 0, reads particle 0: unused)
                    p = wp.max(c, 0)
                    xc = x[p]
                    rj = radius[p]
                    vj = v[p]
                    if wp.static(friction):
                        wj = omega[p]
                    if wp.static(history):
                        xi_e = cand_xi[e]
                xi_old = wp.vec3()
                xi_new = wp.vec3()
                if c >= 0:
                    # inline, not through pair_law_at: with the pair's arithmetic in a function the plain pass
                    # ran 0.71 -> 1.02 ms (frictionless full list at 4M, H200, bench/end_steps.py)
                    if wp.static(not eager):
                        xc = x[c]
                        rj = radius[c]
                    d = image(xi_pos - xc, period)
                    rsum = ri + rj
                    dist2 = wp.dot(d, d)
                    if dist2 < rsum * rsum and dist2 > 0.0:
                        if wp.static(not eager):  # read only in contact: a candidate apart just gets zero
                            vj = v[c]
                            if wp.static(friction):
                                wj = omega[c]
                            if wp.static(history):
                                xi_e = cand_xi[e]
                        if wp.static(history):
                            xi_old = xi_e
                        dist = wp.sqrt(dist2)
                        n = d / dist
                        delta = rsum - dist
                        m_eff, r_eff, coef, k_c, zeta_c, mu_c, mu_r_c, ct_c = pair_constants(
                            own_law, mat_i, mi, ri, coef_same, ct_same, c, rj, rsum, material, n_materials, densities,
                            pair_table, density, stiffness, zeta, ln_e, modulus_pair, kt_ratio, dt)
                        vrel = vi - vj
                        vc = vrel
                        w_rel = wi
                        if wp.static(friction):
                            vc = vrel - wp.cross(wi * ri + wj * rj, n)
                            w_rel = wi - wj
                        vn = wp.dot(vrel, n)
                        if wp.static(passes == "plain"):  # tested first: nothing of it lives through the law
                            if ends_due(delta, vn, coef, zeta_c):
                                mask = mask | due_bit(k)
                        fi, ti, xi_new = respond(fi, ti, n, delta, vn, vc, w_rel, ri, r_eff, coef, k_c, zeta_c, mu_c,
                                                 mu_r_c, ct_c, zeta_t, xi_old, dt)
                        used += 1
                        max_overlap = wp.max(max_overlap, delta / wp.min(ri, rj))
                elif wp.static(walls):
                    w = -2 - c
                    vw = vi - wall_velocity[w]
                    delta, nw = wall_overlap(xi_pos, vw, ri, dt, w, wall_point, wall_normal, wall_lo, wall_hi, pid[i],
                                             monitor)
                    if delta > 0.0:
                        if wp.static(history):
                            if wp.static(not eager):
                                xi_e = cand_xi[e]
                            xi_old = xi_e
                        if wp.static(passes == "plain"):
                            if wall_due(vw, nw, delta, mat_i, mi, ri, w, wall_point.shape[0], wall_table, stiffness, zeta,
                                        ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, dt):
                                mask = mask | due_bit(k)
                        fi, ti, xi_new, f_wall, t_wall = wall_respond(
                            fi, ti, xi_pos, nw, delta, vw, wi, ri, mat_i, mi, w, wall_point.shape[0], wall_table,
                            stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, zeta_t, xi_old, dt,
                            load_point[w], loads)
                        if loads != 0:
                            load_force[w * load_stride + i] = f_wall
                            load_torque[w * load_stride + i] = t_wall
                        used += 1
                        max_overlap = wp.max(max_overlap, delta / ri)
                if wp.static(history):
                    xi_out[e] = xi_new
        if wp.static(passes == "plain"):
            due = mask != 0  # the "ends" pass corrects this row, from the same springs
        if due:
            slot = wp.atomic_add(end_count, 0, 1)
            end_rows[slot] = i
            end_masks[slot] = mask
        moves = bool(False)  # (a row the "plain" pass queues keeps its sum in f and torque for the "ends" pass)
        if wp.static(integrate):
            moves = not due
        if moves:
            advance(i, xi_pos, vi, wi, fi, ti, mi, ri, pid, gravity, dt, dt_over_voxel, box_lo, box_hi, wrap_lo,
                    period, x_build, x_out, v_out, omega_out, monitor)
        else:
            f[i] = fi
            if wp.static(friction):
                torque[i] = ti
        if wp.static(history):
            if used > slots_cap:  # the slots a rebuild carries the springs in (pack_springs)
                wp.atomic_max(monitor, SLOTS_NEEDED, float(used))
        if max_overlap > monitor[1]:
            wp.atomic_max(monitor, 1, max_overlap)

    return list_forces


@wp.kernel(enable_backward=False)
def pack_springs(
    pid: wp.array[wp.int32],
    bounds: wp.array[wp.int32],
    cand: wp.array[wp.int32],
    cand_count: wp.array[wp.int32],
    cand_xi: wp.array[wp.vec3],
    row_stride: int,
    col_stride: int,
    slots: int,
    hist_id: wp.array[wp.int32],
    hist_xi: wp.array[wp.vec3],
):
    """Before a rebuild: each owned particle's springs (candidates with xi != 0, in row order)
    into its slots (partner id, xi), which the sort and the exchange carry; the list build reads
    them back. A contact whose spring is exactly zero needs no slot: a new one starts at zero."""
    i = wp.tid()
    if i < bounds[0] or i >= bounds[1]:
        return
    base = i * slots
    used = int(0)
    row = i * row_stride
    for k in range(cand_count[i]):
        e = row + k * col_stride
        xi = cand_xi[e]
        if used < slots and (xi[0] != 0.0 or xi[1] != 0.0 or xi[2] != 0.0):
            c = cand[e]
            partner = c
            if c >= 0:
                partner = pid[c]
            hist_id[base + used] = partner
            hist_xi[base + used] = xi
            used += 1
    for k in range(used, slots):
        hist_id[base + k] = -1
        hist_xi[base + k] = wp.vec3()
