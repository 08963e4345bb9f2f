"""Send-set selection: what each neighbour needs after this step's integration.

The right neighbour of a slab [lo, hi) needs every particle now in column >= hi - 1: the
escaped ones (EP, now beyond the plane) and its new ghosts (GP, within g = d of it). The left
neighbour needs every particle now in column <= lo. Two ways to find them:

- "grid" (Harada's method): when no particle moved a voxel this step (Courant number < 1),
  SP = EP + GP lay in the two columns next to the plane when the grid was built, and with x
  outermost those columns are one contiguous run of the sorted arrays. The send set is that
  run, read off the grid's column bounds: no flag, no scan, no packing. It sends a superset;
  the receiver's keep window drops the rest in its next sort.
- "prefix" (the baseline): flag each owned particle by its new position, inclusive prefix sum,
  scatter the flagged ones into a compact send buffer. Exact, and correct at any Courant number.

A send is (state, begin, count): the receiver copies it with transport.copy_run.
"""

from __future__ import annotations

import functools

import warp as wp

from .grid import cell_of
from .state import State

SELECTIONS = ("grid", "prefix")


@wp.kernel(enable_backward=False)
def flag_outgoing(
    x: wp.array[wp.vec3],
    bounds: wp.array[wp.int32],
    n: int,
    slab_lo: int,
    slab_hi: int,
    lower: wp.vec3,
    inv_voxel: float,
    dims: wp.vec3i,
    to_left: wp.array[wp.int32],
    to_right: wp.array[wp.int32],
):
    i = wp.tid()
    left = 0
    right = 0
    if i >= bounds[0] and i < bounds[1]:
        col = cell_of(x[i], lower, inv_voxel, dims)[0]
        if col <= slab_lo:
            left = 1
        if col >= slab_hi - 1:
            right = 1
    to_left[i] = left
    to_right[i] = right


@functools.cache
def scatter_kernel(rotation: bool):
    @wp.kernel(enable_backward=False, module="unique")
    def scatter_flagged(
        flags: wp.array[wp.int32],
        slots: wp.array[wp.int32],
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
        if flags[i] == 0:
            return
        s = slots[i] - 1  # inclusive scan
        x_out[s] = x[i]
        v_out[s] = v[i]
        pid_out[s] = pid[i]
        radius_out[s] = radius[i]
        if wp.static(rotation):
            omega_out[s] = omega[i]

    return scatter_flagged


@wp.kernel(enable_backward=False)
def scatter_slots(
    flags: wp.array[wp.int32],
    slots: wp.array[wp.int32],
    width: int,
    hist_id: wp.array[wp.int32],
    hist_xi: wp.array[wp.vec3],
    hist_id_out: wp.array[wp.int32],
    hist_xi_out: wp.array[wp.vec3],
):
    """The contact slots of flagged entries follow them into the send buffer."""
    k = wp.tid()
    i = k / width
    if flags[i] == 0:
        return
    dst = (slots[i] - 1) * width + k % width
    hist_id_out[dst] = hist_id[k]
    hist_xi_out[dst] = hist_xi[k]


class PrefixSelector:
    """Scratch arrays of the prefix-sum baseline for one device (allocated on first use)."""

    def __init__(self, rotation: bool, slots: int, device):
        self.rotation = rotation
        self.slots = slots
        self.device = device
        self.capacity = 0
        self.buffers = {}

    def _ensure(self, n: int, owned: int):
        if n > self.capacity:
            self.capacity = max(n, 2 * self.capacity)
            for side in ("left", "right"):
                self.buffers[side] = (
                    wp.zeros(self.capacity, dtype=wp.int32, device=self.device),
                    wp.zeros(self.capacity, dtype=wp.int32, device=self.device),
                )
        for side in ("left", "right"):
            buf = self.buffers.get(side + "_state")
            if buf is None or buf.capacity < owned:
                self.buffers[side + "_state"] = State(max(owned, 16), self.rotation, self.device, self.slots)

    def select(self, state: State, bounds, n: int, owned: int, slab, grid_args):
        """Flag, scan and compact; returns {"left": (State, 0, count), "right": ...}."""
        self._ensure(n, owned)
        (fl, sl), (fr, sr) = self.buffers["left"], self.buffers["right"]
        lower, inv_voxel, dims = grid_args[:3]
        wp.launch(
            flag_outgoing,
            dim=n,
            inputs=[state.x, bounds, n, slab[0], slab[1], lower, inv_voxel, dims],
            outputs=[fl, fr],
            device=self.device,
        )
        sends = {}
        for side, flags, slots in (("left", fl, sl), ("right", fr, sr)):
            wp.utils.array_scan(flags[:n], slots[:n], inclusive=True)
            out = self.buffers[side + "_state"]
            wp.launch(
                scatter_kernel(self.rotation),
                dim=n,
                inputs=[flags, slots, state.x, state.v, state.id, state.radius, state.omega],
                outputs=[out.x, out.v, out.id, out.radius, out.omega],
                device=self.device,
            )
            if self.slots:
                wp.launch(scatter_slots, dim=n * self.slots,
                          inputs=[flags, slots, self.slots, state.hist_id, state.hist_xi],
                          outputs=[out.hist_id, out.hist_xi], device=self.device)
            count = int(slots[n - 1 : n].numpy()[0]) if n else 0
            sends[side] = (out, 0, count)
        return sends
