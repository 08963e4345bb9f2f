"""Scene files: TOML (or a dict) -> a validated, immutable `Scene`.

Everything a run needs is checked here, before any Warp kernel starts, so that a bad scene
fails with one readable `SceneError` ("scenes/x.toml: material.restitution = 1.5: must be a
number in (0, 1]") rather than a traceback or a simulation that explodes a million steps in.
Values that derive from others (dt, a lattice's default spacing) stay derived: they are left
out of `to_dict` / `to_toml`, so overriding an input re-derives them.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
import numbers
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from dem_warp import generate
from dem_warp.lifecycle import region_box
from dem_warp.materials import NORMAL_LAWS, RIGID, ContactTables, critical_time_step, critical_time_step_tables

__all__ = [
    "DeviceSpec",
    "DomainSpec",
    "ContactSpec",
    "Material",
    "MaterialSpec",
    "OutputSpec",
    "PairSpec",
    "ParticleBlock",
    "Plane",
    "Scene",
    "SceneError",
    "SimulationSpec",
    "apply_overrides",
    "load_scene",
    "reference",
]

INTEGRATORS = ("symplectic_euler",)
WALLS = ("x-", "x+", "y-", "y+", "z-", "z+")
BLOCK_KINDS = ("lattice", "random", "list")
DISTRIBUTIONS = ("uniform", "normal", "lognormal", "discrete")
FRACTIONS_OF = ("number", "mass")
DEVICE_KINDS = ("auto", "cpu", "cuda")
TANGENTIAL_LAWS = ("viscous", "history")
SELECTIONS = ("grid", "prefix")
NEIGHBOR_LISTS = ("every_step", "skin")
SPLIT_AXES = ("x",)
INSERTION_KINDS = ("box", "cylinder")
OUTLET_KINDS = ("face", "box", "cylinder")

#: Relative slack of geometric comparisons, so that exactly touching spheres or a lattice
#: that exactly fills its box are not rejected for a rounding error.
_TOL = 1e-9

_MISSING = object()  # a key that is absent and has no default


class SceneError(ValueError):
    """A scene that cannot run; the message names source, key path, value and what is allowed,
    and where the value came from when not from the file (origin: "--set", "--devices 2")."""

    def __init__(self, source: str, key: str, value, problem: str, origin: str | None = None):
        self.source, self.key, self.problem, self.origin = source, key, problem, origin
        self.value = None if value is _MISSING else value
        self._raw = value
        where = key if value is _MISSING else f"{key} = {_show(value)}"
        where += f" (from {origin})" if origin else ""
        super().__init__(f"{source}: {where}: {problem}" if key else f"{source}: {problem}")


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class SimulationSpec:
    dt: float | None = None  # None: dt_fraction * critical time step
    dt_fraction: float = 0.1
    steps: int | None = 1000  # exactly one of steps / duration is set
    duration: float | None = None
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    output_every: int = 100
    force_dt: bool = False
    max_overlap: float = 0.25
    integrator: str = "symplectic_euler"


@dataclass(frozen=True)
class Plane:
    """A wall plane; with lower / upper it acts only where the contact point lies in that box
    (None: unbounded), e.g. the two halves of a hopper floor around an orifice."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]  # unit length
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    material: str | None = None  # None: domain.wall_material
    velocity: tuple[float, float, float] | None = None  # None: at rest
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vibration, with frequency
    frequency: float = 0.0
    load_point: tuple[float, float, float] | None = None  # None: the plane's point


@dataclass(frozen=True)
class DomainSpec:
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    walls: tuple[str, ...] = ()
    planes: tuple[Plane, ...] = ()
    wall_material: str | dict | None = None  # a name for every box face, or {face: name}; None: rigid
    periodic: tuple[str, ...] = ()  # axes ("x", "y", "z") that wrap around
    meshes: tuple = ()  # mesh.MeshSpec: triangle-mesh walls


@dataclass(frozen=True)
class Material:
    """The attributes `dem_warp.materials` reads; youngs_modulus is None only for a hooke law
    with an explicit stiffness."""

    model: str
    density: float
    youngs_modulus: float | None = None
    poisson_ratio: float = 0.3
    restitution: float = 0.5
    friction: float = 0.0
    friction_damping: float = 0.2
    stiffness: float | None = None
    tangential: str = "viscous"  # "viscous" (history-free) | "history" (tangential spring per contact)
    contact_slots: int = 12  # history: contacts remembered per particle
    tangential_stiffness_ratio: float = 2.0 / 7.0  # history with hooke: k_t / k_n
    rolling_friction: float = 0.0  # constant-torque rolling resistance coefficient mu_r


@dataclass(frozen=True)
class MaterialSpec:
    """One [[materials]] entry: the per-material values (the law is [contact]'s)."""

    name: str
    density: float
    youngs_modulus: float | None = None
    poisson_ratio: float = 0.3
    restitution: float = 0.5
    friction: float = 0.0
    rolling_friction: float = 0.0
    stiffness: float | None = None


@dataclass(frozen=True)
class PairSpec:
    """One [[contact.pairs]] entry: explicit surface values of a pair of materials (None: mixed)."""

    materials: tuple[str, str]
    restitution: float | None = None
    friction: float | None = None
    rolling_friction: float | None = None


@dataclass(frozen=True)
class ContactSpec:
    """[contact]: the model-wide law of a scene with [[materials]]."""

    model: str
    tangential: str = "viscous"
    friction_damping: float = 0.2
    contact_slots: int = 12
    tangential_stiffness_ratio: float = 2.0 / 7.0
    pairs: tuple[PairSpec, ...] = ()


@dataclass(frozen=True)
class SizeDistribution:
    """A block's [particles.size] table: how radii are drawn (`dem_warp.generate.sample_radii`);
    keys its distribution does not use are None."""

    distribution: str  # one of DISTRIBUTIONS
    r_min: float | None = None  # uniform, normal, lognormal: the range, r_min < r_max
    r_max: float | None = None
    mean: float | None = None  # normal, lognormal: of the radius, before truncation to the range
    std: float | None = None
    radii: tuple[float, ...] | None = None  # discrete: distinct radii
    fractions: tuple[float, ...] | None = None  # discrete: one per radius, >= 0, summing to 1
    fraction_of: str | None = None  # discrete: "number" or "mass"


@dataclass(frozen=True)
class ParticleBlock:
    """One [[particles]] block; keys a kind does not use are None."""

    kind: str
    radius: float | tuple[float, ...] | None  # a tuple only for kind "list"; None when size is given
    size: SizeDistribution | None = None  # lattice, random: radii drawn from a distribution
    packing_fraction: float | None = None  # random: instead of count
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    count: int | tuple[int, int, int] | None = None
    spacing: float | None = None  # lattice; None: the default centre_spacing
    jitter: float | None = None
    velocity: tuple[float, float, float] | None = None
    seed: int | None = None
    positions: tuple[tuple[float, float, float], ...] | None = None
    velocities: tuple[tuple[float, float, float], ...] | None = None
    material: str | None = None  # None: the first material

    @property
    def largest_radius(self) -> float:
        """The fixed radius, or the largest its size distribution can give."""
        return generate.radius_bounds(self.size if self.size is not None else self.radius)[1]

    @property
    def centre_spacing(self) -> float:
        """Lattice pitch: spacing, or by default the closest packing that jitter cannot overlap,
        2 * largest radius * (1 + jitter)."""
        return self.spacing if self.spacing is not None else 2.0 * self.largest_radius * (1.0 + self.jitter)


@dataclass(frozen=True)
class DeviceSpec:
    count: int = 1
    kind: str = "auto"  # "auto": CUDA when Warp finds a CUDA device, else the CPU
    selection: str = "grid"
    split_axis: str = "x"
    rebalance_every: int = 0
    strict_courant: bool = False
    courant_guard: bool = True


@dataclass(frozen=True)
class NeighborSpec:
    list: str = "skin"  # contact candidates rebuilt when needed (dem_warp/neighbour.py); "every_step": the baseline
    skin: float = 0.1  # fraction of the largest diameter
    newton: bool | str = "auto"  # each listed pair evaluated once (dem_warp/half_list.py); false: by both rows


@dataclass(frozen=True)
class OutputSpec:
    dir: str | None = None  # None: runs/<scene file stem>
    checkpoint_every: int = 0  # frames between checkpoints; 0: at the end only
    overwrite: bool = False  # replace an existing run folder instead of refusing
    author: str | None = None  # H5MD author name; None: $DEM_WARP_AUTHOR or "unknown"


@dataclass(frozen=True)
class InsertionSpec:
    """One [[insertions]] region: particles added during the run (dem_warp.lifecycle). The region
    is an axis-aligned box (lower, upper) or cylinder (center, axis, cylinder_radius, height:
    centred on center along axis); keys its kind does not use are None."""

    kind: str  # "box" | "cylinder"
    radius: float | None  # None when size is given
    size: SizeDistribution | None = None
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    center: tuple[float, float, float] | None = None
    axis: str | None = None
    cylinder_radius: float | None = None
    height: float | None = None
    rate: float | None = None  # particles per second; exactly one of rate / mass_rate
    mass_rate: float | None = None  # kg per second
    total: int | None = None  # None: no cap on the count
    start: float = 0.0
    end: float | None = None  # None: until the run ends
    interval: float = 0.01
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_max: tuple[float, float, float] | None = None  # per component uniform in [velocity, velocity_max]
    seed: int = 0
    material: str | None = None  # None: the first material

    @property
    def radius_range(self) -> tuple[float, float]:
        """(smallest, largest) radius it inserts."""
        return generate.radius_bounds(self.size if self.size is not None else self.radius)


@dataclass(frozen=True)
class OutletSpec:
    """One [[outlets]] entry: particles whose centre passes the domain face (kind "face") or
    enters the box / cylinder region (keys as InsertionSpec's) are removed."""

    kind: str  # "face" | "box" | "cylinder"
    name: str
    face: str | None = None
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    center: tuple[float, float, float] | None = None
    axis: str | None = None
    cylinder_radius: float | None = None
    height: float | None = None


_SECTIONS = ("simulation", "domain", "material", "materials", "contact", "particles", "devices", "neighbor", "output",
             "insertions",
             "outlets")
_OPTIONAL_SECTIONS = ("simulation", "devices", "neighbor", "output")


@dataclass(frozen=True)
class Key:
    """One scene key. The section readers validate it with these bounds and choices, and
    `reference()` (docs/scene-reference.md, `dem-warp keys`) is written from the same entry, so
    a key the validator accepts cannot go undocumented."""

    name: str
    type: str  # number | integer | vector | choice | boolean | string | other (see `allowed`)
    meaning: str
    example: str  # TOML text of a valid value
    default: object = _MISSING  # _MISSING: required; None: absent unless given
    unit: str = ""
    bounds: Mapping = field(default_factory=dict)  # gt / ge / lt / le, as the readers take them
    choices: tuple = ()
    allowed: str = ""  # for type "other": what the reader accepts
    default_text: str = ""  # what an absent key means, where that is not a plain value
    kinds: tuple = ()  # [[particles]] only: the block kinds that use the key

    def allowed_text(self) -> str:
        if self.type == "other":
            return self.allowed
        if self.type in ("number", "integer"):
            text = f"a{'n' if self.type == 'integer' else ''} {self.type}" + _bounds_text(**self.bounds)
        else:
            text = {"vector": "a list of 3 numbers", "choice": f"one of {', '.join(map(repr, self.choices))}",
                    "boolean": "true or false", "string": "a string"}[self.type]
        return f"{text} ({self.allowed})" if self.allowed else text

    def default_shown(self) -> str:
        if self.default_text:
            return self.default_text
        if self.default is _MISSING:
            return "required"
        return "absent" if self.default is None else _show(self.default)


