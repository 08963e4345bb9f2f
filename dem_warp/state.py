"""State: what changes each step, for the particles one device holds (owned + ghosts).

Carried fields travel with a particle through sorting, exchange and migration: position x,
velocity v, global id, radius, and spin omega only when the model rotates (has friction).
Scratch fields (force, torque) are recomputed each step and never travel.
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

VEC3_FIELDS = ("x", "v", "omega")


class State:
    """Particle arrays of one device, with room for `capacity` entries."""

    def __init__(self, capacity: int, rotation: bool, device):
        self.rotation = rotation
        self.device = device
        self.capacity = capacity
        self.carried = ("x", "v", "id", "radius") + (("omega",) if rotation else ())
        for name in self.carried:
            setattr(self, name, wp.zeros(capacity, dtype=self._dtype(name), device=device))
        if not rotation:
            self.omega = None
        self.f = wp.zeros(capacity, dtype=wp.vec3, device=device)
        self.torque = wp.zeros(capacity, dtype=wp.vec3, device=device) if rotation else None

    @staticmethod
    def _dtype(name):
        return {"id": wp.int32, "radius": wp.float32}.get(name, wp.vec3)

    def grow(self, capacity: int, keep: int):
        """Enlarge to `capacity`, keeping the first `keep` entries of every carried field."""
        if capacity <= self.capacity:
            return
        for name in self.carried:
            old = getattr(self, name)
            new = wp.zeros(capacity, dtype=old.dtype, device=self.device)
            if keep:
                wp.copy(new, old, count=keep)
            setattr(self, name, new)
        self.f = wp.zeros(capacity, dtype=wp.vec3, device=self.device)
        if self.rotation:
            self.torque = wp.zeros(capacity, dtype=wp.vec3, device=self.device)
        self.capacity = capacity

    def load(self, arrays: dict, offset: int = 0):
        """Write host arrays (keys as in `carried`) at `offset`."""
        n = len(arrays["id"])
        for name in self.carried:
            src = wp.array(np.ascontiguousarray(arrays[name]), dtype=self._dtype(name), device=self.device)
            wp.copy(getattr(self, name), src, dest_offset=offset, count=n)

    def read(self, begin: int, end: int) -> dict:
        """Host copies of entries [begin, end) of every carried field."""
        return {name: getattr(self, name)[begin:end].numpy() for name in self.carried}


@functools.cache
def gather_kernel(rotation: bool):
    """dst[i] = src[order[i]] for every carried field: applies the grid's sort permutation."""

    @wp.kernel(enable_backward=False, module="unique")
    def gather_particles(
        order: wp.array[wp.int32],
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        pid: wp.array[wp.int32],
        radius: wp.array[wp.float32],
        omega: wp.array[wp.vec3],
        x_out: wp.array[wp.vec3],
        v_out: wp.array[wp.vec3],
        pid_out: wp.array[wp.int32],
        radius_out: wp.array[wp.float32],
        omega_out: wp.array[wp.vec3],
    ):
        i = wp.tid()
        s = order[i]
        x_out[i] = x[s]
        v_out[i] = v[s]
        pid_out[i] = pid[s]
        radius_out[i] = radius[s]
        if wp.static(rotation):
            omega_out[i] = omega[s]

    return gather_particles


def gather(src: State, dst: State, order, count: int):
    wp.launch(
        gather_kernel(src.rotation),
        dim=count,
        inputs=[order, src.x, src.v, src.id, src.radius, src.omega],
        outputs=[dst.x, dst.v, dst.id, dst.radius, dst.omega],
        device=src.device,
    )
