"""State: what changes each step, for the particles one device holds (owned + ghosts).

Carried fields travel with a particle through sorting, exchange and migration: position x,
velocity v, global id, radius; spin omega only when the model rotates (has friction); the
material index only when the scene has several materials (model.tables); and, with tangential
history, `slots` contact slots per particle (partner id, tangential spring
displacement) laid out as entry i's slots at [i * slots, (i + 1) * slots). `extra` fields are
carried fields a feature module adds (mesh_contact.SLOT_FIELDS: (name, dtype, width, fill)).
Scratch fields (force, torque, the next step's slots) are recomputed each step and never travel.
"""

from __future__ import annotations

import functools

import numpy as np

from ._warp import wp  # Warp with dem_warp's settings, before the first kernel is defined

EMPTY_SLOT = -1  # partner id of an unused slot; walls are -2 - wall index

#: carried field -> its name in Simulation.gather(); renamed back, gathered arrays restart a run
GATHERED = {"x": "position", "v": "velocity", "id": "id", "radius": "radius", "omega": "angular_velocity",
            "material": "material", "hist_id": "contact_partner", "hist_xi": "contact_displacement",
            "mesh_tag": "mesh_contact_mesh", "mesh_normal": "mesh_contact_normal", "mesh_xi": "mesh_contact_displacement"}