def _region_keys(kinds: tuple) -> tuple:
    """The keys of a box or cylinder region (insertions, outlets)."""
    box = tuple(k for k in kinds if k == "box")
    cyl = tuple(k for k in kinds if k == "cylinder")
    return (
        Key("lower", "vector", "Lower corner of the box.", "lower = [0.0, 0.0, 0.1]", unit="m", kinds=box),
        Key("upper", "vector", "Upper corner of the box, > lower on every axis.", "upper = [0.1, 0.1, 0.15]",
            unit="m", kinds=box),
        Key("center", "vector", "Centre of the cylinder (middle of its axis).", "center = [0.05, 0.05, 0.12]",
            unit="m", kinds=cyl),
        Key("axis", "choice", "Axis of the cylinder.", 'axis = "z"', choices=("x", "y", "z"), kinds=cyl),
        Key("cylinder_radius", "number", "Radius of the cylinder.", "cylinder_radius = 0.02", unit="m",
            bounds={"gt": 0}, kinds=cyl),
        Key("height", "number", "Length of the cylinder along its axis.", "height = 0.03", unit="m",
            bounds={"gt": 0}, kinds=cyl),
    )


#: [material]'s keys; [[materials]] takes the per-material ones, [contact] the model-wide law
_MATERIAL_KEYS = {k.name: k for k in (
    Key("model", "choice", "Normal contact law: hooke (linear spring-dashpot) or hertz (Hertz spring, "
        "Tsuji dashpot).", 'model = "hertz"', choices=NORMAL_LAWS),
    Key("density", "number", "Particle density.", "density = 2500.0", unit="kg/m^3", bounds={"gt": 0}),
    Key("youngs_modulus", "number", "Young's modulus E (hertz: sets the spring; hooke without stiffness: "
        "k is the Hertz secant stiffness at 1 % overlap).", "youngs_modulus = 1.0e7", None, "Pa",
        {"gt": 0}, default_text="required for hertz, and for hooke without stiffness"),
    Key("poisson_ratio", "number", "Poisson's ratio nu (E* = E / (2 (1 - nu^2)) between two spheres).",
        "poisson_ratio = 0.25", 0.3, "", {"gt": -1, "lt": 0.5}),
    Key("restitution", "number", "Coefficient of restitution e of a normal impact (sets the dashpot).",
        "restitution = 0.5", 0.5, "", {"gt": 0, "le": 1}),
    Key("friction", "number", "Coulomb friction coefficient mu (0: frictionless, no spin).", "friction = 0.4",
        0.0, "", {"ge": 0}),
    Key("friction_damping", "number", "Viscous tangential law: the tangential damping zeta_t as a fraction "
        "of critical damping, F_t = -min(2 zeta_t sqrt(k m*) |v_t|, mu |F_n|) (larger: slower creep).", "friction_damping = 0.2",
        0.2, "", {"gt": 0}),
    Key("stiffness", "number", "hooke only: the normal spring constant k_n.", "stiffness = 5.0e3", None,
        "N/m", {"gt": 0}, default_text="derived from youngs_modulus"),
    Key("tangential", "choice", "Tangential law when friction > 0: viscous (history-free regularised "
        "Coulomb) or history (a tangential spring per contact: sticks, holds piles).",
        'tangential = "history"', "viscous", choices=("viscous", "history")),
    Key("contact_slots", "integer", "history: contacts remembered per particle; a particle with more "
        "contacts stops the run.", "contact_slots = 16", 12, "", {"ge": 1, "le": 64}),
    Key("tangential_stiffness_ratio", "number", "history with hooke: k_t / k_n.",
        "tangential_stiffness_ratio = 0.4", 2.0 / 7.0, "", {"gt": 0, "le": 1}, default_text="2/7 = 0.2857"),
    Key("rolling_friction", "number", "Constant-torque rolling resistance mu_r (torque mu_r R* |F_n| "
        "against the relative spin; needs friction > 0).", "rolling_friction = 0.05", 0.0, "", {"ge": 0}),
)}
PER_MATERIAL = ("density", "youngs_modulus", "poisson_ratio", "restitution", "friction", "rolling_friction", "stiffness")
MODEL_WIDE = ("model", "tangential", "friction_damping", "contact_slots", "tangential_stiffness_ratio")


