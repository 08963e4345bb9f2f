"""The neighbour grid: voxel side d, cells keyed with x outermost, particles sorted by (cell, id).

Memory is O(particles): there is no dense cell array. A particle's sort key packs its cell
(ix, iy, iz) into one int64 (ix outermost); a stable radix sort over just the cell bits orders
by cell, then `order_by_id` orders each cell's short run by global id, so the result is the
(cell, id) order whatever the input order was (two to four fewer radix passes than sorting ids
in the key). Neighbour cells are found by binary search in the sorted keys. Because x is the most significant field, one voxel column (fixed ix) is one
contiguous run of the sorted arrays, and the three z-neighbours of a cell form one contiguous
key range, so a particle reads 9 runs (27 voxels) with 9 searches.

Entries that must not survive into the next step (stale ghosts, particles outside the device's
keep window) get the dead key, one above every live key: the sort itself compacts them away.

A key's column field is the column plus one: a padding column on either side of the domain. With
periodic x over several slabs (the ring, domain.py) a slab's ghosts from across the wrap keep their
wrapped positions but take the unwrapped column next to the slab (-1 left of column 0, n right of
column n - 1: `unwrapped_column`), so a slab's window stays one contiguous key range, left ghosts
first, and its columns are searched without a wrap; pair distances take the minimum image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._warp import wp  # Warp with dem_warp's settings, before the first kernel is defined


DENSE_CELLS = 8  # a cell-start table when the domain has at most this many cells per particle


@dataclass(frozen=True)
class GridSpec:
    """The global voxel lattice: the same origin and side on every device."""

    lower: tuple  # domain lower corner: column 0 starts here
    voxel: float  # d, the largest particle diameter
    dims: tuple  # voxels per axis covering the domain
    bits: tuple  # key bits per axis
    n_particles: int

    @staticmethod
    def build(lower, upper, voxel: float, n_particles: int, periodic: tuple = ()) -> "GridSpec":
        """periodic: axes ("x", "y", "z") that wrap. Such an axis gets floor(L / d) cells, the last one
        wider than d (cell_of clamps into it), so the cells next to a face across the wrap still
        hold every partner within d; it needs at least 3, so that the 3 neighbour rows differ."""
        dims = []
        for a, (lo, hi) in enumerate(zip(lower, upper)):
            if "xyz"[a] in periodic:
                n = math.floor((hi - lo) / voxel)
                if n < 3:
                    raise ValueError(
                        f"domain.periodic: the periodic axis {'xyz'[a]!r} is {hi - lo:g} m long, less than 3 voxels of "
                        f"side {voxel:g} (the largest diameter, times 1 + skin with contact candidates); lengthen it to at "
                        f"least {3 * voxel:g} m")
                dims.append(n)
            else:
                dims.append(max(1, math.ceil((hi - lo) / voxel)))
        dims = tuple(dims)
        spans = (dims[0] + 2, dims[1], dims[2])  # x: the padding column on either side (module doc)
        bits = tuple(max(1, math.ceil(math.log2(n))) if n > 1 else 1 for n in spans)
        if sum(bits) > 62:
            raise ValueError(
                f"the domain spans {dims} voxels of side {voxel:g}: the cell sort key needs {sum(bits)} bits, "
                "at most 62 are available; shrink the domain or enlarge the particles"
            )
        return GridSpec(tuple(float(v) for v in lower), float(voxel), dims, bits, n_particles)

    @property
    def dense(self) -> bool:
        """Whether a cell-start table pays: the domain holds at most DENSE_CELLS cells per
        particle, so the table stays O(particles). Sparse domains use binary search only."""
        return self.dims[0] * self.dims[1] * self.dims[2] <= DENSE_CELLS * self.n_particles

    def window_cells(self, window: tuple) -> int:
        """Cells of the columns [window[0], window[1]]: the size of a device's cell-start table."""
        return (window[1] - window[0] + 1) * self.dims[1] * self.dims[2]

    @property
    def key_bits(self) -> int:
        return sum(self.bits)

    @property
    def dead_key(self) -> int:
        return 1 << self.key_bits

    @property
    def n_columns(self) -> int:
        return self.dims[0]

    def column_key(self, column: int) -> int:
        """Smallest key of (unwrapped) voxel column `column`, -1 to n_columns (module doc); the
        next column's gives the end of a column."""
        return (column + 1) << (self.bits[1] + self.bits[2])

    def columns_of(self, x: np.ndarray) -> np.ndarray:
        """Column index of positions, with exactly the float32 arithmetic of the kernels."""
        inv = np.float32(1.0 / self.voxel)
        c = np.floor((x[:, 0].astype(np.float32) - np.float32(self.lower[0])) * inv)
        return np.clip(c, 0, self.dims[0] - 1).astype(np.int64)

    def window_columns(self, x: np.ndarray, window: tuple, ring: bool) -> np.ndarray:
        """Columns of positions as a device with keep window `window` sees them: on the ring the
        image nearest the window (unwrapped_column), else columns_of."""
        c = self.columns_of(x)
        if not ring:
            return c
        n, centre2 = self.dims[0], window[0] + window[1]
        return np.where(2 * c - centre2 > n, c - n, np.where(centre2 - 2 * c > n, c + n, c))

    def kernel_args(self):
        """(lower, inv_voxel, dims, shift_x, shift_y) as passed to the kernels."""
        return (
            wp.vec3(*self.lower),
            float(np.float32(1.0 / self.voxel)),
            wp.vec3i(*self.dims),
            self.bits[1] + self.bits[2],
            self.bits[2],
        )


