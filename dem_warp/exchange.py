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
  scatter the flagged ones into a compact send buffer. Exact for the direct neighbours.

Both rely on no particle moving a voxel in one step. On a step where one did (Courant number
>= 1), the simulation sends every slab's owned run to every slab within reach instead
(simulation.py), so neither selection is used and nothing depends on it.

A send is (state, begin, count): the receiver copies it with transport.copy_run.
"""

from __future__ import annotations


import warp as wp

from .grid import cell_of
from .state import State, move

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


class PrefixSelector:
    """Scratch arrays of the prefix-sum baseline for one device (allocated on first use)."""

    def __init__(self, rotation: bool, slots: int, device):
        self.rotation = rotation
        self.slots = slots
        self.device = device
        self.capacity = 0
        self.buffers = {}

    def _ensure(self, n: int, owned: int):
        if n > self.capacity or not self.buffers:  # an empty slab still gets (empty) buffers
            self.capacity = max(n, 2 * self.capacity, 16)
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
            out = self.buffers[side + "_state"]
            count = 0
            if n:
                wp.utils.array_scan(flags[:n], slots[:n], inclusive=True)
                move(state, out, n, "scatter", index=slots, flags=flags)
                count = int(slots[n - 1 : n].numpy()[0])
            sends[side] = (out, 0, count)
        return sends