SCHEMA: dict[str, tuple[Key, ...]] = {
    "simulation": (
        Key("dt", "number", "Time step. Give dt or dt_fraction (dt wins when both are given).", "dt = 1.0e-5",
            None, "s", {"gt": 0}, default_text="dt_fraction x the critical time step"),
        Key("dt_fraction", "number", "Time step as a fraction of the critical time step of the stiffest contact "
            "(hooke: the symplectic-Euler limit of two of the smallest spheres; hertz: the Rayleigh step of the "
            "smallest sphere; with tangential history, times the tangential spring's factor "
            "materials.tangential_dt_factor). Above 1 the validator refuses unless force_dt = true.", "dt_fraction = 0.1",
            0.1, "", {"gt": 0}),
        Key("steps", "integer", "Steps to run. Give steps or duration, not both.", "steps = 20000",
            1000, "", {"ge": 0}, default_text="1000 when duration is absent"),
        Key("duration", "number", "Simulated time to run: steps = ceil(duration / dt).", "duration = 0.5",
            None, "s", {"gt": 0}),
        Key("gravity", "vector", "Gravitational acceleration.", "gravity = [0.0, 0.0, -9.81]",
            (0.0, 0.0, 0.0), "m/s^2"),
        Key("output_every", "integer", "Steps between trajectory frames (frame 0 and the last step are always "
            "written).", "output_every = 500", 100, "", {"ge": 1}),
        Key("force_dt", "boolean", "Run with a dt above the critical time step (for stability studies).",
            "force_dt = true", False),
        Key("max_overlap", "number", "Stop the run when an overlap exceeds this fraction of the smaller radius "
            "(contacts too soft or dt too large).", "max_overlap = 0.1", 0.25, "of a radius", {"gt": 0, "le": 1}),
        Key("integrator", "choice", "Time integration: symplectic Euler (leapfrog), second order in position.",
            'integrator = "symplectic_euler"', "symplectic_euler", choices=INTEGRATORS),
    ),
    "domain": (
        Key("lower", "vector", "Lower corner of the simulation box; every sphere must lie inside the box.",
            "lower = [0.0, 0.0, 0.0]", unit="m"),
        Key("upper", "vector", "Upper corner of the box, > lower on every axis.", "upper = [0.4, 0.03, 0.2]",
            unit="m"),
        Key("walls", "other", "Box faces that are walls (same contact law as particle pairs, rigid); the other "
            "faces are open.", 'walls = ["x-", "x+", "z-"]', (), allowed="a list of distinct names from "
            + ", ".join(map(repr, WALLS))),
        Key("planes", "other", "Extra wall planes, each a table of the keys in [domain.planes] below.",
            "planes = [{point = [0.0, 0.0, 0.0], normal = [0.0, 0.0, 1.0]}]", (),
            allowed="an array of tables (point, normal, lower, upper, material)"),
        Key("wall_material", "other", "Material of the box faces in walls (and the default of the planes): a "
            "[[materials]] name, or \"rigid\" (a rigid wall with each sphere's own surface values: the single "
            "[material] behaviour); or a table giving it per face.", 'wall_material = "steel"', None,
            allowed='a material name or "rigid", or a table {face = name}', default_text='"rigid"'),
        Key("periodic", "other", "Axes that wrap around: a sphere leaving through one face re-enters through the "
            "opposite one, and contacts across the faces use the minimum image. Neither face of a periodic axis "
            "may be a wall or an outlet face, and its length must span at least 3 voxels (3 largest diameters, times 1 + skin with the candidate list). "
            "Periodic x (the slab axis) on several devices closes the slabs into a ring: the first and the "
            "last slab exchange across the wrap.", 'periodic = ["y", "z"]', (),
            allowed="a list of distinct names from 'x', 'y', 'z'"),
        Key("meshes", "other", "Triangle-mesh walls read from STL (binary or ASCII) or OBJ files, each a table of "
            "the keys in [domain.meshes] below (`[[domain.meshes]]`).", 'meshes = [{file = "meshes/plate.stl"}]',
            (), allowed="an array of tables (file, name, scale, rotate, translate, material, motion keys)"),
    ),
    "domain.meshes": (
        Key("file", "string", "The mesh file: binary or ASCII STL, or OBJ (read with trimesh; shared vertices are "
            "merged). A relative path is relative to the scene file's folder (a run folder's scene.toml names its "
            "copies in meshes/).", 'file = "meshes/plate.stl"'),
        Key("name", "string", "Names the mesh's load observables (mesh_<name>_force, mesh_<name>_torque).",
            'name = "floor"', None, default_text='"mesh<index>"', allowed="letters, digits and _, unique"),
        Key("scale", "number", "Factor on the file's coordinates (a CAD file in mm: 0.001); applied first.",
            "scale = 0.5", 1.0, "", {"gt": 0}),
        Key("rotate", "vector", "Rotation applied after scale, about the file's origin, as a rotation vector: its "
            "direction is the axis and its length the angle in degrees (right hand).", "rotate = [90.0, 0.0, 0.0]",
            (0.0, 0.0, 0.0), "deg"),
        Key("translate", "vector", "Shift applied last.", "translate = [0.1, 0.0, 0.05]", (0.0, 0.0, 0.0), "m"),
        Key("material", "string", "The mesh's material: a [[materials]] name, or \"rigid\".", 'material = "steel"',
            None, default_text="domain.wall_material"),
        Key("velocity", "vector", "Motion: constant translation velocity of the whole mesh.", "velocity = [0.0, 0.0, 0.1]",
            (0.0, 0.0, 0.0), "m/s"),
        Key("point", "vector", "A point of the rotation axis (placed, at t = 0), moving with the translation; the "
            "mesh's torque observable is about it.", "point = [0.0, 0.05, 0.05]", None, "m",
            default_text="centre of the placed mesh's bounding box"),
        Key("axis", "vector", "Direction of the rotation axis.", "axis = [0.0, 1.0, 0.0]", (0.0, 0.0, 1.0),
            allowed="non-zero"),
        Key("angular_velocity", "number", "Motion: rotation rate about axis through point (right hand).",
            "angular_velocity = 3.14", 0.0, "rad/s"),
        Key("ramp", "number", "Time over which the rotation rate rises linearly from 0 to angular_velocity.",
            "ramp = 0.2", 0.0, "s", {"ge": 0}),
        Key("amplitude", "vector", "Motion: sinusoidal vibration s = amplitude sin(2 pi frequency t) (a vector: its "
            "direction is that of the vibration).", "amplitude = [0.0, 0.0, 0.001]", (0.0, 0.0, 0.0), "m"),
        Key("frequency", "number", "Frequency of the vibration.", "frequency = 50.0", 0.0, "Hz", {"ge": 0}),
    ),
    "domain.planes": (
        Key("point", "vector", "A point on the plane.", "point = [0.0, 0.0, 0.0]", unit="m"),
        Key("normal", "vector", "Normal pointing to the side where particles are (normalised when read).",
            "normal = [0.0, 0.0, 1.0]", allowed="non-zero"),
        Key("lower", "vector", "With upper: the plane acts only where the contact point lies in this box "
            "(its edges act as rims).", "lower = [0.0125, -1.0, -1.0]", None, "m", default_text="unbounded"),
        Key("upper", "vector", "Upper corner of that box, >= lower on every axis.", "upper = [-0.0125, 1.0, 1.0]",
            None, "m", default_text="unbounded"),
        Key("material", "string", "The plane's material: a [[materials]] name, or \"rigid\".", 'material = "steel"',
            None, default_text="domain.wall_material"),
        Key("velocity", "vector", "The plane moves at this constant velocity (its bounds move with it); the "
            "surface velocity enters every contact's relative velocity, so a plane moving along itself drags "
            "particles like a belt.", "velocity = [0.05, 0.0, 0.0]", None, "m s-1", default_text="at rest"),
        Key("amplitude", "vector", "Sinusoidal vibration: the plane is displaced by amplitude sin(2 pi frequency t) "
            "(a vector: its direction is that of the vibration; added to any velocity).",
            "amplitude = [0.0, 0.0, 0.001]", (0.0, 0.0, 0.0), "m"),
        Key("frequency", "number", "Frequency of that vibration; > 0 when amplitude is given.", "frequency = 30.0",
            0.0, "Hz", {"ge": 0}),
        Key("load_point", "vector", "Point about which the plane's torque (the wall_torque observable) is taken.",
            "load_point = [0.0, 0.0, 0.0]", None, "m", default_text="the plane's point"),
    ),
    "material": tuple(_MATERIAL_KEYS.values()),
    "materials": (
        Key("name", "string", "Name the blocks, insertions and walls use (not \"rigid\").", 'name = "glass"',
            allowed="letters, digits, _ and -, unique"),
        *(_MATERIAL_KEYS[name] for name in PER_MATERIAL),
    ),
    "contact": (
        *(_MATERIAL_KEYS[name] for name in MODEL_WIDE),
        Key("pairs", "other", "Explicit surface values of pairs of materials, each a table of the keys in "
            "[contact.pairs] below; a pair not listed mixes (each value the smaller of the two materials').",
            'pairs = [{materials = ["glass", "steel"], restitution = 0.8}]', (),
            allowed="an array of tables (materials and any of restitution, friction, rolling_friction)"),
    ),
    "contact.pairs": (
        Key("materials", "other", "The two materials of the pair (either order; the same name twice: that "
            "material with itself).", 'materials = ["glass", "steel"]',
            allowed="a list of 2 [[materials]] names"),
        Key("restitution", "number", "Coefficient of restitution of the pair.", "restitution = 0.8", None, "",
            {"gt": 0, "le": 1}, default_text="the smaller of the two"),
        Key("friction", "number", "Coulomb friction coefficient of the pair.", "friction = 0.3", None, "",
            {"ge": 0}, default_text="the smaller of the two"),
        Key("rolling_friction", "number", "Rolling resistance coefficient of the pair.", "rolling_friction = 0.01",
            None, "", {"ge": 0}, default_text="the smaller of the two"),
    ),
    "particles": (
        Key("kind", "choice", "How the block places its spheres: lattice (a cubic lattice in a box), random "
            "(non-overlapping random centres in a box) or list (given centres).", 'kind = "lattice"',
            choices=BLOCK_KINDS, kinds=BLOCK_KINDS),
        Key("radius", "other", "Sphere radius (list: one number, or one per position). Lattice and random "
            "blocks give radius or size.", "radius = 0.003", unit="m",
            allowed="a number > 0 (list: or a list of numbers > 0, one per position)",
            default_text="required unless size is given", kinds=BLOCK_KINDS),
        Key("size", "other", "Radii drawn from a distribution instead of one radius: a table of the keys in "
            "[particles.size] below (inline, or a [particles.size] table after the block). The voxel is the "
            "largest diameter of the scene, dt follows the smallest radius.",
            'size = {distribution = "uniform", r_min = 0.002, r_max = 0.003}', None,
            allowed="a table (distribution and its keys)", default_text="absent: every sphere has radius",
            kinds=("lattice", "random")),
        Key("lower", "vector", "Lower corner of the box the block fills.", "lower = [0.0, 0.0, 0.0]", unit="m",
            kinds=("lattice", "random")),
        Key("upper", "vector", "Upper corner of that box, > lower on every axis.", "upper = [0.08, 0.03, 0.17]",
            unit="m", kinds=("lattice", "random")),
        Key("count", "other", "Number of spheres (lattice: or sites along x, y, z; a single number fills the "
            "smallest cube of sites, x fastest).", "count = [12, 4, 25]", allowed="an integer >= 1 (lattice: "
            "or a list of 3 integers >= 1)", default_text="required (random: unless packing_fraction is given)",
            kinds=("lattice", "random")),
        Key("packing_fraction", "number", "random, instead of count: draw radii until the spheres' volume "
            "reaches this fraction of the box's, and place them without overlap (random sequential addition, "
            "then relaxation; measured with about 4,000 spheres in a walled cube, it reaches 0.60 "
            "monodisperse, 0.62 and 0.66 for bimodal mixtures of size ratio 2 and 5: bench/README.md, "
            "size_ratio).", "packing_fraction = 0.3", None, "", {"gt": 0, "lt": 1}, kinds=("random",)),
        Key("spacing", "number", "Lattice pitch between centres, >= 2 radius (1 + jitter).", "spacing = 0.0066",
            None, "m", {"gt": 0}, default_text="2 radius (1 + jitter)", kinds=("lattice",)),
        Key("jitter", "number", "Random displacement of each lattice centre, up to jitter x radius per axis.",
            "jitter = 0.05", 0.0, "of a radius", {"ge": 0, "lt": 0.5}, kinds=("lattice",)),
        Key("velocity", "vector", "Initial velocity of every sphere of the block.", "velocity = [0.0, 0.0, -1.0]",
            (0.0, 0.0, 0.0), "m/s", kinds=("lattice", "random")),
        Key("seed", "integer", "Random seed of the jitter or the random placement.", "seed = 2", 0, "", {"ge": 0},
            kinds=("lattice", "random")),
        Key("positions", "other", "Sphere centres.", "positions = [[-0.01, 0.0, 0.0], [0.01, 0.0, 0.0]]",
            unit="m", allowed="a list of [x, y, z], at least one, not overlapping", kinds=("list",)),
        Key("velocities", "other", "Initial velocity of each sphere.",
            "velocities = [[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]]", None, "m/s",
            allowed="a list of [vx, vy, vz], one per position", default_text="at rest", kinds=("list",)),
        Key("material", "string", "Name of the spheres' material (a [[materials]] entry).", 'material = "glass"',
            None, default_text="the first material", kinds=BLOCK_KINDS),
    ),
    "particles.size": (
        Key("distribution", "choice", "uniform (in [r_min, r_max]), normal or lognormal (given mean and std of "
            "the radius, truncated to [r_min, r_max]), or discrete (radii with fractions by number or mass).",
            'distribution = "lognormal"', choices=DISTRIBUTIONS, kinds=DISTRIBUTIONS),
        Key("r_min", "number", "Smallest radius.", "r_min = 0.002", unit="m", bounds={"gt": 0},
            kinds=DISTRIBUTIONS[:3]),
        Key("r_max", "number", "Largest radius, > r_min.", "r_max = 0.004", unit="m", bounds={"gt": 0},
            kinds=DISTRIBUTIONS[:3]),
        Key("mean", "number", "Mean radius of the distribution before truncation (lognormal: of the radius, "
            "not of its logarithm).", "mean = 0.003", unit="m", bounds={"gt": 0}, kinds=DISTRIBUTIONS[1:3]),
        Key("std", "number", "Standard deviation of the radius before truncation; [r_min, r_max] must hold at "
            f"least {generate.MIN_ACCEPTANCE:g} of the distribution.", "std = 0.0005", unit="m",
            bounds={"gt": 0}, kinds=DISTRIBUTIONS[1:3]),
        Key("radii", "other", "The radii of a mixture (bimodal: two).", "radii = [0.002, 0.004]", unit="m",
            allowed="a list of distinct numbers > 0, at least one", kinds=("discrete",)),
        Key("fractions", "other", "Share of each radius, by number of spheres or by mass (fraction_of).",
            "fractions = [0.5, 0.5]", allowed="a list of numbers >= 0, one per radius, summing to 1 (within 1e-6)",
            kinds=("discrete",)),
        Key("fraction_of", "choice", "What the fractions count: spheres (number) or mass (every sphere has "
            "the material's density).", 'fraction_of = "mass"', choices=FRACTIONS_OF, kinds=("discrete",)),
    ),
    "devices": (
        Key("count", "integer", "Slabs (simulated devices) along x; each needs >= 2 voxel columns.",
            "count = 2", 1, "", {"ge": 1}),
        Key("kind", "choice", "Where the slabs run: auto (CUDA when Warp finds a CUDA device, else the CPU), "
            "cpu, or cuda (slabs on cuda:0..n-1 round robin).", 'kind = "cpu"', "auto", choices=DEVICE_KINDS),
        Key("selection", "choice", "How a slab picks what its neighbours need: grid (the two voxel columns at "
            "the split plane) or prefix (flag, prefix sum, compact).", 'selection = "prefix"', "grid",
            choices=SELECTIONS),
        Key("split_axis", "choice", "Axis of the slab decomposition.", 'split_axis = "x"', "x", choices=SPLIT_AXES),
        Key("rebalance_every", "integer", "Steps between moves of the split planes that even out the owned "
            "counts (0: never).", "rebalance_every = 500", 0, "", {"ge": 0}),
        Key("strict_courant", "boolean", "Stop the run when a particle moves a voxel or more in a step "
            "(false: the exchange falls back to prefix selection on such steps).", "strict_courant = true", False),
        Key("courant_guard", "boolean", "On steps where a particle moves a voxel or more, send every particle "
            "within reach of a neighbour (keeps no particle lost).", "courant_guard = false", True),
    ),
    "neighbor": (
        Key("list", "choice", "How contacts are found: every_step (the grid rebuilt and searched every step, "
            "the method's baseline) or skin (a list of contact candidates within r_i + r_j + skin, built from "
            "a grid of voxel d (1 + skin) and rebuilt only when a particle has moved skin / 2 since the build, "
            "or the particle set changed; the same trajectory to float32 round-off).", 'list = "every_step"',
            "skin", choices=NEIGHBOR_LISTS),
        Key("skin", "number", "The skin as a fraction of the largest diameter (skin list only): larger means "
            "fewer rebuilds but more candidates per particle and wider voxels.", "skin = 0.2", 0.1, "",
            {"gt": 0, "le": 1}),
        Key("newton", "other", "With the skin list, evaluate each pair once, in the row of its lower id, and "
            "give the partner minus its force (Newton's third law; dem_warp/half_list.py), instead of once from "
            "each side: the same trajectory to float32 round-off. \"auto\": once on CPU devices, from each side on "
            "GPUs, the faster way on each (bench/README.md, half_list and throughput).", "newton = false", "auto",
            allowed='true, false or "auto"'),
    ),
    "output": (
        Key("dir", "string", "Run folder (relative to the working directory); --out wins.",
            'dir = "runs/my_run"', None, default_text="runs/ + the scene file's name (runs/settle)", allowed="a non-empty path"),
        Key("checkpoint_every", "integer", "Frames between checkpoints (0: at the end only).",
            "checkpoint_every = 10", 0, "", {"ge": 0}),
        Key("overwrite", "boolean", "Replace an existing run in the run folder instead of refusing.",
            "overwrite = true", False),
        Key("author", "string", "The author's name written to traj.h5 (H5MD h5md/author/name); "
            "$DEM_WARP_AUTHOR wins.", 'author = "Ada Lovelace"', None, default_text='"unknown"',
            allowed="a non-empty string"),
    ),
    "insertions": (
        Key("kind", "choice", "Region the new spheres are placed in: box or cylinder (axis-aligned).",
            'kind = "box"', choices=INSERTION_KINDS, kinds=INSERTION_KINDS),
        *_region_keys(INSERTION_KINDS),
        Key("radius", "number", "Radius of the inserted spheres.", "radius = 0.003", unit="m", bounds={"gt": 0},
            default_text="required unless size is given", kinds=INSERTION_KINDS),
        Key("size", "other", "Radii drawn from a distribution instead of one radius: a table of the keys in "
            "[particles.size] (inline, or an [insertions.size] table after the entry).",
            'size = {distribution = "discrete", radii = [0.002, 0.003], fractions = [0.5, 0.5], fraction_of = "mass"}',
            None, allowed="a table (distribution and its keys)", default_text="absent: every sphere has radius",
            kinds=INSERTION_KINDS),
        Key("rate", "number", "Spheres inserted per second (give rate or mass_rate).", "rate = 2000.0", None,
            "1/s", {"gt": 0}, kinds=INSERTION_KINDS),
        Key("mass_rate", "number", "Mass inserted per second (give rate or mass_rate).", "mass_rate = 0.5", None,
            "kg/s", {"gt": 0}, kinds=INSERTION_KINDS),
        Key("total", "integer", "Stop after this many spheres.", "total = 5000", None, "", {"ge": 1},
            default_text="no limit", kinds=INSERTION_KINDS),
        Key("start", "number", "Time of the first insertion.", "start = 0.05", 0.0, "s", {"ge": 0},
            kinds=INSERTION_KINDS),
        Key("end", "number", "No insertion from this time on.", "end = 0.5", None, "s", {"gt": 0},
            default_text="the end of the run", kinds=INSERTION_KINDS),
        Key("interval", "number", "Time between insertion events; each inserts what the rate owes since the "
            "last (a shortfall, when the region is full, is carried over).", "interval = 0.005", 0.01, "s",
            {"gt": 0}, kinds=INSERTION_KINDS),
        Key("velocity", "vector", "Velocity of each inserted sphere (with velocity_max: the lower end of a "
            "uniform range per component).", "velocity = [0.0, 0.0, -1.0]", (0.0, 0.0, 0.0), "m/s",
            kinds=INSERTION_KINDS),
        Key("velocity_max", "vector", "Upper end of the velocity range, >= velocity per component.",
            "velocity_max = [0.1, 0.1, 0.0]", None, "m/s", default_text="velocity exactly", kinds=INSERTION_KINDS),
        Key("seed", "integer", "Seed of the placement and velocity draws.", "seed = 3", 0, "", {"ge": 0},
            kinds=INSERTION_KINDS),
        Key("material", "string", "Name of the spheres' material (a [[materials]] entry).", 'material = "glass"',
            None, default_text="the first material", kinds=INSERTION_KINDS),
    ),
    "outlets": (
        Key("kind", "choice", "face: an open domain face, a sphere whose centre passes it is removed; box / "
            "cylinder: a sphere whose centre enters the region is removed.", 'kind = "face"',
            choices=OUTLET_KINDS, kinds=OUTLET_KINDS),
        Key("name", "string", "Name of the outlet's observables (outlet_<name>_count, outlet_<name>_mass).",
            'name = "orifice"', None, default_text="outlet<index> (outlet0, ...)",
            allowed="letters, digits and _, unique", kinds=OUTLET_KINDS),
        Key("face", "choice", "The domain face; it must not be in domain.walls.", 'face = "z-"', choices=WALLS,
            kinds=("face",)),
        *_region_keys(("box", "cylinder")),
    ),
}

