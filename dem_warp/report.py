"""Human-readable text about runs: the end-of-run summary, `dem-warp info`, `dem-warp render`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PHASES = ("grid", "force", "integrate", "select", "transfer")


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[c])) for r in [header] + rows) for c in range(len(header))]
    fmt = lambda r: "  ".join(str(x).rjust(w) if i else str(x).ljust(w) for i, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def run_summary(stats: dict, n_particles: int, frames: int, run_dir) -> str:
    """Throughput, the per-phase time table across devices, counts and exchange events."""
    devices = stats["devices"]
    lines = [
        f"done: step {stats['steps']}, t = {stats['time']:.6g} s, {frames} frame(s) in {run_dir}/",
        f"  {n_particles} particles, wall {stats['wall_time']:.2f} s stepping, "
        f"{stats['particle_steps_per_s']:.4g} particle-steps/s",
    ]
    phases = [p for p in PHASES if any(p in d["times"] for d in devices)]
    phases += sorted({p for d in devices for p in d["times"]} - set(phases))
    header = ["phase [s]"] + [f"dev{i} {d['device']}" for i, d in enumerate(devices)] + ["total"]
    rows = []
    for p in phases:
        vals = [d["times"].get(p, 0.0) for d in devices]
        rows.append([p] + [f"{v:.3f}" for v in vals] + [f"{sum(vals):.3f}"])
    rows.append(["owned"] + [str(d["owned"]) for d in devices] + [str(sum(d["owned"] for d in devices))])
    rows.append(["ghosts"] + [str(d["ghosts"]) for d in devices] + [str(sum(d["ghosts"] for d in devices))])
    rows.append(["slab (columns)"] + [f"{d['slab'][0]}-{d['slab'][1]}" for d in devices] + [""])
    rows.append(["migrated in"] + [str(d["migrated"]) for d in devices] + [str(sum(d["migrated"] for d in devices))])
    rows.append(["received"] + [str(d["received"]) for d in devices] + [str(sum(d["received"] for d in devices))])
    lines.append(_indent(_table(rows, header)))
    planes = ", ".join(f"{p:.4g}" for p in stats.get("split_planes", [])) or "none"
    lines.append(f"  selection {stats['selection']}; split planes x = {planes}; fallbacks {stats['fallbacks']}, "
                 f"rebalances {stats['rebalances']}, courant violations {stats['courant_violations']} "
                 f"(max Courant {stats['max_courant']:.3g})")
    return "\n".join(lines)


def _indent(text: str, pad: str = "  ") -> str:
    return "\n".join(pad + line for line in text.splitlines())


def _resolve_traj(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "traj.h5"
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such file (give a run folder, traj.h5 or checkpoint.h5)")
    return p


def info(path: str | Path) -> str:
    """A summary of a traj.h5 (or a run folder) or a checkpoint.h5."""
    import h5py

    p = _resolve_traj(path)
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise ValueError(f"{p}: not an HDF5 file ({e})") from None
    with f:
        if f.attrs.get("format") == "dem_warp-checkpoint-1":
            ids = f["id"]
            splits = list(f.attrs["splits"])
            return (f"{p}: dem_warp checkpoint (dem_warp {f.attrs['version']})\n"
                    f"  step {int(f.attrs['step'])}, t = {float(f.attrs['time']):.6g} s, dt = {float(f.attrs['dt']):.4g} s\n"
                    f"  {ids.shape[0]} particles, arrays {', '.join(sorted(f.keys()))}\n"
                    f"  {len(splits) - 1} device(s), split columns {splits}\n"
                    f"  run folder {f.attrs['run_dir']}")
        if "h5md" not in f or "particles/all/position" not in f:
            raise ValueError(f"{p}: neither a dem_warp trajectory (H5MD) nor a checkpoint")
        part = f["particles/all"]
        pos = part["position"]
        steps, times = pos["step"][()], pos["time"][()]
        n_frames, n = pos["value"].shape[0], pos["value"].shape[1]
        creator = f["h5md/creator"].attrs
        lines = [f"{p}: H5MD {'.'.join(str(v) for v in f['h5md'].attrs['version'])}, "
                 f"written by {creator['name']} {creator['version']}",
                 f"  {n_frames} frame(s), {n} particles, elements {', '.join(k for k in part if k != 'box')}"]
        if n_frames:
            lines.append(f"  steps {steps[0]} .. {steps[-1]}, time {times[0]:.6g} .. {times[-1]:.6g} s")
            edges = part["box/edges"][()]
            lines.append(f"  box edges {np.array2string(edges, precision=4)}")
            x = pos["value"][-1]
            v = part["velocity/value"][-1]
            lines.append(f"  last frame: x in {np.array2string(x.min(axis=0), precision=4)} .. "
                         f"{np.array2string(x.max(axis=0), precision=4)}, max speed "
                         f"{float(np.linalg.norm(v, axis=1).max()):.4g} m/s")
            rows = []
            for name in f["observables"]:
                val = f["observables"][name]["value"][()]
                unit = f["observables"][name].attrs.get("unit", "")
                if val.ndim == 1:
                    rows.append([name, f"{val.min():.4g}", f"{val.max():.4g}", f"{val[0]:.4g}", f"{val[-1]:.4g}", unit])
                else:
                    rows.append([name, str(val.min(axis=0).tolist()), str(val.max(axis=0).tolist()),
                                 str(val[0].tolist()), str(val[-1].tolist()), unit])
            lines.append(_indent(_table(rows, ["observable", "min", "max", "first", "last", "unit"])))
        return "\n".join(lines)


def render(path: str | Path, frame: int = -1, out: str | Path | None = None) -> Path:
    """A PNG of one frame: a 3D scatter of the particles coloured by speed."""
    p = _resolve_traj(path)  # a wrong path is reported before a missing extra
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("render needs matplotlib, which is not installed; "
                           "install the plot extra: pip install 'dem-warp[plot]'") from None
    import h5py

    from .io import read_frame

    data = read_frame(p, frame)
    with h5py.File(p, "r") as f:
        lower = f["parameters/domain_lower"][()] if "parameters/domain_lower" in f else data["position"].min(axis=0)
        upper = f["parameters/domain_upper"][()] if "parameters/domain_upper" in f else data["position"].max(axis=0)
    x, r = data["position"], data["radius"]
    speed = np.linalg.norm(data["velocity"], axis=1)
    fig = plt.figure(figsize=(7, 6), dpi=120)
    ax = fig.add_subplot(projection="3d")
    extent = float(np.max(upper - lower))
    # marker area in points^2 roughly matching the sphere's size on a ~5 inch axis
    size = (r / extent * 5 * 72 * 0.7) ** 2
    sc = ax.scatter(x[:, 0], x[:, 1], x[:, 2], c=speed, s=size, cmap="viridis", depthshade=True)
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_zlim(lower[2], upper[2])
    ax.set_box_aspect(tuple(upper - lower))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="speed [m/s]")
    ax.set_title(f"{p.parent.name}: frame {data['frame']}, step {data['step']}, t = {data['time']:.4g} s")
    out = Path(out) if out is not None else p.parent / f"frame_{data['frame']:05d}.png"
    fig.savefig(out)
    plt.close(fig)
    return out