class State:
    """Particle arrays of one device, with room for `capacity` entries."""

    def __init__(self, capacity: int, rotation: bool, device, slots: int = 0, materials: bool = False, extra: tuple = (),
                 buffered: bool = False):
        self.rotation = rotation
        self.buffered = buffered  # x, v, omega double-buffered: a force launch that integrates writes the next ones
        self.extra = {name: (dtype, width, fill) for name, dtype, width, fill in extra}
        self.slots = slots
        self.materials = materials
        self.device = device
        self.capacity = 0
        self.carried = ("x", "v", "id", "radius") + (("omega",) if rotation else ()) + (
            ("material",) if materials else ()) + (("hist_id", "hist_xi") if slots else ()) + tuple(self.extra)
        self.omega = self.material = self.torque = self.hist_id = self.hist_xi = self.hist_id_next = self.hist_xi_next = None
        self.x_next = self.v_next = self.omega_next = None
        self.grow(capacity, keep=0)
        # The fields a model does not use are one element, never read, rather than None: an array
        # passed as None turns off the fast (contiguous) indexing of every array of a Warp CPU
        # kernel (the integrate kernel ran 15 % slower with one None array).
        for name, used, dtype in (("omega", rotation, wp.vec3), ("torque", rotation, wp.vec3),
                                  ("material", materials, wp.int32), ("hist_id", slots, wp.int32),
                                  ("hist_xi", slots, wp.vec3), ("hist_id_next", slots, wp.int32),
                                  ("hist_xi_next", slots, wp.vec3)):
            if not used:
                setattr(self, name, wp.zeros(1, dtype=dtype, device=device))

    def dtype_of(self, name):
        """The Warp dtype of a carried field."""
        if name in self.extra:
            return self.extra[name][0]
        return {"id": wp.int32, "radius": wp.float32, "hist_id": wp.int32, "material": wp.int32}.get(name, wp.vec3)

    @property
    def dynamic(self) -> tuple:
        """The fields a step changes (x, v, omega): what a ghost refresh between list rebuilds copies."""
        return ("x", "v") + (("omega",) if self.rotation else ())

    def width(self, name) -> int:
        """Array elements per particle entry."""
        if name in self.extra:
            return self.extra[name][1]
        return self.slots if name.startswith("hist") else 1

    def _new(self, name, count: int):
        """A fresh field: empty slots (partner -1, or the extra field's fill), zeros elsewhere."""
        fill = EMPTY_SLOT if name == "hist_id" else self.extra[name][2] if name in self.extra else 0
        if fill:
            return wp.full(count, fill, dtype=self.dtype_of(name), device=self.device)
        return wp.zeros(count, dtype=self.dtype_of(name), device=self.device)

    def grow(self, capacity: int, keep: int):
        """Enlarge to `capacity`, keeping the first `keep` entries of every carried field."""
        if capacity <= self.capacity:
            return
        for name in self.carried:
            new = self._new(name, capacity * self.width(name))
            if keep:
                wp.copy(new, getattr(self, name), count=keep * self.width(name))
            setattr(self, name, new)
        self.f = wp.zeros(capacity, dtype=wp.vec3, device=self.device)
        if self.rotation:
            self.torque = wp.zeros(capacity, dtype=wp.vec3, device=self.device)
        if self.slots:
            self.hist_id_next = wp.zeros(capacity * self.slots, dtype=wp.int32, device=self.device)
            self.hist_xi_next = wp.zeros(capacity * self.slots, dtype=wp.vec3, device=self.device)
        if self.buffered:
            for name in self.dynamic:
                setattr(self, name + "_next", wp.zeros(capacity, dtype=wp.vec3, device=self.device))
        self.capacity = capacity

    def swap_dynamic(self):
        """Make the x, v, omega a force launch that integrates just wrote the current ones (their
        owned rows; the ghosts' come with the next refresh, the next grid build drops the rest)."""
        for name in self.dynamic:
            current, following = getattr(self, name), getattr(self, name + "_next")
            setattr(self, name, following)
            setattr(self, name + "_next", current)

    def swap_history(self):
        """Make the slots the contact kernel just wrote the current ones."""
        self.hist_id, self.hist_id_next = self.hist_id_next, self.hist_id
        self.hist_xi, self.hist_xi_next = self.hist_xi_next, self.hist_xi

    def load(self, arrays: dict, offset: int = 0, fields: tuple | None = None):
        """Write host arrays (keys as in `carried`, or `fields` of them; slots (n, slots[, 3])) at `offset`."""
        fields = fields or self.carried
        n = len(arrays[fields[0]])
        for name in fields:
            w = self.width(name)
            if name not in arrays and name in self.extra:  # new particles: empty extra fields
                if n:
                    wp.copy(getattr(self, name), self._new(name, n * w), dest_offset=offset * w, count=n * w)
                continue
            host = np.ascontiguousarray(arrays[name]).reshape((n * w, 3) if self.dtype_of(name) == wp.vec3 else (n * w,))
            src = wp.array(host, dtype=self.dtype_of(name), device=self.device)
            wp.copy(getattr(self, name), src, dest_offset=offset * w, count=n * w)

    def read(self, begin: int, end: int, fields: tuple | None = None) -> dict:
        """Host copies of entries [begin, end) of every carried field, or of `fields` (slots as (n, slots[, 3]))."""
        out = {}
        for name in fields or self.carried:
            w = self.width(name)
            a = getattr(self, name)[begin * w:end * w].numpy()
            out[name] = a.reshape((end - begin, w) + a.shape[1:]) if w > 1 else a
        return out


@functools.cache
def source_and_destination(mode: str):
    """The (source, destination, moves) of entry i for a move mode (see move_kernel)."""

    @wp.func
    def pair(i: int, index: wp.array[wp.int32], flags: wp.array[wp.int32], begin: int, offset: int):
        s = begin + i
        d = offset + i
        moves = int(1)
        if wp.static(mode == "gather"):
            s = index[i]
        if wp.static(mode == "scatter"):
            moves = flags[i]
            d = index[i] - 1
        return wp.vec3i(s, d, moves)

    return pair