_SECTION_TEXT = {
    "simulation": "Time stepping and output cadence.",
    "domain": "The box and its walls.",
    "domain.planes": "Each entry of domain.planes (`planes = [{...}, ...]` inside [domain]).",
    "domain.meshes": "Each triangle-mesh wall (`[[domain.meshes]]`): placed as translate + R(rotate) (scale p) for "
                     "every file vertex p, then moved rigidly during the run by its motion keys "
                     "(p(t) = R(angle(t)) (p - point) + point + velocity t + amplitude sin(2 pi frequency t)). "
                     "Spheres touch either side of a triangle; one smooth surface gives one contact however it is "
                     "triangulated (dem_warp/mesh_contact.py). The mesh must reach into the domain, hold no "
                     "zero-area triangle, and be neither smaller than the smallest radius nor 100 domain "
                     "diagonals across.",
    "material": "One material for every particle and wall (named \"default\"); or give [[materials]] and "
                "[contact] instead.",
    "materials": "Several named materials (instead of [material]), each with its own density, stiffness and "
                 "surface values; every particle block, insertion and wall names one (default: the first). "
                 "A pair mixes them: 1/E* = sum (1 - nu^2)/E, 1/G* = sum (2 - nu)/G, hooke k = 2 k_i k_j / "
                 "(k_i + k_j), restitution, friction and rolling friction the smaller of the two, unless "
                 "[[contact.pairs]] gives them.",
    "contact": "The contact law every material shares, with [[materials]] (required with it).",
    "contact.pairs": "Each entry of contact.pairs (`[[contact.pairs]]`).",
    "particles": "One or more blocks (`[[particles]]`); each places spheres in one way (`kind`). Blocks must "
                 "not overlap. The kinds column says which kinds use a key; any other key is refused.",
    "particles.size": "The `size` table of a lattice or random block (or of an insertion): the distribution "
                      "its radii are drawn from (seeded by the block's seed). The kinds column names the "
                      "distributions that use a key; any other key is refused.",
    "devices": "How the domain is split and where the slabs run.",
    "neighbor": "How contacts are found each step (README: what one step does).",
    "output": "The run folder (see README: what a run writes).",
    "insertions": "Zero or more regions (`[[insertions]]`) that add spheres during the run at a rate, never "
                  "overlapping spheres or walls; ids continue after the largest so far, drawn in one global order "
                  "(the same on any device count and after a restart).",
    "outlets": "Zero or more outlets (`[[outlets]]`) that remove the spheres whose centre passes an open domain "
               "face or enters a region; the count and mass each removes per frame are observables in traj.h5.",
}

_ARRAYS_OF_TABLES = ("materials", "particles", "insertions", "outlets")


def _keys_of(section: str, kind: str | None = None) -> tuple[str, ...]:
    return tuple(k.name for k in SCHEMA[section] if kind is None or kind in k.kinds)


def reference() -> str:
    """docs/scene-reference.md: every section and key, from SCHEMA (what the validator uses)."""
    out = ["# Scene file reference", "",
           "Generated from `dem_warp.scene.SCHEMA` (the table the validator reads); `dem-warp keys` prints it.",
           "A scene is a TOML file; [domain], [material] and at least one [[particles]] block are required.",
           "Any value can be changed from the command line with `--set section.key=value` (TOML syntax, e.g.",
           "`--set particles[0].count=[4,4,4]`); overrides are applied in order, then `--devices`, `--steps`",
           "and `--selection`, and the result is validated once.", ""]
    for section, keys in SCHEMA.items():
        title = f"[[{section}]]" if section in _ARRAYS_OF_TABLES else f"[{section}]"
        by_kind = any(k.kinds for k in keys)
        out += [f"## {title}", "", _SECTION_TEXT[section], ""]
        cols = ["key", "meaning", "unit", "default", "allowed", "example"] + (["kinds"] if by_kind else [])
        out += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for k in keys:
            row = [f"`{k.name}`", k.meaning, k.unit or "-", k.default_shown(), k.allowed_text(), f"`{k.example}`"]
            row += [", ".join(k.kinds)] if by_kind else []
            out.append("| " + " | ".join(x.replace("|", "\\|") for x in row) + " |")
        out.append("")
    return "\n".join(out)


