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
  what the step sees (no state): the first (approaching, delta <= -v_n dt: the last step was a
  straight line from outside, the contact began tau = delta / |v_n| ago) gets the force that puts
  the next overlap on the pulse of slope |v_n| / K at its zero that passes through this overlap;
  the last (separating, and the plain step would leave) gets the force that makes the outgoing
  speed K x the slope at the zero of the pulse through this and the last overlap. So e holds for
  every entry phase (float32 leaves ~1e-4). K = max(1, e^(sigma dt) sin(w dt) / (w dt)), sigma =
  zeta w0, is the smallest factor with which the last step always leaves (a smaller one leaves
  a sliver of overlap for one more, wrong, step). What cannot be had with one step per end is
  the start as well: the first overlap is a straight line's while the pulse has already bent
  (no dashpot acted before the step), so contact times spread by ~ sigma dt^2 (|ln e| / S^2 of
  t_c at S steps per contact; the pulse is lengthened by half the spread, hooke_coefficients, so
  they centre on pi / w_d): within 1 % for e >= 0.5 at 10 steps per contact, 2.2 % at e = 0.2
  (tests/test_entry_phase.py). The correction is off (the plain matched law) below 6 steps per
  contact or where the dashpot decays by more than 0.2 per step (END_STEPS_MIN, END_DECAY_MAX).
  The dashpot may pull at the very end of a contact; keeping that tension is what makes the
  rebound equal e.
- hertz: F_n = 4/3 E* sqrt(R* delta) delta - 2 sqrt(5/6) zeta sqrt(S_n m*) v_c with
  S_n = 2 E* sqrt(R* delta) (the Tsuji / LIGGGHTS dashpot, zeta = -beta). The v_n a step sees
  is the velocity that moved the spheres over the last step, half a step old; the dashpot takes
  the velocity now, v_c = v_n + F_n dt / (2 m*) (the mean of the velocities before and after the
  step), so its error is second order in dt (with v_n it was first order: contact times 1.9 %
  short at e = 0.5 and 20 steps per contact, now 0.5 %; bench/entry_phase.py). No end-step
  correction: the rebound still scatters with the entry phase (about +-1.5 % at e = 0.5 and 20
  steps per contact, +-3 % at 10).
Tangential (only compiled when mu > 0), on the relative velocity v_t at the contact point
(spin included), with the matching torque -r_i n x F_t:
- "viscous" (default): history-free regularised Coulomb friction,
  F_t = -min(2 zeta_t sqrt(k_eff m*) |v_t|, mu |F_n|) v_t / |v_t|. It reproduces sliding, rolling
  and spin-up, but not sticking: a tangential load below mu F_n creeps at the speed that
  balances the viscous term, so static piles slowly slump.
- "history": a tangential spring per contact (Mindlin / LIGGGHTS tangential_history). Each
  particle keeps, per contact, the partner's id and the spring displacement xi. Each step:
  xi is rotated into the current tangent plane (projected, length kept), xi += v_t dt,
  F_t = -k_t xi - g_t v_t; if |k_t xi| > mu |F_n| the contact slides: xi is scaled to
  |k_t xi| = mu |F_n| and F_t = -k_t xi. k_t = 8 G* sqrt(R* delta) (hertz) or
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


#: what a hooke contact's end steps need (hooke_coefficients)
HookeLaw = wp.types.vector(length=8, dtype=wp.float32)
#: the end-step correction needs this many steps per contact (w dt <= pi / 6) and a dashpot that
#: decays by at most this much per step (sigma dt <= 0.2, e >= 0.2 at 8 steps per contact):
#: beyond, the first step's Newton solve can lose its root, and the plain discrete-matched law runs
END_STEPS_MIN = 6.0
END_DECAY_MAX = 0.2


@wp.func
def unit_pulse(x: float, sigma: float, w: float):
    """The overlap a time x after a linear spring-dashpot contact began, per unit entry speed."""
    return wp.exp(-sigma * x) * wp.sin(w * x) / w


@wp.func
def pulse_start(target: float, sigma: float, w: float):
    """x with unit_pulse(x) = target (Newton from x = target; the pulse rises with slope <= 1)."""
    x = target
    for _ in range(4):
        decay = wp.exp(-sigma * x)
        rate = decay * (wp.cos(w * x) - sigma * wp.sin(w * x) / w)
        x = x - (decay * wp.sin(w * x) / w - target) / rate
    return x


