"""The trajectory file traj.h5 in the H5MD 1.1 layout, with the units module (1.0, "SI").

    /h5md                      version = [1, 1]; author/ (name); creator/ (name, version);
                               modules/units (version = [1, 0], system = "SI")
    /particles/all/box         dimension = 3, boundary = ["none"] * 3; edges = upper - lower [m]
    /particles/all/<element>   position [m] (float64), velocity [m s-1], id, radius [m]
                               [, angular_velocity [rad s-1]][, material (index into
                               parameters' material_names; several materials only)]: step (F,), time (F,) [s],
                               value (F, N, 3) or (F, N); rows sorted by id
    /observables/<name>        OBSERVABLES below (F,), owned (F, K): step, time, value
                               [, LIFECYCLE_OBSERVABLES and per outlet outlet_<name>_count / _mass]
                               [, per mesh mesh_<name>_force / _torque (F, 3)]
    /parameters                dem_warp's own: scene TOML, domain lower / upper

Every element of a group shares one step and one time dataset (HDF5 hard links, which H5MD
allows). String attributes are fixed-length and scalar (boundary: rank 1, size 3) as the spec
asks; a `unit` sits on each dimensional `value` and `time` dataset. The author is
$DEM_WARP_AUTHOR, else the scene's output.author, else "unknown" (H5MD asks for
the real name, which a login name is not).
Datasets are chunked with maxshape None along frames and the file is flushed after every frame,
so an interrupted run leaves a readable file with every frame written so far.

A scene with insertions or outlets has a varying particle count: the particle axis of every
element's value grows to the largest count so far (maxshape None), each frame's rows are its
particles sorted by id, and the rows past them hold the dataset's fill value (id -1, NaN
elsewhere); observables/particle_count says how many rows each frame has, and read_frame and
the XDMF take just those.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from . import observables

AUTHOR_ENV = "DEM_WARP_AUTHOR"
PARTICLE_ELEMENTS = {  # gathered name -> (dtype, trailing shape: 3 for vectors, () for scalars, unit)
    "position": (np.float64, (3,), "m"),  # absolute: float32 steps are too coarse far from 0
    "velocity": (np.float32, (3,), "m s-1"),
    "id": (np.int32, (), None),
    "radius": (np.float32, (), "m"),
    "angular_velocity": (np.float32, (3,), "rad s-1"),
    "material": (np.int32, (), None),  # several materials: the index into parameters/material_names
}
OBSERVABLES = {  # name -> (dtype, unit or None for dimensionless counts and ratios, description)
    "kinetic_energy": (np.float64, "J", "translational + rotational kinetic energy at the frame"),
    "max_speed": (np.float64, "m s-1", "largest particle speed at the frame"),
    "contact_count": (np.int64, None, "contacts at the frame: particle pairs and particle-wall"),
    "max_overlap": (np.float64, "m", "largest overlap at the frame, pairs and walls"),
    "max_overlap_ratio": (np.float64, None, "largest overlap / smaller radius at the frame, pairs and walls"),
    "peak_overlap_ratio": (np.float64, None, "largest overlap / smaller radius over every step since the "
                                             "previous frame (the engine's monitor), pairs and walls"),
}
LIFECYCLE_OBSERVABLES = {  # scenes with insertions or outlets: counts since the previous frame
    "particle_count": (np.int64, None, "particles present at the frame (the rows of this frame)"),
    "inserted_count": (np.int64, None, "spheres inserted since the previous frame"),
    "inserted_mass": (np.float64, "kg", "mass inserted since the previous frame"),
}
WALL_OBSERVABLES = {  # scenes with walls: (F, n_walls, 3), walls in the group's "walls" attribute order
    "wall_force": (np.float64, "N", "force the particles put on each wall in the step that ends at the frame "
                                    "(NaN where no step ended there: the first frame of a run)"),
    "wall_torque": (np.float64, "N m", "torque of those forces about each wall's load point (domain.planes "
                                       "load_point; a box face's own corner point)"),
}
STRINGS = h5py.string_dtype()
CHUNK_ROWS = 4096  # particle rows per chunk of a varying particle count


def fixed_string(text: str) -> np.ndarray:
    """A scalar fixed-length string (ASCII, or UTF-8 when it has to be) for an attribute."""
    data = text.encode("utf-8")
    charset = "ascii" if data.isascii() else "utf-8"
    return np.array(data, dtype=h5py.string_dtype(charset, max(1, len(data))))


def _set_string(obj, name: str, text: str):
    obj.attrs.create(name, fixed_string(text))


def wall_names(scene) -> tuple:
    """The walls in Model.walls order: box faces (domain.walls), then "planes[i]"."""
    dom = scene.domain
    return tuple(dom.walls) + tuple(f"planes[{i}]" for i in range(len(dom.planes)))


def author_name(scene=None) -> str:
    """$DEM_WARP_AUTHOR, else the scene's output.author, else "unknown"."""
    output = getattr(scene, "output", None)
    return (os.environ.get(AUTHOR_ENV, "").strip() or str(getattr(output, "author", "") or "").strip()
            or "unknown")