# --------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class Scene:
    """A validated scene; constructing one runs every cross-section check (and places the
    particles, which random blocks need anyway to prove they fit)."""

    domain: DomainSpec
    material: Material  # [material], or the first of [[materials]] resolved with [contact]'s law
    particles: tuple[ParticleBlock, ...]
    materials: tuple[MaterialSpec, ...] = ()  # [[materials]] (empty: the one [material])
    contact: ContactSpec | None = None  # [contact], with [[materials]]
    simulation: SimulationSpec = SimulationSpec()
    devices: DeviceSpec = DeviceSpec()
    neighbor: NeighborSpec = NeighborSpec()
    output: OutputSpec = OutputSpec()
    insertions: tuple[InsertionSpec, ...] = ()
    outlets: tuple[OutletSpec, ...] = ()
    source: str = field(default="<dict>", compare=False)

    def __post_init__(self):
        self._validate()

    # ---- construction

    @classmethod
    def from_dict(cls, mapping: Mapping, source: str = "<dict>", overrides: Sequence = ()) -> Scene:
        """Validate `mapping` with `overrides` applied first (see `apply_overrides`), so an
        override can repair a value that alone would fail; an error on an overridden key says so."""
        if overrides:
            mapping = apply_overrides(source, mapping, overrides)
            try:
                return cls.from_dict(mapping, source)
            except SceneError as e:
                raise _with_origin(e, overrides) from None
        root = _Table(source, "", mapping, None, what="section")
        materials, contact = (), None
        if "materials" in root.data:
            if "material" in root.data:
                raise SceneError(source, "materials", _MISSING, "give [material] (one material) or [[materials]] "
                                 "with [contact] (several), not both")
            if "contact" not in root.data:
                raise SceneError(source, "contact", _MISSING, "missing; [[materials]] needs a [contact] section "
                                 "with the model (and tangential law) every material shares")
            materials = _materials(source, root.data["materials"])
            contact = _contact(source, root.data["contact"], materials)
        elif "contact" in root.data:
            raise SceneError(source, "contact", _MISSING, "only with [[materials]]; the single [material] holds its law")
        first = _resolved(materials[0], contact) if materials else None
        for name in ("domain",) + (() if first else ("material",)) + (() if root.data.get("insertions") else ("particles",)):
            if name not in root.data:
                raise SceneError(source, name, _MISSING, f"missing; the [{name}] section is required"
                                 + (" (or [[insertions]] that add spheres)" if name == "particles" else "")
                                 + (" (or [[materials]] with [contact])" if name == "material" else ""))
        blocks = root.data.get("particles", ())
        if isinstance(blocks, (str, Mapping)) or not isinstance(blocks, Sequence) or not (blocks or root.data.get("insertions")):
            raise SceneError(source, "particles", blocks, "must be a non-empty array of tables ([[particles]])")
        lifecycle = {name: _array(source, name, root.data.get(name, ())) for name in ("insertions", "outlets")}
        return cls(
            simulation=_simulation(source, root.data.get("simulation", {})),
            domain=_domain(source, root.data["domain"]),
            material=first or _material(source, root.data["material"]),
            materials=materials,
            contact=contact,
            particles=tuple(_block(source, f"particles[{i}]", b) for i, b in enumerate(blocks)),
            devices=_devices(source, root.data.get("devices", {})),
            neighbor=_neighbor(source, root.data.get("neighbor", {})),
            output=_output(source, root.data.get("output", {})),
            insertions=tuple(_insertion(source, f"insertions[{i}]", d) for i, d in enumerate(lifecycle["insertions"])),
            outlets=tuple(_outlet(source, f"outlets[{i}]", d, i) for i, d in enumerate(lifecycle["outlets"])),
            source=source,
        )

    @classmethod
    def from_toml(cls, path: str | Path, overrides: Sequence = ()) -> Scene:
        source = str(path)
        if Path(path).is_dir():
            raise SceneError(source, "", _MISSING, "is a folder, not a scene file"
                             + (f"; did you mean {Path(path) / 'scene.toml'}?" if (Path(path) / "scene.toml").is_file()
                                else "; give a .toml scene file"))
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except OSError as e:
            raise SceneError(source, "", _MISSING, f"cannot read scene file: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise SceneError(source, "", _MISSING, f"invalid TOML: {e}") from None
        return cls.from_dict(data, source, overrides)

    def with_overrides(self, overrides: Sequence) -> Scene:
        """A copy with "key.path=value" edits applied (see `apply_overrides`)."""
        return Scene.from_dict(self.to_dict(), self.source, overrides)

    # ---- export

    def to_dict(self, mesh_files: Sequence[str] | None = None) -> dict:
        """Plain Python types; absent optional keys are left out, so derived values stay derived.
        mesh_files: the `file` to write for each [[domain.meshes]] entry (a run folder's scene.toml
        names its own copies, relative to itself); default the absolute path read."""
        domain = _plain(self.domain)
        if mesh_files is not None:
            domain["meshes"] = [{**m, "file": str(f)} for m, f in zip(domain["meshes"], mesh_files, strict=True)]
        return {
            "simulation": _plain(self.simulation),
            "domain": domain,
            **({"contact": _plain(self.contact), "materials": [_plain(m) for m in self.materials]} if self.materials
               else {"material": _plain(self.material)}),
            "particles": [_plain(b) for b in self.particles],
            "devices": _plain(self.devices),
            "neighbor": _plain(self.neighbor),
            "output": _plain(self.output),
            **{name: [_plain(x) for x in getattr(self, name)] for name in ("insertions", "outlets")
               if getattr(self, name)},
        }

    def to_toml(self, mesh_files: Sequence[str] | None = None) -> str:
        """The scene as a TOML file (see to_dict for mesh_files)."""
        lines = []
        for name, section in self.to_dict(mesh_files).items():
            tables = section if isinstance(section, list) else [section]
            header = f"[[{name}]]" if isinstance(section, list) else f"[{name}]"
            for table in tables:
                lines += ["", header] + [f"{k} = {_toml_value(v, multiline=True)}" for k, v in table.items()]
        return "\n".join(lines[1:]) + "\n"

    # ---- derived quantities

    def build_particles(self) -> dict[str, np.ndarray]:
        """position (N,3), velocity (N,3), radius (N,) float64, ids in block order; the arrays
        are cached and read-only, since the scene is immutable."""
        arrays = self._arrays
        return {name: arrays[name] for name in ("position", "velocity", "radius")}

    @property
    def n_particles(self) -> int:
        return len(self._arrays["radius"])

    @property
    def radius_min(self) -> float:
        """The smallest radius, of the initial spheres and the inserted ones (it sets dt)."""
        return float(min([self._arrays["radius"].min(initial=math.inf), *(s.radius_range[0] for s in self.insertions)]))

    @property
    def radius_max(self) -> float:
        """The largest radius, initial or inserted (it sets the voxel)."""
        return float(max([self._arrays["radius"].max(initial=0.0), *(s.radius_range[1] for s in self.insertions)]))

    @property
    def voxel_size(self) -> float:
        """The largest diameter, plus the skin with a candidate list (interaction range + skin)."""
        return 2.0 * self.radius_max * (1.0 + self.skin)

    @property
    def skin(self) -> float:
        """The candidate list's skin as a fraction of the largest diameter (0: no list)."""
        return self.neighbor.skin if self.neighbor.list == "skin" else 0.0

    @property
    def material_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.materials) or ("default",)

    @cached_property
    def resolved_materials(self) -> tuple[Material, ...]:
        """Every material with the model-wide law keys filled in (what dem_warp.materials reads)."""
        return tuple(_resolved(m, self.contact) for m in self.materials) or (self.material,)

    @property
    def particle_materials(self) -> np.ndarray:
        """Material index (into material_names) of every initial sphere, in id order."""
        off = self._arrays["offsets"]
        names = self.material_names
        return np.repeat(np.array([names.index(b.material or names[0]) for b in self.particles], np.int32),
                         np.diff(off)).astype(np.int32)

    def insertion_materials(self) -> tuple[int, ...]:
        return tuple(self.material_names.index(s.material or self.material_names[0]) for s in self.insertions)

    @property
    def wall_materials(self) -> tuple[str, ...]:
        """A material name or "rigid" per wall, box faces (domain.walls order) then planes."""
        dom = self.domain
        default = dom.wall_material if isinstance(dom.wall_material, str) else RIGID
        faces = dict.fromkeys(dom.walls, default)
        if isinstance(dom.wall_material, Mapping):
            faces.update(dom.wall_material)
        return tuple(faces[f] for f in dom.walls) + tuple(p.material or default for p in dom.planes)

    @property
    def mesh_materials(self) -> tuple[str, ...]:
        """A material name or "rigid" per mesh (domain.meshes order): its own, else domain.wall_material's
        name (rigid when that is a per-face table)."""
        dom = self.domain
        default = dom.wall_material if isinstance(dom.wall_material, str) else RIGID
        return tuple(m.material or default for m in dom.meshes)

    def wall_tables(self, wall_materials: tuple) -> ContactTables:
        """ContactTables of the scene's materials against these walls (a name or "rigid" each)."""
        surfaces = {p.materials: (p.restitution, p.friction, p.rolling_friction)
                    for p in (self.contact.pairs if self.contact else ())}
        return ContactTables.build(self.material.model, self.resolved_materials, self.material_names,
                                   tuple(wall_materials), surfaces, self.radius_min)

    @cached_property
    def contact_tables(self) -> ContactTables | None:
        """The per-pair tables when the kernels need them: several materials, or one material
        with walls both rigid and of that material. None: the one-material kernels."""
        walls = set(self.wall_materials)
        if len(self.material_names) == 1 and len(walls) <= 1:
            return None
        return self.wall_tables(self.wall_materials)

    @property
    def rigid_walls(self) -> bool:
        """One material: whether its walls are rigid (else they are of the material)."""
        return all(w == RIGID for w in self.wall_materials)

    @property
    def critical_dt(self) -> float:
        """The stability limit of `dem_warp.materials.critical_time_step` (dt_fraction = 1); with
        several materials or with meshes, over every pair, wall and mesh (critical_time_step_tables:
        a mesh contact has the constants of a wall of the mesh's material, mesh.from_scene)."""
        if self.contact_tables is None and not self.domain.meshes:
            return critical_time_step(self.material, self.radius_min)
        walls = self.wall_materials + self.mesh_materials
        names = self.material_names
        used = sorted({names[i] for i in self.particle_materials} | {names[i] for i in self.insertion_materials()},
                      key=names.index)
        return critical_time_step_tables(self.material, dict(zip(names, self.resolved_materials)),
                                         self.wall_tables(walls), tuple(used), len(walls), self.radius_min)

    @property
    def dt(self) -> float:
        sim = self.simulation
        return sim.dt if sim.dt is not None else sim.dt_fraction * self.critical_dt

    @property
    def n_steps(self) -> int:
        sim = self.simulation
        if sim.steps is not None:
            return sim.steps
        return max(1, math.ceil(sim.duration / self.dt * (1.0 - _TOL)))

    # ---- validation

    @cached_property
    def _arrays(self) -> dict:
        try:
            built = [generate.build_block(f"particles[{i}]", b) for i, b in enumerate(self.particles)]
        except generate.GenerateError as e:
            raise SceneError(self.source, e.key, e.value, e.problem) from None
        arrays = {
            name: np.concatenate([b[k] for b in built] + [np.zeros((0, 3) if k < 2 else 0)])
            for k, name in enumerate(("position", "velocity", "radius"))
        }
        for a in arrays.values():
            a.setflags(write=False)
        arrays["offsets"] = np.cumsum([0] + [len(b[2]) for b in built])
        return arrays

    def _validate(self):
        src, dom = self.source, self.domain
        pos, rad, off = self._arrays["position"], self._arrays["radius"], self._arrays["offsets"]
        lo, hi = np.array(dom.lower), np.array(dom.upper)
        tol = _TOL * float(np.max(hi - lo))
        boxes = []
        closed = np.array([a not in dom.periodic for a in "xyz"])  # across a periodic face a sphere may straddle it
        for i, block in enumerate(self.particles):
            p, r = pos[off[i] : off[i + 1]], rad[off[i] : off[i + 1], None]
            reach = r * closed
            outside = np.any((p - reach < lo - tol) | (p + reach > hi + tol), axis=1)
            if outside.any():
                j = int(np.argmax(outside))
                key = f"particles[{i}].positions[{j}]" if block.kind == "list" else f"particles[{i}]"
                raise SceneError(src, key, _rounded(p[j]), f"the sphere of radius {r[j, 0]:g} at this centre leaves "
                                 f"the domain {_show(dom.lower)}..{_show(dom.upper)}; every sphere must fit inside "
                                 "(on a periodic axis: its centre)")
            boxes.append(((p - r).min(axis=0), (p + r).max(axis=0)))
        for j, (lo_j, hi_j) in enumerate(boxes):
            for i, (lo_i, hi_i) in enumerate(boxes[:j]):
                if np.all(np.minimum(hi_i, hi_j) - np.maximum(lo_i, lo_j) > tol):
                    raise SceneError(src, f"particles[{j}]", [_rounded(lo_j), _rounded(hi_j)],
                                     f"the bounding box of this block's spheres overlaps that of particles[{i}] "
                                     f"{_show([_rounded(lo_i), _rounded(hi_i)])}; "
                                     "blocks must not overlap (touching is fine)")
        _check_material_names(self)
        sim = self.simulation
        limit = self.critical_dt
        if self.dt > limit * (1.0 + _TOL) and not sim.force_dt:
            given = "dt" if sim.dt is not None else "dt_fraction"
            key, value = f"simulation.{given}", getattr(sim, given)
            raise SceneError(src, key, value, f"dt = {self.dt:.6g} s exceeds the stability limit {limit:.6g} s "
                             f"({self.material.model}, radius_min = {self.radius_min:g}); lower simulation.dt / "
                             "simulation.dt_fraction or set simulation.force_dt = true")
        extent = dom.upper[0] - dom.lower[0]
        columns = math.floor(extent / self.voxel_size + _TOL)
        if self.devices.count > 1 and self.devices.count > columns // 2:
            raise SceneError(src, "devices.count", self.devices.count,
                             f"the domain's x extent {extent:g} holds {columns} voxel columns of {self.voxel_size:g} "
                             f"(2 * radius_max, times 1 + skin with a skin list) and each device needs >= 2, so at most {columns // 2} device(s)")
        for axis in dom.periodic:  # grid.GridSpec.build: the neighbour rows across the wrap must differ
            a = "xyz".index(axis)
            length = dom.upper[a] - dom.lower[a]
            if math.floor(length / self.voxel_size) < 3:
                raise SceneError(src, "domain.periodic", list(dom.periodic),
                                 f"the periodic axis {axis!r} is {length:g} m long, less than 3 voxels of "
                                 f"{self.voxel_size:g} (2 * radius_max, times 1 + skin with a skin list); lengthen it to at least "
                                 f"{3 * self.voxel_size:g} m or make it non-periodic")
        _check_lifecycle(self, tol)
        self.mesh_set  # reads and checks the mesh files

    @cached_property
    def mesh_set(self):
        """The domain's meshes as one dem_warp.mesh.MeshSet (None without meshes)."""
        from dem_warp import mesh

        return mesh.from_scene(self)


def load_scene(path: str | Path, overrides: Sequence = ()) -> Scene:
    """A scene file with "key.path=value" overrides applied before it is validated."""
    return Scene.from_toml(path, overrides)


def apply_overrides(source: str, mapping: Mapping, overrides: Sequence) -> dict:
    """A copy of a raw scene mapping with overrides applied in order (a later one wins).

    Each override is "key.path=value" (the value read as TOML, else a bare string) or a pair
    (that text, its origin for messages, e.g. "--devices 2"); a bare string comes from "--set".
    Setting simulation.steps drops simulation.duration and vice versa, so a command line can
    switch between them; an absent optional section ([simulation], [devices], [output]) is created.
    """
    data = copy.deepcopy(dict(mapping))
    for item in overrides:
        text, _origin = _override(item)
        path, sep, raw = text.partition("=")
        path = path.strip()
        if not sep or not _OVERRIDE_PATH.fullmatch(path):
            raise SceneError(source, path, raw if sep else _MISSING, f"bad override {text!r}: expected key.path=value")
        _assign(source, data, path, _parse_value(raw.strip()), text)
        if path in ("simulation.steps", "simulation.duration"):
            other = "duration" if path.endswith("steps") else "steps"
            data["simulation"].pop(other, None)
    return data