@functools.cache
def move_kernel(rotation: bool, mode: str, materials: bool = False):
    """dst[d] = src[s] for every carried field but the slots; the pair (s, d) by mode:
    "gather" s = index[i], d = i (the grid's sort permutation); "scatter" flagged i only,
    s = i, d = index[i] - 1 (an inclusive scan of the flags); "copy" s = begin + i, d = offset + i."""

    @wp.kernel(enable_backward=False, module="unique")
    def move_particles(
        index: wp.array[wp.int32],
        flags: wp.array[wp.int32],
        begin: int,
        offset: int,
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        pid: wp.array[wp.int32],
        radius: wp.array[wp.float32],
        omega: wp.array[wp.vec3],
        material: wp.array[wp.int32],
        x_out: wp.array[wp.vec3],
        v_out: wp.array[wp.vec3],
        pid_out: wp.array[wp.int32],
        radius_out: wp.array[wp.float32],
        omega_out: wp.array[wp.vec3],
        material_out: wp.array[wp.int32],
    ):
        sd = wp.static(source_and_destination(mode))(wp.tid(), index, flags, begin, offset)
        if sd[2] == 0:
            return
        s = sd[0]
        d = sd[1]
        x_out[d] = x[s]
        v_out[d] = v[s]
        pid_out[d] = pid[s]
        radius_out[d] = radius[s]
        if wp.static(rotation):
            omega_out[d] = omega[s]
        if wp.static(materials):
            material_out[d] = material[s]

    return move_particles


@functools.cache
def move_slots_kernel(mode: str, per_particle: bool = False):
    """The contact slots follow their particles, (s, d) as move_kernel. One thread per slot
    (dim count * width: neighbouring threads touch neighbouring slots, coalesced on a GPU) or,
    per_particle, one thread per particle looping its width slots (dim count: on the CPU each
    thread is a loop iteration, so this does 1/width the index arithmetic and flag reads)."""

    @wp.kernel(enable_backward=False, module="unique")
    def move_slots(
        index: wp.array[wp.int32],
        flags: wp.array[wp.int32],
        begin: int,
        offset: int,
        width: int,
        hist_id: wp.array[wp.int32],
        hist_xi: wp.array[wp.vec3],
        hist_id_out: wp.array[wp.int32],
        hist_xi_out: wp.array[wp.vec3],
    ):
        k = wp.tid()
        sd = wp.static(source_and_destination(mode))(k / width, index, flags, begin, offset)
        if sd[2] == 0:
            return
        s = sd[0]
        d = sd[1]
        hist_id_out[d * width + k % width] = hist_id[s * width + k % width]
        hist_xi_out[d * width + k % width] = hist_xi[s * width + k % width]

    @wp.kernel(enable_backward=False, module="unique")
    def move_particle_slots(
        index: wp.array[wp.int32],
        flags: wp.array[wp.int32],
        begin: int,
        offset: int,
        width: int,
        hist_id: wp.array[wp.int32],
        hist_xi: wp.array[wp.vec3],
        hist_id_out: wp.array[wp.int32],
        hist_xi_out: wp.array[wp.vec3],
    ):
        sd = wp.static(source_and_destination(mode))(wp.tid(), index, flags, begin, offset)
        if sd[2] == 0:
            return
        s = sd[0]
        d = sd[1]
        for j in range(width):
            hist_id_out[d * width + j] = hist_id[s * width + j]
            hist_xi_out[d * width + j] = hist_xi[s * width + j]

    return move_particle_slots if per_particle else move_slots


def move(src: State, dst: State, count: int, mode: str, index=None, flags=None, begin: int = 0, offset: int = 0):
    """Move `count` particles (all carried fields) from src to dst on their device; see move_kernel."""
    args = [index, flags, begin, offset]
    wp.launch(move_kernel(src.rotation, mode, src.materials), dim=count,
              inputs=args + [src.x, src.v, src.id, src.radius, src.omega, src.material],
              outputs=[dst.x, dst.v, dst.id, dst.radius, dst.omega, dst.material], device=dst.device)
    if src.slots:
        cpu = wp.get_device(dst.device).is_cpu  # per particle on the CPU, per slot (coalesced) on a GPU
        wp.launch(move_slots_kernel(mode, cpu), dim=count if cpu else count * src.slots,
                  inputs=args + [src.slots, src.hist_id, src.hist_xi], outputs=[dst.hist_id, dst.hist_xi],
                  device=dst.device)
    for name, (dtype, width, _) in src.extra.items():
        wp.launch(move_field_kernel(mode, dtype), dim=count, inputs=args + [width, getattr(src, name)],
                  outputs=[getattr(dst, name)], device=dst.device)


