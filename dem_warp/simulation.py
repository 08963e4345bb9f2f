"""Simulation: the devices, the step loop and the exchange between neighbouring slabs.

Per step: every device builds its grid, computes forces on its owned particles and integrates
them (in parallel: one thread per CPU partition, one stream per CUDA partition). Then each
device selects what its neighbours need (grid columns or prefix sum), the transport delivers
the send sets, and each device appends its arrivals to the tail of its arrays; its next grid
build merges them. One device is the same loop with no neighbours. Under MPI each rank runs
this loop for its own slabs; only the transport knows.

Nothing is lost, whatever the speeds: on a step where a particle moved a voxel or more
(Courant number C >= 1, known from the monitor before anything is sent) both selections are
bypassed and every slab sends its whole owned run to every slab within ceil(C) + 1 columns,
as rebalancing does; the receivers' keep windows sort out the rest. Slabs one column wide
(only given explicitly: balancing makes them at least MIN_SLAB_COLUMNS wide) are served the
same way on every step, since a particle entering one can be a ghost of the slab beyond it. The census (census.py)
then proves it: owned counts and an id checksum over all devices must equal the expected ones
at every monitor read, or the run stops.

With contact candidates (neighbour.py) the grid, the exchange of migrants and the list are
built only on a rebuild step, which the monitor calls for after integration (a centre moved
skin / 2 since the build, an outlet removed one, or this step inserts or rebalances: decided for
every device and rank together). The steps between refresh the ghosts instead: each copies its
owner's x, v, omega, from the neighbour's first or last column at the build (device.py).

Particles come and go: after integration each device's outlets (outlets.py) mark the owned
particles in an outlet region dead and tally them; on an insertion event, after the exchange,
the particles near the regions are gathered from every device (and rank), lifecycle.Inserter
draws the new ones in one global order, and each slab appends those in its keep window, as it
does arrivals. The expected census is the initial particles plus those inserted minus the
outlets' tallies, so it stays exact while the count changes.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np
import warp as wp

import math
import warnings

from . import census, monitor
from .device import Device
from .lifecycle import Inserter
from .mesh_contact import MESH_SLOTS
from .outlets import OutletArrays, combine_tallies, COUNT as T_COUNT, CHECKSUM as T_CHECKSUM, MASS as T_MASS, TALLY
from .domain import MIN_SLAB_COLUMNS, Decomposition
from .exchange import SELECTIONS
from .integrate import COURANT, DISPLACEMENT, MESH_SLOTS_NEEDED, OVERLAP, REMOVED
from .model import Model, check_precision
from .state import EMPTY_SLOT, GATHERED
from .transport import LocalTransport, copy_run
from .walls import wall_displacement

LEFT, RIGHT, OWNED = range(3)  # a transport key's third part: a run travelling left, right, or an owned run
SIDES = {LEFT: "left", RIGHT: "right"}
#: How long a CPU device thread waits for the others to integrate before the ghost refresh (a
#: failing device aborts the wait at once; this bounds only a hung one).
REFRESH_WAIT_S = 600.0
CUDA_MONITOR_EVERY = 10  # a monitor read is a host sync; on one GPU check every few steps


class DeviceAborted(RuntimeError):
    """A CPU device thread that stopped its step because another device's step failed."""


class ParticleLossError(monitor.StabilityError):
    """The devices together no longer own exactly the scene's particles."""


def reach_columns(courant: float) -> int:
    """Columns an owned particle may have crossed this step: 1 below Courant 1, else ceil(C) + 1
    (one more than the exact bound, for float32 rounding of the position and of C)."""
    return 1 if courant < 1.0 else int(math.ceil(courant)) + 1


def pairs_within_reach(old, new, reach: int) -> list:
    """(j, i) for every slab j of `old` whose owned columns, widened by `reach`, meet slab i's
    keep window in `new`: where j's particles can be now, for owned and ghost copies."""
    return [(j, i) for i in range(new.n_devices) for j in range(old.n_devices)
            if j != i and old.reaches(j, new.keep_window(i), reach)]


def resolve_devices(devices, kind: str, count: int) -> list:
    """Turn `devices` (None, a count, or a list of Warp device names) into device names."""
    if devices is None:
        devices = count
    if isinstance(devices, int):
        if devices < 1:
            raise ValueError(f"devices = {devices}: need at least one device")
        if kind == "auto":  # CUDA when Warp finds a CUDA device, else the CPU
            kind = "cuda" if wp.get_cuda_device_count() else "cpu"
        if kind == "cuda":
            n_gpu = wp.get_cuda_device_count()
            if n_gpu == 0:
                raise ValueError("devices.kind = 'cuda' but Warp finds no CUDA device on this machine; use 'cpu'")
            return [f"cuda:{i % n_gpu}" for i in range(devices)]
        return ["cpu"] * devices
    names = [str(d) for d in devices]
    for name in names:
        try:
            wp.get_device(name)
        except Exception as exc:  # Warp raises a bare RuntimeError for unknown names
            raise ValueError(f"device {name!r} is not available here ({exc})") from None
    return names


