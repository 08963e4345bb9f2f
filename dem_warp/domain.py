"""Domain decomposition: the split planes m between slabs, on voxel-column boundaries.

A slab is a half-open range of global voxel columns [lo, hi). A device owns the particles whose
column lies in its slab and keeps ghosts from the one column on either side (ghost width g = d,
the interaction range), so its keep window is [lo - 1, hi]. Planes are chosen from the
per-column particle histogram, which the grid gives for free.

With periodic x over several slabs (`ring`) the slabs close into a ring: the first and the last
slab are neighbours across the wrap, and the keep windows are not clipped: slab 0 keeps column -1
(column n - 1 seen across the wrap) and the last slab column n (column 0), in the unwrapped
columns of grid.unwrapped_column. Every slab is then at least MIN_SLAB_COLUMNS wide, so each
window is narrower than the ring and sees at most one image of any column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_SLAB_COLUMNS = 2  # the neighbour-only sends of both selections need slabs this wide


@dataclass(frozen=True)
class Decomposition:
    splits: tuple  # K + 1 column indices: 0 = splits[0] < ... < splits[K] = n_columns
    ring: bool = False  # periodic x over several slabs: slab K - 1 and slab 0 are neighbours

    @property
    def n_devices(self) -> int:
        return len(self.splits) - 1

    @property
    def n_columns(self) -> int:
        return self.splits[-1]

    @property
    def narrowest(self) -> int:
        """Columns of the narrowest slab."""
        return int(np.min(np.diff(self.splits)))

    def slab(self, i: int) -> tuple:
        return self.splits[i], self.splits[i + 1]

    def keep_window(self, i: int) -> tuple:
        """Columns device i holds: its slab plus one ghost column each side (clipped at the
        domain's faces; on the ring the window goes one column past them, module doc)."""
        lo, hi = self.slab(i)
        if self.ring:
            return lo - 1, hi
        return max(lo - 1, 0), min(hi, self.n_columns - 1)

    def left_of(self, i: int) -> int | None:
        """The slab across slab i's lower plane (None at the domain's face)."""
        if i > 0:
            return i - 1
        return self.n_devices - 1 if self.ring else None

    def right_of(self, i: int) -> int | None:
        """The slab across slab i's upper plane (None at the domain's face)."""
        if i < self.n_devices - 1:
            return i + 1
        return 0 if self.ring else None

    def reaches(self, j: int, window: tuple, reach: int) -> bool:
        """Whether slab j's owned columns, widened by `reach`, meet the columns `window` (on the
        ring, any image of them)."""
        lo, hi = self.slab(j)
        shifts = (-self.n_columns, 0, self.n_columns) if self.ring else (0,)
        return any(lo - reach + s <= window[1] and hi - 1 + reach + s >= window[0] for s in shifts)

    def planes(self, lower_x: float, voxel: float) -> np.ndarray:
        """x positions of the interior split planes."""
        return lower_x + voxel * np.asarray(self.splits[1:-1], dtype=np.float64)

    @staticmethod
    def balanced(counts: np.ndarray, n_devices: int, ring: bool = False) -> "Decomposition":
        """Splits that make owned counts as even as one-column granularity allows.

        Each plane k_i is put where the cumulative count is nearest i N / K, within the range
        that leaves every slab at least MIN_SLAB_COLUMNS wide. On the ring the first plane stays
        at column 0 (the wrap).
        """
        counts = np.asarray(counts, dtype=np.int64)
        n_cols = len(counts)
        if n_devices == 1:  # one slab holds every column, however few
            return Decomposition((0, n_cols))
        if n_cols < MIN_SLAB_COLUMNS * n_devices:
            raise ValueError(
                f"{n_devices} devices need at least {MIN_SLAB_COLUMNS * n_devices} voxel columns along x, "
                f"the domain has {n_cols}"
            )
        cum = np.concatenate([[0], np.cumsum(counts)])  # cum[k] = particles in columns < k
        total = cum[-1]
        splits = [0]
        for i in range(1, n_devices):
            lo = splits[-1] + MIN_SLAB_COLUMNS
            hi = n_cols - MIN_SLAB_COLUMNS * (n_devices - i)
            candidates = np.arange(lo, hi + 1)
            target = total * i / n_devices
            splits.append(int(candidates[np.argmin(np.abs(cum[candidates] - target))]))
        splits.append(n_cols)
        return Decomposition(tuple(splits), ring)