@wp.func
def hooke_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    """(k', c', sqrt(k m*), dt, m*, sigma, w, K) of the discrete-matched spring-dashpot for one
    (m*, R*) (module doc); K = 0: no end-step correction. sigma and w are the pulse's decay rate
    and frequency, lengthened by half the end steps' spread so that contact times centre on
    pi / w_d: the first overlap is a straight line's, which starts the pulse up to `early`
    sooner (unit_pulse(dt + early) = K dt, one Newton step), and the exit line through the last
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
        early = (scale * dt - s1 / (grow * w)) * grow / (c1 - sigma * s1 / w)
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
    return HookeLaw(k_step, c_step, w0 * m_eff, dt, m_eff, -theta * ln_e / (wp.pi * dt), theta / dt, scale)


@wp.func
def hooke_entry(delta: float, speed: float, law: HookeLaw):
    """F_n of a contact's first step. It began tau = delta / speed ago (the last step was a
    straight line from outside); the force puts the next overlap on the pulse of speed speed / K
    at its zero that passes through this overlap."""
    dt = law[3]
    sigma = law[5]
    w = law[6]
    scale = law[7]
    start = pulse_start(scale * delta / speed, sigma, w)  # the pulse's age now
    d_next = speed / scale * unit_pulse(start + dt, sigma, w)
    return law[4] * (speed - (d_next - delta) / dt) / dt


@wp.func
def hooke_exit(delta: float, vn: float, law: HookeLaw):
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
def hooke_normal(delta: float, vn: float, coef: HookeLaw, k: float, zeta: float):
    """(F_n, k_eff, sqrt(k_eff m*)) of the linear spring-dashpot from its coefficients, the
    first and last step of a contact corrected for where within the step it begins and ends."""
    fn = coef[0] * delta - coef[1] * vn
    if coef[7] > 0.0:
        dt = coef[3]
        if vn < 0.0 and delta <= -vn * dt:
            fn = hooke_entry(delta, -vn, coef)
        elif vn > 0.0 and delta <= (vn + fn * dt / coef[4]) * dt:
            fn = hooke_exit(delta, vn, coef)
    return wp.vec3(fn, k, coef[2])


@wp.func
def hertz_coefficients(m_eff: float, r_eff: float, e_star: float, k: float, zeta: float, ln_e: float, dt: float):
    """(2 E* sqrt(R*), sqrt(2 E* sqrt(R*) m*), dt / (2 m*)): S_n = c0 sqrt(delta),
    sqrt(S_n m*) = c1 delta^(1/4), and the half step of the dashpot's centred velocity."""
    c0 = 2.0 * e_star * wp.sqrt(r_eff)
    return wp.vec3(c0, wp.sqrt(c0 * m_eff), 0.5 * dt / m_eff)


