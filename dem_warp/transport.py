"""Moving particle runs between devices: the one place that knows how bytes travel.

A run is `count` consecutive entries of every carried field of a State. Locally (partitions on
"cpu", or cuda:i -> cuda:j) it is one wp.copy per field: a peer copy between GPUs, a memcpy on
the CPU. An MPI transport replaces this module's functions and nothing else.
"""

from __future__ import annotations

import warp as wp


def copy_run(src, begin: int, count: int, dst, offset: int, stream=None) -> int:
    """Copy entries [begin, begin + count) of `src` to `dst` at `offset`; returns bytes moved."""
    if count <= 0:
        return 0
    moved = 0
    for name in dst.carried:
        a = getattr(src, name)
        wp.copy(getattr(dst, name), a, dest_offset=offset, src_offset=begin, count=count, stream=stream)
        moved += count * wp.types.type_size_in_bytes(a.dtype)
    return moved
