"""Human-readable text about runs: the end-of-run summary, `dem-warp info`, `dem-warp render`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PHASES = ("grid", "list", "force", "integrate", "select", "transfer")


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
    if "rebuilds" in devices[0]:  # contact candidates (neighbour.py)
        rows.append(["list rebuilds"] + [str(d["rebuilds"]) for d in devices] + [""])
        rows.append(["candidates"] + [f"{d['candidates_per_particle']:.1f}" for d in devices] + [""])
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


def _text(value) -> str:
    """An HDF5 string attribute (fixed-length ones read back as bytes) as str."""
    return value.decode() if isinstance(value, bytes) else str(value)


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
            splits = [int(c) for c in f.attrs["splits"]]  # plain numbers, not numpy reprs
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
        counts = f["observables/particle_count/value"][()] if "observables/particle_count" in f else None
        rows = int(counts[-1]) if counts is not None and n_frames else n  # a varying count: the last frame's
        creator = f["h5md/creator"].attrs
        howmany = (f"{n} particles" if counts is None else
                   f"{counts.min(initial=0)}-{counts.max(initial=0)} particles (insertion / outlets)")
        lines = [f"{p}: H5MD {'.'.join(str(v) for v in f['h5md'].attrs['version'])}, "
                 f"written by {_text(creator['name'])} {_text(creator['version'])}",
                 f"  {n_frames} frame(s), {howmany}, elements {', '.join(k for k in part if k != 'box')}"]
        if n_frames:
            lines.append(f"  steps {steps[0]} .. {steps[-1]}, time {times[0]:.6g} .. {times[-1]:.6g} s")
            edges = part["box/edges"][()]
            lines.append(f"  box edges {np.array2string(edges, precision=4)}")
            x = pos["value"][-1][:rows]
            v = part["velocity/value"][-1][:rows]
            if rows:
                lines.append(f"  last frame: x in {np.array2string(x.min(axis=0), precision=4)} .. "
                             f"{np.array2string(x.max(axis=0), precision=4)}, max speed "
                             f"{float(np.linalg.norm(v, axis=1).max()):.4g} m/s")
            rows = []
            for name in f["observables"]:
                val = f["observables"][name]["value"][()]
                unit = _text(f["observables"][name]["value"].attrs.get("unit", ""))
                if val.ndim == 1:
                    rows.append([name, f"{val.min():.4g}", f"{val.max():.4g}", f"{val[0]:.4g}", f"{val[-1]:.4g}", unit])
                elif val.ndim == 3:  # a vector per wall (wall loads): its magnitude's range, the last vector
                    labels = [_text(w) for w in f["observables"][name].attrs.get("walls", range(val.shape[1]))]
                    for k, label in enumerate(labels):
                        size = np.linalg.norm(val[:, k], axis=1)
                        known = size[np.isfinite(size)]
                        rows.append([f"{name} {label}", f"|{known.min():.4g}|" if known.size else "-",
                                     f"|{known.max():.4g}|" if known.size else "-", "-",
                                     np.array2string(val[-1, k], precision=4), unit])
                else:
                    rows.append([name, str(val.min(axis=0).tolist()), str(val.max(axis=0).tolist()),
                                 str(val[0].tolist()), str(val[-1].tolist()), unit])
            lines.append(_indent(_table(rows, ["observable", "min", "max", "first", "last", "unit"])))
        return "\n".join(lines)


AXES = "xyz"
VIEW_ALONG = {0: (0.0, 0.0), 1: (0.0, -90.0), 2: (90.0, -90.0)}  # (elev, azim) looking down x, y, z
TICK_SPACING_PX = 70  # room per tick label along an axis: "0.125" plus a gap, at 100 dpi
LABEL_GAP_PX = 4  # the least space kept between a tick label and any other text
LABEL_PAD = 14  # axis labels this far out (points) leave the middle tick its room


def parse_slice(text: str) -> tuple[int, float, float]:
    """'y=0.01:0.012' -> (1, 0.01, 0.012): keep the spheres that reach into lo <= y <= hi."""
    what = f"--slice {text!r}: expected AXIS=LO:HI with AXIS x, y or z and numbers LO < HI (e.g. y=0.01:0.012)"
    axis, _, bounds = text.partition("=")
    lo, _, hi = bounds.partition(":")
    try:
        k, lo, hi = AXES.index(axis.strip().lower()), float(lo), float(hi)
    except ValueError:
        raise ValueError(what) from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi) or len(axis.strip()) != 1:
        raise ValueError(what)
    return k, lo, hi


def parse_frames(text: str, n_frames: int) -> list[int]:
    """'START:STOP[:STEP]' (Python slice syntax over frame indices; ':' for all) -> indices."""
    what = f"--frames {text!r}: expected START:STOP[:STEP] of frame indices (e.g. 0:40:2, or : for every frame)"
    parts = text.split(":")
    if not 2 <= len(parts) <= 3:
        raise ValueError(what)
    try:
        start, stop, *step = (int(x) if x.strip() else None for x in parts)
    except ValueError:
        raise ValueError(what) from None
    if step and step[0] is not None and step[0] <= 0:
        raise ValueError(what)
    picked = list(range(n_frames))[slice(start, stop, step[0] if step else None)]
    if not picked:
        raise ValueError(f"--frames {text!r}: selects no frame of the {n_frames} in the file")
    return picked


def _in_slice(x, r, cut):
    """Spheres that reach into the slab lo <= x[axis] <= hi."""
    if cut is None:
        return np.ones(len(r), bool)
    k, lo, hi = cut
    c = x[:, k]
    return np.abs(c - np.clip(c, lo, hi)) < r


def _pixels_per_metre(fig, ax, centre, extent: float) -> np.ndarray:
    """(2, 3) display pixels per metre along x, y, z at `centre` (orthographic: a linear map)."""
    from mpl_toolkits.mplot3d import proj3d

    fig.canvas.draw()
    pts = np.array([centre] + [centre + extent * 1e-3 * e for e in np.eye(3)])
    u, v, _ = proj3d.proj_transform(pts[:, 0], pts[:, 1], pts[:, 2], ax.get_proj())
    px = ax.transData.transform(np.column_stack([u, v]))
    return (px[1:] - px[0]).T / (extent * 1e-3)


def drawn_texts(fig) -> list:
    """(Text, its extent in pixels) for every text the figure draws, as laid out while drawing
    (3D axes place tick labels only then; asking a tick label afterwards gives a 2D layout)."""
    renderer = fig.canvas.get_renderer()
    seen, draw_text = [], renderer.draw_text

    def record(gc, x, y, s, prop, angle, ismath=False, mtext=None):
        if mtext is not None and s:
            seen.append((mtext, mtext.get_window_extent(renderer)))
        return draw_text(gc, x, y, s, prop, angle, ismath=ismath, mtext=mtext)

    renderer.draw_text = record
    try:
        fig.canvas.draw()
    finally:
        del renderer.draw_text
    return seen


def _ticks(fig, ax, lower, upper, jac, hidden: int | None):
    """As many ticks as fit each axis's drawn length; then, drawn once, a tick whose label would
    come within LABEL_GAP_PX of any other text (axis labels, title, colour bar, labels kept) is
    dropped, each axis's middle tick first: thin boxes and corners where axes meet stay legible.
    An axis left without a tick says its range in its label instead."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, MaxNLocator

    axes = (ax.xaxis, ax.yaxis, ax.zaxis)
    for k, axis in enumerate(axes):
        length = float(np.linalg.norm(jac[:, k])) * (upper[k] - lower[k])
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.6g}"))  # a label's text never changes
        if k == hidden:
            axis.set_major_locator(FixedLocator([]))
        elif length < 2 * TICK_SPACING_PX:  # room for one label: the middle of the axis
            axis.set_major_locator(FixedLocator([float(np.round(0.5 * (lower[k] + upper[k]), 6))]))
        else:
            axis.set_major_locator(MaxNLocator(nbins=int(length // TICK_SPACING_PX), min_n_ticks=2))
    for _ in range(2):  # a second pass when an axis label had to take the range
        texts = drawn_texts(fig)  # ticks take their locations while drawn: map labels after it
        owner = {id(t.label1): (k, t.get_loc()) for k, axis in enumerate(axes) for t in axis.get_major_ticks()}
        kept_boxes, candidates = [], []
        for text, box in texts:
            box = box.padded(LABEL_GAP_PX / 2)
            if id(text) not in owner:
                kept_boxes.append(box)
                continue
            k, loc = owner[id(text)]
            if lower[k] - 1e-12 <= loc <= upper[k] + 1e-12:
                rank = abs(loc - 0.5 * (lower[k] + upper[k])) / (upper[k] - lower[k])  # 0: the middle tick
                candidates.append((rank, k, loc, box))
        kept = {0: [], 1: [], 2: []}
        for _, k, loc, box in sorted(candidates, key=lambda c: (c[0], c[1])):
            if not any(box.overlaps(other) for other in kept_boxes):
                kept_boxes.append(box)
                kept[k].append(loc)
        for k, axis in enumerate(axes):
            axis.set_major_locator(FixedLocator(sorted(kept[k])))
        bare = [k for k in range(3) if k != hidden and not kept[k] and "]:" not in axes[k].get_label_text()]
        if not bare:
            break
        for k in bare:
            axes[k].set_label_text(f"{AXES[k]} [m]: {lower[k]:.4g} to {upper[k]:.4g}")
            axes[k].set_major_locator(FixedLocator([]))


class _Canvas:
    """One figure for frames of a run: fixed axes, view, colour range and sphere scale."""

    def __init__(self, plt, lower, upper, cut, vmax: float):
        self.plt, self.lower, self.upper, self.cut = plt, lower, upper, cut
        self.fig = plt.figure(figsize=(7, 6), dpi=100)
        ax = self.ax = self.fig.add_subplot(projection="3d", proj_type="ortho")
        ax.set_xlim(lower[0], upper[0])
        ax.set_ylim(lower[1], upper[1])
        ax.set_zlim(lower[2], upper[2])
        ax.set_box_aspect(tuple(upper - lower))  # one metre is as long along every axis
        if cut is not None:
            ax.view_init(*VIEW_ALONG[cut[0]])
        for k, name in enumerate(AXES):
            label = "" if cut is not None and k == cut[0] else f"{name} [m]"
            getattr(ax, f"set_{name}label")(label, labelpad=LABEL_PAD)
        self.norm = plt.Normalize(0.0, vmax if vmax > 0.0 else 1.0)  # all at rest: any range
        self.fig.colorbar(plt.cm.ScalarMappable(self.norm, "viridis"), ax=ax, shrink=0.7, pad=0.16,
                          label="speed [m/s]")
        jac = _pixels_per_metre(self.fig, ax, 0.5 * (lower + upper), float(np.max(upper - lower)))
        _ticks(self.fig, ax, lower, upper, jac, cut[0] if cut is not None else None)
        # an orthographic view of an equal-aspect box maps lengths across the view by one factor
        self.scale = float(np.sqrt(np.trace(jac @ jac.T) / 2.0))
        self.points = self.walls = None

    def marker_area(self, r) -> np.ndarray:
        """scatter sizes [points^2]: a sphere of radius r is a disc of diameter 2 r on screen."""
        diameter_pt = 2.0 * np.asarray(r, np.float64) * self.scale * 72.0 / self.fig.dpi
        return diameter_pt**2

    def draw(self, data: dict, title: str, triangles=None):
        """The frame's spheres, and the mesh walls' triangles (T, 3, 3) when given: light grey,
        see-through, so the spheres behind them show."""
        if self.points is not None:
            self.points.remove()
        if self.walls is not None:
            self.walls.remove()
            self.walls = None
        if triangles is not None:
            from mpl_toolkits.mplot3d.art3d import Poly3DCollection

            self.walls = self.ax.add_collection3d(Poly3DCollection(
                triangles, facecolors=(0.55, 0.55, 0.55, 0.12), edgecolors=(0.3, 0.3, 0.3, 0.25), linewidths=0.3))
        x = np.asarray(data["position"], np.float64)
        r = np.asarray(data["radius"], np.float64)
        keep = _in_slice(x, r, self.cut)
        speed = np.linalg.norm(data["velocity"], axis=1)[keep]
        x, r = x[keep], r[keep]
        self.points = self.ax.scatter(x[:, 0], x[:, 1], x[:, 2], c=speed, s=self.marker_area(r), cmap="viridis",
                                      norm=self.norm, linewidths=0, depthshade=self.cut is None)
        self.ax.set_title(title, fontsize=10)


def _mesh_triangles(path: Path, frame: int):
    """The mesh walls' triangles at a frame, (T, 3, 3) absolute, or None (no /meshes in traj.h5)."""
    import h5py

    with h5py.File(path, "r") as f:
        if "meshes" not in f:
            return None
        g = f["meshes"]
        points = g["points/value"][frame] if isinstance(g["points"], h5py.Group) else g["points"][()]
        return points[g["triangles"][()]]


def _title(run: str, data: dict, cut) -> str:
    where = "" if cut is None else f", {AXES[cut[0]]} in [{cut[1]:.4g}, {cut[2]:.4g}] m"
    return f"{run}: frame {data['frame']}, step {data['step']}, t = {data['time']:.4g} s{where}"


def render(path: str | Path, frame: int = -1, out: str | Path | None = None, cut: str | None = None,
           frames: str | None = None, fps: float = 10.0) -> Path:
    """A PNG of one frame, or with `frames` ('START:STOP[:STEP]') an animation (.gif, or .mp4
    where ffmpeg is installed): a 3D view of the spheres at their true size, coloured by speed.
    `cut` ('y=LO:HI') keeps the spheres reaching into that slab and looks at it face-on. Mesh
    walls (traj.h5's /meshes) are drawn as see-through grey triangles, where they are at the frame."""
    p = _resolve_traj(path)  # a wrong path or option is reported before a missing extra
    section = parse_slice(cut) if cut is not None else None
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("render needs matplotlib, which is not installed; "
                           "install the plot extra: pip install 'dem-warp[plot]'") from None
    import h5py

    from .io import read_frame

    with h5py.File(p, "r") as f:
        n_frames = f["particles/all/position/step"].shape[0]
        picked = parse_frames(frames, n_frames) if frames is not None else None
        lower = f["parameters/domain_lower"][()] if "parameters/domain_lower" in f else None
        upper = f["parameters/domain_upper"][()] if "parameters/domain_upper" in f else None
        speeds = f["observables/max_speed/value"][()] if "observables/max_speed" in f else None
    if picked is None:
        data = read_frame(p, frame)
        shown = [data]
    else:
        data, shown = None, None
    if lower is None:  # a trajectory written by another program: the particles' bounds
        x = read_frame(p, frame if picked is None else picked[0])["position"]
        lower, upper = x.min(axis=0), x.max(axis=0)
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    if picked is None:
        vmax = float(np.linalg.norm(data["velocity"], axis=1).max()) if len(data["radius"]) else 0.0
    elif speeds is not None:
        vmax = float(speeds[picked].max())
    else:
        vmax = max(float(np.linalg.norm(read_frame(p, k)["velocity"], axis=1).max()) for k in picked)
    canvas = _Canvas(plt, lower, upper, section, vmax)
    run = p.parent.name
    try:
        if picked is None:
            out = Path(out) if out is not None else p.parent / f"frame_{data['frame']:05d}.png"
            canvas.draw(data, _title(run, data, section), _mesh_triangles(p, data["frame"]))
            canvas.fig.savefig(out)
            return out
        out = Path(out) if out is not None else p.parent / "traj.gif"
        writer = _animation_writer(out, fps)
        with writer.saving(canvas.fig, str(out), canvas.fig.dpi):
            for k in picked:
                data = read_frame(p, k)
                canvas.draw(data, _title(run, data, section), _mesh_triangles(p, data["frame"]))
                writer.grab_frame()
        return out
    finally:
        plt.close(canvas.fig)


def _animation_writer(out: Path, fps: float):
    from matplotlib import animation

    suffix = out.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise RuntimeError(f"{out}: writing MP4 needs ffmpeg on the PATH; write a .gif instead")
        return animation.FFMpegWriter(fps=fps)
    raise ValueError(f"{out}: an animation is written as .gif (or .mp4 with ffmpeg), not {suffix or 'no suffix'}")
