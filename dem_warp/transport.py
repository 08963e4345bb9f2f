"""Moving particle runs between devices: the one place that knows how bytes travel.

A run is (state, begin, count): `count` consecutive entries of every carried field of a State.
The step loop hands a transport the runs its local devices send, keyed (source slab,
destination slab, kind: travelling left, right, or an owned run; with 2 slabs on a ring both
neighbours are the same slab), and gets back the runs its local devices receive.

- LocalTransport: every slab lives in this process (partitions on "cpu", or cuda:i): the
  receiver copies straight from the sender's arrays, one wp.copy per field (a memcpy on the
  CPU, a peer copy between GPUs).
- MpiTransport: one process (rank) per group of slabs, through mpi4py. Remote runs travel as
  host buffers: counts first (so the receiver sizes its buffers), then each field, all
  non-blocking, with bounded waits that abort the whole job instead of hanging.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from .state import State, copy_dynamic, move


def run_bytes(src, count: int, names) -> int:
    """Bytes of `count` entries of the fields `names` of a State."""
    return sum(count * src.width(n) * wp.types.type_size_in_bytes(getattr(src, n).dtype) for n in names)


def copy_run(src, begin: int, count: int, dst, offset: int, stream=None, fields: tuple | None = None) -> int:
    """Copy entries [begin, begin + count) of `src` to `dst` at `offset`; returns bytes moved.

    Within one device (partitions) one kernel copies every field, or the step's changing ones
    (`fields` = State.dynamic: a ghost refresh); between devices each field is one wp.copy (a
    peer copy between GPUs)."""
    if count <= 0:
        return 0
    names = fields or dst.carried
    moved = run_bytes(src, count, names)
    if src.device == dst.device and fields is None:
        move(src, dst, count, "copy", begin=begin, offset=offset)
        return moved
    if src.device == dst.device and tuple(fields) == dst.dynamic:  # a ghost refresh: one launch
        copy_dynamic(src, begin, count, dst, offset)
        return moved
    for name in names:
        w = src.width(name)
        wp.copy(getattr(dst, name), getattr(src, name), dest_offset=offset * w, src_offset=begin * w, count=count * w,
                stream=stream)
    return moved


class LocalTransport:
    """All slabs in this process."""

    rank, size = 0, 1

    def __init__(self):
        self.peer_pairs = {}  # (device a, device b) -> True (peer access) / False (driver-staged copy)

    def connect(self, devices: list, ring: bool = False):
        """Enable peer access between neighbouring slabs on different GPUs where supported;
        elsewhere wp.copy between GPUs is staged by the driver through host memory. ring: the
        last and the first slab are neighbours too."""
        for a, b in list(zip(devices, devices[1:])) + ([(devices[-1], devices[0])] if ring else []):
            da, db = a.device, b.device
            if da.is_cuda and db.is_cuda and da != db and (str(da), str(db)) not in self.peer_pairs:
                ok = wp.is_peer_access_supported(da, db) and wp.is_peer_access_supported(db, da)
                if ok:
                    wp.set_peer_access_enabled(da, db, True)
                    wp.set_peer_access_enabled(db, da, True)
                self.peer_pairs[(str(da), str(db))] = ok

    def exchange(self, outgoing: dict, expected: list, devices: dict, fields: tuple | None = None) -> dict:
        return {pair: outgoing[pair] for pair in expected}

    def allgather(self, value) -> list:
        return [value]

    def allreduce_max(self, values: np.ndarray) -> np.ndarray:
        return values


class MpiTransport:
    """Slabs spread over MPI ranks in contiguous blocks: rank r holds slabs [first[r], first[r+1])."""

    def __init__(self, comm, local_slabs: int, timeout: float = 60.0):
        self.comm = comm
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        counts = comm.allgather(local_slabs)
        self.first = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        self.timeout = timeout

    @property
    def n_slabs(self) -> int:
        return int(self.first[-1])

    def owner(self, slab: int) -> int:
        return int(np.searchsorted(self.first, slab, side="right") - 1)

    def _wait(self, requests):
        """Wait for all requests, but abort every rank if a peer stops answering."""
        from mpi4py import MPI

        deadline = time.monotonic() + self.timeout
        while requests and not MPI.Request.Testall(requests):
            if time.monotonic() > deadline:
                self.abort(f"no answer from a neighbour rank within {self.timeout:g} s")
            time.sleep(1e-4)

    def exchange(self, outgoing: dict, expected: list, devices: dict, fields: tuple | None = None) -> dict:
        """outgoing: {(src, dst, kind): run} for local src; expected: the keys local
        destinations receive. Returns {key: run}; remote arrivals are staged in a State on
        the receiving device (`devices` maps local slab -> Device). fields: only these of the
        carried fields travel (a ghost refresh), else all."""
        incoming, sends = {}, []
        for key, (state, begin, count) in sorted(outgoing.items()):
            src, dst, _ = key
            peer = self.owner(dst)
            if peer == self.rank:
                continue
            with devices[src].scoped():
                host = state.read(begin, begin + count, fields)
            tag = self._tag(key)
            sends.append(self.comm.isend(count, dest=peer, tag=2 * tag))
            for name in fields or state.carried:
                sends.append(self.comm.Isend(np.ascontiguousarray(host[name]), dest=peer, tag=2 * tag + 1))
        for key in expected:
            src, dst, _ = key
            if self.owner(src) == self.rank:
                incoming[key] = outgoing[key]
                continue
            tag = self._tag(key)
            req = self.comm.irecv(source=self.owner(src), tag=2 * tag)
            count = self._wait_value(req)
            dev = devices[dst]
            staged = State(max(count, 1), dev.model.rotation, dev.device, dev.model.slots, dev.model.tables is not None,
                           dev.model.extra_fields)
            host, reqs = {}, []
            for name in fields or staged.carried:
                w, dtype = staged.width(name), staged.dtype_of(name)
                shape = (count,) + ((w,) if w > 1 else ()) + ((3,) if dtype == wp.vec3 else ())
                host[name] = np.empty(shape, dtype=np.int32 if dtype == wp.int32 else np.float32)
                reqs.append(self.comm.Irecv(host[name], source=self.owner(src), tag=2 * tag + 1))
            self._wait(reqs)
            if count:
                with dev.scoped():
                    staged.load(host, fields=fields)
            incoming[key] = (staged, 0, count)
        self._wait(sends)
        return incoming

    def _tag(self, key: tuple) -> int:
        """One message tag per (src, dst, kind) key (each key sends a count, then its fields)."""
        src, dst, kind = key
        return (src * self.n_slabs + dst) * 3 + kind

    def _wait_value(self, request):
        deadline = time.monotonic() + self.timeout
        while True:
            done, value = request.test()
            if done:
                return value
            if time.monotonic() > deadline:
                self.abort(f"no answer from a neighbour rank within {self.timeout:g} s")
            time.sleep(1e-4)

    def allgather(self, value) -> list:
        return self.comm.allgather(value)

    def allreduce_max(self, values: np.ndarray) -> np.ndarray:
        return np.max(np.stack(self.comm.allgather(np.asarray(values))), axis=0)

    def abort(self, message: str, code: int = 1):
        from .mpi import abort_on_error

        abort_on_error(self, message, code)
