"""One run, start to finish: scene -> run folder with trajectory, checkpoint, summary and log.

    run_dir/traj.h5         H5MD trajectory (frame 0, every simulation.output_every steps, the last step)
    run_dir/traj.xdmf       XDMF index over traj.h5 for ParaView
    run_dir/traj.pvsm       ParaView state showing it (File > Load State)
    run_dir/checkpoint.h5   full state at the last checkpoint (every output.checkpoint_every frames, and the end)
    run_dir/scene.toml      the resolved scene (overrides applied; mesh files as meshes/..., relative to it)
    run_dir/meshes/         copies of the scene's mesh files, so the folder can move and restart
    run_dir/summary.json    stats, command, versions, date, status
    run_dir/log.txt         what the run printed

SIGINT / SIGTERM finish the current frame, write a checkpoint, close the files and end the run
with status 130 / 143; a second signal stops at once (the files stay readable: every frame is
flushed when written). `--restart checkpoint.h5` continues bit for bit: appending to traj.h5
when the run folder is the checkpoint's, else starting a new folder whose frame 0 is the
checkpoint's state.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import platform
import signal
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io as dio
from . import mesh, mpi, report
from .monitor import StabilityError
from .scene import Scene, load_scene

RUN_FILES = ("traj.h5", "traj.xdmf", "traj.pvsm", "checkpoint.h5", "scene.toml", "summary.json", "log.txt")
XDMF_EVERY_S = 5.0  # traj.xdmf lists every frame (rewritten whole): at most this often, and at the end
EXIT_OK, EXIT_INPUT, EXIT_UNSTABLE = 0, 2, 3


class UsageError(Exception):
    """Bad input (scene, options, files): reported as one line, exit status 2."""


def _copy_meshes(scene, run_dir: Path) -> tuple:
    """The run folder's own copies of the scene's meshes (mesh.copy_into); a copy that fails (disk
    full, no permission) is bad input for the run: one line naming the file and the folder."""
    try:
        return mesh.copy_into(scene.domain.meshes, run_dir)
    except OSError as e:
        where = e.filename or run_dir
        raise UsageError(f"{where}: cannot copy the scene's mesh files into the run folder {run_dir / mesh.RUN_MESHES} "
                         f"({e.strerror or e}); free space there or choose another --out") from None


@dataclass
class RunOptions:
    scene: str | None = None
    devices: str | int | list | None = None  # "2", "cpu,cpu", 2, ["cpu", "cpu"]
    selection: str | None = None
    steps: int | None = None
    out: str | None = None
    overrides: list = field(default_factory=list)
    restart: str | None = None
    quiet: bool = False
    overwrite: bool = False
    command: list = field(default_factory=list)
    progress: bool | None = None  # None: a tqdm bar when stdout is a terminal


def parse_devices(text) -> tuple[int | None, list | None]:
    """"2" -> (2, None); "cpu,cpu" / "cuda:0,cuda:1" -> (2, [names]); None -> (None, None)."""
    if text is None:
        return None, None
    if isinstance(text, int):
        names = None
        count = text
    elif isinstance(text, (list, tuple)):
        names = [str(t) for t in text]
        count = len(names)
    else:
        s = str(text).strip()
        if s.isdigit():
            count, names = int(s), None
        else:
            names = [t.strip() for t in s.split(",")]
            if not names or any(not n or not (n == "cpu" or n == "cuda" or n.startswith("cuda:")) for n in names):
                raise UsageError(f"--devices {text!r}: expected a count (2) or Warp device names "
                                 "(cpu,cpu or cuda:0,cuda:1)")
            count = len(names)
    if count < 1:
        raise UsageError(f"--devices {text!r}: need at least one device")
    if names and len({n.split(':')[0] for n in names}) > 1:
        raise UsageError(f"--devices {text!r}: mix of CPU and CUDA devices; use one kind")
    return count, names


class _Log:
    """Messages to stdout / stderr and to log.txt (once the run folder is known)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.file = None
        self.pending = []

    def open(self, path: Path, append: bool):
        self.file = open(path, "a" if append else "w", encoding="utf-8")
        for line in self.pending:
            self.file.write(line + "\n")
        self.pending = []
        self.file.flush()

    def _record(self, text: str):
        for line in text.splitlines() or [""]:
            if self.file is not None:
                self.file.write(line + "\n")
            else:
                self.pending.append(line)
        if self.file is not None:
            self.file.flush()

    def info(self, text: str, always: bool = False):
        self._record(text)
        if always or not self.quiet:
            print(text, flush=True)

    def error(self, text: str):
        self._record("error: " + text)
        print(f"dem-warp: error: {text}", file=sys.stderr, flush=True)

    def close(self):
        if self.file is not None:
            self.file.close()
            self.file = None


