"""Running under MPI: detect mpirun, start the transport, and never let one rank hang the rest.

`mpirun -n R dem-warp run SCENE` runs one process per rank; each rank owns a contiguous block of
slabs (one by default, `--devices N` for N per rank) and the MpiTransport moves the same send
buffers the local transport copies. Rank 0 writes the output files.
"""

from __future__ import annotations

import os
import sys

SIZE_VARS = ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE", "MV2_COMM_WORLD_SIZE", "SLURM_NTASKS")
LOCAL_RANK_VARS = ("OMPI_COMM_WORLD_LOCAL_RANK", "MPI_LOCALRANKID", "MV2_COMM_WORLD_LOCAL_RANK", "SLURM_LOCALID")


def launched() -> bool:
    """True when this process is one of several started by mpirun / mpiexec / srun."""
    for var in SIZE_VARS:
        try:
            if int(os.environ.get(var, "1")) > 1:
                return True
        except ValueError:
            pass
    return False


def local_rank() -> int:
    """This rank's index among the ranks on its node (to pick its GPU)."""
    for var in LOCAL_RANK_VARS:
        if var in os.environ:
            return int(os.environ[var])
    return 0


def start(local_slabs: int, timeout: float = 30.0):
    """The MpiTransport for this rank; a clear message when mpi4py is missing."""
    try:
        from mpi4py import MPI
    except ImportError:
        raise RuntimeError(
            "dem-warp was started by mpirun but mpi4py is not installed: pip install 'dem-warp[mpi]'"
        ) from None
    from .transport import MpiTransport

    return MpiTransport(MPI.COMM_WORLD, local_slabs, timeout=timeout)


def abort_on_error(transport, message: str, code: int = 1):  # used by MpiTransport's bounded waits
    """Print this rank's error and abort every rank (MPI_Abort), so none waits forever."""
    print(f"dem-warp: error on rank {transport.rank}: {message}", file=sys.stderr, flush=True)
    transport.comm.Abort(code)


def guard(fn):
    """Run fn() on this rank; on an exception or a non-zero status, abort every rank.

    One rank failing alone would leave the others waiting in a collective call forever.
    """
    from mpi4py import MPI

    try:
        code = fn()
    except BaseException as exc:  # noqa: BLE001 - any failure must take the whole job down
        print(f"dem-warp: error on rank {MPI.COMM_WORLD.Get_rank()}: {type(exc).__name__}: {exc}",
              file=sys.stderr, flush=True)
        MPI.COMM_WORLD.Abort(1)
        raise
    if code:
        MPI.COMM_WORLD.Abort(code)
    return code
