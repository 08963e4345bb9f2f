"""Model: what is simulated, built once from a Scene and never changed by a step.

It fixes the feature set the kernels are compiled for (contact law, friction and spin, walls),
the contact parameters, the global voxel grid and the time step. Nothing here knows how many
devices run it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grid import GridSpec
from .materials import ContactParameters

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


@dataclass(frozen=True)
class Model:
    n_particles: int
    dt: float
    gravity: tuple
    grid: GridSpec
    contact: ContactParameters
    walls: tuple
    max_overlap: float

    @property
    def law(self) -> str:
        return self.contact.law

    @property
    def rotation(self) -> bool:
        """Spin is simulated only when friction can create torque."""
        return self.contact.friction > 0.0

    @property
    def has_walls(self) -> bool:
        return len(self.walls) > 0

    @property
    def slots(self) -> int:
        """Contact slots per particle (0: no tangential history)."""
        return self.contact.slots

    @property
    def features(self) -> tuple:
        """The compile-time feature set: (law, friction, walls, history slots, rolling resistance,
        dense cell table)."""
        return (self.law, self.rotation, self.has_walls, self.slots, self.contact.rolling_friction > 0, self.grid.dense)

    @staticmethod
    def from_scene(scene, n_particles: int | None = None) -> "Model":
        """`n_particles` (one more than the largest id) overrides the scene's for given states."""
        n_particles = scene.n_particles if n_particles is None else n_particles
        lower, upper = scene.domain.lower, scene.domain.upper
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
                )
            )
        radius_min = float(scene.radius_min)
        return Model(
            n_particles=n_particles,
            dt=float(scene.dt),
            gravity=tuple(float(g) for g in scene.simulation.gravity),
            grid=GridSpec.build(lower, upper, scene.voxel_size, n_particles),
            contact=ContactParameters.from_material(scene.material, radius_min),
            walls=tuple(walls),
            max_overlap=float(scene.simulation.max_overlap),
        )

    def wall_arrays(self) -> dict:
        """Wall planes as float32 arrays (point, normal, lo, hi), shape (n_walls, 3) each."""
        cols = ("point", "normal", "lo", "hi")
        if not self.walls:
            return {c: np.zeros((0, 3), np.float32) for c in cols}
        return {c: np.array([getattr(w, c) for w in self.walls], np.float32) for c in cols}