@wp.func
def axis_cell(x: float, lower: float, inv_voxel: float, n: int) -> int:
    c = wp.clamp(wp.floor((x - lower) * inv_voxel), 0.0, float(n - 1))
    return wp.clamp(int(c), 0, n - 1)


@wp.func
def cell_of(x: wp.vec3, lower: wp.vec3, inv_voxel: float, dims: wp.vec3i) -> wp.vec3i:
    """Voxel of a position, clamped to the domain (clamping keeps every contact findable)."""
    return wp.vec3i(
        axis_cell(x[0], lower[0], inv_voxel, dims[0]),
        axis_cell(x[1], lower[1], inv_voxel, dims[1]),
        axis_cell(x[2], lower[2], inv_voxel, dims[2]),
    )


@wp.func
def unwrapped_column(c: int, window_lo: int, window_hi: int, ring: int) -> int:
    """Column c as a slab with columns [window_lo, window_hi] sees it: with `ring` = n columns
    (periodic x over several slabs) the image c - n, c or c + n nearest the window's centre (at
    most one image lies in a window narrower than n); ring = 0: c."""
    if ring > 0:
        centre2 = window_lo + window_hi
        if 2 * c - centre2 > ring:
            return c - ring
        if centre2 - 2 * c > ring:
            return c + ring
    return c


@wp.func
def cell_key(ix: int, iy: int, iz: int, shift_x: int, shift_y: int) -> wp.int64:
    """ix: -1 to n_columns (the padding columns, module doc)."""
    return (
        (wp.int64(ix + 1) << wp.int64(shift_x))
        | (wp.int64(iy) << wp.int64(shift_y))
        | wp.int64(iz)
    )


@wp.func
def lower_bound(keys: wp.array[wp.int64], begin: int, end: int, key: wp.int64) -> int:
    lo = begin
    hi = end
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def gallop(keys: wp.array[wp.int64], begin: int, end: int, key: wp.int64) -> int:
    """lower_bound starting from `begin`, for a key known to lie a short way ahead of it
    (the next (x, y) row of the same column): O(log distance) instead of O(log n)."""
    step = int(1)
    lo = begin
    while lo + step < end and keys[lo + step] < key:
        lo = lo + step
        step = step * 2
    return lower_bound(keys, lo, wp.min(lo + step + 1, end), key)


@wp.kernel
def compute_cell_keys(
    x: wp.array[wp.vec3],
    pid: wp.array[wp.int32],
    prev_bounds: wp.array[wp.int32],
    keep_lo: int,
    keep_hi: int,
    slab_lo: int,
    slab_hi: int,
    lower: wp.vec3,
    inv_voxel: float,
    dims: wp.vec3i,
    shift_x: int,
    shift_y: int,
    dead_key: wp.int64,
    ring: int,
    keys: wp.array[wp.int64],
    order: wp.array[wp.int32],
    migrated: wp.array[wp.int32],
):
    """Key = cell; dead for last step's ghosts, for removed entries (id < 0: outlets.py) and for
    columns outside [keep_lo, keep_hi].

    Arrivals (entries past last step's live ones) that land in the slab are counted as migrated.
    ring: periodic x over several slabs, the number of columns (unwrapped_column), else 0.
    """
    i = wp.tid()
    order[i] = i
    c = cell_of(x[i], lower, inv_voxel, dims)
    col = unwrapped_column(c[0], keep_lo, keep_hi, ring)
    stale = i < prev_bounds[0] or (i >= prev_bounds[1] and i < prev_bounds[2]) or pid[i] < 0
    if stale or col < keep_lo or col > keep_hi:
        keys[i] = dead_key
    else:
        keys[i] = cell_key(col, c[1], c[2], shift_x, shift_y)
        if i >= prev_bounds[2] and col >= slab_lo and col < slab_hi:
            wp.atomic_add(migrated, 0, 1)


@wp.kernel(enable_backward=False)
def order_by_id(
    keys: wp.array[wp.int64],
    order: wp.array[wp.int32],
    pid: wp.array[wp.int32],
    n: int,
    dead_key: wp.int64,
    out: wp.array[wp.int32],
):
    """out = `order` (sorted by cell) with each cell's run ordered by id: the sorted entry p
    goes to its run's start plus the number of run members with a smaller id. Runs are a
    cell's particles (about one in a dense bed); dead entries keep their place."""
    p = wp.tid()
    k = keys[p]
    o = order[p]
    if k == dead_key:
        out[p] = o
        return
    a = p
    while a > 0 and keys[a - 1] == k:
        a -= 1
    b = p + 1
    while b < n and keys[b] == k:
        b += 1
    me = pid[o]
    rank = a
    for j in range(a, b):
        if pid[order[j]] < me:
            rank += 1
    out[rank] = o


@wp.kernel
def count_cells(
    x: wp.array[wp.vec3],
    bounds: wp.array[wp.int32],
    window_lo: int,
    window_hi: int,
    ring: int,
    lower: wp.vec3,
    inv_voxel: float,
    dims: wp.vec3i,
    counts: wp.array[wp.int32],
):
    """Particles per cell of the window (x, y, z order); an exclusive scan makes them starts."""
    i = wp.tid()
    if i < bounds[2]:
        c = cell_of(x[i], lower, inv_voxel, dims)
        col = unwrapped_column(c[0], window_lo, window_hi, ring)
        wp.atomic_add(counts, ((col - window_lo) * dims[1] + c[1]) * dims[2] + c[2], 1)


@wp.kernel
def search_keys(
    keys: wp.array[wp.int64], n: int, queries: wp.array[wp.int64], out: wp.array[wp.int32]
):
    """out[q] = first sorted index whose key >= queries[q] (column starts, live count)."""
    q = wp.tid()
    out[q] = lower_bound(keys, 0, n, queries[q])