def _override(item) -> tuple[str, str]:
    """(text, origin) of an override given as text or as a pair."""
    return (item, "--set") if isinstance(item, str) else (str(item[0]), str(item[1]))


def _with_origin(e: SceneError, overrides: Sequence) -> SceneError:
    """The error again, saying which override set the value it names (the last one that wrote
    that key or a table holding it), or which overrides were applied when none did."""
    texts = [_override(o) for o in overrides]
    origin = None
    for text, source in texts:
        path = text.partition("=")[0].strip()
        if e.key and (e.key == path or e.key.startswith((path + ".", path + "[")) or path.startswith(e.key + ".")):
            origin = source
    if origin is not None:
        return SceneError(e.source, e.key, e._raw, e.problem, origin)
    applied = ", ".join(f"--set {t}" if src == "--set" else src for t, src in texts)
    return SceneError(e.source, e.key, e._raw, f"{e.problem} (with {applied})", e.origin)


# --------------------------------------------------------------------------- value readers


def _bounds_text(gt=None, ge=None, lt=None, le=None) -> str:
    lo, hi = (gt if gt is not None else ge), (lt if lt is not None else le)
    if lo is not None and hi is not None:
        return f" in {'(' if gt is not None else '['}{lo:g}, {hi:g}{')' if lt is not None else ']'}"
    if lo is not None:
        return f" {'>' if gt is not None else '>='} {lo:g}"
    if hi is not None:
        return f" {'<' if lt is not None else '<='} {hi:g}"
    return ""


def _in_bounds(x, gt=None, ge=None, lt=None, le=None) -> bool:
    return ((gt is None or x > gt) and (ge is None or x >= ge)
            and (lt is None or x < lt) and (le is None or x <= le))


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _number(src, key, value, **bounds) -> float:
    allowed = "a number" + _bounds_text(**bounds)
    if not _is_real(value) or not math.isfinite(value) or not _in_bounds(value, **bounds):
        raise SceneError(src, key, value, f"must be {allowed}")
    return float(value)


def _integer(src, key, value, **bounds) -> int:
    allowed = "an integer" + _bounds_text(**bounds)
    if not _is_real(value) or not isinstance(value, numbers.Integral) or not _in_bounds(value, **bounds):
        raise SceneError(src, key, value, f"must be {allowed}")
    return int(value)


def _vector(src, key, value) -> tuple[float, float, float]:
    if (isinstance(value, str) or not isinstance(value, Sequence) or len(value) != 3
            or not all(_is_real(v) and math.isfinite(v) for v in value)):
        raise SceneError(src, key, value, "must be a list of 3 numbers")
    return tuple(float(v) for v in value)


def _array(src, key, value) -> Sequence:
    if isinstance(value, (str, Mapping)) or not isinstance(value, Sequence):
        raise SceneError(src, key, value, "must be an array")
    return value


def _choice(src, key, value, options) -> str:
    if value not in options or not isinstance(value, str):
        hint = difflib.get_close_matches(str(value), options, n=1)
        suggestion = f"; did you mean {hint[0]!r}?" if hint else ""
        raise SceneError(src, key, value, f"must be one of {', '.join(map(repr, options))}{suggestion}")
    return value


class _Table:
    """One table of the input and its schema section: rejects unknown keys (with a difflib
    suggestion) on entry, then reads each key as its schema entry says, applying the default
    for an absent key."""

    def __init__(self, src, key, data, section, kind=None, what="key"):
        known = _SECTIONS if section is None else _keys_of(section, kind)
        if not isinstance(data, Mapping):
            hint = f"[{section}]" if section in _SECTIONS else "{...}"
            raise SceneError(src, key, data, f"must be a table ({hint} with keys {', '.join(known)})")
        self.src, self.key, self.data = src, key, data
        self.schema = {} if section is None else {k.name: k for k in SCHEMA[section]}
        for name in data:
            if name not in known:
                hint = difflib.get_close_matches(str(name), known, n=1)
                tail = f"did you mean {hint[0]!r}?" if hint else f"allowed: {', '.join(known)}"
                raise SceneError(src, self.path(name), data[name], f"unknown {what}; {tail}")

    def path(self, name) -> str:
        return f"{self.key}.{name}" if self.key else str(name)

    def read(self, name, default=_MISSING):
        """The value of `name` as its schema entry describes it; `default` replaces the entry's
        default where it depends on other keys."""
        k = self.schema[name]
        default = k.default if default is _MISSING else default
        if name not in self.data:
            if default is _MISSING:
                raise SceneError(self.src, self.path(name), _MISSING, f"missing; required: {k.allowed_text()}")
            return default
        value, key = self.data[name], self.path(name)
        if k.type == "number":
            return _number(self.src, key, value, **k.bounds)
        if k.type == "integer":
            return _integer(self.src, key, value, **k.bounds)
        if k.type == "vector":
            return _vector(self.src, key, value)
        if k.type == "choice":
            return _choice(self.src, key, value, k.choices)
        if k.type == "boolean":
            if not isinstance(value, (bool, np.bool_)):
                raise SceneError(self.src, key, value, "must be true or false")
            return bool(value)
        if k.type == "string":
            if not isinstance(value, str):
                raise SceneError(self.src, key, value, "must be a string")
            return value
        raise TypeError(f"{key}: schema type {k.type!r} has no plain reader")


# --------------------------------------------------------------------------- sections


def _simulation(src, data) -> SimulationSpec:
    t = _Table(src, "simulation", data, "simulation")
    if "steps" in data and "duration" in data:
        raise SceneError(src, "simulation.duration", data["duration"],
                         "give simulation.steps or simulation.duration, not both")
    duration = t.read("duration")
    return SimulationSpec(
        dt=t.read("dt"),
        dt_fraction=t.read("dt_fraction"),
        steps=t.read("steps", None if duration is not None else _MISSING),
        duration=duration,
        gravity=t.read("gravity"),
        output_every=t.read("output_every"),
        force_dt=t.read("force_dt"),
        max_overlap=t.read("max_overlap"),
        integrator=t.read("integrator"),
    )


def _box(src, t: _Table):
    """lower/upper of a table, upper > lower on every axis."""
    lower, upper = t.read("lower"), t.read("upper")
    if any(u <= l for l, u in zip(lower, upper)):
        raise SceneError(src, t.path("upper"), t.data["upper"],
                         f"must be > {t.path('lower')} = {_show(lower)} on every axis")
    return lower, upper


def _domain(src, data) -> DomainSpec:
    t = _Table(src, "domain", data, "domain")
    lower, upper = _box(src, t)
    walls = tuple(_choice(src, f"domain.walls[{i}]", w, WALLS)
                  for i, w in enumerate(_array(src, "domain.walls", data.get("walls", ()))))
    if len(set(walls)) != len(walls):
        raise SceneError(src, "domain.walls", data["walls"], f"duplicate wall; each of {', '.join(WALLS)} at most once")
    periodic = tuple(_periodic_axis(src, f"domain.periodic[{i}]", a, walls)
                     for i, a in enumerate(_array(src, "domain.periodic", data.get("periodic", ()))))
    if len(set(periodic)) != len(periodic):
        raise SceneError(src, "domain.periodic", data["periodic"], "duplicate axis; each of 'x', 'y', 'z' at most once")
    planes = tuple(_plane(src, f"domain.planes[{i}]", p)
                   for i, p in enumerate(_array(src, "domain.planes", data.get("planes", ()))))
    wall_material = data.get("wall_material")
    if isinstance(wall_material, Mapping):
        for face, name in wall_material.items():
            _choice(src, f"domain.wall_material.{face}", face, walls or ("(no walls)",))
            if not isinstance(name, str):
                raise SceneError(src, f"domain.wall_material.{face}", name, "must be a material name (a string)")
        wall_material = dict(wall_material)
    elif wall_material is not None and not isinstance(wall_material, str):
        raise SceneError(src, "domain.wall_material", wall_material,
                         'must be a material name or "rigid", or a table {face = name}')
    meshes = tuple(_mesh(src, f"domain.meshes[{i}]", m, i)
                   for i, m in enumerate(_array(src, "domain.meshes", data.get("meshes", ()))))
    if len({m.name for m in meshes}) != len(meshes):
        raise SceneError(src, "domain.meshes", [m.name for m in meshes], "mesh names must be unique")
    return DomainSpec(lower=lower, upper=upper, walls=walls, planes=planes, wall_material=wall_material,
                      periodic=tuple(sorted(periodic)), meshes=meshes)


def _mesh(src, key, data, index):
    """One [[domain.meshes]] entry (dem_warp.mesh.MeshSpec); the file is read by Scene._validate."""
    from dem_warp.mesh import MeshSpec

    t = _Table(src, key, data, "domain.meshes")
    path = Path(t.read("file"))
    if not path.is_absolute():
        base = Path(src).parent if src and not src.startswith("<") else Path.cwd()
        path = base / path
    name = t.read("name") or f"mesh{index}"
    if not re.fullmatch(r"\w+", name):
        raise SceneError(src, f"{key}.name", name, "must be letters, digits and _ (it names observables)")
    axis = t.read("axis")
    if not any(axis):
        raise SceneError(src, f"{key}.axis", data["axis"], "must be a non-zero vector")
    return MeshSpec(file=str(path.resolve()), name=name, scale=t.read("scale"), rotate=t.read("rotate"),
                    translate=t.read("translate"), material=t.read("material"), velocity=t.read("velocity"),
                    point=t.read("point"), axis=axis, angular_velocity=t.read("angular_velocity"),
                    ramp=t.read("ramp"), amplitude=t.read("amplitude"), frequency=t.read("frequency"))


def _periodic_axis(src, key, axis, walls) -> str:
    """One axis of domain.periodic, with no wall on either of its faces."""
    _choice(src, key, axis, ("x", "y", "z"))
    faces = [f for f in walls if f[0] == axis]
    if faces:
        raise SceneError(src, key, axis, f"the face {faces[0]!r} is in domain.walls; a periodic axis has no walls "
                         f"(remove {faces[0]!r} from domain.walls or {axis!r} from domain.periodic)")
    return axis


def _plane(src, key, data) -> Plane:
    t = _Table(src, key, data, "domain.planes")
    point, normal = t.read("point"), t.read("normal")
    norm = math.sqrt(sum(n * n for n in normal))
    if norm == 0.0:
        raise SceneError(src, f"{key}.normal", data["normal"], "must be a non-zero vector")
    if abs(norm - 1.0) > 1e-12:  # already unit: keep it bit for bit, so round trips are exact
        normal = tuple(n / norm for n in normal)
    lower, upper = t.read("lower"), t.read("upper")
    if lower is not None and upper is not None and any(u < l for l, u in zip(lower, upper)):
        raise SceneError(src, f"{key}.upper", data["upper"], f"must be >= {key}.lower = {_show(lower)} on every axis")
    amplitude, frequency = t.read("amplitude"), t.read("frequency")
    if any(amplitude) and frequency == 0.0:
        raise SceneError(src, f"{key}.frequency", data.get("frequency", _MISSING),
                         f"must be > 0 with {key}.amplitude = {_show(amplitude)} (a vibration needs a frequency)")
    return Plane(point=point, normal=normal, lower=lower, upper=upper, material=t.read("material"),
                 velocity=t.read("velocity"), amplitude=amplitude, frequency=frequency, load_point=t.read("load_point"))