@wp.func
def copy_dynamic_entry(x: wp.array[wp.vec3], v: wp.array[wp.vec3], omega: wp.array[wp.vec3], s: int, rotation: int,
                       x_out: wp.array[wp.vec3], v_out: wp.array[wp.vec3], omega_out: wp.array[wp.vec3], d: int):
    x_out[d] = x[s]
    v_out[d] = v[s]
    if rotation != 0:
        omega_out[d] = omega[s]


@wp.kernel(enable_backward=False)
def copy_dynamic_kernel(
    begin: int,
    count: int,
    offset: int,
    begin_b: int,
    offset_b: int,
    rotation: int,
    x: wp.array[wp.vec3],
    v: wp.array[wp.vec3],
    omega: wp.array[wp.vec3],
    x_b: wp.array[wp.vec3],
    v_b: wp.array[wp.vec3],
    omega_b: wp.array[wp.vec3],
    x_out: wp.array[wp.vec3],
    v_out: wp.array[wp.vec3],
    omega_out: wp.array[wp.vec3],
):
    """dst[offset + i] = src[begin + i] for x, v (and omega with rotation), i < count; the threads
    past count copy a second run (b) to offset_b: a slab's two ghost refreshes in one launch
    instead of one copy per field and side (a launch argument for rotation: one kernel for all)."""
    t = wp.tid()
    if t < count:
        copy_dynamic_entry(x, v, omega, begin + t, rotation, x_out, v_out, omega_out, offset + t)
    else:
        copy_dynamic_entry(x_b, v_b, omega_b, begin_b + t - count, rotation, x_out, v_out, omega_out,
                           offset_b + t - count)


def copy_dynamic_launch(runs: list, dst: State) -> tuple:
    """(kernel, dim, inputs, outputs) copying the step's changing fields (State.dynamic) of up to
    two runs ((src, begin, count, offset) each, src on dst's device) into dst, in one launch."""
    (a, begin, count, offset), (b, begin_b, count_b, offset_b) = (list(runs) + [(dst, 0, 0, 0)] * 2)[:2]
    return (copy_dynamic_kernel, count + count_b,
            [begin, count, offset, begin_b, offset_b, int(dst.rotation), a.x, a.v, a.omega, b.x, b.v, b.omega],
            [dst.x, dst.v, dst.omega])


def copy_dynamic(src: State, begin: int, count: int, dst: State, offset: int):
    """The step's changing fields (State.dynamic) of `count` entries, src to dst on one device."""
    kernel, dim, inputs, outputs = copy_dynamic_launch([(src, begin, count, offset)], dst)
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dst.device)


@functools.cache
def move_field_kernel(mode: str, dtype):
    """An extra carried field (width elements per particle) follows its particles, (s, d) as move_kernel."""

    def move_field(index, flags, begin, offset, width, src, dst):
        sd = wp.static(source_and_destination(mode))(wp.tid(), index, flags, begin, offset)
        if sd[2] == 0:
            return
        for j in range(width):
            dst[sd[1] * width + j] = src[sd[0] * width + j]

    # annotations as objects: this module's postponed (string) annotations cannot name the closure's dtype
    move_field.__annotations__ = {"index": wp.array(dtype=wp.int32), "flags": wp.array(dtype=wp.int32), "begin": int,
                                  "offset": int, "width": int, "src": wp.array(dtype=dtype), "dst": wp.array(dtype=dtype)}
    return wp.kernel(move_field, enable_backward=False, module="unique")
