"""Scene files: TOML (or a dict) -> a validated, immutable `Scene`.

Everything a run needs is checked here, before any Warp kernel starts, so that a bad scene
fails with one readable `SceneError` ("scenes/x.toml: material.restitution = 1.5: must be a
number in (0, 1]") rather than a traceback or a simulation that explodes a million steps in.
Values that derive from others (dt, a lattice's default spacing) stay derived: they are left
out of `to_dict` / `to_toml`, so overriding an input re-derives them.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
import re
import tomllib
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from dem_warp.materials import NORMAL_LAWS, critical_time_step

__all__ = [
    "DeviceSpec",
    "DomainSpec",
    "Material",
    "OutputSpec",
    "ParticleBlock",
    "Plane",
    "Scene",
    "SceneError",
    "SimulationSpec",
    "load_scene",
]

INTEGRATORS = ("symplectic_euler",)
WALLS = ("x-", "x+", "y-", "y+", "z-", "z+")
BLOCK_KINDS = ("lattice", "random", "list")
DEVICE_KINDS = ("cpu", "cuda")
SELECTIONS = ("grid", "prefix")
SPLIT_AXES = ("x",)

#: Relative slack of geometric comparisons, so that exactly touching spheres or a lattice
#: that exactly fills its box are not rejected for a rounding error.
_TOL = 1e-9
#: Rejection sampling gives up after this many candidates per requested particle.
_ATTEMPTS_PER_PARTICLE = 100

_MISSING = object()  # a key that is absent and has no default


class SceneError(ValueError):
    """A scene that cannot run; the message names source, key path, value and what is allowed."""

    def __init__(self, source: str, key: str, value, problem: str):
        self.source, self.key, self.problem = source, key, problem
        self.value = None if value is _MISSING else value
        where = key if value is _MISSING else f"{key} = {_show(value)}"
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


@dataclass(frozen=True)
class DomainSpec:
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    walls: tuple[str, ...] = ()
    planes: tuple[Plane, ...] = ()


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
class ParticleBlock:
    """One [[particles]] block; keys a kind does not use are None."""

    kind: str
    radius: float | tuple[float, ...]  # a tuple only for kind "list"
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    count: int | tuple[int, int, int] | None = None
    spacing: float | None = None  # lattice; None: the default centre_spacing
    jitter: float | None = None
    velocity: tuple[float, float, float] | None = None
    seed: int | None = None
    positions: tuple[tuple[float, float, float], ...] | None = None
    velocities: tuple[tuple[float, float, float], ...] | None = None

    @property
    def centre_spacing(self) -> float:
        """Lattice pitch: spacing, or by default the closest packing that jitter cannot overlap,
        2 * radius * (1 + jitter)."""
        return self.spacing if self.spacing is not None else 2.0 * self.radius * (1.0 + self.jitter)


@dataclass(frozen=True)
class DeviceSpec:
    count: int = 1
    kind: str = "cpu"
    selection: str = "grid"
    split_axis: str = "x"
    rebalance_every: int = 0
    strict_courant: bool = False
    courant_guard: bool = True


@dataclass(frozen=True)
class OutputSpec:
    dir: str | None = None  # None: runs/<scene file stem>
    checkpoint_every: int = 0  # frames between checkpoints; 0: at the end only
    overwrite: bool = False  # replace an existing run folder instead of refusing


_BLOCK_KEYS = {
    "lattice": ("kind", "radius", "lower", "upper", "count", "spacing", "jitter", "velocity", "seed"),
    "random": ("kind", "radius", "lower", "upper", "count", "velocity", "seed"),
    "list": ("kind", "radius", "positions", "velocities"),
}
_SECTIONS = ("simulation", "domain", "material", "particles", "devices", "output")


def _keys(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


# --------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class Scene:
    """A validated scene; constructing one runs every cross-section check (and places the
    particles, which random blocks need anyway to prove they fit)."""

    domain: DomainSpec
    material: Material
    particles: tuple[ParticleBlock, ...]
    simulation: SimulationSpec = SimulationSpec()
    devices: DeviceSpec = DeviceSpec()
    output: OutputSpec = OutputSpec()
    source: str = field(default="<dict>", compare=False)

    def __post_init__(self):
        self._validate()

    # ---- construction

    @classmethod
    def from_dict(cls, mapping: Mapping, source: str = "<dict>") -> Scene:
        root = _Table(source, "", mapping, _SECTIONS, what="section")
        for name in ("domain", "material", "particles"):
            if name not in root.data:
                raise SceneError(source, name, _MISSING, f"missing; the [{name}] section is required")
        blocks = root.data["particles"]
        if isinstance(blocks, (str, Mapping)) or not isinstance(blocks, Sequence) or not blocks:
            raise SceneError(source, "particles", blocks, "must be a non-empty array of tables ([[particles]])")
        return cls(
            simulation=_simulation(source, root.data.get("simulation", {})),
            domain=_domain(source, root.data["domain"]),
            material=_material(source, root.data["material"]),
            particles=tuple(_block(source, f"particles[{i}]", b) for i, b in enumerate(blocks)),
            devices=_devices(source, root.data.get("devices", {})),
            output=_output(source, root.data.get("output", {})),
            source=source,
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> Scene:
        source = str(path)
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except OSError as e:
            raise SceneError(source, "", _MISSING, f"cannot read scene file: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise SceneError(source, "", _MISSING, f"invalid TOML: {e}") from None
        return cls.from_dict(data, source)

    def with_overrides(self, overrides: Sequence[str]) -> Scene:
        """A copy with "key.path=value" edits applied (value read as TOML, else a bare string).

        Setting simulation.steps drops simulation.duration and vice versa, so a command line can
        switch between them.
        """
        data = self.to_dict()
        for text in overrides:
            path, sep, raw = text.partition("=")
            path = path.strip()
            if not sep or not _OVERRIDE_PATH.fullmatch(path):
                raise SceneError(self.source, path, raw if sep else _MISSING,
                                 f"bad override {text!r}: expected key.path=value")
            _assign(self.source, data, path, _parse_value(raw.strip()), text)
            if path in ("simulation.steps", "simulation.duration"):
                other = "duration" if path.endswith("steps") else "steps"
                data["simulation"].pop(other, None)
        try:
            return Scene.from_dict(data, self.source)
        except SceneError as e:
            value = _MISSING if e.value is None else e.value  # None is no TOML value: it was absent
            raise SceneError(e.source, e.key, value, f"{e.problem} (after overrides {list(overrides)})") from None

    # ---- export

    def to_dict(self) -> dict:
        """Plain Python types; absent optional keys are left out, so derived values stay derived."""
        return {
            "simulation": _plain(self.simulation),
            "domain": _plain(self.domain),
            "material": _plain(self.material),
            "particles": [_plain(b) for b in self.particles],
            "devices": _plain(self.devices),
            "output": _plain(self.output),
        }

    def to_toml(self) -> str:
        lines = []
        for name, section in self.to_dict().items():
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
        return float(self._arrays["radius"].min())

    @property
    def radius_max(self) -> float:
        return float(self._arrays["radius"].max())

    @property
    def voxel_size(self) -> float:
        return 2.0 * self.radius_max

    @property
    def critical_dt(self) -> float:
        """The stability limit of `dem_warp.materials.critical_time_step` (dt_fraction = 1)."""
        return critical_time_step(self.material, self.radius_min)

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
        built = [_build_block(self.source, f"particles[{i}]", b) for i, b in enumerate(self.particles)]
        arrays = {
            name: np.concatenate([b[k] for b in built]) for k, name in enumerate(("position", "velocity", "radius"))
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
        for i, block in enumerate(self.particles):
            p, r = pos[off[i] : off[i + 1]], rad[off[i] : off[i + 1], None]
            outside = np.any((p - r < lo - tol) | (p + r > hi + tol), axis=1)
            if outside.any():
                j = int(np.argmax(outside))
                key = f"particles[{i}].positions[{j}]" if block.kind == "list" else f"particles[{i}]"
                raise SceneError(src, key, _rounded(p[j]), f"the sphere of radius {r[j, 0]:g} at this centre leaves "
                                 f"the domain {_show(dom.lower)}..{_show(dom.upper)}; every sphere must fit inside")
            boxes.append(((p - r).min(axis=0), (p + r).max(axis=0)))
        for j, (lo_j, hi_j) in enumerate(boxes):
            for i, (lo_i, hi_i) in enumerate(boxes[:j]):
                if np.all(np.minimum(hi_i, hi_j) - np.maximum(lo_i, lo_j) > tol):
                    raise SceneError(src, f"particles[{j}]", [_rounded(lo_j), _rounded(hi_j)],
                                     f"the bounding box of this block's spheres overlaps that of particles[{i}] "
                                     f"{_show([_rounded(lo_i), _rounded(hi_i)])}; "
                                     "blocks must not overlap (touching is fine)")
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
        if self.devices.count > columns // 2:
            raise SceneError(src, "devices.count", self.devices.count,
                             f"the domain's x extent {extent:g} holds {columns} voxel columns of {self.voxel_size:g} "
                             f"(2 * radius_max) and each device needs >= 2, so at most {columns // 2} device(s)")


def load_scene(path: str | Path) -> Scene:
    return Scene.from_toml(path)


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
    """One table of the input: rejects unknown keys (with a difflib suggestion) on entry, then
    reads typed values, applying defaults for absent keys."""

    def __init__(self, src, key, data, known, what="key"):
        if not isinstance(data, Mapping):
            raise SceneError(src, key, data, "must be a table")
        self.src, self.key, self.data = src, key, data
        for name in data:
            if name not in known:
                hint = difflib.get_close_matches(str(name), known, n=1)
                tail = f"did you mean {hint[0]!r}?" if hint else f"allowed: {', '.join(known)}"
                raise SceneError(src, self.path(name), data[name], f"unknown {what}; {tail}")

    def path(self, name) -> str:
        return f"{self.key}.{name}" if self.key else str(name)

    def _read(self, name, default, allowed, reader, *args, **kwargs):
        if name in self.data:
            return reader(self.src, self.path(name), self.data[name], *args, **kwargs)
        if default is _MISSING:
            raise SceneError(self.src, self.path(name), _MISSING, f"missing; required: {allowed}")
        return default

    def number(self, name, default=_MISSING, **bounds):
        return self._read(name, default, "a number" + _bounds_text(**bounds), _number, **bounds)

    def integer(self, name, default=_MISSING, **bounds):
        return self._read(name, default, "an integer" + _bounds_text(**bounds), _integer, **bounds)

    def vector(self, name, default=_MISSING):
        return self._read(name, default, "a list of 3 numbers", _vector)

    def choice(self, name, options, default=_MISSING):
        return self._read(name, default, f"one of {', '.join(map(repr, options))}", _choice, options)

    def boolean(self, name, default):
        value = self.data.get(name, default)
        if not isinstance(value, (bool, np.bool_)):
            raise SceneError(self.src, self.path(name), value, "must be true or false")
        return bool(value)

    def string(self, name, default):
        value = self.data.get(name, default)
        if value is not None and not isinstance(value, str):
            raise SceneError(self.src, self.path(name), value, "must be a string")
        return value


# --------------------------------------------------------------------------- sections


def _simulation(src, data) -> SimulationSpec:
    t = _Table(src, "simulation", data, _keys(SimulationSpec))
    if "steps" in data and "duration" in data:
        raise SceneError(src, "simulation.duration", data["duration"],
                         "give simulation.steps or simulation.duration, not both")
    duration = t.number("duration", None, gt=0)
    return SimulationSpec(
        dt=t.number("dt", None, gt=0),
        dt_fraction=t.number("dt_fraction", 0.1, gt=0),
        steps=t.integer("steps", 1000 if duration is None else None, ge=0),
        duration=duration,
        gravity=t.vector("gravity", (0.0, 0.0, 0.0)),
        output_every=t.integer("output_every", 100, ge=1),
        force_dt=t.boolean("force_dt", False),
        max_overlap=t.number("max_overlap", 0.25, gt=0, le=1),
        integrator=t.choice("integrator", INTEGRATORS, "symplectic_euler"),
    )


def _box(src, t: _Table):
    """lower/upper of a table, upper > lower on every axis."""
    lower, upper = t.vector("lower"), t.vector("upper")
    if any(u <= l for l, u in zip(lower, upper)):
        raise SceneError(src, t.path("upper"), t.data["upper"],
                         f"must be > {t.path('lower')} = {_show(lower)} on every axis")
    return lower, upper


def _domain(src, data) -> DomainSpec:
    t = _Table(src, "domain", data, _keys(DomainSpec))
    lower, upper = _box(src, t)
    walls = tuple(_choice(src, f"domain.walls[{i}]", w, WALLS)
                  for i, w in enumerate(_array(src, "domain.walls", data.get("walls", ()))))
    if len(set(walls)) != len(walls):
        raise SceneError(src, "domain.walls", data["walls"], f"duplicate wall; each of {', '.join(WALLS)} at most once")
    planes = tuple(_plane(src, f"domain.planes[{i}]", p)
                   for i, p in enumerate(_array(src, "domain.planes", data.get("planes", ()))))
    return DomainSpec(lower=lower, upper=upper, walls=walls, planes=planes)


def _plane(src, key, data) -> Plane:
    t = _Table(src, key, data, _keys(Plane))
    point, normal = t.vector("point"), t.vector("normal")
    norm = math.sqrt(sum(n * n for n in normal))
    if norm == 0.0:
        raise SceneError(src, f"{key}.normal", data["normal"], "must be a non-zero vector")
    if abs(norm - 1.0) > 1e-12:  # already unit: keep it bit for bit, so round trips are exact
        normal = tuple(n / norm for n in normal)
    lower, upper = t.vector("lower", None), t.vector("upper", None)
    if lower is not None and upper is not None and any(u < l for l, u in zip(lower, upper)):
        raise SceneError(src, f"{key}.upper", data["upper"], f"must be >= {key}.lower = {_show(lower)} on every axis")
    return Plane(point=point, normal=normal, lower=lower, upper=upper)


TANGENTIAL_LAWS = ("viscous", "history")


def _material(src, data) -> Material:
    t = _Table(src, "material", data, _keys(Material))
    model = t.choice("model", NORMAL_LAWS)
    stiffness = t.number("stiffness", None, gt=0)
    if model == "hertz" and stiffness is not None:
        raise SceneError(src, "material.stiffness", data["stiffness"],
                         "only allowed for model 'hooke' (hertz derives its stiffness from youngs_modulus)")
    if "youngs_modulus" not in data and stiffness is None:
        raise SceneError(src, "material.youngs_modulus", _MISSING,
                         "missing; required (a number > 0) for hertz, and for hooke without material.stiffness")
    return Material(
        model=model,
        density=t.number("density", gt=0),
        youngs_modulus=t.number("youngs_modulus", None, gt=0),
        poisson_ratio=t.number("poisson_ratio", 0.3, gt=-1, lt=0.5),
        restitution=t.number("restitution", 0.5, gt=0, le=1),
        friction=t.number("friction", 0.0, ge=0),
        friction_damping=t.number("friction_damping", 0.2, gt=0),
        stiffness=stiffness,
        tangential=t.choice("tangential", TANGENTIAL_LAWS, "viscous"),
        contact_slots=t.integer("contact_slots", 12, ge=1, le=64),
        tangential_stiffness_ratio=t.number("tangential_stiffness_ratio", 2.0 / 7.0, gt=0, le=1),
        rolling_friction=t.number("rolling_friction", 0.0, ge=0),
    )


def _block(src, key, data) -> ParticleBlock:
    if not isinstance(data, Mapping):
        raise SceneError(src, key, data, "must be a table")
    if "kind" not in data:
        raise SceneError(src, f"{key}.kind", _MISSING, f"missing; required: one of {', '.join(map(repr, BLOCK_KINDS))}")
    kind = _choice(src, f"{key}.kind", data["kind"], BLOCK_KINDS)
    known = _BLOCK_KEYS[kind]
    for name in data:
        if name in _keys(ParticleBlock) and name not in known:
            raise SceneError(src, f"{key}.{name}", data[name],
                             f"not used by kind {kind!r}; its keys are {', '.join(known)}")
    t = _Table(src, key, data, known)
    if kind == "list":
        return _list_block(src, key, t)
    radius = t.number("radius", gt=0)
    lower, upper = _box(src, t)
    raw = data.get("count", _MISSING)
    if kind == "random" or _is_real(raw):
        count = t.integer("count", ge=1)
    else:
        if raw is _MISSING or isinstance(raw, str) or not isinstance(raw, Sequence) or len(raw) != 3:
            raise SceneError(src, f"{key}.count", raw, "must be an integer >= 1 or a list of 3 integers >= 1")
        count = tuple(_integer(src, f"{key}.count[{a}]", n, ge=1) for a, n in enumerate(raw))
    block = ParticleBlock(kind=kind, radius=radius, lower=lower, upper=upper, count=count,
                          velocity=t.vector("velocity", (0.0, 0.0, 0.0)), seed=t.integer("seed", 0, ge=0))
    if kind == "random":
        return block
    jitter = t.number("jitter", 0.0, ge=0, lt=0.5)
    spacing = t.number("spacing", None, gt=0)
    closest = 2.0 * radius * (1.0 + jitter)
    if spacing is not None and spacing < closest * (1.0 - _TOL):
        raise SceneError(src, f"{key}.spacing", data["spacing"],
                         f"must be >= 2 * radius * (1 + jitter) = {closest:g}, or neighbours could overlap")
    return dataclasses.replace(block, spacing=spacing, jitter=jitter)


def _list_block(src, key, t: _Table) -> ParticleBlock:
    if "positions" not in t.data:
        raise SceneError(src, f"{key}.positions", _MISSING, "missing; required for kind 'list': a list of [x, y, z]")
    raw = _array(src, f"{key}.positions", t.data["positions"])
    if not raw:
        raise SceneError(src, f"{key}.positions", raw, "must hold at least one [x, y, z]")
    positions = tuple(_vector(src, f"{key}.positions[{j}]", p) for j, p in enumerate(raw))
    radius = t.data.get("radius", _MISSING)
    if _is_real(radius) or radius is _MISSING:
        radius = t.number("radius", gt=0)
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
    return ParticleBlock(kind="list", radius=radius, positions=positions, velocities=velocities)


def _devices(src, data) -> DeviceSpec:
    t = _Table(src, "devices", data, _keys(DeviceSpec))
    return DeviceSpec(
        count=t.integer("count", 1, ge=1),
        kind=t.choice("kind", DEVICE_KINDS, "cpu"),
        selection=t.choice("selection", SELECTIONS, "grid"),
        split_axis=t.choice("split_axis", SPLIT_AXES, "x"),
        rebalance_every=t.integer("rebalance_every", 0, ge=0),
        strict_courant=t.boolean("strict_courant", False),
        courant_guard=t.boolean("courant_guard", True),
    )


def _output(src, data) -> OutputSpec:
    t = _Table(src, "output", data, _keys(OutputSpec))
    directory = t.string("dir", None)
    if directory is not None and not directory.strip():
        raise SceneError(src, "output.dir", directory, "must be a non-empty path")
    return OutputSpec(dir=directory, checkpoint_every=t.integer("checkpoint_every", 0, ge=0),
                      overwrite=t.boolean("overwrite", False))


# --------------------------------------------------------------------------- particle placement


class _SphereGrid:
    """Spheres hashed into cubic cells at least one largest diameter wide, so an overlap test
    only visits the 27 cells around a centre."""

    def __init__(self, cell: float):
        self.cell = cell
        self.cells = defaultdict(list)

    def _cell(self, p):
        return tuple(math.floor(c / self.cell) for c in p)

    def find_overlap(self, p, r) -> int | None:
        """Index of a stored sphere that overlaps (touching is fine), or None."""
        cx, cy, cz = self._cell(p)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    for i, q, rq in self.cells.get((cx + dx, cy + dy, cz + dz), ()):
                        d2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2
                        if d2 < ((r + rq) * (1.0 - _TOL)) ** 2:
                            return i
        return None

    def add(self, i, p, r):
        self.cells[self._cell(p)].append((i, tuple(p), r))


def _build_block(src, key, block: ParticleBlock):
    """(positions, velocities, radii) of one block, checking it can be placed as asked."""
    if block.kind == "list":
        pos = np.array(block.positions, dtype=np.float64)
        rad = np.broadcast_to(np.asarray(block.radius, dtype=np.float64), (len(pos),)).copy()
        grid = _SphereGrid(2.0 * rad.max())
        for j, (p, r) in enumerate(zip(block.positions, rad.tolist())):
            other = grid.find_overlap(p, r)
            if other is not None:
                raise SceneError(src, f"{key}.positions[{j}]", list(p),
                                 f"overlaps {key}.positions[{other}] {_show(list(block.positions[other]))}: centres "
                                 "must be at least the sum of the radii apart")
            grid.add(j, p, r)
        vel = np.array(block.velocities, dtype=np.float64) if block.velocities else np.zeros_like(pos)
        return pos, vel, rad
    pos = _lattice(src, key, block) if block.kind == "lattice" else _random(src, key, block)
    return pos, np.tile(np.array(block.velocity), (len(pos), 1)), np.full(len(pos), block.radius)


def _lattice(src, key, block: ParticleBlock) -> np.ndarray:
    """Centres from lower + radius*(1 + jitter), pitch centre_spacing, x fastest."""
    r, s, j = block.radius, block.centre_spacing, block.jitter
    lo, extent = np.array(block.lower), np.subtract(block.upper, block.lower)
    reach = 2.0 * r * (1.0 + j)  # what one particle, jittered both ways, occupies on an axis
    fits = [math.floor((e - reach) / s + _TOL) + 1 if e >= reach * (1.0 - _TOL) else 0 for e in extent]
    if isinstance(block.count, tuple):
        for a, n in enumerate(block.count):
            need = (n - 1) * s + reach
            if need > extent[a] * (1.0 + _TOL):
                raise SceneError(src, f"{key}.count", list(block.count),
                                 f"{n} particles along {'xyz'[a]} need (n-1)*spacing + 2*radius*(1+jitter) = {need:g} "
                                 f"> the box extent {extent[a]:g}; at most {fits[a]} fit")
        dims, n_total = block.count, math.prod(block.count)
    else:
        n_total = block.count
        if n_total > math.prod(fits):
            raise SceneError(src, f"{key}.count", n_total,
                             f"only {math.prod(fits)} lattice sites ({fits[0]} x {fits[1]} x {fits[2]}) fit in the box")
        side = 1  # the smallest cube, clipped by the box, that holds count sites
        while math.prod(min(side, f) for f in fits) < n_total:
            side += 1
        dims = tuple(min(side, f) for f in fits)
    i = np.arange(n_total)
    ijk = np.stack([i % dims[0], (i // dims[0]) % dims[1], i // (dims[0] * dims[1])], axis=1)
    pos = lo + r * (1.0 + j) + ijk * s
    if j > 0.0:
        pos += np.random.default_rng(block.seed).uniform(-j * r, j * r, size=pos.shape)
    return pos


def _random(src, key, block: ParticleBlock) -> np.ndarray:
    """Rejection sampling of non-overlapping centres in the box, a bounded number of tries."""
    r, n = block.radius, block.count
    lo, hi = np.array(block.lower) + r, np.array(block.upper) - r
    if np.any(hi < lo):
        raise SceneError(src, f"{key}.radius", r, f"must be <= half the smallest box extent "
                         f"{float(np.min(np.subtract(block.upper, block.lower))) / 2:g}")
    rng = np.random.default_rng(block.seed)
    grid, placed = _SphereGrid(2.0 * r), []
    for _ in range(_ATTEMPTS_PER_PARTICLE):
        for p in rng.uniform(lo, hi, size=(n, 3)).tolist():
            if grid.find_overlap(p, r) is None:
                grid.add(len(placed), p, r)
                placed.append(p)
                if len(placed) == n:
                    return np.array(placed)
    raise SceneError(src, f"{key}.count", n, f"too dense: placed {len(placed)} of {n} spheres of radius {r:g} "
                     f"after {_ATTEMPTS_PER_PARTICLE * n} tries; lower count or enlarge the box")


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
