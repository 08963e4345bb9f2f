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


def hooke_critical_dt(stiffness: float, effective_mass: float, restitution: float) -> float:
    """Stability limit of symplectic Euler on a damped linear oscillator: 2/w0 (sqrt(1+z^2) - z)."""
    w0 = math.sqrt(stiffness / effective_mass)
    z = damping_ratio(restitution)
    return 2.0 / w0 * (math.sqrt(1.0 + z * z) - z)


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


def critical_time_step(material, radius_min: float) -> float:
    """The time step this engine treats as its stability limit (dt_fraction = 1).

    hooke: the symplectic-Euler limit of the stiffest pair (two of the smallest particles,
    m* = m/2); hertz: the Rayleigh step of the smallest particle.
    """
    if material.model == "hooke":
        params = ContactParameters.from_material(material, radius_min)
        m_eff = 0.5 * sphere_mass(radius_min, material.density)
        return hooke_critical_dt(params.stiffness, m_eff, material.restitution)
    return rayleigh_dt(radius_min, material.density, material.youngs_modulus, material.poisson_ratio)
