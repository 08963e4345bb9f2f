"""Material constants -> contact-law parameters and time-step limits.

Pure host-side arithmetic (no Warp): the kernels in contact.py receive the numbers computed
here, so every formula that turns E, nu, e, mu, k into a law lives in this one file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Laws this engine implements (material.model).
NORMAL_LAWS = ("hooke", "hertz")


def damping_ratio(restitution: float) -> float:
    """Viscous damping ratio zeta of a linear spring-dashpot that rebounds with restitution e.

    zeta = -ln e / sqrt(pi^2 + ln^2 e); zeta = 0 for e = 1.
    """
    if restitution >= 1.0:
        return 0.0
    ln_e = math.log(restitution)
    return -ln_e / math.sqrt(math.pi**2 + ln_e**2)


def effective_modulus(youngs_modulus: float, poisson_ratio: float, wall: bool = False) -> float:
    """E* of two identical spheres (1/E* = 2 (1 - nu^2) / E), or a sphere on a rigid wall."""
    factor = 1.0 if wall else 2.0
    return youngs_modulus / (factor * (1.0 - poisson_ratio**2))


def effective_shear_modulus(youngs_modulus: float, poisson_ratio: float, wall: bool = False) -> float:
    """Mindlin G* of two identical spheres (1/G* = 2 (2 - nu) / G), or a sphere on a rigid wall."""
    shear = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    return shear / ((1.0 if wall else 2.0) * (2.0 - poisson_ratio))


def sphere_mass(radius: float, density: float) -> float:
    return density * 4.0 / 3.0 * math.pi * radius**3


def hooke_stiffness_from_modulus(youngs_modulus: float, poisson_ratio: float, radius: float) -> float:
    """A linear k_n when none is given: the secant stiffness of the Hertz law between two spheres
    of this radius at an overlap of 1 % of the effective radius, F/delta = 4/3 E* sqrt(R* delta)."""
    r_eff = 0.5 * radius
    return 4.0 / 3.0 * effective_modulus(youngs_modulus, poisson_ratio) * math.sqrt(r_eff * 0.01 * r_eff)


def damped_limit_factor(zeta: float) -> float:
    """Stability limit of symplectic Euler on an oscillator of damping ratio zeta, in units of
    2 / w0: sqrt(1 + zeta^2) - zeta (1 undamped)."""
    return math.sqrt(1.0 + zeta * zeta) - zeta


def hooke_critical_dt(stiffness: float, effective_mass: float, restitution: float) -> float:
    """Stability limit of symplectic Euler on a damped linear oscillator: 2/w0 (sqrt(1+z^2) - z)."""
    w0 = math.sqrt(stiffness / effective_mass)
    return 2.0 / w0 * damped_limit_factor(damping_ratio(restitution))


def hooke_contact_time(stiffness: float, effective_mass: float, restitution: float) -> float:
    """Duration of a linear spring-dashpot contact, pi / w_d with w_d = w0 sqrt(1 - zeta^2)."""
    w0 = math.sqrt(stiffness / effective_mass)
    z = damping_ratio(restitution)
    return math.pi / (w0 * math.sqrt(1.0 - z * z))


def rayleigh_dt(radius: float, density: float, youngs_modulus: float, poisson_ratio: float) -> float:
    """Rayleigh-wave time step pi r sqrt(rho/G) / (0.1631 nu + 0.8766), the usual Hertz limit."""
    shear_modulus = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


@dataclass(frozen=True)
class ContactParameters:
    """The numbers the contact kernels need, identical on every device."""

    law: str  # "hooke" | "hertz"
    stiffness: float  # hooke: k_n [N/m]; unused for hertz
    damping_ratio: float  # hooke: zeta; hertz: -beta (both >= 0)
    log_restitution: float  # ln e (<= 0): hooke matches its discrete rebound to it
    modulus_pair: float  # hertz: E* between two particles [Pa]
    modulus_wall: float  # hertz: E* between a particle and a rigid wall [Pa]
    friction: float  # Coulomb mu
    friction_damping: float  # tangential regularisation, fraction of critical damping
    density: float
    slots: int = 0  # contact slots per particle when the tangential spring (history) is on
    shear_pair: float = 0.0  # hertz history: Mindlin G* particle-particle [Pa]
    shear_wall: float = 0.0  # hertz history: Mindlin G* particle-wall [Pa]
    tangential_ratio: float = 0.0  # hooke history: k_t / k_n
    rolling_friction: float = 0.0  # constant-torque rolling resistance mu_r

    @staticmethod
    def from_material(material, radius_min: float) -> "ContactParameters":
        """`material` is a scene.Material; radius_min sizes a derived hooke stiffness."""
        stiffness = 0.0
        if material.model == "hooke":
            stiffness = material.stiffness or hooke_stiffness_from_modulus(
                material.youngs_modulus, material.poisson_ratio, radius_min
            )
        modulus = material.youngs_modulus or 0.0
        return ContactParameters(
            law=material.model,
            stiffness=float(stiffness),
            damping_ratio=damping_ratio(material.restitution),
            log_restitution=math.log(material.restitution),
            modulus_pair=effective_modulus(modulus, material.poisson_ratio),
            modulus_wall=effective_modulus(modulus, material.poisson_ratio, wall=True),
            friction=float(material.friction),
            friction_damping=float(material.friction_damping),
            density=float(material.density),
            # history and rolling resistance exist only where friction can act
            slots=int(material.contact_slots) if material.tangential == "history" and material.friction > 0 else 0,
            shear_pair=effective_shear_modulus(modulus, material.poisson_ratio),
            shear_wall=effective_shear_modulus(modulus, material.poisson_ratio, wall=True),
            tangential_ratio=float(material.tangential_stiffness_ratio),
            rolling_friction=float(material.rolling_friction) if material.friction > 0 else 0.0,
        )


def tangential_dt_factor(material) -> float:
    """How much the tangential spring (history) shortens the stable step: 1 without history.

    A sticking contact's slip u (contact-point displacement, spin included) has the inertia
    m* / 3.5: each sphere's translation and spin both move the contact point, and
    1/m_i + 1/m_j + r_i^2/I_i + r_j^2/I_j = 3.5 / m* with I = 2/5 m r^2. So u oscillates at
    w_t = sqrt(3.5 k_t / m*) with damping ratio zeta_t = 3.5 g_t / (2 m* w_t), and one step of the
    slot update (xi += v_t dt, then the velocities) is the same symplectic-Euler map as the normal
    mode's, stable below 2 / w_t (sqrt(1 + zeta_t^2) - zeta_t). Relative to the normal mode
    (w_n, zeta_n) the limit shrinks by (w_n / w_t) f(zeta_t) / f(zeta_n), f = damped_limit_factor:
    - hooke: k_t = ratio k, g_t = 2 zeta sqrt(k_t m*): w_t / w_n = sqrt(3.5 ratio),
      zeta_n = zeta, zeta_t = sqrt(3.5) zeta.
    - hertz: k_t = 8 G* sqrt(R* delta) against the normal tangent stiffness S_n = 2 E* sqrt(R* delta),
      so k_t / S_n = 4 G*/E* = 2 (1 - nu) / (2 - nu) at every overlap (pairs and walls alike):
      w_t / w_n = sqrt(7 (1 - nu) / (2 - nu)) (1.53 at nu = 0.5 to 1.87 at nu = 0); the dashpots
      2 sqrt(5/6) zeta sqrt(S m*) give zeta_n = sqrt(5/6) zeta, zeta_t = sqrt(3.5 * 5/6) zeta.
      The Rayleigh step, which this engine uses as the Hertz normal limit, is shortened by the
      same factor: whatever overlap it is the normal limit for, the tangential mode at that
      overlap is faster by w_t / w_n.
    The factor is capped at 1 (a soft tangential spring never lengthens the normal limit).
    """
    if material.tangential != "history" or material.friction <= 0.0:
        return 1.0
    zeta = damping_ratio(material.restitution)
    if material.model == "hooke":
        frequency_ratio = math.sqrt(3.5 * material.tangential_stiffness_ratio)
        zeta_n = zeta
    else:
        nu = material.poisson_ratio
        frequency_ratio = math.sqrt(7.0 * (1.0 - nu) / (2.0 - nu))
        zeta_n = math.sqrt(5.0 / 6.0) * zeta
    zeta_t = math.sqrt(3.5) * zeta_n
    factor = damped_limit_factor(zeta_t) / (frequency_ratio * damped_limit_factor(zeta_n))
    return min(1.0, factor)


def critical_time_step(material, radius_min: float) -> float:
    """The time step this engine treats as its stability limit (dt_fraction = 1).

    hooke: the symplectic-Euler limit of the stiffest pair (two of the smallest particles,
    m* = m/2); hertz: the Rayleigh step of the smallest particle. With tangential history both
    are multiplied by tangential_dt_factor (the tangential-rotational mode of a sticking
    contact runs faster than the normal one: up to 1.87 x for hooke at ratio 1).
    """
    if material.model == "hooke":
        params = ContactParameters.from_material(material, radius_min)
        m_eff = 0.5 * sphere_mass(radius_min, material.density)
        normal = hooke_critical_dt(params.stiffness, m_eff, material.restitution)
    else:
        normal = rayleigh_dt(radius_min, material.density, material.youngs_modulus, material.poisson_ratio)
    return normal * tangential_dt_factor(material)
