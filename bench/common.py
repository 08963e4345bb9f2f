"""Shared helpers of the benchmarks: arguments, machine description, JSON, tables, timing.

Every script takes --out DIR (default bench/results), --device (cpu | cuda:0) and --quick
(tiny sizes, to check that the script works). Results are written incrementally, so a run
cut short by a time limit still leaves the rows it measured.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import socket
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

wp.config.quiet = True
wp.config.enable_backward = False

import dem_warp as dw  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "results"


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", default=str(DEFAULT_OUT), help="directory for JSON and PNG results")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:0")
    p.add_argument("--quick", action="store_true", help="tiny sizes: check that the script runs")
    p.add_argument("--tag", default="", help="suffix of the result file names (e.g. h100)")
    p.add_argument("--budget", type=float, default=0.0, help="seconds; skip remaining cases after this (0: none)")
    return p


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(device: str) -> dict:
    wp.init()
    dev = wp.get_device(device)
    info = {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "device": str(dev),
        "device_name": dev.name,
        "warp_version": wp.__version__,
        "numpy_version": np.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "load_average_at_start": list(os.getloadavg()),
        "command": " ".join(shlex.quote(a) for a in [sys.executable] + sys.argv),
    }
    if dev.is_cuda:
        try:
            info["cuda_arch"] = dev.arch
            info["gpu_memory_gib"] = round(dev.total_memory / 2**30, 1)
        except Exception as exc:  # noqa: BLE001
            info["cuda_info_error"] = str(exc)
    return info


def card_label(device: str) -> str:
    """A short label of the device for file names: cpu, h100, h200, ..."""
    dev = wp.get_device(device)
    if dev.is_cpu:
        return "cpu"
    name = dev.name.lower()
    for tag in ("h200", "h100", "a100", "l40", "b200"):
        if tag in name:
            return tag
    return "cuda"


class Results:
    """A JSON document written after every added row."""

    def __init__(self, args, name: str, **meta):
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        tag = args.tag or card_label(args.device)
        self.stem = f"{name}_{tag}" + ("_quick" if args.quick else "")
        self.doc = {"benchmark": name, "machine": machine_info(args.device), "quick": args.quick, **meta, "rows": []}
        self.t0 = time.perf_counter()

    @property
    def path(self) -> Path:
        return self.out / f"{self.stem}.json"

    def png(self, suffix: str = "") -> Path:
        return self.out / f"{self.stem}{suffix}.png"

    def add(self, row: dict):
        self.doc["rows"].append(row)
        self.save()

    def save(self):
        self.doc["elapsed_s"] = round(time.perf_counter() - self.t0, 2)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.doc, indent=1, default=_jsonable))
        tmp.replace(self.path)

    def over_budget(self) -> bool:
        b = self.args.budget
        if b and time.perf_counter() - self.t0 > b:
            self.doc.setdefault("skipped_for_budget", True)
            return True
        return False


def _jsonable(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def table(rows: list, cols: list, title: str = "") -> str:
    """Print rows (dicts) as a fixed-width table of the given columns; returns the text."""
    def fmt(v):
        if isinstance(v, float):
            if v != v:
                return "nan"
            a = abs(v)
            return f"{v:.3g}" if (a >= 1e4 or (a < 1e-2 and a > 0)) else f"{v:.3f}".rstrip("0").rstrip(".") or "0"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(cols)]
    lines = ([title] if title else []) + ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(x.rjust(w) for x, w in zip(r, widths)) for r in cells]
    text = "\n".join(lines)
    print(text, flush=True)
    return text


def sync(device: str):
    wp.synchronize_device(device)


def timed_steps(sim, n: int, device: str) -> float:
    """Wall seconds of sim.step(n), synchronised on CUDA (launches are async there)."""
    sync(device)
    t0 = time.perf_counter()
    sim.step(n)
    sync(device)
    return time.perf_counter() - t0


def warm_up(sim, steps: int = 2):
    """Steps that compile and load every kernel a timed window can launch: `steps`, and with
    contact candidates a whole rebuild cycle (spring packing, exchange, grid, list build), which
    a static bed may otherwise first reach inside the window."""
    sim.step(steps)
    if sim.model.listed:
        sim.request_rebuild()
        sim.step(2)


def devices_for(device: str, k: int) -> list:
    return [device] * k


def lattice_dims(n: int, aspect=(1, 1, 1)) -> tuple:
    """Integer lattice dims with product close to n in the given aspect ratio."""
    a = np.asarray(aspect, float)
    s = (n / a.prod()) ** (1 / 3)
    return tuple(max(1, int(round(s * x))) for x in a)


def measure_copy_bandwidth(device: str, nbytes: int = 1 << 28) -> float:
    """Device-to-device copy bandwidth, bytes read + written per second."""
    n = nbytes // 16
    a = wp.zeros(n, dtype=wp.vec4, device=device)
    b = wp.zeros(n, dtype=wp.vec4, device=device)
    wp.copy(b, a)
    sync(device)
    reps = 10 if wp.get_device(device).is_cuda else 3
    t0 = time.perf_counter()
    for _ in range(reps):
        wp.copy(b, a)
    sync(device)
    dt = (time.perf_counter() - t0) / reps
    return 2 * n * 16 / dt


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


class PhaseTimer:
    """Times the phases of a step by wrapping each device's phase methods.

    compute (grid + force + integrate), monitor (read_back), select (compact_sends, the prefix
    baseline's kernels, plus select), transfer (receive: the copies of the neighbours' send sets;
    refresh_ghosts: with contact candidates, the ghosts' copies between rebuilds). On CUDA each phase is synchronised after it, so the
    times are device times, and partitions of one GPU, which run one after another, add up; on
    the CPU the partitions run in parallel threads and a phase costs its slowest device.
    `other` = step time not in a phase.
    """

    PHASES = {"compute": "compute", "read_back": "monitor", "compact_sends": "select", "select": "select",
              "receive": "transfer", "refresh_ghosts": "transfer"}

    def __init__(self, sim, device: str):
        self.sim, self.device = sim, device
        self.cuda = wp.get_device(device).is_cuda
        self.per_device = {name: [0.0] * len(sim.devices) for name in self.PHASES.values()}
        self.steps = 0
        self.total = 0.0
        self._patched = []
        for k, d in enumerate(sim.devices):
            for method, name in self.PHASES.items():
                original = getattr(d, method)

                def timed(*args, _original=original, _name=name, _k=k, **kwargs):
                    t0 = time.perf_counter()
                    out = _original(*args, **kwargs)
                    if self.cuda:
                        sync(self.device)
                    self.per_device[_name][_k] += time.perf_counter() - t0
                    return out

                setattr(d, method, timed)  # the instance attribute shadows the method
                self._patched.append((d, method))

    @property
    def times(self) -> dict:
        combine = sum if self.cuda else max
        return {name: combine(v) for name, v in self.per_device.items()}

    def run(self, n: int):
        sync(self.device)
        t0 = time.perf_counter()
        for _ in range(n):
            self.sim.step(1)
        sync(self.device)
        self.total += time.perf_counter() - t0
        self.steps += n

    def per_step(self) -> dict:
        out = {k: v / self.steps for k, v in self.times.items()}
        out["total"] = self.total / self.steps
        out["other"] = out["total"] - sum(v for k, v in out.items() if k != "total")
        return out

    def detach(self):
        for d, method in self._patched:
            delattr(d, method)


def exchange_counts(sim) -> tuple:
    """(particles received, bytes received) summed over devices so far."""
    ds = sim.stats["devices"]
    return sum(d["received"] for d in ds), sum(d["bytes_received"] for d in ds)


def gas_scene(dims, k_devices: int, radius=0.01, spacing_factor=1.1, courant=0.005, seed=1, law="hooke",
              walls=True, extra=None):
    """A lattice gas in a walled box: spacing 2 r * spacing_factor, uniform random velocities in
    [-v0, v0]^3 with v0 = courant * d / dt, on the every-step grid (the exchange every step, which
    exchange.py and scaling.py measure). Returns (scene, initial)."""
    r = radius
    s = 2 * r * spacing_factor
    ext = [n * s + 2 * r for n in dims]
    upper = [e + 2 * r for e in ext]
    d = {
        "simulation": {"dt_fraction": 0.1, "steps": 1},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": upper, "walls": list(("x-", "x+", "y-", "y+", "z-", "z+")) if walls else []},
        "material": {"model": law, "density": 2500.0, "youngs_modulus": 1e7, "poisson_ratio": 0.3,
                     "restitution": 0.9},
        "particles": [{"kind": "lattice", "radius": r, "lower": [r, r, r], "upper": ext, "count": list(dims),
                       "spacing": s}],
        "devices": {"count": k_devices},
        "neighbor": {"list": "every_step"},
    }
    if extra:
        for sec, kv in extra.items():
            d[sec].update(kv)
    scene = dw.Scene.from_dict(d)
    p = scene.build_particles()
    n = len(p["radius"])
    v0 = courant * scene.voxel_size / scene.dt
    rng = np.random.default_rng(seed)
    initial = {"x": np.asarray(p["position"], np.float32),
               "v": rng.uniform(-v0, v0, size=(n, 3)).astype(np.float32),
               "id": np.arange(n, dtype=np.int32), "radius": np.asarray(p["radius"], np.float32)}
    return scene, initial
