"""Model: what is simulated, built once from a Scene and never changed by a step.

It fixes the feature set the kernels are compiled for (contact law, friction and spin, walls),
the contact parameters, the global voxel grid and the time step. Nothing here knows how many
devices run it.

Positions live on the devices in float32 relative to `origin`, the domain centre (float64, on
the host): the precision of a position then depends on the domain's size, not on where it
sits, so a scene 1 km from the origin steps exactly like the same scene at the origin. The
grid and the wall arrays handed to kernels are in this local frame; `walls`, the scene and
everything a user reads are absolute. `check_precision` refuses a domain too large for float32
to resolve its particles.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .grid import GridSpec
from .materials import ContactParameters, ContactTables

BOX_FACES = {
    "x-": (0, 1.0), "x+": (0, -1.0),
    "y-": (1, 1.0), "y+": (1, -1.0),
    "z-": (2, 1.0), "z+": (2, -1.0),
}
UNBOUNDED = 1e30


@dataclass(frozen=True)
class Wall:
    """A plane x . normal = point . normal, acting where the contact point lies in [lo, hi]."""

    point: tuple
    normal: tuple
    lo: tuple = (-UNBOUNDED,) * 3
    hi: tuple = (UNBOUNDED,) * 3
    velocity: tuple = (0.0, 0.0, 0.0)  # prescribed motion (walls.py): x(t) = x0 + velocity t + A sin(2 pi f t)
    amplitude: tuple = (0.0, 0.0, 0.0)
    frequency: float = 0.0
    load_point: tuple | None = None  # the wall torque's reference point (None: `point`)

    @property
    def moving(self) -> bool:
        return any(self.velocity) or any(self.amplitude)


#: float32 must resolve this fraction of the smallest radius anywhere in the domain ...
RADIUS_RESOLUTION = 1e-4
#: ... and this fraction of the distance the fastest expected particle moves in one step (x + v dt
#: rounds to the float32 grid: a speed is quantised by up to half a spacing per step, at most
#: 12.5 % at the domain's faces here, and proportionally less nearer its centre)
STEP_RESOLUTION = 0.25


class PrecisionError(ValueError):
    """A domain too large for float32 positions to resolve its particles' size or motion."""


def float32_spacing(magnitude: float) -> float:
    """Distance between adjacent float32 values at |x| = magnitude."""
    return float(np.spacing(np.float32(max(magnitude, 1e-30))))


def check_precision(lower, upper, radius_min: float, dt: float, speed: float) -> None:
    """Refuse a domain whose float32 local coordinates cannot resolve r or v dt.

    Local coordinates reach half the domain's largest extent; there the float32 spacing must be
    at most RADIUS_RESOLUTION r_min (an overlap of 1e-4 r is the scale of a stiff contact) and
    at most STEP_RESOLUTION v dt for the fastest expected speed (the initial speeds and the
    free-fall speed across the domain): below half a spacing per step a particle does not move.
    """
    half = 0.5 * max(float(hi) - float(lo) for lo, hi in zip(lower, upper))
    spacing = float32_spacing(half)
    limits = [(RADIUS_RESOLUTION * radius_min, f"{RADIUS_RESOLUTION:g} of the smallest radius {radius_min:g} m")]
    if speed > 0.0:
        limits.append((STEP_RESOLUTION * speed * dt,
                       f"{STEP_RESOLUTION:g} of the step v dt = {speed:.3g} m/s x {dt:.3g} s"))
    for limit, what in limits:
        if spacing > limit:
            raise PrecisionError(
                f"the domain spans {2 * half:.4g} m, so float32 positions (kept relative to its centre) are "
                f"{spacing:.3g} m apart at its faces, coarser than {what} ({limit:.3g} m): shrink the domain "
                "(split the scene), or use larger particles or a larger dt"
            )