class _Progress:
    """A tqdm bar on a terminal, else a plain line at every ~10 % of the steps."""

    def __init__(self, log: _Log, start: int, total: int, particle_steps, enabled: bool | None):
        """`particle_steps`: a callable, the particle-steps simulated so far (the count may change)."""
        self.log, self.start, self.total, self.particle_steps = log, start, total, particle_steps
        self.t0 = time.perf_counter()
        tty = sys.stdout.isatty() if enabled is None else enabled
        self.bar = None
        self.next_mark = 1
        if log.quiet:
            return
        if tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, file=sys.stdout)

    def update(self, step: int, sim_time: float):
        if self.log.quiet:
            return
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            return
        span = max(1, self.total - self.start)
        done = (step - self.start) / span
        if done * 10 >= self.next_mark or step == self.total:
            while self.next_mark <= done * 10:
                self.next_mark += 1
            wall = time.perf_counter() - self.t0
            rate = self.particle_steps() / wall if wall > 0 else 0.0
            self.log.info(f"step {step}/{self.total} ({100 * step / max(1, self.total):.0f}%)  "
                          f"t = {sim_time:.5g} s  wall {wall:.1f} s  {rate:.3g} particle-steps/s")

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class _Signals:
    """First SIGINT/SIGTERM: request a clean stop; a second one: KeyboardInterrupt now."""

    def __init__(self):
        self.received = None
        self.old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum

    def __exit__(self, *exc):
        for sig, handler in self.old.items():
            signal.signal(sig, handler)
        return False


# --------------------------------------------------------------------------- helpers


def _scene_from_text(text: str, source: str, overrides=()) -> Scene:
    try:
        return Scene.from_dict(tomllib.loads(text), source, overrides)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{source}: invalid scene TOML in the checkpoint ({e})") from None


def _physics(scene: Scene) -> dict:
    """What must match between a checkpoint's scene and the scene it restarts with; a mesh file by
    its bytes, not its path (the checkpoint's scene names the run folder's copy)."""
    d = scene.to_dict([hashlib.sha256(Path(m.file).read_bytes()).hexdigest() for m in scene.domain.meshes])
    sim = {k: v for k, v in d["simulation"].items() if k not in ("steps", "duration", "output_every")}
    meshes = d["domain"].pop("meshes")
    return {"simulation": sim, "dt": scene.dt, "domain": d["domain"], "meshes": meshes, "material": d.get("material"),
            "materials": d.get("materials"), "contact": d.get("contact"), "n_particles": scene.n_particles,
            "insertions": d.get("insertions"), "outlets": d.get("outlets")}


def _default_dir(scene: Scene, scene_path: str | None) -> Path:
    if scene.output.dir:
        return Path(scene.output.dir)
    stem = Path(scene_path).stem if scene_path else "run"
    return Path("runs") / stem


