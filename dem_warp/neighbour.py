"""Contact candidates with a skin (a Verlet list), rebuilt only when needed.

With `neighbor.list = "skin"` the grid's voxel is the largest diameter plus the skin s, and a
rebuild step does today's grid build (keys, sort, reorder, the exchange merged), then one list
build (contact.contact_kernel with build=True): for each owned particle every particle within
r_i + r_j + s, in partner-id order, then every wall plane nearer than r_i + s (-2 - w, in wall
order), in a row of `width` entries. The steps between rebuilds do no keys, no sort and no
move: half_list.py walks the rows (each pair evaluated once; contact.list_force_kernel with
neighbor.newton = false, by both rows). A rebuild comes when the largest displacement
of an owned centre since the build exceeds s / 2 (integrate.py's DISPLACEMENT slot, over all
devices), so at every force evaluation both partners of a contact moved at most s / 2 and every
pair within r_i + r_j was within r_i + r_j + s at the build: the list is complete. The particle
set changing (insertion, an outlet removal, a rebalance) forces one too.

Id order makes each force sum independent of when the list was built and of the array order:
K devices give bitwise one device's trajectory and the rebuild schedule (the skin) changes no
result. With tangential history each candidate keeps its spring in its own entry; before a
rebuild pack_springs writes the non-zero ones into the particle's slots (partner id, xi), the
sort and the exchange carry the slots as in every-step mode, and the list build reads each new
candidate's spring back from them (zero for a new contact).

Rows are laid out row-major (entry k of particle i at i * width + k) on the CPU, where one
thread walks one row, and slot-major (k * rows + i) on a GPU, where neighbouring threads then
read neighbouring entries. A row too short for a particle is grown and the list rebuilt at once
(a read-back after the build; nothing is dropped).
"""

from __future__ import annotations

import numpy as np

from ._warp import wp

#: entries per row at the start: a dense monodisperse bed with a skin of 0.1 d has ~8-12
#: candidates; a row too short grows (to the need plus GROW_MARGIN) at its first build
FIRST_WIDTH = 16
GROW_MARGIN = 1.25


class CandidateList:
    """The candidate rows of one device: index of each candidate, its spring (history), the
    candidate count and the build position of each entry; with `halves` (half_list.py) also
    each entry's link and the pairs' slots; with `split` (contact.PASSES' two launches) a second
    spring buffer."""

    def __init__(self, device, history: bool, rows: int = 1, width: int = 1, halves: bool = False,
                 rotation: bool = False, split: bool = False):
        self.device = device
        self.history = history
        self.halves = halves
        self.split = split  # springs double-buffered (xi read, xi_next written)
        self.rotation = rotation
        self.width = width
        self.rows = 0
        self._allocate(rows)

    def _allocate(self, rows: int):
        self.rows = rows
        self.cand = wp.zeros(rows * self.width, dtype=wp.int32, device=self.device)
        self.count = wp.zeros(rows, dtype=wp.int32, device=self.device)
        self.xi = wp.zeros(rows * self.width if self.history else 1, dtype=wp.vec3, device=self.device)
        self.xi_next = wp.zeros_like(self.xi) if self.split and self.history else self.xi
        self.x_build = wp.zeros(rows, dtype=wp.vec3, device=self.device)
        entries = rows * self.width if self.halves else 1  # half_list.py's links, and its slots (at most one per entry)
        per_row = rows if self.halves else 1
        self.link = wp.zeros(entries, dtype=wp.int32, device=self.device)
        self.slot_count = wp.zeros(per_row, dtype=wp.int32, device=self.device)
        self.slot_first = wp.zeros(per_row, dtype=wp.int32, device=self.device)
        self.springs = wp.zeros(per_row if self.history else 1, dtype=wp.int32, device=self.device)
        self.pair_f = wp.zeros(entries, dtype=wp.vec3, device=self.device)
        self.pair_t = wp.zeros(entries if self.rotation else 1, dtype=wp.vec3, device=self.device)
        self.pair_xi = wp.zeros(entries if self.history else 1, dtype=wp.vec3, device=self.device)

    def ensure(self, rows: int, width: int | None = None):
        """Room for `rows` particles of `width` entries; contents are dropped (a build follows)."""
        width = self.width if width is None else width
        if rows != self.rows or width != self.width:
            self.width = width
            self._allocate(rows)

    def swap_springs(self):
        """After a step's force launches: the springs they wrote become the ones the next reads."""
        self.xi, self.xi_next = self.xi_next, self.xi

    def grow_to(self, needed: int) -> int:
        """A width for rows that needed `needed` entries."""
        return max(int(needed * GROW_MARGIN) + 1, self.width + 1)

    @property
    def strides(self) -> tuple:
        """(row stride, entry stride) of the layout (module doc)."""
        return (1, self.rows) if wp.get_device(self.device).is_cuda else (self.width, 1)

    def mean_count(self, begin: int, end: int) -> float:
        """Candidates per particle of the owned run [begin, end) (host read; stats only)."""
        if end <= begin or end > self.rows:  # nothing built yet
            return 0.0
        return float(np.mean(self.count[begin:end].numpy()))
