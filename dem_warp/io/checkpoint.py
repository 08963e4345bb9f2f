"""checkpoint.h5: the full state of a run, from which `Simulation` continues bit for bit.

The engine sorts by (cell, id) every step, so the owned particles (sorted by id), the step
count and the split planes are the whole state. Saved: x, v, id, radius[, omega] exactly as
gathered (with the tangential contact history when the model keeps one), step, time, dt,
splits, the resolved scene TOML (mesh files relative to the checkpoint's folder), the run folder
it belongs to (relative to the checkpoint's folder, so a moved run folder is still its own; older
files hold absolute paths, read as such) and, for scenes with insertions or outlets, their state
(`lifecycle`: generator states, counts, next id, outlet tallies, as JSON). Positions are stored
as the devices hold them, float32 relative to the `origin` attribute (the domain centre), so that
restarting reproduces them bit for bit wherever the domain lies.
Written to a temporary name and renamed, so an interrupt never leaves half a checkpoint.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from ..state import GATHERED

FORMAT = "dem_warp-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read or is not one of ours."""


def write_checkpoint(path: str | Path, frame: dict, step: int, time: float, dt: float, splits,
                     scene_toml: str, run_dir: str | Path, version: str, lifecycle: dict | None = None):
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = version
        f.attrs["step"] = np.int64(step)
        f.attrs["time"] = np.float64(time)
        f.attrs["dt"] = np.float64(dt)
        f.attrs["splits"] = np.asarray(splits, np.int64)
        if "origin" in frame:  # positions in the devices' frame (Simulation.gather(local=True))
            f.attrs["origin"] = np.asarray(frame["origin"], np.float64)
        f.attrs.create("scene_toml", scene_toml, dtype=h5py.string_dtype())
        f.attrs.create("run_dir", _relative(run_dir, path.parent), dtype=h5py.string_dtype())
        if lifecycle is not None:
            f.attrs.create("lifecycle", json.dumps(lifecycle), dtype=h5py.string_dtype())
        for key, name in GATHERED.items():
            if name in frame:
                f.create_dataset(key, data=frame[name])
    os.replace(tmp, path)


def _relative(folder, start) -> str:
    """`folder` relative to `start` (the checkpoint's folder: "." for a run's own), so a moved run
    folder is still the checkpoint's; absolute where no relative path exists (another drive)."""
    try:
        return os.path.relpath(Path(folder).resolve(), Path(start).resolve())
    except ValueError:
        return str(Path(folder).resolve())


def read_checkpoint(path: str | Path) -> dict:
    """{"initial": {x (local), origin, v, id, radius[, omega]...}, step, time, dt, splits, scene_toml, run_dir,
    lifecycle (None without insertions and outlets)}."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise CheckpointError(f"{path}: not a dem_warp checkpoint (no format attribute {FORMAT!r})")
            initial = {k: f[k][()] for k in GATHERED if k in f}
            if "origin" in f.attrs:  # else the positions are absolute
                initial["origin"] = np.asarray(f.attrs["origin"], np.float64)
            return {
                "initial": initial,
                "step": int(f.attrs["step"]),
                "time": float(f.attrs["time"]),
                "dt": float(f.attrs["dt"]),
                "splits": tuple(int(s) for s in f.attrs["splits"]),
                "scene_toml": f.attrs["scene_toml"],
                "run_dir": str((path.parent / f.attrs["run_dir"]).resolve()),  # an absolute one (older files) stays
                "lifecycle": json.loads(f.attrs["lifecycle"]) if "lifecycle" in f.attrs else None,
            }
    except CheckpointError:
        raise
    except (OSError, KeyError, ValueError) as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from None