def _frame_steps(start: int, total: int, every: int):
    """Steps after `start` at which a frame is written: multiples of `every`, and `total`."""
    s = start
    while s < total:
        s = min((s // every + 1) * every, total)
        yield s


def _versions() -> dict:
    import h5py
    import warp as wp

    from . import __version__

    return {"dem_warp": __version__, "warp": wp.config.version, "h5py": h5py.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


# --------------------------------------------------------------------------- the run


def prepare(opts: RunOptions):
    """Resolve scene, checkpoint and run folder; raises UsageError / SceneError on bad input.

    The scene's overrides are, in order: every --set, then --devices, --steps and --selection
    (so those options win over a --set of the same key); they are applied to the raw scene,
    which is then validated once.
    """
    ck = dio.read_checkpoint(opts.restart) if opts.restart else None
    count, names = parse_devices(opts.devices)
    overrides = [(text, "--set") for text in opts.overrides]
    if ck is not None:
        k = len(ck["splits"]) - 1
        if count is not None and count != k:
            raise UsageError(f"--devices {opts.devices}: the checkpoint {opts.restart} was written by {k} device(s); "
                             f"a restart continues on {k}")
        count = k
    if count is not None:
        overrides.append((f"devices.count={count}", f"--devices {opts.devices}" if opts.devices else "the checkpoint"))
    if names is not None:
        overrides.append((f'devices.kind="{"cuda" if names[0].startswith("cuda") else "cpu"}"', f"--devices {opts.devices}"))
    if opts.steps is not None:
        if opts.steps < 0:
            raise UsageError(f"--steps {opts.steps}: must be >= 0")
        overrides.append((f"simulation.steps={opts.steps}", f"--steps {opts.steps}"))
    if opts.selection is not None:
        overrides.append((f'devices.selection="{opts.selection}"', f"--selection {opts.selection}"))
    if opts.scene is not None:
        path = Path(opts.scene)
        if path.is_dir() and (path / "checkpoint.h5").is_file():
            raise UsageError(f"{opts.scene}: is a run folder, not a scene file; continue that run with "
                             f"--restart {path / 'checkpoint.h5'}, or run its scene, {path / 'scene.toml'}")
        if not path.exists():
            raise UsageError(f"{opts.scene}: no such scene file")
        scene = load_scene(opts.scene, overrides)
    elif ck is not None:
        scene = _scene_from_text(ck["scene_toml"], f"{opts.restart} (scene)", overrides)
    else:
        raise UsageError("run: give a SCENE file (or --restart CHECKPOINT)")
    if ck is not None:
        saved = _scene_from_text(ck["scene_toml"], f"{opts.restart} (scene)")
        a, b = _physics(saved), _physics(scene)
        diff = [k for k in a if a[k] != b[k]]
        if diff:
            raise UsageError(f"--restart {opts.restart}: the scene differs from the checkpoint's in {', '.join(diff)}; "
                             "a restart must simulate the same system (only steps, output and devices may change)")
        if ck["step"] >= scene.n_steps:
            raise UsageError(f"--restart {opts.restart}: the checkpoint is at step {ck['step']}, and the scene "
                             f"ends at step {scene.n_steps}; pass --steps N with N > {ck['step']}")
        if len(ck["initial"]["id"]) != scene.n_particles and not (scene.insertions or scene.outlets):
            raise UsageError(f"--restart {opts.restart}: holds {len(ck['initial']['id'])} particles, "
                             f"the scene {scene.n_particles}")
    if opts.out:
        run_dir = Path(opts.out)
    elif ck is not None and opts.scene is None and not scene.output.dir:
        run_dir = Path(ck["run_dir"])
    else:
        run_dir = _default_dir(scene, opts.scene)
    append = (ck is not None and run_dir.resolve() == Path(ck["run_dir"]) and (run_dir / "traj.h5").is_file())
    overwrite = opts.overwrite or scene.output.overwrite
    if not append and run_dir.exists():
        if not run_dir.is_dir():
            raise UsageError(f"{run_dir}: exists and is not a folder; choose another --out")
        present = [f for f in RUN_FILES if (run_dir / f).exists()]
        if present and not overwrite:
            raise UsageError(f"{run_dir}: already holds a run ({', '.join(present)}); pass --overwrite to replace "
                             "it, --out DIR for another folder, or --restart its checkpoint.h5 to continue it")
    try:  # before Warp starts: an impossible folder is bad input, not a failure at the end
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{run_dir}: cannot create the run folder ({e.strerror}); choose another "
                         f"{'--out' if opts.out else 'output.dir or --out'}") from None
    return scene, ck, names, run_dir, append, _previous_summary(ck)


def _previous_summary(ck) -> dict | None:
    """The summary.json of the run a checkpoint continues, when it ended at the checkpoint's step
    (a run stopped past its last checkpoint cannot be split at it)."""
    if ck is None:
        return None
    try:
        previous = json.loads((Path(ck["run_dir"]) / "summary.json").read_text())
        if previous["stats"]["steps"] == ck["step"]:
            return previous
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def choose_devices(scene: Scene, names, option: str | None) -> tuple[list, str]:
    """This process's device names and why they were chosen ("auto", "auto: no CUDA device",
    'devices.kind = "cpu"', "--devices cpu,cpu"); starts Warp, saying nothing about CUDA unless
    a CUDA device was asked for.

    kind "auto" and "cuda" put devices.count slabs on cuda:0..n-1 round robin; "auto" falls back
    to the CPU when Warp finds no CUDA device, "cuda" is then bad input.
    """
    from . import _warp

    kind = scene.devices.kind
    notes = _warp.init()
    import warp as wp

    n_gpu = wp.get_cuda_device_count()
    cuda_wanted = kind == "cuda" if names is None else names[0].startswith("cuda")
    if cuda_wanted and n_gpu == 0:
        reason = f" ({notes[0].removeprefix('Warp CUDA warning: ').rstrip('.')})" if notes else ""
        if names is not None:
            raise UsageError(f"--devices {option}: Warp finds no CUDA device on this machine{reason}; "
                             "use --devices cpu or a count")
        raise UsageError(f'{scene.source}: devices.kind = "cuda": Warp finds no CUDA device on this machine{reason}; '
                         'set devices.kind = "auto" or "cpu" (or pass --devices cpu)')
    if cuda_wanted:
        for line in notes:  # a driver that works but complained: worth seeing when CUDA is in use
            print(line, file=sys.stderr, flush=True)
    if names is not None:
        return list(names), f"--devices {option}"
    if kind == "cpu" or n_gpu == 0:
        return ["cpu"] * scene.devices.count, ('devices.kind = "cpu"' if kind == "cpu" else "auto: no CUDA device")
    return [f"cuda:{i % n_gpu}" for i in range(scene.devices.count)], ("auto" if kind == "auto" else 'devices.kind = "cuda"')


def describe_devices(names: list) -> str:
    """ "cpu", "2 slabs on cpu", "cuda:0 NVIDIA H100 80GB HBM3", "2 slabs on cuda:0 ..., cuda:1 ..." """
    from . import _warp

    unique = list(dict.fromkeys(names))
    text = ", ".join(n if n == "cpu" else f"{n} {_warp.device_name(n)}" for n in unique)
    return text if len(names) == 1 else f"{len(names)} slabs on {text}"


def _rank_devices(names, scene, ck, size: int) -> list:
    """This rank's devices under MPI: its share of the checkpoint's slabs, `--devices`, or one."""
    if ck is not None:
        total = len(ck["splits"]) - 1
        if total % size:
            raise UsageError(f"--restart: the checkpoint's {total} slabs cannot be shared evenly by {size} ranks")
        per_rank = total // size
    else:
        per_rank = len(names) if names is not None else scene.devices.count if scene.devices.count > 1 else 1
    if names is not None and len(names) == per_rank:
        return names
    import warp as wp

    n_gpu = wp.get_cuda_device_count()
    if scene.devices.kind == "cuda" or (scene.devices.kind == "auto" and n_gpu > 0):
        return [f"cuda:{(mpi.local_rank() * per_rank + k) % max(n_gpu, 1)}" for k in range(per_rank)]
    return ["cpu"] * per_rank


def execute(opts: RunOptions) -> int:
    """Run a scene; returns the exit status. Bad input raises UsageError or SceneError.

    Under mpirun every rank runs this with the same input and takes the same steps, gathers and
    decisions; rank 0 alone writes the run folder.
    """
    log = _Log(opts.quiet)
    scene, ck, given, run_dir, append, previous = prepare(opts)
    names, why = choose_devices(scene, given, opts.devices)  # Warp starts here, after the input is known to be good

    from . import _warp
    from .simulation import Simulation

    transport = None
    if mpi.launched():
        size = int(next(os.environ[v] for v in mpi.SIZE_VARS if v in os.environ))
        names = _rank_devices(given, scene, ck, size)
        transport = mpi.start(len(names))
        transport.comm.barrier()  # every rank has checked the run folder before rank 0 writes it
    root = transport is None or transport.rank == 0
    start_step = ck["step"] if ck else 0
    try:
        sim = Simulation(scene, devices=names, courant_guard=scene.devices.courant_guard,
                         initial=ck["initial"] if ck else None, step=start_step,
                         splits=ck["splits"] if ck else None, transport=transport,
                         lifecycle=ck.get("lifecycle") if ck else None)
    except ValueError as e:  # devices that are not there, too few columns for the devices, ...
        raise UsageError(str(e)) from None

    versions = _versions()
    hardware = {"choice": why, "slabs": [str(d.device) for d in sim.devices],
                "names": {str(d.device): _warp.device_name(str(d.device)) for d in sim.devices},
                "cuda_driver": _warp.cuda_driver_version()}
    writer = scene_toml = None
    if root:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not append:
            for name in RUN_FILES:
                path = run_dir / name
                if path.exists() and not (ck is not None and path.resolve() == Path(opts.restart).resolve()):
                    path.unlink()
        log.open(run_dir / "log.txt", append)
        # the run folder's files name its own copies of the meshes, relative to it: it can move
        scene_toml = scene.to_toml(_copy_meshes(scene, run_dir) if scene.domain.meshes else None)
        (run_dir / "scene.toml").write_text(scene_toml)
        writer = dio.TrajectoryWriter(run_dir / "traj.h5", scene, sim.n_devices, sim.model.rotation,
                                      versions["dem_warp"], append_after_step=start_step if append else None,
                                      walls=sim.model.walls, scene_toml=scene_toml)
    else:
        log.quiet = True
    command = opts.command or ["dem-warp", "run", str(opts.scene)]
    ranks = f", {transport.size} MPI ranks" if transport is not None else ""
    devices_text = f"{describe_devices(hardware['slabs'])} ({why})"
    head = (f"dem_warp {versions['dem_warp']} (warp {versions['warp']}) on {devices_text}{ranks}\n"
            f"  {scene.source} -> {run_dir}/\n"
            f"  {_count_text(scene, sim)}, {scene.material.model} law, dt = {sim.dt:.4g} s, "
            f"steps {start_step} -> {scene.n_steps}, frame every {scene.simulation.output_every} steps, "
            f"selection {sim.selection}"
            + (f", contact candidates (skin {scene.neighbor.skin:g} d)" if sim.model.listed else ""))
    if ck is not None:
        head += f"\n  restarted from {opts.restart} at step {start_step}" + (" (appending)" if append else "")
    log.info(head)

    status, code, message = "completed", EXIT_OK, None
    xdmf_written = [time.perf_counter()]  # when traj.xdmf was last brought up to date
    frames_this_run = 0
    progress = None

    def owned(gathered):
        """Owned particles per slab: the slab each particle's column falls in."""
        cols = sim.model.columns_of(gathered["position"])
        slab = np.searchsorted(np.asarray(sim.decomposition.splits[1:-1]), cols, side="right")
        return np.bincount(slab, minlength=sim.n_devices)

    varying = bool(scene.insertions or scene.outlets)
    last_totals = sim.lifecycle_totals() if varying else None  # inserted / removed up to the start

    def frame():
        nonlocal frames_this_run, last_totals
        gathered = sim.gather()  # collective under MPI
        peaks = sim.take_peaks()  # the monitor's maxima since the previous frame
        lifecycle = None
        loads = sim.wall_loads() if sim.model.walls and sim.loads_ready else None  # collective under MPI
        if varying:
            totals = sim.lifecycle_totals()
            lifecycle = _lifecycle_observables(totals, last_totals)
            last_totals = totals
        mesh_loads = None
        if sim.model.meshes is not None:  # force and torque per mesh (collective under MPI)
            from .mesh_contact import gather_loads

            mesh_loads = gather_loads(sim)
        if root:
            writer.write_frame(sim.step_count, sim.time, gathered, owned(gathered), peaks, lifecycle, loads, mesh_loads)
            if time.perf_counter() - xdmf_written[0] > XDMF_EVERY_S:  # it lists every frame: not each one
                write_index()
        frames_this_run += 1

    def write_index():
        dio.write_xdmf(run_dir / "traj.xdmf", writer.file)
        if sim.model.meshes is not None:
            dio.write_mesh_xdmf(run_dir / "meshes.xdmf", writer.file)
        xdmf_written[0] = time.perf_counter()

    def checkpoint():
        gathered = sim.gather(local=True)  # the devices' float32 frame + origin: restart is bitwise
        state = sim.lifecycle_state() if varying else None  # collective under MPI
        if root:
            dio.write_checkpoint(run_dir / "checkpoint.h5", gathered, sim.step_count, sim.time, sim.dt,
                                 sim.decomposition.splits, scene_toml, run_dir, versions["dem_warp"], state)

    try:
        with _Signals() as signals:
            try:
                # rank 0 decides from the file whether the current state is already its last frame
                if sim.transport.allgather(writer.last_step != sim.step_count if root else None)[0]:
                    frame()
                elif root:
                    write_index()
                progress = _Progress(log, start_step, scene.n_steps, lambda: sim.particle_steps,
                                     opts.progress if root else False)
                chunk = max(1, (scene.n_steps - start_step) // 200)
                every_ck = scene.output.checkpoint_every
                stopped = False
                for target in _frame_steps(start_step, scene.n_steps, scene.simulation.output_every):
                    sim.want_loads(target)
                    while sim.step_count < target:
                        sim.step(min(chunk, target - sim.step_count))
                        progress.update(sim.step_count, sim.time)
                    frame()
                    stopped = _stop_requested(sim, signals.received)
                    if stopped:
                        break
                    if every_ck and frames_this_run % every_ck == 0 and sim.step_count < scene.n_steps:
                        checkpoint()
                progress.close()
                checkpoint()
                if stopped:
                    signum = signals.received or signal.SIGINT
                    status, code = "interrupted", 128 + signum
                    message = (f"{signal.Signals(signum).name}: stopped at step {sim.step_count} after finishing "
                               f"the frame; continue with: dem-warp run --restart {run_dir / 'checkpoint.h5'}")
            except StabilityError as e:
                status, code, message = "unstable", EXIT_UNSTABLE, str(e)
    except KeyboardInterrupt:  # a second signal: stop now; every written frame is already flushed
        status, code = "interrupted", 130
        message = (f"interrupted twice: stopped at step {sim.step_count} without a new checkpoint; "
                   f"traj.h5 holds the frames written so far")
    finally:
        if progress is not None:
            progress.close()
        n_frames = writer.n_frames if writer is not None else frames_this_run
        if writer is not None:
            if writer.file.id.valid:
                write_index()
            writer.close()
        stats = _all_stats(sim)
        stats["steps_run"] = stats["steps"] - start_step
        if varying:
            stats["lifecycle"] = _lifecycle_summary(sim.lifecycle_totals())
        sim.close()
    if not root:
        return code

    summary = {
        "status": status,
        "message": message,
        "command": command,
        "cwd": os.getcwd(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": versions,
        "warp_version": versions["warp"],
        "scene": scene.source,
        "run_dir": str(run_dir),
        "mpi_ranks": transport.size if transport is not None else None,
        "restarted_from": {"checkpoint": str(opts.restart), "step": start_step, "appended": append} if ck else None,
        "devices": hardware,
        "n_particles": scene.n_particles,
        "n_steps": scene.n_steps,
        "frames": n_frames,
        "stats": stats,
        "segments": [],
    }
    segment = {"command": command, "date": summary["date"], "status": status, "steps": [start_step, stats["steps"]],
               "wall_time": stats["wall_time"], "devices": hardware}
    if ck is not None and previous is None:
        segment["note"] = (f"the summary of the run before step {start_step} was not found or ended at another step: "
                           "its stats are not included")
    summary["segments"] = (previous.get("segments") or [_segment_of(previous)] if previous else []) + [segment]
    if previous:
        summary["stats"] = _combined(previous["stats"], stats)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    if status == "completed" or not opts.quiet:
        log.info(report.run_summary(stats, stats.get("lifecycle", {}).get("present", scene.n_particles), n_frames,
                                    run_dir), always=False)
        if varying:
            log.info(_lifecycle_text(stats["lifecycle"]), always=False)
        log.info(f"  devices: {devices_text}; CUDA driver {hardware['cuda_driver'] or 'none'}, warp {versions['warp']}")
    if message is not None:
        if status == "unstable":
            log.error(message)
        else:
            log.info(message, always=True)
    log.close()
    return code


def _segment_of(summary: dict) -> dict:
    """A summary.json that lists no segments, as one segment."""
    stats, restarted = summary["stats"], summary.get("restarted_from") or {}
    return {"command": summary.get("command"), "date": summary.get("date"), "status": summary.get("status"),
            "steps": [restarted.get("step", 0), stats["steps"]], "wall_time": stats["wall_time"],
            "devices": summary.get("devices")}


def _combined(before: dict, now: dict) -> dict:
    """Stats of a whole run from those up to a restart and those of the segment after it: times,
    counts and events add up, the state (step, owned, slabs, split planes) is the latest."""
    out = dict(now)
    for key in ("wall_time", "fallbacks", "rebalances", "courant_violations"):
        out[key] = before.get(key, 0) + now[key]
    out["max_courant"] = max(before.get("max_courant", 0.0), now["max_courant"])
    out["steps_run"] = before.get("steps_run", before["steps"]) + now["steps_run"]
    out["particle_steps"] = (before.get("particle_steps", before["particle_steps_per_s"] * before["wall_time"])
                             + now["particle_steps"])
    out["particle_steps_per_s"] = out["particle_steps"] / out["wall_time"] if out["wall_time"] else 0.0
    devices = []
    for old, new in zip(before["devices"], now["devices"]):
        d = dict(new)
        d["times"] = {p: old["times"].get(p, 0.0) + new["times"].get(p, 0.0) for p in {**old["times"], **new["times"]}}
        for key in ("migrated", "received", "bytes_received", "grows"):
            d[key] = old.get(key, 0) + new[key]
        devices.append(d)
    out["devices"] = devices
    return out


def _count_text(scene: Scene, sim) -> str:
    """ "1000 particles", or with insertions / outlets what changes the count."""
    if not (scene.insertions or scene.outlets):
        return f"{scene.n_particles} particles"
    parts = [f"{len(scene.insertions)} insertion region(s)"] if scene.insertions else []
    parts += [f"outlets {', '.join(o.name for o in scene.outlets)}"] if scene.outlets else []
    return f"{sim.lifecycle_totals()['present']} particles at the start, {', '.join(parts)}"


def _lifecycle_observables(totals: dict, last: dict) -> dict:
    """The frame's inserted / outlet observables: what changed since the previous frame."""
    out = {"inserted_count": totals["inserted"][0] - last["inserted"][0],
           "inserted_mass": totals["inserted"][1] - last["inserted"][1]}
    for name, (count, mass) in totals["removed"].items():
        out[f"outlet_{name}_count"] = count - last["removed"][name][0]
        out[f"outlet_{name}_mass"] = mass - last["removed"][name][1]
    return out


def _lifecycle_summary(totals: dict) -> dict:
    """summary.json's stats.lifecycle: totals since step 0."""
    return {"present": totals["present"], "inserted": {"count": totals["inserted"][0], "mass": totals["inserted"][1]},
            "removed": {name: {"count": c, "mass": m} for name, (c, m) in totals["removed"].items()}}


def _lifecycle_text(life: dict) -> str:
    ins = life["inserted"]
    parts = [f"inserted {ins['count']} ({ins['mass']:.4g} kg)"]
    parts += [f"outlet {name} removed {v['count']} ({v['mass']:.4g} kg)" for name, v in life["removed"].items()]
    return f"  {'; '.join(parts)}; present {life['present']} (observables in traj.h5: per frame)"


def _stop_requested(sim, received) -> bool:
    """Whether any rank got SIGINT / SIGTERM (all ranks must stop at the same frame)."""
    return any(r is not None for r in sim.transport.allgather(received))


def _all_stats(sim) -> dict:
    """sim.stats with the per-device entries of every rank."""
    stats = sim.stats
    stats["devices"] = [d for part in sim.transport.allgather(stats["devices"]) for d in part]
    return stats


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else str(v)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
