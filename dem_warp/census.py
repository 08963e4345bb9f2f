"""The particle census: a device-side count and id checksum of the owned particles.

Nothing may be lost or duplicated between slabs, however a step went. Each device reduces
(count, sum of mix(id)) over the particles it owns after a step's outlets; the host sums these
over every device and rank and compares them with the expected (N, checksum): the initial
particles, plus those inserted, minus those the outlets removed (their tallies hold the same
sums, outlets.py). mix is the splitmix64 finaliser and the sum wraps mod 2^64, so a lost particle, a duplicate, or a loss hidden by a
duplicate of another id all change the checksum (a collision needs a 2^-64 coincidence).
"""

from __future__ import annotations

import numpy as np

from ._warp import wp  # Warp with dem_warp's settings, before the first kernel is defined

COUNT, CHECKSUM = 0, 1
CENSUS_SIZE = 2

_GOLDEN, _MIX1, _MIX2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB


@wp.func
def mix_id(i: wp.int32) -> wp.uint64:
    z = wp.uint64(i) + wp.uint64(_GOLDEN)
    z = (z ^ (z >> wp.uint64(30))) * wp.uint64(_MIX1)
    z = (z ^ (z >> wp.uint64(27))) * wp.uint64(_MIX2)
    return z ^ (z >> wp.uint64(31))


@wp.kernel(enable_backward=False)
def owned_census(pid: wp.array[wp.int32], bounds: wp.array[wp.int32], census: wp.array[wp.uint64]):
    """census += (1, mix(id)) for every owned entry [bounds[0], bounds[1]) not removed (id >= 0)."""
    i = wp.tid()
    if i >= bounds[0] and i < bounds[1] and pid[i] >= 0:
        wp.atomic_add(census, COUNT, wp.uint64(1))
        wp.atomic_add(census, CHECKSUM, mix_id(pid[i]))


def checksum(ids: np.ndarray) -> tuple:
    """(count, checksum) of a host id array, with the kernel's arithmetic."""
    z = np.asarray(ids, np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        z = z + np.uint64(_GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(_MIX1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(_MIX2)
        z = z ^ (z >> np.uint64(31))
        return len(z), int(np.sum(z, dtype=np.uint64))


def combine(parts: list) -> tuple:
    """Sum per-device (count, checksum) pairs, the checksum mod 2^64."""
    return sum(int(p[COUNT]) for p in parts), sum(int(p[CHECKSUM]) for p in parts) % (1 << 64)