def _material(src, data) -> Material:
    t = _Table(src, "material", data, "material")
    model = t.read("model")
    stiffness = t.read("stiffness")
    if model == "hertz" and stiffness is not None:
        raise SceneError(src, "material.stiffness", data["stiffness"],
                         "only allowed for model 'hooke' (hertz derives its stiffness from youngs_modulus)")
    if "youngs_modulus" not in data and stiffness is None:
        raise SceneError(src, "material.youngs_modulus", _MISSING,
                         "missing; required (a number > 0) for hertz, and for hooke without material.stiffness")
    return Material(
        model=model,
        density=t.read("density"),
        youngs_modulus=t.read("youngs_modulus"),
        poisson_ratio=t.read("poisson_ratio"),
        restitution=t.read("restitution"),
        friction=t.read("friction"),
        friction_damping=t.read("friction_damping"),
        stiffness=stiffness,
        tangential=t.read("tangential"),
        contact_slots=t.read("contact_slots"),
        tangential_stiffness_ratio=t.read("tangential_stiffness_ratio"),
        rolling_friction=t.read("rolling_friction"),
    )


def _materials(src, data) -> tuple[MaterialSpec, ...]:
    """[[materials]]: named entries, each valid alone as a [material] of its law would be."""
    out = []
    for i, entry in enumerate(_array(src, "materials", data)):
        key = f"materials[{i}]"
        t = _Table(src, key, entry, "materials")
        name = t.read("name")
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name) or name == RIGID:
            raise SceneError(src, f"{key}.name", name, f"must be letters, digits, _ and - (and not {RIGID!r})")
        if name in (m.name for m in out):
            raise SceneError(src, f"{key}.name", name, "must be unique among the materials")
        out.append(MaterialSpec(**{k: t.read(k) for k in _keys_of("materials")}))
    if not out:
        raise SceneError(src, "materials", data, "must hold at least one material ([[materials]] with a name)")
    return tuple(out)


def _contact(src, data, materials: tuple[MaterialSpec, ...]) -> ContactSpec:
    t = _Table(src, "contact", data, "contact")
    model = t.read("model")
    names = tuple(m.name for m in materials)
    for i, m in enumerate(materials):  # the [material] rules of stiffness and E, per material
        if model == "hertz" and m.stiffness is not None:
            raise SceneError(src, f"materials[{i}].stiffness", m.stiffness,
                             "only allowed for contact.model 'hooke' (hertz derives its stiffness from youngs_modulus)")
        if m.youngs_modulus is None and m.stiffness is None:
            raise SceneError(src, f"materials[{i}].youngs_modulus", _MISSING, "missing; required (a number > 0) for "
                             "hertz, and for hooke without a stiffness")
    pairs = []
    for j, entry in enumerate(_array(src, "contact.pairs", data.get("pairs", ()))):
        key = f"contact.pairs[{j}]"
        p = _Table(src, key, entry, "contact.pairs")
        raw = p.data.get("materials", _MISSING)
        if raw is _MISSING:
            raise SceneError(src, f"{key}.materials", raw, "missing; required: a list of 2 material names")
        if isinstance(raw, str) or not isinstance(raw, Sequence) or len(raw) != 2:
            raise SceneError(src, f"{key}.materials", raw, "must be a list of 2 material names")
        for name in raw:
            _material_name(src, f"{key}.materials", name, names)
        if {tuple(raw), tuple(raw[::-1])} & {q.materials for q in pairs}:
            raise SceneError(src, f"{key}.materials", list(raw), "this pair is already given; each pair at most once")
        pairs.append(PairSpec(materials=tuple(raw), **{k: p.read(k) for k in ("restitution", "friction",
                                                                              "rolling_friction")}))
    return ContactSpec(model=model, pairs=tuple(pairs), **{k: t.read(k) for k in MODEL_WIDE if k != "model"})


def _material_name(src, key, name, names, rigid: bool = False) -> str:
    """A material name that the scene defines (or "rigid", where walls are meant)."""
    allowed = names + ((RIGID,) if rigid else ())
    if not isinstance(name, str) or name not in allowed:
        hint = difflib.get_close_matches(str(name), allowed, n=1)
        raise SceneError(src, key, name, f"unknown material; the scene's are {', '.join(map(repr, allowed))}"
                         + (f"; did you mean {hint[0]!r}?" if hint else ""))
    return name


def _block(src, key, data) -> ParticleBlock:
    if not isinstance(data, Mapping):
        raise SceneError(src, key, data, "must be a table ([[particles]] with a kind and its keys)")
    if "kind" not in data:
        raise SceneError(src, f"{key}.kind", _MISSING, f"missing; required: one of {', '.join(map(repr, BLOCK_KINDS))}")
    kind = _choice(src, f"{key}.kind", data["kind"], BLOCK_KINDS)
    known = _keys_of("particles", kind)
    for name in data:
        if name in _keys_of("particles") and name not in known:
            raise SceneError(src, f"{key}.{name}", data[name],
                             f"not used by kind {kind!r}; its keys are {', '.join(known)}")
    t = _Table(src, key, data, "particles", kind)
    if kind == "list":
        return _list_block(src, key, t)
    size = None
    if "size" in data:
        if "radius" in data:
            raise SceneError(src, f"{key}.size", data["size"], f"give {key}.radius or {key}.size, not both")
        size, radius = _size(src, f"{key}.size", data["size"]), None
    else:
        radius = _number(src, f"{key}.radius", data["radius"], gt=0) if "radius" in data else t.read("radius")
    lower, upper = _box(src, t)
    raw = data.get("count", _MISSING)
    packing = t.read("packing_fraction")
    if packing is not None:
        if raw is not _MISSING:
            raise SceneError(src, f"{key}.packing_fraction", packing, f"give {key}.count or {key}.packing_fraction, not both")
        count = None
    elif kind == "random" or _is_real(raw):
        count = _integer(src, f"{key}.count", raw, ge=1) if raw is not _MISSING else t.read("count")
    else:
        if raw is _MISSING or isinstance(raw, str) or not isinstance(raw, Sequence) or len(raw) != 3:
            raise SceneError(src, f"{key}.count", raw, "must be an integer >= 1 or a list of 3 integers >= 1")
        count = tuple(_integer(src, f"{key}.count[{a}]", n, ge=1) for a, n in enumerate(raw))
    block = ParticleBlock(kind=kind, radius=radius, size=size, packing_fraction=packing, lower=lower, upper=upper,
                          count=count, velocity=t.read("velocity"), seed=t.read("seed"), material=t.read("material"))
    if kind == "random":
        return block
    jitter = t.read("jitter")
    spacing = t.read("spacing")
    closest = 2.0 * block.largest_radius * (1.0 + jitter)
    if spacing is not None and spacing < closest * (1.0 - _TOL):
        largest = "radius" if size is None else "the largest radius"
        raise SceneError(src, f"{key}.spacing", data["spacing"],
                         f"must be >= 2 * {largest} * (1 + jitter) = {closest:g}, or neighbours could overlap")
    return dataclasses.replace(block, spacing=spacing, jitter=jitter)


def _size(src, key, data) -> SizeDistribution:
    """A [particles.size] table: its distribution's keys, a valid range, fractions that sum to 1."""
    t, dist = _kinded(src, key, data, "particles.size", DISTRIBUTIONS, "distribution")
    if dist != "discrete":
        r_min, r_max = t.read("r_min"), t.read("r_max")
        if r_max <= r_min:
            raise SceneError(src, f"{key}.r_max", data["r_max"], f"must be > {key}.r_min = {r_min:g} "
                             f"(one radius: give the block's radius instead of size)")
        spec = SizeDistribution(dist, r_min=r_min, r_max=r_max)
        if dist == "uniform":
            return spec
        spec = dataclasses.replace(spec, mean=t.read("mean"), std=t.read("std"))
        share = generate.acceptance(spec)
        if not share >= generate.MIN_ACCEPTANCE:
            raise SceneError(src, f"{key}.std", spec.std, f"[r_min, r_max] = [{r_min:g}, {r_max:g}] holds {share:.2g} "
                             f"of this {dist} distribution (mean {spec.mean:g}); it must hold at least "
                             f"{generate.MIN_ACCEPTANCE:g}: move the range or the mean, or widen std")
        return spec
    if "radii" not in data:
        raise SceneError(src, f"{key}.radii", _MISSING, f"missing; required: {t.schema['radii'].allowed_text()}")
    radii = tuple(_number(src, f"{key}.radii[{k}]", r, gt=0) for k, r in enumerate(_array(src, f"{key}.radii", data["radii"])))
    if not radii or len(set(radii)) != len(radii):
        raise SceneError(src, f"{key}.radii", data["radii"], "must be a list of distinct numbers > 0, at least one")
    if "fractions" not in data:
        raise SceneError(src, f"{key}.fractions", _MISSING, f"missing; required: {t.schema['fractions'].allowed_text()}")
    raw = _array(src, f"{key}.fractions", data["fractions"])
    if len(raw) != len(radii):
        raise SceneError(src, f"{key}.fractions", raw, f"must hold {len(radii)} numbers (one per radius)")
    fractions = tuple(_number(src, f"{key}.fractions[{k}]", f, ge=0) for k, f in enumerate(raw))
    if abs(sum(fractions) - 1.0) > 1e-6:
        raise SceneError(src, f"{key}.fractions", raw, f"must sum to 1 (within 1e-6); they sum to {sum(fractions):.9g}")
    return SizeDistribution("discrete", radii=radii, fractions=fractions, fraction_of=t.read("fraction_of"))


def _list_block(src, key, t: _Table) -> ParticleBlock:
    if "positions" not in t.data:
        raise SceneError(src, f"{key}.positions", _MISSING, "missing; required for kind 'list': a list of [x, y, z]")
    raw = _array(src, f"{key}.positions", t.data["positions"])
    if not raw:
        raise SceneError(src, f"{key}.positions", raw, "must hold at least one [x, y, z]")
    positions = tuple(_vector(src, f"{key}.positions[{j}]", p) for j, p in enumerate(raw))
    radius = t.data.get("radius", _MISSING)
    if radius is _MISSING:
        raise SceneError(src, f"{key}.radius", _MISSING, f"missing; required: {t.schema['radius'].allowed_text()}")
    if _is_real(radius):
        radius = _number(src, f"{key}.radius", radius, gt=0)
    else:
        if isinstance(radius, str) or not isinstance(radius, Sequence) or len(radius) != len(positions):
            raise SceneError(src, f"{key}.radius", radius,
                             f"must be a number > 0 or a list of {len(positions)} numbers > 0 (one per position)")
        radius = tuple(_number(src, f"{key}.radius[{j}]", r, gt=0) for j, r in enumerate(radius))
    velocities = None
    if "velocities" in t.data:
        raw = _array(src, f"{key}.velocities", t.data["velocities"])
        if len(raw) != len(positions):
            raise SceneError(src, f"{key}.velocities", raw,
                             f"must hold {len(positions)} [vx, vy, vz] (one per position)")
        velocities = tuple(_vector(src, f"{key}.velocities[{j}]", v) for j, v in enumerate(raw))
    return ParticleBlock(kind="list", radius=radius, positions=positions, velocities=velocities,
                         material=t.read("material"))


def _devices(src, data) -> DeviceSpec:
    t = _Table(src, "devices", data, "devices")
    return DeviceSpec(**{name: t.read(name) for name in _keys_of("devices")})


def _neighbor(src, data) -> NeighborSpec:
    t = _Table(src, "neighbor", data, "neighbor")
    newton = data.get("newton", "auto")
    if newton != "auto" and not isinstance(newton, (bool, np.bool_)):
        raise SceneError(src, "neighbor.newton", newton, 'must be true, false or "auto"')
    return NeighborSpec(**{name: t.read(name) for name in _keys_of("neighbor") if name != "newton"},
                        newton=newton if newton == "auto" else bool(newton))


