"""Warp, configured once for dem_warp, and started quietly.

The modules whose kernels do not import another dem_warp kernel module first (grid, state,
census) import warp from here, so the settings below are in place before any Warp module is
created (Warp copies enable_backward into a module when its first kernel is defined).
`import dem_warp` alone does not import Warp: `dem-warp info` and `dem-warp keys` never load it.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no per-module compile/load lines
wp.config.enable_backward = False
# CPU kernels at -O3 with fused multiply-adds (CUDA's defaults: -O3, fmad on): on the settled 10k bed
# with history the force kernel ran 3.65 -> 2.62 ms a step (bench/cpu_flags.py). Every slab of a
# run uses the same kernels, so K devices stay bitwise one device.
if wp.config.optimization_level is None:
    wp.config.optimization_level = 3
_flags = wp.config.cpu_compiler_flags if wp.config.cpu_compiler_flags is not None else "-march=native"
if "-ffp-contract" not in _flags:
    wp.config.cpu_compiler_flags = f"{_flags} -ffp-contract=fast"


def _serialise_module_loads():
    """Put a lock around Warp's Module.load, which has none: two CPU device threads launching a
    kernel of one module for the first time each load an executable, the later replaces the
    earlier in the module's table and the earlier is unloaded while the first thread's recorded
    launch still points into it (a segfault in the first step, 8 runs in 8, when two CPU
    partitions record and replay launches; Warp issue 1705 is a relative). Once a module is
    loaded the lock costs one acquire per launch."""
    from warp._src.context import Module

    if getattr(Module.load, "_dem_warp_locked", False):
        return
    lock = threading.RLock()
    unlocked = Module.load

    def load(self, *args, **kwargs):
        with lock:
            return unlocked(self, *args, **kwargs)

    load._dem_warp_locked = True
    Module.load = load


_serialise_module_loads()

#: What Warp's native library prints (to file descriptor 2, from C) about a missing or
#: unusable CUDA driver while it starts.
CUDA_NOTE = "Warp CUDA"


def init() -> list[str]:
    """Start Warp; return what its native library printed about CUDA while starting.

    On a machine without a GPU, Warp's C code writes "Warp CUDA warning: Could not find or load
    the NVIDIA CUDA driver" straight to file descriptor 2 on every start; no Warp setting or
    environment variable turns it off. So the start runs with fd 2 sent to a file: the CUDA lines
    are returned for the caller to report where a CUDA device was asked for, everything else is
    echoed as it came. A second call returns [] (Warp starts once per process).
    """
    from warp._src import context

    if context.runtime is not None:
        return []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:  # also when the start fails: what the library said is then the explanation
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            lines = captured.read().decode("utf-8", "replace").splitlines()
            for line in lines:
                if not line.startswith(CUDA_NOTE):
                    print(line, file=sys.stderr, flush=True)
    return [line for line in lines if line.startswith(CUDA_NOTE)]


def device_name(alias: str) -> str:
    """Warp's name of a device ("NVIDIA H100 80GB HBM3"; the CPU's is its processor name)."""
    return str(wp.get_device(alias).name)


def cuda_driver_version() -> str | None:
    """The CUDA driver version Warp found ("12.8"), or None without a driver."""
    version = wp.get_cuda_driver_version()
    return None if version is None else ".".join(map(str, version))
