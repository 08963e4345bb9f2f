"""NumPy reference of one hertz contact step, written from contact.py's module doc (float64,
its own RK4): the Tsuji dashpot on the centred velocity, and the first and last step of a contact
on the continuous law, entered at |v_n| / K and left at K x its exit speed. Tests compare the
engine's float32 forces with it."""

import math

ENTRY_LAG = 0.05
STEPS_MIN = 5.0  # an elastic contact at the entry speed must last this many steps for the end steps
RESTITUTION_MIN = 0.15  # and e must be at least this (and below 1)
LEAD_MARGIN = 1.002  # K = this x the mean speed over a contact's last step / its exit speed


def _rate(d, u, k, g, m):
    d = max(d, 0.0)
    return -(k * d**1.5 + g * d**0.25 * u) / m


def _advance(d, u, span, k, g, m, n=4):
    """RK4 of (delta, rate) over span in n steps."""
    h = span / n
    for _ in range(n):
        a1 = _rate(d, u, k, g, m)
        u2 = u + h / 2 * a1
        a2 = _rate(d + h / 2 * u, u2, k, g, m)
        u3 = u + h / 2 * a2
        a3 = _rate(d + h / 2 * u2, u3, k, g, m)
        u4 = u + h * a3
        a4 = _rate(d + h * u3, u4, k, g, m)
        d, u = d + h / 6 * (u + 2 * u2 + 2 * u3 + u4), u + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    return d, u


def _speed_at(s0, s1, u, n, k, g, m):
    """du/ds along s = delta^(1/4): -4 s^3 (k s^6 + g s u) / (m u)."""
    def f(s, u):
        return -4 * s**3 * (k * s**6 + g * s * u) / (m * u)
    h = (s1 - s0) / n
    s = s0
    for _ in range(n):
        k1 = f(s, u)
        k2 = f(s + h / 2, u + h / 2 * k1)
        k3 = f(s + h / 2, u + h / 2 * k2)
        k4 = f(s + h, u + h * k3)
        u, s = u + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), s + h
    return u


def _lead(w, dt, k, g, m):
    """K of the contact leaving at w: back from zero overlap in s, (speed, time) by RK4 (2 steps),
    two secant passes towards a span of dt."""
    def f(s, y):
        u, _ = y
        return (-4 * s**3 * (k * s**6 - g * s * u) / (m * u), 4 * s**3 / u)  # u: the separating speed
    s_end = (w * dt) ** 0.25
    for _ in range(2):
        h = s_end / 2
        s, y = 0.0, (w, 0.0)
        for _ in range(2):
            k1 = f(s, y)
            k2 = f(s + h / 2, tuple(a + h / 2 * b for a, b in zip(y, k1)))
            k3 = f(s + h / 2, tuple(a + h / 2 * b for a, b in zip(y, k2)))
            k4 = f(s + h, tuple(a + h * b for a, b in zip(y, k3)))
            y = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))
            s += h
        ratio = s_end**4 / (w * y[1])
        s_end *= (dt / y[1]) ** 0.25
    return max(1.0, LEAD_MARGIN * ratio)


def _resolved(speed, dt, k, m):
    return 2.9432 * (1.25 * m * speed**2 / k) ** 0.4 >= STEPS_MIN * speed * dt


def hertz_step_force(delta, vn, m, r_eff, e_star, e, dt):
    """F_n (positive: repulsive) of a hertz contact at overlap delta > 0 with normal velocity vn
    (the velocity over the last step; < 0 approaching)."""
    lg = math.log(e)
    zeta = -lg / math.hypot(math.pi, lg)
    c0 = 2 * e_star * math.sqrt(r_eff)
    k = 2 / 3 * c0
    g = 2 * math.sqrt(5 / 6) * zeta * math.sqrt(c0 * m)
    spring = k * delta**1.5
    dashpot = g * delta**0.25
    half = dt / (2 * m)
    v_c = (vn + spring * half) / (1 + dashpot * half)
    fn = spring - dashpot * v_c
    ends = RESTITUTION_MIN <= e < 1  # no end steps without a dashpot, or with a very strong one
    if ends and vn < 0 and delta <= -vn * dt * (1 + ENTRY_LAG) and _resolved(-vn, dt, k, m):
        if delta <= -vn * dt * ENTRY_LAG:
            return 0.0
        lead = 1.0
        for _ in range(2):
            lead = _lead(-e * vn / lead, dt, k, g, m)
        u_now = _speed_at(0.0, delta**0.25, -vn / lead, 8, k, g, m)
        ahead, _ = _advance(delta, u_now, dt, k, g, m)
        return m * (-vn - (ahead - delta) / dt) / dt
    if ends and vn > 0 and delta <= (vn + fn * dt / m) * dt and _resolved(vn / e, dt, k, m):
        last = delta + vn * dt
        u = -v_c
        for _ in range(2):
            u += (_advance(delta, u, -dt, k, g, m)[0] - last) / (dt * (1 + dashpot * half))
        ahead, _ = _advance(delta, u, dt, k, g, m)
        if u < 0 and ahead <= 0:
            w = -_speed_at(delta**0.25, 0.0, u, 4, k, g, m)
            return m * (_lead(w, dt, k, g, m) * w - vn) / dt
        if u < 0:
            return m * (-vn - (ahead - delta) / dt) / dt
    return fn