def outlet_observables(names) -> dict:
    """The per-outlet observables (LIFECYCLE_OBSERVABLES' layout) of outlets named `names`."""
    out = {}
    for name in names:
        out[f"outlet_{name}_count"] = (np.int64, None, f"spheres removed by outlet {name!r} since the previous frame")
        out[f"outlet_{name}_mass"] = (np.float64, "kg", f"mass removed by outlet {name!r} since the previous frame "
                                                        "(divide by the frame interval for the mass flow rate)")
    return out


def _time_dependent(group: h5py.Group, name: str, dtype, trailing: tuple, step, time, unit,
                    varying: bool = False) -> h5py.Group:
    g = group.create_group(name)
    if step is None:
        step = g.create_dataset("step", (0,), dtype=np.int64, maxshape=(None,), chunks=(256,))
        time = g.create_dataset("time", (0,), dtype=np.float64, maxshape=(None,), chunks=(256,))
        _set_string(time, "unit", "s")
    else:
        g["step"], g["time"] = step, time  # hard links to the group's shared datasets
    per_frame = int(np.prod(trailing)) if trailing else 1
    rows = 1 if per_frame >= 64 else 64  # a frame per chunk, or 64 frames of small values
    if varying:  # trailing = (n, ...): the particle axis grows too; absent rows read as the fill value
        fill = -1 if np.dtype(dtype).kind == "i" else np.nan
        value = g.create_dataset("value", (0, *trailing), dtype=dtype, maxshape=(None, None, *trailing[1:]),
                                 chunks=(1, CHUNK_ROWS, *trailing[1:]), fillvalue=fill)
    else:
        value = g.create_dataset("value", (0, *trailing), dtype=dtype, maxshape=(None, *trailing),
                                 chunks=(rows, *trailing))
    if unit is not None:
        _set_string(value, "unit", unit)
    return g