class Simulation:
    """Advance a Scene on one or more (simulated) devices.

    `devices` are this process's devices (a count or Warp device names); `transport` is None
    for one process, or a transport.MpiTransport, in which case the slabs of all ranks together
    form the decomposition and every rank calls the same methods in the same order.
    """

    def __init__(self, scene, device: str | None = None, devices=None, selection: str | None = None,
                 rebalance_every: int | None = None, strict_courant: bool | None = None,
                 courant_guard: bool | None = None, initial: dict | None = None, step: int = 0,
                 splits: tuple | None = None, transport=None, lifecycle: dict | None = None):
        wp.init()
        spec = scene.devices
        self.scene = scene
        lifecycle = lifecycle or {}
        n_ids = scene.n_particles if initial is None or not len(initial["id"]) else int(np.max(initial["id"])) + 1
        grid_n = lifecycle.get("grid_particles") or max(n_ids, self._expected_particles(scene))
        if device is not None and devices is None:
            devices = [device] * spec.count
        names = resolve_devices(devices, spec.kind, spec.count)
        self.transport = transport or LocalTransport()
        first = self.transport.first[self.transport.rank] if transport is not None else 0
        self.n_slabs = self.transport.n_slabs if transport is not None else len(names)
        self.model = Model.from_scene(scene, int(grid_n), self.n_slabs)
        self.outlets = OutletArrays(scene.outlets, self.model) if scene.outlets else None
        self.inserter = Inserter(scene.insertions, self._insertion_densities(scene), self.model.walls, self.model.dt,
                                 n_ids, lifecycle.get("insertion"), meshes=self.model.meshes)
        # outlet totals (count, checksum, mass per outlet) before this Simulation: a restart's
        self._removed_before = np.asarray(lifecycle.get("removed", [0] * (TALLY * len(scene.outlets))), np.uint64)
        self._inserted_now = (0, 0)  # (count, checksum) inserted by this Simulation
        self._first_inserted = self.inserter.next_id
        self.selection = selection or spec.selection
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection = {self.selection!r}: allowed {SELECTIONS}")
        self.rebalance_every = spec.rebalance_every if rebalance_every is None else rebalance_every
        self.strict_courant = spec.strict_courant if strict_courant is None else strict_courant
        self.courant_guard = getattr(spec, "courant_guard", True) if courant_guard is None else courant_guard
        self.step_count = step
        self.counters = {"fallbacks": 0, "rebalances": 0, "courant_violations": 0, "max_courant": 0.0}
        self._peak_overlap = 0.0
        self._rebuild_next = True  # contact candidates (neighbour.py): the first step builds them
        self._rebuild_requested = False  # request_rebuild
        self._merged = None  # the last monitor values judged (all devices and ranks)
        self._warned_unguarded = False
        self._warned_mesh_slots = False
        self._loads_step = -1  # want_loads: the step whose wall loads are computed
        self._build_time = 0.0  # contact candidates: the time of the last build (moving walls' displacement)
        self.wall_time = 0.0
        self._steps_run = 0
        self._particle_steps = 0

        particles = initial if initial is not None else self._initial_particles()
        if len(particles["radius"]) and float(np.max(particles["radius"])) > scene.radius_max * (1 + 1e-6):
            raise ValueError(
                f"initial state has radius {float(np.max(particles['radius'])):g} above the scene's largest "
                f"radius {scene.radius_max:g}, which sets the voxel size"
            )
        particles = self._to_local(particles)
        check_precision(scene.domain.lower, scene.domain.upper,
                        float(np.min(particles["radius"], initial=scene.radius_min)), self.model.dt,
                        self._expected_speed(particles["v"]))
        self._ids = np.sort(np.asarray(particles["id"]))
        self._census = census.checksum(self._ids)
        self._n_present = len(self._ids)
        g = self.model.grid
        cols = g.columns_of(particles["x"])
        ring = self.model.ring
        if splits is None:
            counts = np.bincount(cols, minlength=g.n_columns) if len(cols) else np.ones(g.n_columns, np.int64)
            self.decomposition = Decomposition.balanced(counts, self.n_slabs, ring)
        else:
            splits = tuple(int(c) for c in splits)
            widest = MIN_SLAB_COLUMNS if ring else 1  # the ring's windows must be narrower than it (domain.py)
            if (len(splits) != self.n_slabs + 1 or splits[0] != 0 or splits[-1] != g.n_columns
                    or any(b - a < widest for a, b in zip(splits, splits[1:]))):
                raise ValueError(f"splits = {splits}: need {self.n_slabs + 1} increasing voxel columns from 0 to "
                                 f"{g.n_columns} (one slab per device, each at least {widest} column(s) wide"
                                 + (" with periodic x" if ring else "") + ")")
            self.decomposition = Decomposition(splits, ring)
        self.devices = []
        for k, name in enumerate(names):
            i = first + k
            lo, hi = self.decomposition.keep_window(i)
            seen = g.window_columns(particles["x"], (lo, hi), ring)
            mask = (seen >= lo) & (seen <= hi)
            part = {key: v[mask] for key, v in particles.items()}
            self.devices.append(Device(self.model, i, name, self.decomposition.slab(i), (lo, hi), part, self.outlets))
        self._by_index = {d.index: d for d in self.devices}
        for d in self.devices:  # mesh walls stand where their motion has them at this step
            if d.meshes is not None:
                d.meshes.step = step
        if isinstance(self.transport, LocalTransport):
            self.transport.connect(self.devices, self.model.ring)
        self._pool = self._integrated_all = None
        self._refresh_broken = {}  # device index -> a ghost layout mismatch seen by its thread's refresh
        if len(self.devices) > 1 and all(d.device.is_cpu for d in self.devices):
            # device 0 runs in the calling thread (_map), the others one pool thread each
            self._pool = ThreadPoolExecutor(len(self.devices) - 1, thread_name_prefix="dem-device")
            if isinstance(self.transport, LocalTransport):  # the device threads refresh each other's ghosts
                self._integrated_all = threading.Barrier(len(self.devices))

    def _to_local(self, particles: dict) -> dict:
        """Positions into the devices' frame; an "origin" entry marks them as local already
        (checkpoints store them so: a restart is bitwise whatever the positions)."""
        out = dict(particles)
        origin = out.pop("origin", None)
        if origin is None:
            out["x"] = self.model.to_local(out["x"])
        elif not np.array_equal(np.asarray(origin, np.float64), np.asarray(self.model.origin)):
            out["x"] = self.model.to_local(np.asarray(out["x"], np.float32).astype(np.float64) + origin)
        else:
            out["x"] = np.asarray(out["x"], np.float32)
        return out

    def _expected_speed(self, v) -> float:
        """The fastest speed to expect: the initial and insertion speeds, or free fall across the domain."""
        d = self.scene.domain
        height = max(float(hi) - float(lo) for lo, hi in zip(d.lower, d.upper))
        fall = math.sqrt(2.0 * float(np.linalg.norm(self.model.gravity)) * height)
        inserted = [float(np.linalg.norm(u)) for s in self.scene.insertions for u in (s.velocity, s.velocity_max) if u]
        return max([fall, *inserted] + ([float(np.max(np.linalg.norm(v, axis=1)))] if len(v) else []))

    @staticmethod
    def _expected_particles(scene) -> int:
        """The particles to size the grid's dense-table rule for: the initial ones plus what the
        insertions add (with total or end), at most a domain full of the smallest spheres at a
        packing of 0.64; an insertion without either may fill it. Not the run's length, so
        --steps changes no kernel."""
        if not scene.insertions:
            return scene.n_particles
        ins = Inserter(scene.insertions, Simulation._insertion_densities(scene), (), scene.dt, 0)
        volume = float(np.prod(np.subtract(scene.domain.upper, scene.domain.lower)))
        full = int(0.64 * volume / (4.0 / 3.0 * math.pi * scene.radius_min ** 3))
        added = sum(ins.count_bound(j, s.end - s.start) if s.end is not None else s.total if s.total is not None
                    else full for j, s in enumerate(scene.insertions))
        return max(scene.n_particles, min(scene.n_particles + added, full))

    @staticmethod
    def _insertion_densities(scene) -> list:
        """The density of each insertion's material."""
        return [scene.resolved_materials[m].density for m in scene.insertion_materials()]

    def _initial_particles(self) -> dict:
        p = self.scene.build_particles()
        n = len(p["radius"])
        out = {
            "x": np.asarray(p["position"], np.float64),  # float32 only relative to the origin
            "v": np.asarray(p["velocity"], np.float32),
            "id": np.arange(n, dtype=np.int32),
            "radius": np.asarray(p["radius"], np.float32),
        }
        if self.model.rotation:
            out["omega"] = np.zeros((n, 3), np.float32)
        if self.model.tables is not None:
            out["material"] = self.scene.particle_materials
        if self.model.slots:
            out["hist_id"] = np.full((n, self.model.slots), EMPTY_SLOT, np.int32)
            out["hist_xi"] = np.zeros((n, self.model.slots, 3), np.float32)
        return out

    # ---- public API -----------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.model.dt

    @property
    def time(self) -> float:
        return self.step_count * self.model.dt

    @property
    def particle_steps(self) -> int:
        """Particles x steps simulated by this Simulation (the count as last known on the host)."""
        return self._particle_steps

    @property
    def n_devices(self) -> int:
        return self.n_slabs

    def step(self, n: int = 1):
        """Advance n steps; raises monitor.StabilityError when the run becomes unstable."""
        t0 = time.perf_counter()
        try:
            for _ in range(n):
                self._advance()
            if n and self.n_slabs == 1 and self.step_count % CUDA_MONITOR_EVERY:
                d = self.devices[0]
                if d.device.is_cuda:  # the loop checks a GPU run every few steps: check the last one
                    self._judge([d.read_back()], False)
        finally:
            self.wall_time += time.perf_counter() - t0

    def gather(self, local: bool = False) -> dict:
        """All owned particles (of every rank) as host arrays sorted by id: id, position,
        velocity, radius[, angular_velocity][, contact_partner, contact_displacement].

        position is absolute float64; with local=True it is the devices' float32 frame and
        "origin" is added (what a checkpoint stores: Simulation(initial=...) restarts bitwise)."""
        merged = self._collect([self._owned_now(d) for d in self.devices])
        order = np.argsort(merged["id"], kind="stable")
        out = {GATHERED[k]: v[order] for k, v in merged.items()}
        if local:
            out["origin"] = np.asarray(self.model.origin, np.float64)
        else:
            out["position"] = self.model.to_absolute(out["position"])
        return out

    def take_peaks(self) -> dict:
        """{"max_overlap_ratio"}: the largest overlap / smaller radius (pairs and walls) seen by
        the monitor since the previous call, over every device and rank; resets."""
        peak, self._peak_overlap = self._peak_overlap, 0.0
        return {"max_overlap_ratio": float(peak)}

    def lifecycle_totals(self) -> dict:
        """Since step 0 (restarts included): spheres inserted {"inserted": (count, mass)} and per
        outlet name removed {"removed": {name: (count, mass)}}; "present", the particles now.
        Collective under MPI (reads every device's tallies)."""
        for d in self.devices:
            d.read_back()
        with np.errstate(over="ignore"):
            removed = self._removed_before + self._removed_now() if self.outlets is not None else self._removed_before
        out = {"removed": {}}
        for k, name in enumerate(o.name for o in self.scene.outlets):
            out["removed"][name] = (int(removed[TALLY * k + T_COUNT]),
                                    self.outlets.mass(int(removed[TALLY * k + T_MASS])))
        ins = self.inserter
        out["inserted"] = (sum(ins.inserted), float(sum(ins.inserted_mass)))
        self._n_present = self._expected_census(self._removed_now())[0]
        out["present"] = self._n_present
        return out

    def lifecycle_state(self) -> dict:
        """What a checkpoint keeps of insertion and outlets (JSON-able); Simulation(lifecycle=)."""
        for d in self.devices:
            d.read_back()
        with np.errstate(over="ignore"):
            removed = self._removed_before + self._removed_now() if self.outlets is not None else self._removed_before
        return {"insertion": self.inserter.state(), "removed": [int(v) for v in removed],
                "grid_particles": self.model.n_particles}

    def _insert(self):
        """This step's insertion events: new spheres, checked against the particles present near
        the regions (gathered from every device and rank), into every slab whose window holds them."""
        lo, hi = (self.model.to_local(c[None])[0] for c in self.inserter.box())
        near = self._collect([d.owned_in_box(lo, hi) for d in self.devices])
        new = self.inserter.insert(self.time, self.model.to_absolute(near["x"]), near["radius"])
        k = len(new["id"])
        if not k:
            return
        n_count, n_sum = census.checksum(new["id"])
        self._inserted_now = (self._inserted_now[0] + n_count, (self._inserted_now[1] + n_sum) % (1 << 64))
        self._n_present += k
        part = {"x": self.model.to_local(new["position"]), "v": new["velocity"], "id": new["id"],
                "radius": new["radius"]}
        if self.model.rotation:
            part["omega"] = np.zeros((k, 3), np.float32)
        if self.model.tables is not None:
            part["material"] = np.asarray(self.scene.insertion_materials(), np.int32)[new["region"]]
        if self.model.slots:
            part["hist_id"] = np.full((k, self.model.slots), EMPTY_SLOT, np.int32)
            part["hist_xi"] = np.zeros((k, self.model.slots, 3), np.float32)
        for d in self.devices:
            cols = d.columns_of(part["x"])
            mask = (cols >= d.window[0]) & (cols <= d.window[1])
            if mask.any():
                d.append({key: v[mask] for key, v in part.items()}, single=self.n_slabs == 1)

    @property
    def stats(self) -> dict:
        """Counters and per-device phase times of this process's devices."""
        per_device = []
        for d in self.devices:
            held = d.held()
            owned = int(np.count_nonzero(held["owned"]))
            per_device.append({
                "device": str(d.device), "slab": list(d.slab), "owned": owned, "ghosts": len(held["id"]) - owned,
                "times": dict(d.times), "migrated": int(d.migrated.numpy()[0]) - d.counts["inserted"],
                "received": d.counts["received"], "bytes_received": d.counts["bytes_received"],
                "grows": d.counts["grows"],
                **({"rebuilds": d.counts["rebuilds"],
                    "candidates_per_particle": d.lists.mean_count(int(d.host_bounds[0]), int(d.host_bounds[1]))}
                   if self.model.listed else {}),
            })
        return {
            "steps": self.step_count, "time": self.time, "dt": self.dt, "wall_time": self.wall_time,
            "particle_steps": self._particle_steps,
            "particle_steps_per_s": self._particle_steps / self.wall_time if self.wall_time else 0.0,
            "selection": self.selection,
            "neighbor": {"list": "skin", "skin": self.model.skin} if self.model.listed else {"list": "every_step"},
            "split_planes": (self.decomposition.planes(self.model.grid.lower[0], self.model.grid.voxel)
                             + self.model.origin[0]).tolist(),
            "devices": per_device, **self.counters,
        }

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    # ---- the step -------------------------------------------------------------------------
    def _map(self, fn, items=None):
        """[fn(d) for d in items]; with CPU device threads the first item runs in this thread while
        the pool runs the rest (one hand-off fewer per call, and no thread idles waiting on two
        cores). Once every item has finished, a failure is raised: the first in item order that
        is not a DeviceAborted (a device that stopped because another failed)."""
        items = self.devices if items is None else items
        if self._pool is None or len(items) < 2:
            return [fn(x) for x in items]
        futures = [self._pool.submit(fn, x) for x in items[1:]]
        first, failures = None, []
        try:
            first = fn(items[0])
        except BaseException as exc:
            failures.append(exc)
        wait(futures)
        failures += [e for e in (f.exception() for f in futures) if e is not None]
        if failures:
            raise next((e for e in failures if not isinstance(e, DeviceAborted)), failures[0])
        return [first] + [f.result() for f in futures]

    def _census_due(self) -> bool:
        """Whether this step's monitor read includes the census (every read on the CPU; on GPUs
        every CUDA_MONITOR_EVERY steps: a loss persists, so it is caught at the next one)."""
        return self.devices[0].device.is_cpu or self.step_count % CUDA_MONITOR_EVERY == 0

    def _advance(self):
        self.step_count += 1
        self._steps_run += 1
        self._particle_steps += self._n_present
        self._step_and_exchange()
        if self.inserter and self.inserter.due(self.time):
            self._insert()

    def want_loads(self, step: int):
        """Compute the wall loads (walls.py) in the step that ends at `step`; wall_loads() then
        returns them. Other steps run the kernel without them."""
        self._loads_step = int(step)

    @property
    def loads_ready(self) -> bool:
        """Whether the last step computed the wall loads (the step want_loads named)."""
        return self.step_count == self._loads_step

    def wall_loads(self) -> dict:
        """{"force", "torque"}: (n_walls, 3) float64, what the particles put on each wall (box faces
        in domain.walls order, then the planes) in the step want_loads named, the torque about each
        wall's load point; the devices (of every rank) are added in slab order."""
        parts = [p for rank in self.transport.allgather([(d.index, d.wall_loads()) for d in self.devices])
                 for p in rank]
        total = np.zeros((len(self.model.walls), 2, 3), np.float64)
        for _, part in sorted(parts, key=lambda p: p[0]):
            total += part
        return {"force": total[:, 0], "torque": total[:, 1]}

    def _rebuild_due(self, flags) -> bool:
        """Whether the next step rebuilds the contact candidates: a centre moved more than skin / 2
        since the build, a moving wall did (walls.py: its motion is known in advance), an outlet
        removed a particle, or this step inserts or rebalances."""
        walls_moved = 0.0
        if self.model.moving_walls:
            walls_moved = wall_displacement(self.model.wall_motion(), self._build_time, self.time)
        requested, self._rebuild_requested = self._rebuild_requested, False
        return bool(flags[0] > 0.5 * self.model.skin or flags[1] > 0 or walls_moved > 0.5 * self.model.skin
                    or requested or (self.inserter and self.inserter.due(self.time))
                    or (self.rebalance_every and self.step_count % self.rebalance_every == 0))

    def request_rebuild(self):
        """With contact candidates: the step after the next one rebuilds them whatever moved (the
        next step packs the springs and exchanges as for any rebuild). Benchmarks warm up through
        one, so that no rebuild kernel compiles inside their timed steps."""
        self._rebuild_requested = True

    def _step_listed(self):
        """One step with contact candidates (neighbour.py): the grid, the exchange of migrants and
        the list only on a rebuild step; else forces from the list and a ghost refresh."""
        rebuild = self._rebuild_next
        k = self.n_slabs
        take = k > 1 and self._census_due()
        t = (self.step_count - 1) * self.model.dt  # the step's start (step_count counts it already)
        loads = self.step_count == self._loads_step
        if rebuild:
            self._build_time = t
        if k == 1:
            d = self.devices[0]
            d.compute(rebuild=rebuild, t=t, loads=loads)
            if d.device.is_cpu or self.step_count % CUDA_MONITOR_EVERY == 0:
                self._judge([d.read_back()], take)
                flags = self._merged[[DISPLACEMENT, REMOVED]]
            else:
                flags = d.read_flags()
            self._rebuild_next = self._rebuild_due(flags)
            if self._rebuild_next:
                d.pack_springs()
            return
        self._refresh_broken = {}
        # GPUs: enqueue every device's work before the first sync; between rebuilds (the ghost layout
        # is the last build's, whose bounds the host has) the ghost refresh too, ordered after the
        # owners' integration on the devices, so that its host work overlaps the force launches
        # instead of following the monitor's sync; before a rebuild it is wasted but harmless
        early = (self._pool is None and not rebuild and isinstance(self.transport, LocalTransport)
                 and all(d.stream is not None for d in self.devices))
        if self._pool is None:
            for d in self.devices:
                d.compute(take, rebuild=rebuild, t=t, loads=loads)
                if early:
                    d.stream.record_event(d.computed)
            if early:
                self._refresh_ghosts(early=True)

        threads_refresh = self._integrated_all is not None
        if threads_refresh and self._integrated_all.broken:  # a device failed in an earlier step
            self._integrated_all.reset()

        def local(d):
            if self._pool is None:
                return d.read_back()
            try:
                d.compute(take, rebuild=rebuild, t=t, loads=loads)
                flags = d.read_back()
                if threads_refresh:
                    self._refresh_in_thread(d)
                return flags
            except BaseException:
                if threads_refresh:
                    self._integrated_all.abort()  # the other device threads stop waiting for this one
                raise

        self._judge(self._map(local), take)
        self._rebuild_next = self._rebuild_due(self._merged[[DISPLACEMENT, REMOVED]])
        if not self._rebuild_next:
            broken = [m for _, m in sorted(self._refresh_broken.items()) if m]
            if broken:
                raise RuntimeError(broken[0])
            if not threads_refresh and not early:
                self._refresh_ghosts()
            return

        def pack(d):  # the springs into the slots before anything is sent (prefix compacts them: after)
            d.pack_springs()
            if self.selection == "prefix":
                d.compact_sends()
                d.read_back()

        self._map(pack)
        # Harada's columns are those of the grid at the last build: what matters is the largest
        # displacement since then, in voxels
        self._exchange(float(self._merged[DISPLACEMENT]) / self.model.grid.voxel)

    def _refresh_ghosts(self, early: bool = False):
        """Between list rebuilds: every ghost's x, v, omega from its owner, whose first or last
        column at the build it is, in the same order (device.py). early: enqueued before the step's
        sync (LocalTransport): each slab's copies wait on its neighbours' `computed` events, and a
        ghost layout that does not match is kept in _refresh_broken (an error only if no rebuild
        follows) instead of raised."""
        outgoing = {}
        for d in self.devices:
            runs = d.ghost_runs()
            for side, dst in self._neighbours(d.index):
                outgoing[(d.index, dst, side)] = runs[SIDES[side]]
        fields = self.devices[0].state.dynamic
        incoming = self.transport.exchange(outgoing, self._arriving(), self._by_index, fields=fields)
        dec = self.decomposition
        # the runs are the owners' own arrays (staged copies over MPI): the owners' streams wait for the
        # copies on the device, not a host sync per slab and step
        local = isinstance(self.transport, LocalTransport)

        def refresh(d):
            if early:
                for _, j in self._neighbours(d.index):
                    d.stream.wait_event(self._by_index[j].computed)
            broken = d.refresh_ghosts(incoming.get((dec.left_of(d.index), d.index, RIGHT)),
                                      incoming.get((dec.right_of(d.index), d.index, LEFT)), copy_run,
                                      strict=not early, host_sync=not local, replay=local)
            if early:
                self._refresh_broken[d.index] = broken

        self._map(refresh)
        if local:
            for d in self.devices:
                if d.stream is not None:
                    for _, j in self._neighbours(d.index):
                        d.stream.wait_event(self._by_index[j].ghosts_read)

    def _refresh_in_thread(self, d: Device):
        """The ghost refresh inside CPU device d's thread, once every device has integrated: its
        ghosts from the neighbours' runs, as _refresh_ghosts does (one thread per device, so no
        second round trip through the pool). It runs before the rebuild decision: before a rebuild
        it is wasted but harmless (the grid build drops last step's ghosts), and a layout that does
        not match (a lost ghost, which only a rebuild can mend) is reported by _step_listed only if
        no rebuild follows."""
        try:
            self._integrated_all.wait(timeout=REFRESH_WAIT_S)
        except threading.BrokenBarrierError:
            raise DeviceAborted(f"device {d.index}: another device failed this step; its ghosts were not refreshed") \
                from None
        dec = self.decomposition
        left, right = dec.left_of(d.index), dec.right_of(d.index)
        self._refresh_broken[d.index] = d.refresh_ghosts(
            None if left is None else self._by_index[left].ghost_runs()["right"],
            None if right is None else self._by_index[right].ghost_runs()["left"], copy_run, strict=False,
            replay=True)

    def _neighbours(self, i: int) -> list:
        """(side, slab) of slab i's neighbours: LEFT across its lower plane, RIGHT across its upper
        (on the ring with 2 slabs both are the other one: the side keeps the two runs apart)."""
        dec = self.decomposition
        return [(side, j) for side, j in ((LEFT, dec.left_of(i)), (RIGHT, dec.right_of(i))) if j is not None]

    def _arriving(self) -> list:
        """Transport keys (source, destination, side of travel) of what this process's slabs
        receive from their neighbours."""
        return [(j, d.index, RIGHT if side == LEFT else LEFT) for d in self.devices for side, j in self._neighbours(d.index)]

    def _step_and_exchange(self):
        if self.model.listed:
            return self._step_listed()
        take = self.n_slabs > 1 and self._census_due()
        t = (self.step_count - 1) * self.model.dt  # the step's start (step_count counts it already)
        loads = self.step_count == self._loads_step
        if self.n_slabs == 1:
            d = self.devices[0]
            d.compute(t=t, loads=loads)
            if d.device.is_cpu or self.step_count % CUDA_MONITOR_EVERY == 0:
                self._judge([d.read_back()], take)
            return
        prefix = self.selection == "prefix"

        def enqueue(d):
            d.compute(take, t=t, loads=loads)
            if prefix:
                d.compact_sends()

        if self._pool is None:  # GPUs: enqueue every device's work before the first sync
            for d in self.devices:
                enqueue(d)

        def local(d):
            if self._pool is not None:
                enqueue(d)
            return d.read_back()

        self._exchange(self._judge(self._map(local), take))

    def _exchange(self, courant: float):
        """Rebalance, or send what the neighbours need: a fallback within reach when a particle may
        have moved `courant` voxels or more, else the selection's runs."""
        rebalance = bool(self.rebalance_every) and self.step_count % self.rebalance_every == 0
        if rebalance:
            self._rebalance(courant)
            return
        if courant >= 1.0 and self.courant_guard:  # a particle may be past a neighbour: send within reach
            self.counters["fallbacks"] += 1
            self._deliver_owned(self.decomposition, reach_columns(courant))
            return
        if self.decomposition.narrowest < MIN_SLAB_COLUMNS:  # a ghost can land two slabs away
            self._deliver_owned(self.decomposition, reach_columns(courant if self.courant_guard else 0.0))
            return
        if courant >= 1.0 and not self._warned_unguarded:
            self._warned_unguarded = True
            warnings.warn(
                f"step {self.step_count}: a particle moved {courant:.3g} voxels with devices.courant_guard off: "
                f"{self.selection!r} selection may now miss ghosts (forces not exact); a lost particle stops the run",
                RuntimeWarning, stacklevel=3)
        dec = self.decomposition
        sends = self._map(lambda d: d.select(self.selection, dec.left_of(d.index) is not None,
                                             dec.right_of(d.index) is not None))
        outgoing = {(d.index, dst, side): side_runs[SIDES[side]]
                    for d, side_runs in zip(self.devices, sends) for side, dst in self._neighbours(d.index)}
        self._deliver(outgoing, self._arriving())

    def _deliver(self, outgoing: dict, expected: list):
        """Move runs through the transport, then append each device's arrivals."""
        incoming = self.transport.exchange(outgoing, expected, self._by_index)
        self._map(lambda d: d.receive([run for key, run in sorted(incoming.items()) if key[1] == d.index], copy_run))

    def _deliver_owned(self, new, reach: int):
        """Send each slab's whole owned run to every slab of `new` it can reach (rebalancing, and
        steps with Courant >= 1); the keep windows of the next grid build drop the rest."""
        pairs = pairs_within_reach(self.decomposition, new, reach)
        outgoing = {(j, i, OWNED): self._by_index[j].owned_run() for j, i in pairs if j in self._by_index}
        for d in self.devices:
            if new is not self.decomposition:
                d.set_slab(new.slab(d.index), new.keep_window(d.index))
        self._deliver(outgoing, [(j, i, OWNED) for j, i in pairs if i in self._by_index])

    def _judge(self, values: list, take_census: bool = False) -> float:
        """Apply the monitor (and the census) to this step's values, all ranks; returns the
        Courant number."""
        merged = self.transport.allreduce_max(np.max(np.stack(values), axis=0))
        self._merged = merged
        courant = float(merged[COURANT])
        self.counters["max_courant"] = max(self.counters["max_courant"], courant)
        self._peak_overlap = max(self._peak_overlap, float(merged[OVERLAP]))
        if courant >= 1.0:
            self.counters["courant_violations"] += 1
        monitor.check(merged, self.step_count, self.model, self._integrated, 1.0 if self.strict_courant else None)
        if merged[MESH_SLOTS_NEEDED] > 0 and not self._warned_mesh_slots:
            self._warned_mesh_slots = True
            warnings.warn(
                f"step {self.step_count}: a particle touched {int(merged[MESH_SLOTS_NEEDED])} mesh surfaces at once; "
                f"tangential history is kept for {MESH_SLOTS} of them (mesh_contact.MESH_SLOTS), so the springs of "
                "the others restart from zero each step (their friction acts as a stiff dashpot, without sticking)",
                RuntimeWarning, stacklevel=3)
        if take_census:
            self._check_census(courant)
        for d in self.devices:
            d.reset_monitor()
        return courant

    def _expected_census(self, removed: np.ndarray) -> tuple:
        """(count, checksum) the devices must own: the initial particles, plus those inserted,
        minus those the outlets removed (`removed`: this Simulation's summed tallies)."""
        count, total = self._census
        count += self._inserted_now[0]
        total += self._inserted_now[1]
        for k in range(len(self.scene.outlets)):
            count -= int(removed[TALLY * k + T_COUNT])
            total -= int(removed[TALLY * k + T_CHECKSUM])
        return count, total % (1 << 64)

    def _removed_now(self) -> np.ndarray:
        """This Simulation's outlet tallies summed over devices and ranks (as last read back)."""
        if self.outlets is None:
            return np.zeros(0, np.uint64)
        return combine_tallies([p for rank in self.transport.allgather([d.host_tallies for d in self.devices])
                                for p in rank])

    def _check_census(self, courant: float):
        """Owned counts and id checksum of all devices against the expected ones (census.py)."""
        parts = [p for rank in self.transport.allgather([d.host_census for d in self.devices]) for p in rank]
        expected = self._expected_census(self._removed_now())
        if census.combine(parts) == expected:
            return
        owned = self._collect([self._owned_now(d) for d in self.devices])["id"]
        ids, counts = np.unique(owned, return_counts=True)
        known = np.union1d(self._ids, np.arange(self._first_inserted, self.inserter.next_id))
        lost = np.setdiff1d(known, ids)[:5].tolist() if self.outlets is None else "unknown (outlets remove ids)"
        doubled = ids[counts > 1][:5].tolist()
        raise ParticleLossError(
            f"step {self.step_count}: the devices own {len(owned)} particles, {expected[0]} are expected "
            f"(missing ids {lost}, owned twice {doubled}); largest Courant number {self.counters['max_courant']:.3g} "
            f"voxels per step with selection {self.selection!r}, courant_guard {self.courant_guard}. Keep "
            "devices.courant_guard = true (sends within reach on fast steps) or lower dt."
        )

    def _rebalance(self, courant: float):
        """Move the split planes to even out owned counts, then migrate accordingly."""
        local = {d.index: d.column_counts() for d in self.devices}
        counts = {}
        for part in self.transport.allgather(local):
            counts.update(part)
        new = Decomposition.balanced(np.concatenate([counts[i] for i in range(self.n_slabs)]), self.n_slabs,
                                     self.model.ring)
        self._deliver_owned(new, reach_columns(courant))
        self.decomposition = new
        self.counters["rebalances"] += 1

    def _collect(self, parts: list) -> dict:
        """Concatenate host dicts of arrays from every local device and every rank."""
        parts = [p for rank_parts in self.transport.allgather(parts) for p in rank_parts]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def _integrated(self) -> dict:
        """The particles integrated this step (each device's owned run, before any exchange)."""
        runs = []
        for d in self.devices:
            d.read_back()
            state, begin, count = d.owned_run()
            with d.scoped():
                runs.append(state.read(begin, begin + count))
        merged = self._collect(runs)
        return {"id": merged["id"], "position": merged["x"], "velocity": merged["v"], "radius": merged["radius"]}

    def _owned_now(self, d: Device) -> dict:
        held = d.held()
        return {k: v[held["owned"]] for k, v in held.items() if k not in ("cols", "owned")}