@wp.func
def hertz_normal(delta: float, vn: float, coef: wp.vec3, k: float, zeta: float):
    """(F_n, S_n, sqrt(S_n m*)) of the Hertz spring (2/3 S_n delta) with the Tsuji dashpot, which
    acts on the velocity at the step's time, v_c = v_n + F_n dt / (2 m*) (module doc), solved
    in closed form: the force is linear in v_c."""
    root = wp.sqrt(delta)
    s_n = coef[0] * root
    damp = coef[1] * wp.sqrt(root)
    spring = 0.6666666666666666 * s_n * delta
    dashpot = 1.8257418583505538 * zeta * damp
    v_c = (vn + spring * coef[2]) / (1.0 + dashpot * coef[2])
    return wp.vec3(spring - dashpot * v_c, s_n, damp)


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
    spring = xi * (-kt)
    ft = spring - vt * gt
    cap = mu * wp.abs(fn)
    spring_len2 = wp.dot(spring, spring)
    if spring_len2 > cap * cap:
        xi = xi * (cap / wp.sqrt(spring_len2))
        ft = xi * (-kt)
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
def history_contact(
    xi_old: wp.vec3,
    hist_id_next: wp.array[wp.int32],
    hist_xi_next: wp.array[wp.vec3],
    base: int,
    slots: int,
    used: int,
    partner: int,
    vrel: wp.vec3,
    n: wp.vec3,
    fn: float,
    kg: wp.vec2,
    mu: float,
    dt: float,
):
    """F_t of one contact whose spring was xi_old (zero for a new contact): advances the spring
    and stores it in slot `used` of the next step's slots (if there is room)."""
    ft, xi_new = history_friction(xi_old, vrel, n, fn, kg[0], kg[1], mu, dt)
    if used < slots:
        hist_id_next[base + used] = partner
        hist_xi_next[base + used] = xi_new
    return ft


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
def contact_kernel(law: str, friction: bool, walls: bool, slots: int = 0, rolling: bool = False, dense: bool = False,
                   tables: bool = False, periodic: tuple = ()):
    """The contact_forces kernel for one feature set (cached: one module per variant).

    dense: the grid also has a cell-start table over the device's window (a count per cell and
    an exclusive scan), so a row of three cells is two table reads instead of a search.
    tables: several materials: the constants come from the pair and wall tables (module doc);
    the scalar constants are then unused.
    periodic: the axes ("x", "y", "z") that wrap (grid.GridSpec.build): neighbour columns, rows
    and cells wrap and pair distances use the minimum image. A wrapped y row is searched afresh
    (rows are then out of key order); periodic z adds, per row, one run for the cell across the z
    faces; periodic x wraps the columns of one slab that holds them all (simulation.py).
    """
    wrap_x = "x" in periodic
    wrap_y = "y" in periodic
    wrap_z = "z" in periodic
    parts = 2 if wrap_z else 1  # runs per (x, y) row: the z window, and (wrap_z) the cell across the z faces
    # monitor slots (integrate.py imports this module, so not at the top)
    from .integrate import CROSSED, CROSSED_STEP, CROSSED_WALL, WALL_STEP, WALL_STEP_ID

    normal_law = hooke_normal if law == "hooke" else hertz_normal
    coefficients = hooke_coefficients if law == "hooke" else hertz_coefficients
    tangential_constants = hooke_tangential_constants if law == "hooke" else hertz_tangential_constants
    history = friction and slots > 0
    viscous = friction and slots == 0
    rolling = friction and rolling
    SlotIds = wp.types.vector(length=max(slots, 1), dtype=wp.int32)

    @wp.kernel(enable_backward=False, module="unique")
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
        hist_id: wp.array[wp.int32],
        hist_xi: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        hist_id_next: wp.array[wp.int32],
        hist_xi_next: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
    ):
        i = wp.tid()
        if i < bounds[0] or i >= bounds[1]:
            return
        live = bounds[2]
        xi_pos = x[i]
        vi = v[i]
        ri = radius[i]
        # the particle's own pair constants (tables: its material with itself)
        own_law = TableRow(stiffness, zeta, ln_e, modulus_pair, mu, shear_pair, mu_r, 0.0)
        mat_i = int(0)
        if wp.static(tables):
            mat_i = material[i]
            own_law = pair_table[mat_i * n_materials + mat_i]
            mi = sphere_mass(ri, densities[mat_i])
        else:
            mi = sphere_mass(ri, density)
        wi = wp.vec3()
        if wp.static(friction):
            wi = omega[i]
        fi = wp.vec3()
        ti = wp.vec3()
        max_overlap = float(0.0)
        # a partner of the same radius (every pair of a monodisperse bed): m*, R* and the law's
        # coefficients once per particle, not once per contact
        m_same = 0.5 * mi
        r_same = 0.5 * ri
        coef_same = coefficients(m_same, r_same, own_law[MODULUS], own_law[K_N], own_law[ZETA], own_law[LN_E], dt)
        ct_pair = tangential_constants(own_law[SHEAR], own_law[MODULUS], kt_ratio, own_law[ZETA])
        base = i * slots
        used = int(0)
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
            if cx >= 0 and cx < dims[0]:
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
                            row = ((cx - window_lo) * dims[1] + cy) * dims[2]
                            j = cell_start[row + za]
                            j_end = cell_start[row + zb + 1]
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
                                d = xi_pos - x[j]
                                if wp.static(wrap_x):
                                    d = wp.vec3(minimum_image(d[0], period[0]), d[1], d[2])
                                if wp.static(wrap_y):
                                    d = wp.vec3(d[0], minimum_image(d[1], period[1]), d[2])
                                if wp.static(wrap_z):
                                    d = wp.vec3(d[0], d[1], minimum_image(d[2], period[2]))
                                rj = radius[j]
                                rsum = ri + rj
                                dist2 = wp.dot(d, d)
                                if dist2 < rsum * rsum and dist2 > 0.0:
                                    dist = wp.sqrt(dist2)
                                    n = d / dist
                                    delta = rsum - dist
                                    m_eff = m_same
                                    r_eff = r_same
                                    coef = coef_same
                                    k_c = own_law[K_N]
                                    zeta_c = own_law[ZETA]
                                    mu_c = own_law[MU]
                                    mu_r_c = own_law[MU_R]
                                    ct_c = ct_pair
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
                                    vrel = vi - v[j]
                                    fk = normal_law(delta, wp.dot(vrel, n), coef, k_c, zeta_c)
                                    fi = fi + n * fk[0]
                                    if wp.static(friction):
                                        wj = omega[j]
                                        vrel = vrel - wp.cross(wi * ri + wj * rj, n)
                                        ft = wp.vec3()
                                        if wp.static(viscous):
                                            ft = coulomb_friction(vrel, n, fk[0], fk[2], mu_c, zeta_t)
                                        if wp.static(history):
                                            kg = tangential_spring(fk, ct_c)
                                            partner = pid[j]
                                            xi_old = wp.vec3()
                                            for k in range(slots):  # a constant bound: unrolled, own in registers
                                                if own[k] == partner:
                                                    xi_old = hist_xi[base + k]
                                            ft = history_contact(xi_old, hist_id_next, hist_xi_next, base, slots,
                                                                 used, partner, vrel, n, fk[0], kg, mu_c, dt)
                                            used += 1
                                        fi = fi + ft
                                        ti = ti + wp.cross(n * (-ri), ft)
                                        if wp.static(rolling):
                                            ti = ti + rolling_torque(wi - wj, fk[0], r_eff, mu_r_c)
                                    max_overlap = wp.max(max_overlap, delta / wp.min(ri, rj))
                            j += 1
        if wp.static(walls):
            step_r = wp.length(vi) * dt / ri
            reach = float(0.0)  # how far in front of a contact a step is checked: only when it is too long
            if step_r > WALL_STEP_LIMIT:
                reach = WALL_REACH_STEPS * step_r * ri
            for w in range(wall_point.shape[0]):
                plane_n = wall_normal[w]
                h = wp.dot(xi_pos - wall_point[w], plane_n)
                nw = plane_n
                delta = float(0.0)
                if h > 0.0 and h < ri + reach:
                    # nearest point of the (bounded) plane: its edges and corners act like rims
                    q = wp.min(wp.max(xi_pos - plane_n * h, wall_lo[w]), wall_hi[w])
                    gap = xi_pos - q
                    dist = wp.length(gap)
                    if dist < ri and dist > 0.0:
                        nw = gap / dist
                        delta = ri - dist
                    if reach > 0.0 and dist < ri + reach:  # too fast this close to a wall
                        wp.atomic_max(monitor, WALL_STEP, step_r)
                        wp.atomic_max(monitor, WALL_STEP_ID, float(pid[i]) + 1.0)
                elif h <= 0.0:
                    if crossed_plane(xi_pos, vi, dt, h, plane_n, wall_lo[w], wall_hi[w], CROSSING_TOLERANCE * ri):
                        delta = ri - h  # >= r: pushed back out, and the monitor stops the run
                        wp.atomic_max(monitor, CROSSED, float(pid[i]) + 1.0)
                        wp.atomic_max(monitor, CROSSED_WALL, float(w) + 1.0)
                        wp.atomic_max(monitor, CROSSED_STEP, wp.length(vi) * dt / ri)
                if delta > 0.0:
                    wall_law = TableRow(stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, 0.0)
                    if wp.static(tables):
                        wall_law = wall_table[mat_i * wall_point.shape[0] + w]
                    coef = coefficients(mi, ri, wall_law[MODULUS], wall_law[K_N], wall_law[ZETA], wall_law[LN_E], dt)
                    fk = normal_law(delta, wp.dot(vi, nw), coef, wall_law[K_N], wall_law[ZETA])
                    fi = fi + nw * fk[0]
                    if wp.static(friction):
                        vrel = vi - wp.cross(wi * ri, nw)
                        ft = wp.vec3()
                        if wp.static(viscous):
                            ft = coulomb_friction(vrel, nw, fk[0], fk[2], wall_law[MU], zeta_t)
                        if wp.static(history):
                            kg = tangential_spring(fk, tangential_constants(wall_law[SHEAR], wall_law[MODULUS], kt_ratio, wall_law[ZETA]))
                            xi_old = wp.vec3()
                            for k in range(slots):
                                if own[k] == -2 - w:
                                    xi_old = hist_xi[base + k]
                            ft = history_contact(xi_old, hist_id_next, hist_xi_next, base, slots,
                                                 used, -2 - w, vrel, nw, fk[0], kg, wall_law[MU], dt)
                            used += 1
                        fi = fi + ft
                        ti = ti + wp.cross(nw * (-ri), ft)
                        if wp.static(rolling):
                            ti = ti + rolling_torque(wi, fk[0], ri, wall_law[MU_R])
                    max_overlap = wp.max(max_overlap, delta / ri)
        f[i] = fi
        if wp.static(friction):
            torque[i] = ti
        if wp.static(history):
            for k in range(used, slots):
                hist_id_next[base + k] = -1
                hist_xi_next[base + k] = wp.vec3()
            if used > slots:
                wp.atomic_max(monitor, 3, float(used))
        # Read before the atomic: after the first few particles almost none need one.
        if max_overlap > monitor[1]:
            wp.atomic_max(monitor, 1, max_overlap)

    return contact_forces