def _output(src, data) -> OutputSpec:
    t = _Table(src, "output", data, "output")
    directory = t.read("dir")
    if directory is not None and not directory.strip():
        raise SceneError(src, "output.dir", directory, "must be a non-empty path")
    author = t.read("author")
    if author is not None and not author.strip():
        raise SceneError(src, "output.author", author, "must be a non-empty string")
    return OutputSpec(dir=directory, checkpoint_every=t.read("checkpoint_every"), overwrite=t.read("overwrite"),
                      author=author)


def _kinded(src, key, data, section, kinds, by="kind") -> tuple[_Table, str]:
    """The table of an [[insertions]] / [[outlets]] entry (or a size table) and its kind (the
    value of key `by`); keys of other kinds are refused."""
    if not isinstance(data, Mapping):
        what = f"[{section}]" if "." in section else f"[[{section}]]"
        raise SceneError(src, key, data, f"must be a table ({what} with a {by} and its keys)")
    if by not in data:
        raise SceneError(src, f"{key}.{by}", _MISSING, f"missing; required: one of {', '.join(map(repr, kinds))}")
    kind = _choice(src, f"{key}.{by}", data[by], kinds)
    known = _keys_of(section, kind)
    for name in data:
        if name in _keys_of(section) and name not in known:
            raise SceneError(src, f"{key}.{name}", data[name], f"not used by {by} {kind!r}; its keys are {', '.join(known)}")
    return _Table(src, key, data, section, kind), kind


def _region(src, key, t: _Table, kind: str) -> dict:
    """The region keys of an insertion or outlet of this kind."""
    if kind == "face":
        return {"kind": kind, "face": t.read("face")}
    if kind == "box":
        lower, upper = t.read("lower"), t.read("upper")
        if any(u <= l for l, u in zip(lower, upper)):
            raise SceneError(src, f"{key}.upper", t.data["upper"], f"must be > {key}.lower = {_show(lower)} on every axis")
        return {"kind": kind, "lower": lower, "upper": upper}
    return {"kind": kind, "center": t.read("center"), "axis": t.read("axis"),
            "cylinder_radius": t.read("cylinder_radius"), "height": t.read("height")}


def _insertion(src, key, data) -> InsertionSpec:
    t, kind = _kinded(src, key, data, "insertions", INSERTION_KINDS)
    rate, mass_rate = t.read("rate"), t.read("mass_rate")
    if (rate is None) == (mass_rate is None):
        raise SceneError(src, f"{key}.rate", data.get("rate", _MISSING),
                         "give exactly one of rate (spheres per second) and mass_rate (kg per second), a number > 0")
    start, end = t.read("start"), t.read("end")
    if end is not None and end <= start:
        raise SceneError(src, f"{key}.end", end, f"must be > {key}.start = {start:g}")
    velocity, velocity_max = t.read("velocity"), t.read("velocity_max")
    if velocity_max is not None and any(b < a for a, b in zip(velocity, velocity_max)):
        raise SceneError(src, f"{key}.velocity_max", data["velocity_max"],
                         f"must be >= {key}.velocity = {_show(velocity)} on every component")
    size, radius = None, None
    if "size" in data:
        if "radius" in data:
            raise SceneError(src, f"{key}.size", data["size"], f"give {key}.radius or {key}.size, not both")
        size = _size(src, f"{key}.size", data["size"])
    else:
        radius = t.read("radius")
    return InsertionSpec(**_region(src, key, t, kind), radius=radius, size=size, rate=rate, mass_rate=mass_rate,
                         total=t.read("total"), start=start, end=end, interval=t.read("interval"), velocity=velocity,
                         velocity_max=velocity_max, seed=t.read("seed"), material=t.read("material"))


def _outlet(src, key, data, index: int) -> OutletSpec:
    t, kind = _kinded(src, key, data, "outlets", OUTLET_KINDS)
    name = t.read("name")
    if name is not None and not re.fullmatch(r"[A-Za-z0-9_]+", name):
        raise SceneError(src, f"{key}.name", name, "must be letters, digits and _ (it names observables)")
    return OutletSpec(**_region(src, key, t, kind), name=name or f"outlet{index}")


def _resolved(m: MaterialSpec, contact: ContactSpec) -> Material:
    """A [[materials]] entry as a full Material with [contact]'s law."""
    return Material(model=contact.model, **{k: getattr(m, k) for k in PER_MATERIAL},
                    **{k: getattr(contact, k) for k in MODEL_WIDE if k != "model"})


def _check_material_names(scene: Scene):
    """Every block, insertion and wall names a material the scene defines."""
    src, names = scene.source, scene.material_names
    for i, b in enumerate(scene.particles):
        if b.material is not None:
            _material_name(src, f"particles[{i}].material", b.material, names)
    for i, s in enumerate(scene.insertions):
        if s.material is not None:
            _material_name(src, f"insertions[{i}].material", s.material, names)
    wm = scene.domain.wall_material
    for face, name in (wm.items() if isinstance(wm, Mapping) else [(None, wm)] if wm is not None else []):
        _material_name(src, "domain.wall_material" + (f".{face}" if face else ""), name, names, rigid=True)
    for i, p in enumerate(scene.domain.planes):
        if p.material is not None:
            _material_name(src, f"domain.planes[{i}].material", p.material, names, rigid=True)
    for i, m in enumerate(scene.domain.meshes):
        if m.material is not None:
            _material_name(src, f"domain.meshes[{i}].material", m.material, names, rigid=True)


def _check_lifecycle(scene: Scene, tol: float):
    """Insertion regions inside the domain, clear of the walls and big enough for a sphere;
    outlets open, inside the domain and uniquely named."""
    src, dom = scene.source, scene.domain
    lo, hi = np.array(dom.lower), np.array(dom.upper)
    for j, ins in enumerate(scene.insertions):
        key, reg = f"insertions[{j}]", ins
        r = ins.radius_range[1]  # the largest sphere must fit
        where = f"{key}.lower" if reg.kind == "box" else f"{key}.center"
        rlo, rhi = region_box(reg)
        if np.any(rlo < lo - tol) or np.any(rhi > hi + tol):
            raise SceneError(src, where, _rounded(rlo if reg.kind == "box" else reg.center),
                             f"the region {_show(_rounded(rlo))}..{_show(_rounded(rhi))} leaves the domain "
                             f"{_show(dom.lower)}..{_show(dom.upper)}; an insertion region must lie inside it")
        small = (np.any(rhi - rlo < 2 * r * (1 - _TOL)) if reg.kind == "box"
                 else reg.cylinder_radius < r * (1 - _TOL) or reg.height < 2 * r * (1 - _TOL))
        if small:
            size = (f"spans {_show(_rounded(rhi - rlo))}" if reg.kind == "box"
                    else f"has cylinder_radius {reg.cylinder_radius:g} and height {reg.height:g}")
            raise SceneError(src, f"{key}.{'radius' if ins.size is None else 'size'}", r, f"the region {size}, too "
                             "small for one sphere of this (largest) radius "
                             f"(needs >= {2 * r:g} across{'' if reg.kind == 'box' else ', cylinder_radius >= radius'})")
        corners = np.array([[(rlo + r, rhi - r)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])
        for k, plane in enumerate(dom.planes):
            h = (corners - np.array(plane.point)) @ np.array(plane.normal)
            q = corners - np.outer(h, plane.normal)
            plo = np.array(plane.lower if plane.lower is not None else [-math.inf] * 3)
            phi = np.array(plane.upper if plane.upper is not None else [math.inf] * 3)
            on = np.all((q >= plo - tol) & (q <= phi + tol), axis=1)
            if np.all(on & (h < r)):
                raise SceneError(src, where, _rounded(rlo if reg.kind == "box" else reg.center),
                                 f"the region lies behind or within one radius ({r:g}) of the wall domain.planes[{k}]: "
                                 "no sphere fits in front of it; move the region into the open part of the domain")
    names = set()
    for i, out in enumerate(scene.outlets):
        key, reg = f"outlets[{i}]", out
        if out.name in names:
            raise SceneError(src, f"{key}.name", out.name, "must be unique among the outlets")
        names.add(out.name)
        if reg.kind == "face":
            if reg.face in dom.walls:
                raise SceneError(src, f"{key}.face", reg.face, "is in domain.walls; an outlet face must be open "
                                 f"(remove {reg.face!r} from domain.walls)")
            if reg.face[0] in dom.periodic:
                raise SceneError(src, f"{key}.face", reg.face, f"is a face of the periodic axis {reg.face[0]!r}; "
                                 "an outlet face must be open (remove it from domain.periodic)")
            continue
        rlo, rhi = region_box(reg)
        if np.any(rhi <= lo) or np.any(rlo >= hi):
            raise SceneError(src, f"{key}.lower" if reg.kind == "box" else f"{key}.center",
                             _rounded(rlo if reg.kind == "box" else reg.center),
                             f"the region {_show(_rounded(rlo))}..{_show(_rounded(rhi))} lies outside the domain "
                             f"{_show(dom.lower)}..{_show(dom.upper)}: it could never remove a sphere")


# --------------------------------------------------------------------------- TOML text


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_OVERRIDE_PATH = re.compile(r"[A-Za-z_]\w*(\[\d+\])*(\.[A-Za-z_]\w*(\[\d+\])*)*")


def _rounded(a) -> list[float]:
    """Computed coordinates to 12 digits, so messages show 0.07 rather than 0.06999999999999999."""
    return [float(f"{x:.12g}") for x in a]


def _plain(spec) -> dict:
    """A dataclass as a dict of plain types, leaving out None."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if getattr(v, f.name) is not None}
        return [plain(x) for x in v] if isinstance(v, tuple) else v

    return plain(spec)


def _toml_value(v, multiline=False) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        return repr(float(v))  # shortest text that reads back to the same double; TOML accepts it
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON string escapes are a subset of TOML's
    if isinstance(v, Mapping):
        keys = (k if _BARE_KEY.fullmatch(str(k)) else json.dumps(str(k)) for k in v)
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in zip(keys, v.values())) + "}"
    if isinstance(v, (list, tuple)):
        items = [_toml_value(x) for x in v]
        if multiline and len(v) > 1 and all(isinstance(x, (list, tuple, Mapping)) for x in v):
            return "[\n" + "".join(f"    {x},\n" for x in items) + "]"
        return "[" + ", ".join(items) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _show(value) -> str:
    """A value as it would be written in the scene file, shortened for messages."""
    try:
        text = _toml_value(value)
    except TypeError:
        text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _parse_value(text: str):
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if len(parsed) == 1 else text


def _assign(src, data, path, value, text):
    """data[path] = value for a "a.b[0].c" path, which must lead through existing tables/arrays."""
    tokens = [(m.group(1), m.group(2)) for m in re.finditer(r"\.?([A-Za-z_]\w*)|\[(\d+)\]", path)]
    node, where = data, ""
    for n, (name, index) in enumerate(tokens):
        last = n == len(tokens) - 1
        if name is not None:
            if node is data and not last and name not in node and name in _OPTIONAL_SECTIONS:
                node[name] = {}
            if not isinstance(node, dict) or (not last and name not in node):
                raise SceneError(src, path, value,
                                 f"bad override {text!r}: {where or 'the scene'} has no table {name!r}")
            step, where = name, f"{where}.{name}" if where else name
        else:
            i = int(index)
            if not isinstance(node, list) or i >= len(node):
                size = f"has {len(node)} entries" if isinstance(node, list) else "is not an array"
                raise SceneError(src, path, value, f"bad override {text!r}: {where} {size}")
            step, where = i, f"{where}[{i}]"
        if last:
            node[step] = value
        else:
            node = node[step]
