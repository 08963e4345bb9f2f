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

from .grid import cell_of, unwrapped_column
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
    ring: int,
    to_left: wp.array[wp.int32],
    to_right: wp.array[wp.int32],
):
    """ring: periodic x over several slabs, the column count: a column is taken as the slab's
    window sees it (grid.unwrapped_column), so one wrapped past a face is still next to it."""
    i = wp.tid()
    left = 0
    right = 0
    if i >= bounds[0] and i < bounds[1]:
        col = unwrapped_column(cell_of(x[i], lower, inv_voxel, dims)[0], slab_lo - 1, slab_hi, ring)
        if col <= slab_lo:
            left = 1
        if col >= slab_hi - 1:
            right = 1
    to_left[i] = left
    to_right[i] = right


@wp.kernel(enable_backward=False)
def send_counts(left_slots: wp.array[wp.int32], right_slots: wp.array[wp.int32], n: int, counts: wp.array[wp.int32]):
    """counts = the last entries of the two inclusive scans (what each side sends)."""
    counts[0] = left_slots[n - 1]
    counts[1] = right_slots[n - 1]


class PrefixSelector:
    """The prefix-sum baseline for one device, at its best: flag, scan and compact are enqueued
    right after integration with no sync of their own, and the two send counts come back with
    the monitor's read-back (the sync every step has anyway), so selecting costs no extra sync."""

    def __init__(self, rotation: bool, slots: int, device, materials: bool = False, extra: tuple = ()):
        self.rotation = rotation
        self.extra = extra
        self.slots = slots
        self.materials = materials
        self.device = device
        self.capacity = 0
        self.counts = wp.zeros(2, dtype=wp.int32, device=device)
        self.out = {}

    def _ensure(self, n: int):
        """Flags, scans and send buffers for n entries (a send holds at most the owned ones)."""
        if n <= self.capacity and self.out:
            return
        self.capacity = max(n, 2 * self.capacity, 16)
        self.flags = [wp.zeros(self.capacity, dtype=wp.int32, device=self.device) for _ in range(2)]
        self.scans = [wp.zeros(self.capacity, dtype=wp.int32, device=self.device) for _ in range(2)]
        self.out = {side: State(self.capacity, self.rotation, self.device, self.slots, self.materials, self.extra) for side in ("left", "right")}

    def enqueue(self, state: State, bounds, n: int, slab, grid_args, ring: int = 0):
        """Flag the owned particles by their new column, scan, compact into the send buffers,
        and write the two counts: all on the current stream, nothing read back."""
        self._ensure(n)
        if n == 0:  # an empty slab sends nothing
            self.counts.zero_()
            return
        lower, inv_voxel, dims = grid_args[:3]
        wp.launch(flag_outgoing, dim=n, inputs=[state.x, bounds, n, slab[0], slab[1], lower, inv_voxel, dims, ring],
                  outputs=self.flags, device=self.device)
        for flags, scan, side in zip(self.flags, self.scans, ("left", "right")):
            wp.utils.array_scan(flags[:n], scan[:n], inclusive=True)
            move(state, self.out[side], n, "scatter", index=scan, flags=flags)
        wp.launch(send_counts, dim=1, inputs=[self.scans[0], self.scans[1], n], outputs=[self.counts],
                  device=self.device)

    def sends(self, counts) -> dict:
        """{"left": (State, 0, count), "right": ...} from the counts read back with the monitor."""
        return {"left": (self.out["left"], 0, int(counts[0])), "right": (self.out["right"], 0, int(counts[1]))}