class TrajectoryWriter:
    """Create (or reopen to append to) traj.h5 and write one frame at a time.

    `walls` (Model.walls, absolute) are counted in the contact observables; `scene_toml` is the
    scene as the run folder's scene.toml holds it (default scene.to_toml())."""

    def __init__(self, path: str | Path, scene, n_devices: int, rotation: bool, version: str,
                 append_after_step: int | None = None, walls=(), scene_toml: str | None = None):
        self.path = Path(path)
        self.scene_toml = scene.to_toml() if scene_toml is None else scene_toml
        self.wall_names = wall_names(scene)
        self.density = float(scene.material.density) if scene.contact_tables is None else \
            [m.density for m in scene.resolved_materials]  # per material index
        self.n_devices = n_devices
        self.walls = walls
        self.mesh_set = getattr(scene, "mesh_set", None)
        self.elements = [e for e in PARTICLE_ELEMENTS if (e != "angular_velocity" or rotation)
                         and (e != "material" or scene.contact_tables is not None)]
        self.varying = bool(getattr(scene, "insertions", ()) or getattr(scene, "outlets", ()))
        self.observables = dict(OBSERVABLES)
        if self.varying:
            self.observables.update(LIFECYCLE_OBSERVABLES)
            self.observables.update(outlet_observables(o.name for o in scene.outlets))
        # mesh walls: force and torque on each mesh (N, N m about its point), 3-vectors per frame
        self.vectors = {f"mesh_{m.name}_{what}": (unit, f"{what} on mesh {m.name!r} at the frame" + (
            " about its point (domain.meshes point)" if what == "torque" else ""))
            for m in getattr(scene.domain, "meshes", ()) for what, unit in (("force", "N"), ("torque", "N m"))}
        if append_after_step is not None:
            self.file = h5py.File(self.path, "a")
            self._reopen(append_after_step)
        else:
            self.file = h5py.File(self.path, "w")
            self._create(scene, version)
        self.file.flush()

    # ---- layout
    def _create(self, scene, version: str):
        f = self.file
        h5 = f.create_group("h5md")
        h5.attrs["version"] = np.array([1, 1], np.int32)
        _set_string(h5.create_group("author"), "name", author_name(scene))
        creator = h5.create_group("creator")
        _set_string(creator, "name", "dem_warp")
        _set_string(creator, "version", version)
        units = h5.create_group("modules/units")
        units.attrs["version"] = np.array([1, 0], np.int32)
        _set_string(units, "system", "SI")
        n = scene.n_particles
        part = f.create_group("particles/all")
        box = part.create_group("box")
        box.attrs["dimension"] = np.int32(3)
        box.attrs.create("boundary", np.array([b"none"] * 3, dtype=h5py.string_dtype("ascii", 4)))
        lo, hi = np.array(scene.domain.lower), np.array(scene.domain.upper)
        _set_string(box.create_dataset("edges", data=hi - lo), "unit", "m")
        step = time = None
        for name in self.elements:
            dtype, trailing, unit = PARTICLE_ELEMENTS[name]
            g = _time_dependent(part, name, dtype, (n, *trailing), step, time, unit, self.varying)
            step, time = g["step"], g["time"]
        obs = f.create_group("observables")
        step = time = None
        for name, (dtype, unit, description) in self.observables.items():
            g = _time_dependent(obs, name, dtype, (), step, time, unit)
            _set_string(g, "description", description)
            step, time = g["step"], g["time"]
        for name, (unit, description) in self.vectors.items():
            g = _time_dependent(obs, name, np.float64, (3,), step, time, unit)
            _set_string(g, "description", description)
        g = _time_dependent(obs, "owned", np.int64, (self.n_devices,), step, time, None)
        _set_string(g, "description", "owned particles per device")
        for name, (dtype, unit, description) in self._wall_observables().items():
            g = _time_dependent(obs, name, dtype, (len(self.wall_names), 3), step, time, unit)
            _set_string(g, "description", description)
            g.attrs.create("walls", list(self.wall_names), dtype=STRINGS)
        ms = getattr(scene, "mesh_set", None)
        if ms is not None:  # mesh walls (not H5MD: an extra root group): triangles, and their vertices per frame
            g = f.create_group("meshes")
            g.create_dataset("triangles", data=ms.faces)
            g.create_dataset("mesh", data=ms.tri_mesh)
            g.attrs.create("names", list(ms.names), dtype=STRINGS)
            if ms.moving:
                _time_dependent(g, "points", np.float64, (len(ms.vertices), 3), step, time, "m")
            else:
                _set_string(g.create_dataset("points", data=ms.vertices), "unit", "m")
        params = f.create_group("parameters")
        params.attrs["program"] = "dem_warp"
        params.attrs.create("scene_toml", self.scene_toml, dtype=STRINGS)
        params.attrs.create("material_names", list(scene.material_names), dtype=STRINGS)
        params.create_dataset("domain_lower", data=lo)
        params.create_dataset("domain_upper", data=hi)

    def _reopen(self, after_step: int):
        """Drop frames past `after_step` (written after the checkpoint) and check the layout."""
        f = self.file
        part = f["particles/all"]
        have = [e for e in PARTICLE_ELEMENTS if e in part]
        observed = sorted(f["observables"])
        if (have != self.elements or f["observables/owned/value"].shape[1] != self.n_devices
                or observed != sorted([*self.observables, *self._wall_observables(), *self.vectors, "owned"])):
            raise ValueError(f"{self.path}: its layout (elements {have}, observables {observed}, "
                             f"{f['observables/owned/value'].shape[1]} devices) does not match this run")
        steps = part["position/step"][()]
        keep = int(np.searchsorted(steps, after_step, side="right"))
        for group in (part, f["observables"], *([f["meshes"]] if "meshes" in f else [])):
            for name in group:
                if isinstance(group[name], h5py.Group) and "value" in group[name]:
                    self._resize(group[name], keep)

    def _wall_observables(self) -> dict:
        return WALL_OBSERVABLES if self.wall_names else {}

    @staticmethod
    def _resize(g: h5py.Group, frames: int):
        for key in ("step", "time", "value"):
            d = g[key]
            if d.shape[0] != frames:
                d.resize(frames, axis=0)

    @property
    def n_frames(self) -> int:
        return int(self.file["particles/all/position/step"].shape[0])

    @property
    def last_step(self) -> int | None:
        steps = self.file["particles/all/position/step"]
        return int(steps[-1]) if steps.shape[0] else None

    # ---- frames
    def write_frame(self, step: int, time: float, frame: dict, owned, peaks: dict, lifecycle: dict | None = None,
                    loads: dict | None = None, mesh_loads: dict | None = None) -> dict:
        """Append one gathered frame; `peaks` is Simulation.take_peaks() (the maxima since the
        previous frame), `lifecycle` the inserted / outlet observables since then (scenes with a
        varying count), `loads` Simulation.wall_loads() of the step that ended here (None: NaN),
        `mesh_loads` mesh_contact.gather_loads (scenes with meshes). Returns the frame's observables."""
        f = self.file
        k = self.n_frames
        part, obs = f["particles/all"], f["observables"]
        values = observables.frame_observables(frame, self.density, self.walls)
        values["peak_overlap_ratio"] = float(peaks["max_overlap_ratio"])
        values["owned"] = np.asarray(owned, np.int64)
        n = len(frame["id"])
        if self.varying:
            values["particle_count"] = n
            values.update(lifecycle or {})
        if self.wall_names:
            nan = np.full((len(self.wall_names), 3), np.nan)
            values["wall_force"] = nan if loads is None else loads["force"]
            values["wall_torque"] = nan if loads is None else loads["torque"]
        meshes = f.get("meshes")
        if meshes is not None and isinstance(meshes["points"], h5py.Group):  # moving meshes: this frame's vertices
            from ..motion import vertices_at

            d = meshes["points/value"]
            d.resize(k + 1, axis=0)
            d[k] = vertices_at(self.mesh_set, time)
        for name, (force, torque) in (mesh_loads or {}).items():
            values[f"mesh_{name}_force"], values[f"mesh_{name}_torque"] = force, torque
        shared = [part[self.elements[0]], obs["kinetic_energy"]]
        for g in shared:
            for key, v in (("step", step), ("time", time)):
                g[key].resize(k + 1, axis=0)
                g[key][k] = v
        for name in self.elements:
            d = part[name]["value"]
            d.resize(k + 1, axis=0)
            if self.varying:
                if n > d.shape[1]:
                    d.resize(n, axis=1)
                if n:
                    d[k, :n] = frame[name]
            else:
                d[k] = frame[name]
        for name, v in values.items():
            d = obs[name]["value"]
            d.resize(k + 1, axis=0)
            d[k] = v
        f.flush()
        return values

    def close(self):
        if self.file.id.valid:
            self.file.flush()
            self.file.close()


def read_frame(path: str | Path, frame: int = -1) -> dict:
    """One frame of a traj.h5 as {step, time, position, velocity, id, radius[, angular_velocity]}."""
    with h5py.File(path, "r") as f:
        part = f["particles/all"]
        n = part["position/step"].shape[0]
        if n == 0:
            raise ValueError(f"{path}: holds no frames")
        k = frame + n if frame < 0 else frame
        if not 0 <= k < n:
            raise ValueError(f"{path}: frame {frame} out of range; it holds {n} frames (0..{n - 1}, or -1 for the last)")
        out = {"frame": k, "step": int(part["position/step"][k]), "time": float(part["position/time"][k])}
        rows = None
        if "particle_count" in f.get("observables", {}):  # a varying count: this frame's rows only
            rows = int(f["observables/particle_count/value"][k])
        for name in PARTICLE_ELEMENTS:
            if name in part:
                out[name] = part[name]["value"][k] if rows is None else part[name]["value"][k, :rows]
        return out
