"""Material constants -> contact-law parameters and time-step limits.

Pure host-side arithmetic (no Warp): the kernels in contact.py receive the numbers computed
here, so every formula that turns E, nu, e, mu, k into a law lives in this one file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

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
    def from_material(material, radius_min: float, rigid_walls: bool = True) -> "ContactParameters":
        """`material` is a scene.Material; radius_min sizes a derived hooke stiffness. rigid_walls
        False: the walls are of the same material (E*, G* of two equal half-spaces)."""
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
            modulus_wall=effective_modulus(modulus, material.poisson_ratio, wall=rigid_walls),
            friction=float(material.friction),
            friction_damping=float(material.friction_damping),
            density=float(material.density),
            # history and rolling resistance exist only where friction can act
            slots=int(material.contact_slots) if material.tangential == "history" and material.friction > 0 else 0,
            shear_pair=effective_shear_modulus(modulus, material.poisson_ratio),
            shear_wall=effective_shear_modulus(modulus, material.poisson_ratio, wall=rigid_walls),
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


# ---------------------------------------------------------------------------- several materials
#
# A scene with [[materials]] has one law (model, tangential law: [contact]) and per material a
# density, E, nu (hooke: k) and surface values e, mu, mu_r. A pair (i, j) of particle materials,
# or a particle of material i on a wall of material w, gets:
#   1/E* = (1 - nu_i^2)/E_i + (1 - nu_j^2)/E_j,  1/G* = (2 - nu_i)/G_i + (2 - nu_j)/G_j  (Hertz / Mindlin)
#   hooke k_ij = 2 k_i k_j / (k_i + k_j) (two springs k_i/2, k_j/2 in series: k_ii = k_i, and for
#     stiffnesses derived from E this is exactly the derived stiffness of E*_ij)
#   e, mu, mu_r: the [[contact.pairs]] entry's values, else the smaller of the two materials'
# A "rigid" wall (the default) has the particle material's own e, mu, mu_r and k, and E*, G* of a
# sphere on a rigid half-space (the single-[material] behaviour).
# Every mix returns its input exactly when the two materials agree, so a pair of identical
# materials has bit for bit the constants of one material.

RIGID = "rigid"  # the wall material that is no material: a rigid wall
#: columns of a pair / wall row of the device tables (ContactTables.rows)
ROW = ("stiffness", "damping_ratio", "log_restitution", "modulus", "friction", "shear", "rolling_friction")
ROW_WIDTH = 8  # padded: one 32-byte load per row


def mixed_modulus(a, b) -> float:
    """E* of a contact between materials a and b (1/E* = sum (1 - nu^2)/E); 0 without E."""
    if not a.youngs_modulus or not b.youngs_modulus:
        return 0.0
    if (a.youngs_modulus, a.poisson_ratio) == (b.youngs_modulus, b.poisson_ratio):
        return effective_modulus(a.youngs_modulus, a.poisson_ratio)
    return 1.0 / ((1.0 - a.poisson_ratio**2) / a.youngs_modulus + (1.0 - b.poisson_ratio**2) / b.youngs_modulus)


def mixed_shear_modulus(a, b) -> float:
    """Mindlin G* of a contact between materials a and b (1/G* = sum (2 - nu)/G); 0 without E."""
    if not a.youngs_modulus or not b.youngs_modulus:
        return 0.0
    if (a.youngs_modulus, a.poisson_ratio) == (b.youngs_modulus, b.poisson_ratio):
        return effective_shear_modulus(a.youngs_modulus, a.poisson_ratio)

    def compliance(m):
        return (2.0 - m.poisson_ratio) * 2.0 * (1.0 + m.poisson_ratio) / m.youngs_modulus

    return 1.0 / (compliance(a) + compliance(b))


def material_stiffness(material, radius_min: float) -> float:
    """hooke k_n of a material: its stiffness, or the one derived from E (ContactParameters)."""
    return float(material.stiffness or hooke_stiffness_from_modulus(
        material.youngs_modulus, material.poisson_ratio, radius_min))


def mixed_stiffness(k_a: float, k_b: float) -> float:
    return k_a if k_a == k_b else 2.0 * k_a * k_b / (k_a + k_b)


@dataclass(frozen=True)
class PairValues:
    """The constants of one contact pair (a particle pair or a particle on a wall)."""

    stiffness: float  # hooke k_n (0 for hertz)
    restitution: float
    modulus: float  # E*
    friction: float
    shear: float  # G*
    rolling_friction: float

    def row(self) -> tuple:
        """A device-table row (ROW order, padded to ROW_WIDTH)."""
        return (self.stiffness, damping_ratio(self.restitution), math.log(self.restitution), self.modulus,
                self.friction, self.shear, self.rolling_friction, 0.0)


def pair_values(law: str, a, b, radius_min: float, surface=None) -> PairValues:
    """Constants of a contact between materials a and b (b = RIGID: a rigid wall). `surface` is
    the explicit (restitution, friction, rolling_friction) of the pair, None where not given."""
    e, mu, mu_r = surface or (None, None, None)
    if b == RIGID:
        return PairValues(
            stiffness=material_stiffness(a, radius_min) if law == "hooke" else 0.0,
            restitution=a.restitution if e is None else e,
            modulus=effective_modulus(a.youngs_modulus or 0.0, a.poisson_ratio, wall=True),
            friction=a.friction if mu is None else mu,
            shear=effective_shear_modulus(a.youngs_modulus or 0.0, a.poisson_ratio, wall=True),
            rolling_friction=a.rolling_friction if mu_r is None else mu_r,
        )
    k = mixed_stiffness(material_stiffness(a, radius_min), material_stiffness(b, radius_min)) if law == "hooke" else 0.0
    return PairValues(
        stiffness=k,
        restitution=min(a.restitution, b.restitution) if e is None else e,
        modulus=mixed_modulus(a, b),
        friction=min(a.friction, b.friction) if mu is None else mu,
        shear=mixed_shear_modulus(a, b),
        rolling_friction=min(a.rolling_friction, b.rolling_friction) if mu_r is None else mu_r,
    )


@dataclass(frozen=True)
class ContactTables:
    """Per-pair constants of a scene with several materials, as the device tables hold them:
    `pairs[i * n + j]` for particle materials (i, j), `walls[i * n_walls + w]` for a particle
    of material i on wall w (walls in Model.walls order), `density[i]`."""

    names: tuple
    density: tuple
    pairs: tuple  # PairValues, n * n
    walls: tuple  # PairValues, n * n_walls

    @staticmethod
    def build(law: str, materials: tuple, names: tuple, wall_materials: tuple, surfaces: dict,
              radius_min: float) -> "ContactTables":
        """materials / names: the scene's (resolved) materials; wall_materials: a name or RIGID per
        wall; surfaces: {(name_a, name_b): (e, mu, mu_r)} for explicit pairs (either order)."""
        by_name = dict(zip(names, materials))

        def surface(a, b):
            return surfaces.get((a, b)) or surfaces.get((b, a))

        pairs = tuple(pair_values(law, by_name[a], by_name[b], radius_min, surface(a, b)) for a in names for b in names)
        walls = tuple(pair_values(law, by_name[a], RIGID if w == RIGID else by_name[w], radius_min,
                                  None if w == RIGID else surface(a, w))
                      for a in names for w in wall_materials)
        return ContactTables(tuple(names), tuple(float(m.density) for m in materials), pairs, walls)

    @property
    def n(self) -> int:
        return len(self.names)

    def pair(self, a: str, b: str) -> PairValues:
        return self.pairs[self.names.index(a) * self.n + self.names.index(b)]

    def wall(self, a: str, w: int) -> PairValues:
        return self.walls[self.names.index(a) * (len(self.walls) // self.n) + w]

    @property
    def friction(self) -> float:
        """The largest mu of any pair or wall (> 0: the kernels simulate spin and friction)."""
        return max(p.friction for p in self.pairs + self.walls)

    @property
    def rolling_friction(self) -> float:
        return max(p.rolling_friction for p in self.pairs + self.walls)

    def rows(self, which: str):
        """The float32 device table (rows of ROW_WIDTH) of "pairs" or "walls" (one zero row if empty)."""
        values = getattr(self, which)
        return np.array([p.row() for p in values] or [(0.0,) * ROW_WIDTH], np.float64).astype(np.float32)


def critical_time_step_tables(material, materials: dict, tables: ContactTables, used: tuple, wall_count: int,
                              radius_min: float) -> float:
    """critical_time_step over every pair of the particle materials in `used` (names) and every
    wall: hooke the symplectic-Euler limit of two of the smallest spheres of materials i, j
    (m* = m_i m_j / (m_i + m_j)) and of one on a wall (m* = m_i); hertz the Rayleigh step of the
    smallest sphere of each used material. Each is multiplied by the tangential factor of its
    pair's restitution and friction (`material` gives the model-wide law keys; materials maps a
    name to its resolved material)."""
    limits = []
    for a in used:
        i = tables.names.index(a)
        mat_a = materials[a]
        m_a = sphere_mass(radius_min, mat_a.density)
        contacts = [(tables.pairs[i * tables.n + tables.names.index(b)], b) for b in used]
        contacts += [(tables.walls[i * wall_count + w], None) for w in range(wall_count)]
        for p, b in contacts:
            if material.model == "hooke":
                m_b = m_a if b is None else sphere_mass(radius_min, materials[b].density)
                m_eff = m_a if b is None else (0.5 * m_a if m_b == m_a else m_a * m_b / (m_a + m_b))
                normal = hooke_critical_dt(p.stiffness, m_eff, p.restitution)
            else:
                normal = rayleigh_dt(radius_min, mat_a.density, mat_a.youngs_modulus, mat_a.poisson_ratio)
            pair = dataclasses.replace(material, restitution=p.restitution, friction=p.friction,
                                       poisson_ratio=mat_a.poisson_ratio)
            limits.append(normal * tangential_dt_factor(pair))
    return min(limits)