@dataclass(frozen=True)
class Model:
    n_particles: int
    dt: float
    gravity: tuple
    grid: GridSpec
    contact: ContactParameters
    walls: tuple
    max_overlap: float
    origin: tuple = (0.0, 0.0, 0.0)  # float64 domain centre: device positions are relative to it
    box: tuple = ((-UNBOUNDED,) * 3, (UNBOUNDED,) * 3)  # absolute domain (lower, upper): centres stay inside
    faces: tuple = ()  # domain.walls: the box faces that are walls (the first len(faces) of `walls`)
    tables: ContactTables | None = None  # several materials: per-pair constants (None: `contact` is all)
    periodic: tuple = ()  # domain.periodic: the axes ("x", "y", "z") that wrap around
    ring: bool = False  # periodic x over several slabs: the slabs form a ring (domain.py)
    radius_max: float = 0.0  # the largest radius, initial or inserted (the voxel is its diameter, + skin)
    skin: float = 0.0  # neighbor.list = "skin": the candidate list's skin (m; the voxel is d_max + skin); 0: none
    newton: bool | None = None  # with the list: each pair evaluated once (half_list.py); None: per device (Device.newton)
    meshes: object = None  # mesh.MeshSet of the domain's triangle-mesh walls (None: no mesh code at all)

    @property
    def law(self) -> str:
        return self.contact.law

    @property
    def rotation(self) -> bool:
        """Spin is simulated only when friction can create torque."""
        return self.contact.friction > 0.0

    @property
    def listed(self) -> bool:
        """Contacts come from a candidate list rebuilt when needed (neighbour.py), not the grid every step."""
        return self.skin > 0.0

    @property
    def has_walls(self) -> bool:
        return len(self.walls) > 0

    @property
    def moving_walls(self) -> bool:
        """Whether any wall moves (the contact kernel then takes each wall's surface velocity)."""
        return any(w.moving for w in self.walls)

    @property
    def slots(self) -> int:
        """Contact slots per particle (0: no tangential history)."""
        return self.contact.slots

    @property
    def features(self) -> tuple:
        """The compile-time feature set: (law, friction, walls, history slots, rolling resistance,
        dense cell table, per-pair material tables, periodic axes, ring of slabs); moving walls are
        not one: their surface velocities are a launch argument."""
        return (self.law, self.rotation, self.has_walls, self.slots, self.contact.rolling_friction > 0, self.grid.dense,
                self.tables is not None, self.periodic, self.ring)

    @property
    def extra_fields(self) -> tuple:
        """Carried per-particle fields beyond the core ones (state.State extra): mesh contact slots."""
        if self.meshes is None or not self.slots:
            return ()
        from .mesh_contact import SLOT_FIELDS

        return SLOT_FIELDS

    @property
    def densities(self) -> tuple:
        """Density per material index."""
        return self.tables.density if self.tables is not None else (self.contact.density,)

    @staticmethod
    def from_scene(scene, n_particles: int | None = None, n_slabs: int = 1) -> "Model":
        """`n_particles` (one more than the largest id) overrides the scene's for given states;
        n_slabs: the slabs of the decomposition (periodic x over several is a ring)."""
        n_particles = scene.n_particles if n_particles is None else n_particles
        lower, upper = scene.domain.lower, scene.domain.upper
        origin = tuple(0.5 * (float(lo) + float(hi)) for lo, hi in zip(lower, upper))
        walls = []
        for face in scene.domain.walls:
            axis, sign = BOX_FACES[face]
            normal = [0.0, 0.0, 0.0]
            normal[axis] = sign
            walls.append(Wall(tuple(lower if sign > 0 else upper), tuple(normal)))
        for plane in scene.domain.planes:
            walls.append(
                Wall(
                    tuple(plane.point),
                    tuple(plane.normal),
                    tuple(getattr(plane, "lower", None) or (-UNBOUNDED,) * 3),
                    tuple(getattr(plane, "upper", None) or (UNBOUNDED,) * 3),
                    tuple(plane.velocity or (0.0, 0.0, 0.0)),
                    tuple(plane.amplitude),
                    float(plane.frequency),
                    tuple(plane.load_point) if plane.load_point is not None else None,
                )
            )
        radius_min = float(scene.radius_min)
        contact = ContactParameters.from_material(scene.material, radius_min, rigid_walls=scene.rigid_walls)
        tables = scene.contact_tables
        if tables is not None:  # the feature flags follow the pairs: spin and slots if any pair has friction
            m = scene.material
            contact = dataclasses.replace(
                contact, friction=tables.friction, rolling_friction=tables.rolling_friction if tables.friction > 0 else 0.0,
                slots=int(m.contact_slots) if m.tangential == "history" and tables.friction > 0 else 0)
        return Model(
            n_particles=n_particles,
            dt=float(scene.dt),
            gravity=tuple(float(g) for g in scene.simulation.gravity),
            grid=GridSpec.build([lo - o for lo, o in zip(lower, origin)], [hi - o for hi, o in zip(upper, origin)],
                                scene.voxel_size, n_particles, tuple(scene.domain.periodic)),
            contact=contact,
            tables=tables,
            walls=tuple(walls),
            max_overlap=float(scene.simulation.max_overlap),
            origin=origin,
            box=(tuple(float(v) for v in lower), tuple(float(v) for v in upper)),
            faces=tuple(scene.domain.walls),
            periodic=tuple(scene.domain.periodic),
            ring="x" in scene.domain.periodic and n_slabs > 1,
            radius_max=float(scene.radius_max),
            skin=float(scene.skin * 2.0 * scene.radius_max),
            newton=None if scene.neighbor.newton == "auto" else bool(scene.neighbor.newton),
            meshes=scene.mesh_set,
        )

    def local_box(self) -> tuple:
        """The domain box in the devices' float32 frame: (lower, upper) of the exit check."""
        return tuple(self.to_local(np.asarray(corner, np.float64)[None])[0] for corner in self.box)

    def period(self) -> tuple:
        """(lower, length) of the periodic wrap in the local frame, float32 as the kernels use them: a
        wrapped coordinate lies in [lower, lower + length) and pair distances are taken modulo length
        (length is that of the float32 box, so wrapping and the minimum image agree exactly)."""
        lo, hi = self.local_box()
        return lo, (hi - lo).astype(np.float32)

    def to_local(self, x) -> np.ndarray:
        """Absolute positions (float64 or float32) -> the devices' float32 local frame."""
        return (np.asarray(x, np.float64) - np.asarray(self.origin)).astype(np.float32)

    def to_absolute(self, x) -> np.ndarray:
        """Device-frame float32 positions -> absolute float64 positions."""
        return np.asarray(x, np.float32).astype(np.float64) + np.asarray(self.origin)

    def columns_of(self, x) -> np.ndarray:
        """Voxel column of absolute positions, with exactly the kernels' float32 arithmetic."""
        return self.grid.columns_of(self.to_local(x))

    def wall_arrays(self) -> dict:
        """Wall planes as float32 arrays in the local frame (point, normal, lo, hi), (n_walls, 3) each."""
        cols = ("point", "normal", "lo", "hi")
        if not self.walls:
            return {c: np.zeros((0, 3), np.float32) for c in cols}
        out = {c: np.array([getattr(w, c) for w in self.walls], np.float64) for c in cols}
        for c in ("point", "lo", "hi"):
            out[c] -= np.asarray(self.origin)
        return {c: v.astype(np.float32) for c, v in out.items()}

    def wall_motion(self) -> dict:
        """Each wall's prescribed motion (walls.py): velocity, amplitude (n_walls, 3) and
        frequency (n_walls,), float64."""
        return {"velocity": np.array([w.velocity for w in self.walls], np.float64).reshape(-1, 3),
                "amplitude": np.array([w.amplitude for w in self.walls], np.float64).reshape(-1, 3),
                "frequency": np.array([w.frequency for w in self.walls], np.float64)}

    def load_points(self) -> np.ndarray:
        """Each wall's torque reference point, float32 in the local frame (n_walls, 3)."""
        points = [w.load_point if w.load_point is not None else w.point for w in self.walls]
        return self.to_local(np.array(points, np.float64).reshape(-1, 3))
