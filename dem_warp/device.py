"""One slab on one Warp device: its State, its grid, and the phases of a step.

Layout of the state arrays after the grid build (sorted by (cell, id), x outermost):
    [0, owned_start)          ghosts of the left ghost column
    [owned_start, owned_end)  owned particles (one contiguous run: the slab's columns)
    [owned_end, live)         ghosts of the right ghost column
    [live, n)                 dead entries, then whatever neighbours append after the step
`bounds` holds (owned_start, owned_end, live, left_send_end, right_send_start, first_column_end,
last_column_start); the next key pass reads it to kill this step's ghosts, so merging arrivals
costs no kernel of its own. With contact candidates (neighbour.py) the layout holds from one
rebuild to the next: the left ghosts are the left neighbour's last column in the same (cell, id)
order, the right ghosts the right neighbour's first column, so a ghost refresh is two run copies.
A Device knows its slab and nothing about how many devices exist.
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import warp as wp

from . import grid as grid_mod
from .census import CENSUS_SIZE, owned_census
from .contact import TableRow, contact_kernel, list_force_kernel, list_gathers, pack_springs
from .half_list import gather_kernel, link_pairs, pair_kernel
from .exchange import PrefixSelector
from .integrate import DISPLACEMENT, LIST_NEEDED, MONITOR_SIZE, REMOVED, integrate_kernel
from .neighbour import FIRST_WIDTH, CandidateList
from .mesh_contact import MeshWalls
from .outlets import UNBOUNDED, empty_tallies, remove_in_outlets
from .state import State, copy_dynamic_launch, move
from .transport import run_bytes
from .walls import WallMotion, sum_loads

OWNED_START, OWNED_END, LIVE, LEFT_SEND_END, RIGHT_SEND_START, FIRST_COLUMN_END, LAST_COLUMN_START = range(7)
N_BOUNDS = 7


def _capacity_for(n: int) -> int:
    return max(64, int(n * 1.25) + 64)


#: whether the force launches of contact candidates also integrate (fuses_integration); benchmarks
#: and tests turn it off to compare against a launch of its own
FUSE_INTEGRATION = True


def fuses_integration(model) -> bool:
    """Whether each force launch moves its rows' particles from the sum in registers (contact.
    list_force_kernel's and half_list.gather_kernel's integrate) instead of writing f and torque for
    integrate_kernel's launch, which read x, v, omega back to write them again: with contact
    candidates and no mesh walls (those add to f after the force launch)."""
    return FUSE_INTEGRATION and model.listed and model.meshes is None


def splits_end_steps(device) -> bool:
    """contact.PASSES: the end steps of contacts in a launch of their own on a GPU, where inline they
    made the force launch 2-2.4x slower (bench/end_steps.py); on a CPU the split is no faster."""
    return device.is_cuda


class Device:
    def __init__(self, model, index: int, warp_device, slab: tuple, window: tuple, particles: dict, outlets=None):
        self.model = model
        self.index = index
        self.device = wp.get_device(warp_device)
        self.stream = wp.Stream(self.device) if self.device.is_cuda else None
        # recorded after this slab's ghost refresh copies: the owners' next writes wait on it (CUDA)
        self.ghosts_read = wp.Event(self.device) if self.device.is_cuda else None
        # recorded after this slab's step when the neighbours' ghost refresh is enqueued before the sync
        self.computed = wp.Event(self.device) if self.device.is_cuda else None
        n = len(particles["id"])
        self.n = n
        self.host_bounds = np.array([0, n, n, 0, 0, 0, 0])
        self.host_census = np.zeros(CENSUS_SIZE, np.uint64)
        self.host_send_counts = np.zeros(2, np.int64)
        self.outlets = outlets
        self.pending_inserted = 0  # inserted into the slab since the last grid build (not migrations)
        self.merging = True  # entries wait for the next grid build (the loaded ones, arrivals: receive)
        self._recorded = {}  # launches replayed between list rebuilds (_replay)
        self._views = None  # CPU devices: numpy views of the per-step arrays (_host_views)
        self.split_end_steps = splits_end_steps(self.device)
        # neighbor.newton = "auto": the half list on a CPU, both rows on a GPU (the faster on each: bench/README.md)
        self.newton = model.newton if model.newton is not None else not self.device.is_cuda
        self.fused = fuses_integration(model)
        self.buffered = self.fused and not self.newton  # the full list integrates into x_next, v_next, omega_next
        self.host_tallies = empty_tallies(len(outlets) if outlets else 0)
        self.times = defaultdict(float)
        self.counts = defaultdict(int)
        self.cell_start = None
        self.grid_args = model.grid.kernel_args()
        self.ring = model.grid.n_columns if model.ring else 0  # the kernels' ring argument (grid.unwrapped_column)
        with self.scoped():  # every allocation and fill on this device's own stream
            self.prefix = PrefixSelector(model.rotation, model.slots, self.device, model.tables is not None,
                                         model.extra_fields)
            cap = _capacity_for(n)
            self.state = State(cap, model.rotation, self.device, model.slots, model.tables is not None, model.extra_fields,
                               self.buffered)
            self.meshes = MeshWalls(model, self.device) if model.meshes is not None else None
            self._allocate_scratch(cap)
            self.bounds = wp.array(np.array([0, n, n, 0, 0, 0, 0], np.int32), device=self.device)
            self.queries = wp.zeros(N_BOUNDS, dtype=wp.int64, device=self.device)
            # contact candidates (one-element arrays, never read, without a list)
            self.lists = CandidateList(self.device, model.rotation and model.slots > 0,
                                       halves=model.listed and self.newton, rotation=model.rotation,
                                       split=self.split_end_steps)
            self.monitor = wp.zeros(MONITOR_SIZE, dtype=wp.float32, device=self.device)
            self.census = wp.zeros(CENSUS_SIZE, dtype=wp.uint64, device=self.device)
            if self.stream is not None:  # page-locked mirrors: the read-back is async copies and one sync
                self.pinned_bounds = wp.zeros(N_BOUNDS, dtype=wp.int32, device="cpu", pinned=True)
                self.pinned_flags = wp.zeros(2, dtype=wp.float32, device="cpu", pinned=True)
                self.pinned_monitor = wp.zeros(MONITOR_SIZE, dtype=wp.float32, device="cpu", pinned=True)
                self.pinned_census = wp.zeros(CENSUS_SIZE, dtype=wp.uint64, device="cpu", pinned=True)
                self.pinned_counts = wp.zeros(2, dtype=wp.int32, device="cpu", pinned=True)
            self.migrated = wp.zeros(1, dtype=wp.int32, device=self.device)
            box = [np.array(corner, np.float32) for corner in model.local_box()]  # the integrate kernel's exit check
            for face in outlets.faces if outlets else ():  # an outlet face is no exit: outlets.py removes
                box[face[1] == "+"]["xyz".index(face[0])] = UNBOUNDED if face[1] == "+" else -UNBOUNDED
            for axis in model.periodic:  # a periodic face is no exit: the kernel wraps
                box[0]["xyz".index(axis)], box[1]["xyz".index(axis)] = -UNBOUNDED, UNBOUNDED
            self.box = [wp.vec3(*corner) for corner in box]
            self.period = [wp.vec3(*v) for v in model.period()]  # (lower, length) of the wrap
            if outlets:
                self.outlet_arrays = outlets.to_device(self.device)
                self.tallies = wp.zeros(len(self.host_tallies), dtype=wp.uint64, device=self.device)
                if self.stream is not None:
                    self.pinned_tallies = wp.zeros(len(self.host_tallies), dtype=wp.uint64, device="cpu", pinned=True)
            walls = model.wall_arrays()
            self.walls = [wp.array(walls[c], dtype=wp.vec3, device=self.device) for c in ("point", "normal", "lo", "hi")]
            self.motion = None  # moving walls: the rest planes stay in motion.rest, self.walls is placed each step
            if model.moving_walls:
                self.motion = WallMotion(model, [wp.clone(a) for a in self.walls], self.device)
            self.unused = wp.zeros(1, dtype=wp.vec3, device=self.device)  # for the kernels' absent arrays
            self.still_walls = wp.zeros(max(1, len(model.walls)), dtype=wp.vec3, device=self.device)  # surface velocities
            self.load_points = wp.array(model.load_points(), dtype=wp.vec3, device=self.device)
            self.load_rows = None  # (force, torque) rows per wall, allocated when loads are first wanted
            self.load_stride = 0  # entries per row (the capacity when the rows were allocated)
            self.densities = wp.array(np.array(model.densities, np.float32), dtype=wp.float32, device=self.device)
            self.tables = [wp.array(model.tables.rows(w) if model.tables else np.zeros((1, 8), np.float32),
                                    dtype=TableRow, device=self.device) for w in ("pairs", "walls")]
            self.set_slab(slab, window)
            self.state.load(particles)

    # ---- bookkeeping -------------------------------------------------------------------
    def scoped(self):
        return wp.ScopedStream(self.stream) if self.stream is not None else wp.ScopedDevice(self.device)

    def set_slab(self, slab: tuple, window: tuple):
        """Own columns [slab) and keep [window]; takes effect at the next grid build."""
        self.slab, self.window = slab, window
        g = self.model.grid
        cells = g.window_cells(window) + 1 if g.dense else 1
        lo, hi = slab
        q = [g.column_key(lo), g.column_key(hi), g.dead_key, g.column_key(min(lo + 2, hi)), g.column_key(max(hi - 2, lo)),
             g.column_key(min(lo + 1, hi)), g.column_key(max(hi - 1, lo))]
        with self.scoped():
            if self.cell_start is None or self.cell_start.shape[0] != cells:
                self.cell_start = wp.zeros(cells, dtype=wp.int32, device=self.device)
                self.cell_count = wp.zeros(cells, dtype=wp.int32, device=self.device)
            self.queries.assign(np.array(q, np.int64))

    def ensure_capacity(self, n: int, keep: int | None = None):
        """Room for n entries, keeping the first `keep` (default: the live ones; buffers grow,
        nothing is lost)."""
        if n <= self.state.capacity:
            return
        cap = _capacity_for(n)
        self._recorded = {}
        with self.scoped():  # ordered before the arrivals' copies and the next grid build
            self.state.grow(cap, keep=int(self.host_bounds[LIVE]) if keep is None else keep)
            self._allocate_scratch(cap)
        self.counts["grows"] += 1

    def _allocate_scratch(self, cap: int):
        """The sort's double buffer, keys and permutations for `cap` entries (radix sort needs 2x)."""
        self.spare = State(cap, self.model.rotation, self.device, self.model.slots, self.model.tables is not None,
                           self.model.extra_fields, self.buffered)
        self.keys = wp.zeros(2 * cap, dtype=wp.int64, device=self.device)
        self.order = wp.zeros(2 * cap, dtype=wp.int32, device=self.device)
        self.by_id = wp.zeros(cap, dtype=wp.int32, device=self.device)
        # contact.PASSES' queue of rows for the end steps' launch (one element, never read, without the split)
        self.end_rows = wp.zeros(cap if self.split_end_steps else 1, dtype=wp.int32, device=self.device)
        self.end_masks = wp.zeros_like(self.end_rows)  # the full list's due entries of each queued row
        self.end_count = wp.zeros(1, dtype=wp.int32, device=self.device)

    def _replay(self, key, make):
        """Launch make() -> (kernel, dim, inputs, outputs). With contact candidates the launch is
        recorded after each grid build and replayed until the next: between rebuilds the arrays
        are the same objects, and packing a force kernel's 40 arguments costs more host time
        than the launch itself (0.3 ms of a 2 ms step at 10k on the CPU). Safe from several CPU
        device threads once Warp's module loads are serialised (_warp.py)."""
        if not self.model.listed:
            kernel, dim, inputs, outputs = make()
            wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs)
            return
        if key not in self._recorded:
            kernel, dim, inputs, outputs = make()  # (a launch of no threads records nothing: None)
            self._recorded[key] = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, record_cmd=True)
        if self._recorded[key] is not None:
            self._recorded[key].launch()

    def _timed(self, phase: str, t0: float):
        self.times[phase] += time.perf_counter() - t0

    # ---- phases of a step --------------------------------------------------------------
    def build_grid(self):
        """Keys (killing stale ghosts and columns outside the window), sort, reorder, bounds."""
        t0 = time.perf_counter()
        g = self.model.grid
        lower, inv_voxel, dims, shift_x, shift_y = self.grid_args
        n = self.n
        wp.launch(
            grid_mod.compute_cell_keys,
            dim=n,
            inputs=[self.state.x, self.state.id, self.bounds, self.window[0], self.window[1],
                    self.slab[0], self.slab[1], lower, inv_voxel, dims, shift_x, shift_y, wp.int64(g.dead_key),
                    self.ring],
            outputs=[self.keys, self.order, self.migrated],
        )
        self.counts["inserted"] += self.pending_inserted  # the build counts them as arrivals
        self.pending_inserted = 0
        wp.utils.radix_sort_pairs(self.keys, self.order, n, end_bit=g.key_bits + 1)
        wp.launch(grid_mod.order_by_id, dim=n, inputs=[self.keys, self.order, self.state.id, n, wp.int64(g.dead_key)],
                  outputs=[self.by_id])
        move(self.state, self.spare, n, "gather", index=self.by_id)
        self.state, self.spare = self.spare, self.state
        self._recorded = {}
        wp.launch(grid_mod.search_keys, dim=N_BOUNDS, inputs=[self.keys, n, self.queries], outputs=[self.bounds])
        if g.dense:
            self.cell_count.zero_()
            wp.launch(grid_mod.count_cells, dim=n, inputs=[self.state.x, self.bounds, *self.window, self.ring, lower,
                                                           inv_voxel, dims],
                      outputs=[self.cell_count])
            wp.utils.array_scan(self.cell_count, self.cell_start, inclusive=False)
        self.merging = False
        self._timed("grid", t0)

    def _contact_args(self, loads: bool = False) -> tuple:
        """(inputs, outputs) of contact_kernel, for forces and for the list build alike."""
        m, s, c, cl = self.model, self.state, self.model.contact, self.lists
        lower, inv_voxel, dims, shift_x, shift_y = self.grid_args
        rows = self._load_outputs(loads)  # first: it sets the stride the inputs pass
        inputs = [s.x, s.v, s.omega, s.radius, s.id, self.keys, self.bounds, self.cell_start, self.window[0],
                  lower, inv_voxel, dims,
                  shift_x, shift_y, c.density, c.stiffness, c.damping_ratio, c.log_restitution, m.dt,
                  c.modulus_pair, c.modulus_wall, c.friction, c.friction_damping, c.shear_pair, c.shear_wall,
                  c.tangential_ratio, c.rolling_friction, *self.walls,
                  s.material, len(m.densities), self.densities, *self.tables, self.period[1], *self._wall_args(loads),
                  s.hist_id, s.hist_xi, m.skin, *cl.strides, cl.width]
        outputs = [s.f, s.torque, s.hist_id_next, s.hist_xi_next, cl.cand, cl.count, cl.xi, cl.x_build, self.monitor,
                   *rows, self.end_rows, self.end_count]
        return inputs, outputs

    def _wall_args(self, loads: bool) -> list:
        """The kernels' wall surface velocities, load points, load row stride and loads flag (walls.py)."""
        return [self.motion.surface_velocity if self.motion else self.still_walls, self.load_points, self.load_stride,
                int(loads)]

    def _load_outputs(self, loads: bool) -> tuple:
        """The load rows of a step with loads (zeroed: only contacts write them), else placeholders."""
        if not loads:
            return self.unused, self.unused
        if self.load_rows is None or self.load_stride != self.state.capacity:
            self.load_stride = self.state.capacity
            size = len(self.model.walls) * self.load_stride
            self.load_rows = tuple(wp.zeros(size, dtype=wp.vec3, device=self.device) for _ in range(2))
        for rows in self.load_rows:
            rows.zero_()
        return self.load_rows

    def wall_loads(self) -> np.ndarray:
        """(n_walls, 2, 3) float64: the force and torque the owned particles put on each wall in
        the last step computed with loads (walls.py); the owned range is that step's (the exchange
        after it appends only beyond `live`)."""
        if self.load_rows is None:
            raise RuntimeError("no step has computed wall loads yet (Simulation.want_loads)")
        with self.scoped():
            bounds = self.bounds.numpy()
            return sum_loads(*self.load_rows, self.load_stride, len(self.model.walls),
                             int(bounds[OWNED_START]), int(bounds[OWNED_END]))

    def build_list(self):
        """The contact candidates of every owned particle (neighbour.py), after the grid build;
        a row too short is grown and the list built again at once (one read-back per rebuild on
        a GPU), so no candidate is ever dropped."""
        t0 = time.perf_counter()
        cl = self.lists
        cl.ensure(self.state.capacity, max(cl.width, FIRST_WIDTH))
        self.monitor[DISPLACEMENT:REMOVED + 1].zero_()  # the rebuild criterion starts afresh
        while True:
            inputs, outputs = self._contact_args()
            wp.launch(contact_kernel(*self.model.features, build=True), dim=self.n, inputs=inputs, outputs=outputs)
            needed = int(self.monitor[LIST_NEEDED:LIST_NEEDED + 1].numpy()[0])
            if needed <= cl.width:
                break
            cl.ensure(self.state.capacity, cl.grow_to(needed))
            self.counts["list_grows"] += 1
        if self.newton:
            link_pairs(cl, self.state.id, self.bounds, self.n)
        self.counts["rebuilds"] += 1
        self._timed("list", t0)

    def compute_forces(self, loads: bool = False):
        t0 = time.perf_counter()
        m, s, c, cl = self.model, self.state, self.model.contact, self.lists
        if m.listed:
            law, friction, walls, slots, rolling, _, tables, periodic, _ = m.features

            def launch(loads=False, passes="one"):
                rows = self._load_outputs(loads)  # first: it sets the stride the inputs pass
                if self.newton:
                    kernel = pair_kernel(law, friction, walls, slots, rolling, tables, periodic, passes)
                else:
                    kernel = list_force_kernel(law, friction, walls, slots, rolling, tables, periodic, passes,
                                               gathers=list_gathers(self.device.is_cuda, friction and slots > 0),
                                               integrate=self.fused)
                halves = [cl.link, s.f, s.torque, cl.pair_f, cl.pair_t, cl.pair_xi, cl.springs] if self.newton else []
                return (kernel, self.n,
                        [s.x, s.v, s.omega, s.radius, s.id, self.bounds, c.density, c.stiffness, c.damping_ratio,
                         c.log_restitution, m.dt, c.modulus_pair, c.modulus_wall, c.friction, c.friction_damping,
                         c.shear_pair, c.shear_wall, c.tangential_ratio, c.rolling_friction, *self.walls,
                         s.material, len(m.densities), self.densities, *self.tables, self.period[1],
                         *self._wall_args(loads), cl.cand, cl.count, *cl.strides, *([] if self.newton else [m.slots]),
                         cl.xi],
                        [*(halves or [s.f, s.torque]), self.monitor, *rows, self.end_rows, self.end_count, cl.xi_next,
                         *([] if self.newton else [*self._moved_to(), self.end_masks])])

            def gather():  # half_list.py's second launch: each row's lower ids from their slots
                # (tables and periodic shape only its integration: one kernel for every scene without it)
                moves = (tables, periodic) if self.fused else (False, ())
                return (gather_kernel(friction, cl.history, self.fused, *moves), self.n,
                        [self.bounds, cl.count, *cl.strides, m.slots, cl.link, cl.pair_f, cl.pair_t, cl.pair_xi,
                         cl.springs, s.x, s.v, s.omega, s.radius, s.id, c.density, s.material, self.densities,
                         *self._motion_args()], [cl.xi_next, s.f, s.torque, self.monitor])
            passes = self._passes()
            for p in passes:
                if loads:  # a frame's step: launched apart, the recorded launches stay as they are
                    kernel, dim, inputs, outputs = launch(True, p)
                    wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs)
                else:  # (with the springs double-buffered, each buffer's launches are recorded apart)
                    self._replay(("force", p, cl.xi.ptr, s.x.ptr), lambda p=p: launch(passes=p))
            if self.newton:
                self._replay(("gather", cl.xi.ptr), gather)
            cl.swap_springs()
            if self.buffered:
                s.swap_dynamic()
        else:
            inputs, outputs = self._contact_args(loads)
            for p in self._passes():
                wp.launch(contact_kernel(*m.features, passes=p), dim=self.n, inputs=inputs, outputs=outputs)
            if m.slots:
                s.swap_history()
        self._timed("force", t0)
        if self.meshes is not None:  # mesh walls (mesh_contact.py): added to f and torque
            t0 = time.perf_counter()
            self.meshes.apply(s, self.bounds, self.n, self.monitor)
            self._timed("mesh", t0)

    def _motion_args(self) -> list:
        """What integrate.advance_func reads beyond the row: gravity, dt, dt / voxel, the exit box, the
        wrap's (lower, length), the positions at the list build."""
        m = self.model
        return [wp.vec3(*m.gravity), m.dt, m.dt / m.grid.voxel, *self.box, *self.period, self.lists.x_build]

    def _moved_to(self) -> list:
        """list_force_kernel's integration arguments: _motion_args but dt and the period's length
        (the kernel has them), then where the moved rows go (placeholders when it does not integrate)."""
        m, s, unused = self.model, self.state, self.unused
        out = [s.x_next, s.v_next, s.omega_next if m.rotation else unused] if self.buffered else [unused] * 3
        return [wp.vec3(*m.gravity), m.dt / m.grid.voxel, *self.box, self.period[0], self.lists.x_build, *out]

    def _passes(self) -> tuple:
        """This step's force launches (contact.PASSES), the queue emptied for a split."""
        if not self.split_end_steps:
            return ("one",)
        self.end_count.zero_()
        return ("plain", "ends")

    def pack_springs(self):
        """Before a rebuild (and a gather): the candidates' springs into the slots that the sort,
        the exchange and checkpoints carry (neighbour.py)."""
        if self.model.listed and self.lists.history and self.lists.rows > 1:
            cl = self.lists
            with self.scoped():
                wp.launch(pack_springs, dim=self.n, inputs=[self.state.id, self.bounds, cl.cand, cl.count, cl.xi,
                                                            *cl.strides, self.model.slots],
                          outputs=[self.state.hist_id, self.state.hist_xi])

    def read_flags(self) -> np.ndarray:
        """(DISPLACEMENT, REMOVED) of the monitor: the rebuild criterion, a small read every step."""
        if self.stream is None:
            return self.monitor.numpy()[DISPLACEMENT:REMOVED + 1].copy()
        wp.copy(self.pinned_flags, self.monitor, src_offset=DISPLACEMENT, count=2, stream=self.stream)
        wp.synchronize_stream(self.stream)
        return self.pinned_flags.numpy().copy()

    def integrate(self):
        t0 = time.perf_counter()
        m, s = self.model, self.state
        self._replay("integrate", lambda: (
            integrate_kernel(m.rotation, m.tables is not None, m.periodic, m.listed), self.n,
            [s.x, s.v, s.omega, s.f, s.torque, s.radius, s.id, self.bounds, wp.vec3(*m.gravity),
             m.dt, m.contact.density, s.material, self.densities, m.dt / m.grid.voxel, *self.box, *self.period,
             self.lists.x_build],
            [self.monitor]))
        self._timed("integrate", t0)

    def remove_outgoing(self):
        """Outlets (outlets.py): owned particles now in an outlet get id -1 and are tallied."""
        t0 = time.perf_counter()
        wp.launch(remove_in_outlets, dim=self.n,
                  inputs=[self.state.x, self.state.id, self.state.radius, self.bounds, *self.outlet_arrays,
                          1.0 / self.outlets.radius_max, self.state.material],
                  outputs=[self.tallies, self.monitor])
        self._timed("integrate", t0)

    def take_census(self):
        """(count, id checksum) of the owned run into `census` (census.py), read with the monitor;
        after the outlets, so removed entries (id -1) are not counted."""
        self._replay(("census", self.n, self.state.id.ptr),
                     lambda: (owned_census, self.n, [self.state.id, self.bounds], [self.census]))

    def compute(self, census: bool = False, rebuild: bool = True, t: float = 0.0, loads: bool = False):
        """Grid, forces, integration and outlets: everything before the exchange. With contact
        candidates the grid and the list are built only on a rebuild step. t: the time at the
        step's start (where moving walls are placed); loads: also write the wall loads."""
        with self.scoped():
            if self.motion is not None:
                self.motion.place(t, self.walls)
            if rebuild or not self.model.listed:
                self.build_grid()
                if self.model.listed:
                    self.build_list()
            self.compute_forces(loads)
            if not self.fused:
                self.integrate()
            if self.outlets:
                self.remove_outgoing()
            if census:
                self.take_census()

    def compact_sends(self):
        """Prefix-sum selection's flag, scan and compact, enqueued before the read-back (its two
        counts come back with the monitor: no sync of its own)."""
        t0 = time.perf_counter()
        with self.scoped():
            self.prefix.enqueue(self.state, self.bounds, self.n, self.slab, self.grid_args, self.ring)
        self._timed("select", t0)

    def _host_views(self) -> dict:
        """CPU devices: numpy views of the small arrays read or reset every step (bounds, monitor,
        census, the prefix counts, the tallies), made once: each .numpy() costs more host time than
        the copy it precedes, under the GIL that the device threads share."""
        if self._views is None:
            arrays = {"bounds": self.bounds, "monitor": self.monitor, "census": self.census,
                      "counts": self.prefix.counts, **({"tallies": self.tallies} if self.outlets else {})}
            self._views = {name: a.numpy() for name, a in arrays.items()}
        return self._views

    def read_back(self) -> np.ndarray:
        """Bounds to the host (one sync); returns the monitor values of this step."""
        if self.stream is None:  # CPU arrays are host memory already
            views = self._host_views()
            self.host_bounds = views["bounds"].astype(np.int64)
            self.host_census = views["census"].copy()
            self.host_send_counts = views["counts"].astype(np.int64)
            if self.outlets:
                self.host_tallies = views["tallies"].copy()
            return views["monitor"].copy()
        wp.copy(self.pinned_bounds, self.bounds, stream=self.stream)
        wp.copy(self.pinned_monitor, self.monitor, stream=self.stream)
        wp.copy(self.pinned_census, self.census, stream=self.stream)
        wp.copy(self.pinned_counts, self.prefix.counts, stream=self.stream)
        if self.outlets:
            wp.copy(self.pinned_tallies, self.tallies, stream=self.stream)
        wp.synchronize_stream(self.stream)
        if self.outlets:
            self.host_tallies = self.pinned_tallies.numpy().copy()
        self.host_send_counts = self.pinned_counts.numpy().astype(np.int64)
        self.host_bounds = self.pinned_bounds.numpy().astype(np.int64)
        self.host_census = self.pinned_census.numpy().copy()
        return self.pinned_monitor.numpy().copy()

    def reset_monitor(self):
        """Start a new monitoring interval (a non-finite count has already stopped the run)."""
        if self.stream is None:
            views = self._host_views()
            views["monitor"][:] = 0
            views["census"][:] = 0
            return
        with self.scoped():
            self.monitor.zero_()
            self.census.zero_()

    def select(self, method: str, has_left: bool, has_right: bool) -> dict:
        """Send sets {"left": (state, begin, count), "right": ...} for the existing neighbours.
        grid: the two column runs read off this step's bounds; prefix: the buffers that
        compact_sends filled, with the counts read back."""
        t0 = time.perf_counter()
        b = self.host_bounds
        if method == "grid":
            sends = {
                "left": (self.state, int(b[OWNED_START]), int(b[LEFT_SEND_END] - b[OWNED_START])),
                "right": (self.state, int(b[RIGHT_SEND_START]), int(b[OWNED_END] - b[RIGHT_SEND_START])),
            }
        else:
            sends = self.prefix.sends(self.host_send_counts)
        if not has_left:
            sends.pop("left")
        if not has_right:
            sends.pop("right")
        self._timed("select", t0)
        return sends

    def owned_run(self) -> tuple:
        b = self.host_bounds
        return (self.state, int(b[OWNED_START]), int(b[OWNED_END] - b[OWNED_START]))

    def receive(self, runs: list, copy_run):
        """Append runs from neighbours after the live entries; the next grid build merges them."""
        t0 = time.perf_counter()
        live = int(self.host_bounds[LIVE])
        incoming = sum(r[2] for r in runs)
        self.ensure_capacity(live + incoming)  # on this device's stream, before the copies
        offset = live
        with self.scoped():
            for src, begin, count in runs:
                self.counts["bytes_received"] += copy_run(src, begin, count, self.state, offset, stream=self.stream)
                offset += count
        self.counts["received"] += incoming
        self.n = offset
        self.merging = True
        self._timed("transfer", t0)

    def ghost_runs(self) -> dict:
        """Between list rebuilds: {"left": run, "right": run} of what the neighbours' ghosts are,
        this slab's first and last column at the last build, in the same order (module doc)."""
        b = self.host_bounds
        return {"left": (self.state, int(b[OWNED_START]), int(b[FIRST_COLUMN_END] - b[OWNED_START])),
                "right": (self.state, int(b[LAST_COLUMN_START]), int(b[OWNED_END] - b[LAST_COLUMN_START]))}

    def refresh_ghosts(self, left, right, copy_run, strict: bool = True, host_sync: bool = True,
                       replay: bool = False) -> str | None:
        """Copy the neighbours' runs (x, v, omega) over this slab's left and right ghosts. A run
        that does not match the ghosts it stands for is an error; with strict=False (a refresh
        before the rebuild decision) the side is skipped and the message returned instead.
        replay: the runs are the owners' own arrays (LocalTransport), the same objects until the
        next rebuild: when they are on this device, both sides are one launch, recorded at the
        first refresh after a build and replayed until the next (no arguments packed per step).
        On CUDA the owners overwrite what the copies read, on their own streams (the next step in
        place, or the one after into the same buffer when x, v, omega are double-buffered), so the
        copies must have read first: host_sync waits for them here; without it the copies end in the
        event ghosts_read, which the owners' streams wait on (Simulation._refresh_ghosts: no host sync)."""
        t0 = time.perf_counter()
        b = self.host_bounds
        broken = None
        sides = []
        for run, offset, count in ((left, 0, int(b[OWNED_START])), (right, int(b[OWNED_END]), int(b[LIVE] - b[OWNED_END]))):
            if run is None:
                continue
            if run[2] != count:
                broken = (f"device {self.index}: a neighbour's column holds {run[2]} particles, this slab has "
                          f"{count} ghosts of it (the list rebuild's ghost layout broke)")
                if strict:
                    raise RuntimeError(broken)
                continue
            sides.append((*run, offset))
        fields = self.state.dynamic
        with self.scoped():
            # (no sides: no neighbour, or with strict=False none whose run matched)
            if sides and replay and all(src.device == self.state.device for src, *_ in sides):
                key = ("refresh", self.state.x.ptr) + tuple((src.x.ptr, begin, count, offset)
                                                             for src, begin, count, offset in sides)
                self._replay(key, lambda: copy_dynamic_launch(sides, self.state))
                self.counts["bytes_received"] += sum(run_bytes(src, count, fields) for src, _, count, _ in sides)
            else:
                for src, begin, count, offset in sides:
                    self.counts["bytes_received"] += copy_run(src, begin, count, self.state, offset,
                                                              stream=self.stream, fields=fields)
            if self.stream is not None:
                if host_sync:
                    wp.synchronize_stream(self.stream)
                else:
                    self.stream.record_event(self.ghosts_read)
        self._timed("transfer", t0)
        return broken

    def held(self) -> dict:
        """Host copy of what the next grid build keeps (owned + ghosts), with "cols" and "owned"
        (a mask) added.

        Mirrors compute_cell_keys: this step's owned entries and the arrivals, within the window.
        Between list rebuilds (no arrivals waiting) the live entries instead: the owned run, whose
        particles stay owned by this slab wherever they moved (neighbour.py), and the ghosts; the
        tail then holds only stale entries.
        """
        self.read_back()
        self.pack_springs()
        b = self.host_bounds
        between = self.model.listed and not self.merging
        with self.scoped():
            spans = [(0, int(b[LIVE]))] if between else [(int(b[OWNED_START]), int(b[OWNED_END])), (int(b[LIVE]), self.n)]
            # (a Warp slice may not start at the array's end: empty spans are not read)
            parts = [self.state.read(a, e) for a, e in spans if e > a] or [self.state.read(0, 0)]
        held = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        held["cols"] = self.columns_of(held["x"])
        if between:  # the live entries [0, live): the owned run by its place
            keep = held["id"] >= 0
            index = np.arange(len(keep))
            owned = (index >= b[OWNED_START]) & (index < b[OWNED_END])
        else:
            keep = (held["cols"] >= self.window[0]) & (held["cols"] <= self.window[1]) & (held["id"] >= 0)
            owned = (held["cols"] >= self.slab[0]) & (held["cols"] < self.slab[1])
        held = {k: v[keep] for k, v in held.items()}
        held["owned"] = owned[keep]
        return held

    def owned_in_box(self, lo, hi) -> dict:
        """x (local), radius and id of the particles this device owns after the exchange (as
        held() sees them) whose centre lies in the local box [lo, hi]: what insertion tests against."""
        self.read_back()
        b = self.host_bounds
        with self.scoped():
            spans = [(int(b[OWNED_START]), int(b[OWNED_END])), (int(b[LIVE]), self.n)]
            parts = {name: np.concatenate([getattr(self.state, name)[a:e].numpy() for a, e in spans if e > a]
                                          + [np.zeros((0, 3) if name == "x" else 0, np.int32 if name == "id" else np.float32)])
                     for name in ("x", "radius", "id")}
        cols = self.columns_of(parts["x"])
        keep = ((cols >= self.slab[0]) & (cols < self.slab[1]) & (parts["id"] >= 0)
                & np.all((parts["x"] >= lo) & (parts["x"] <= hi), axis=1))
        return {k: v[keep] for k, v in parts.items()}

    def append(self, particles: dict, single: bool):
        """New particles (insertion) after the entries held now; the next grid build keys them
        like arrivals. `single`: one slab, whose entries past the live ones are all dead (no
        arrivals), so they are dropped first."""
        if single:
            self.read_back()
            self.n = int(self.host_bounds[LIVE])
        k = len(particles["id"])
        self.ensure_capacity(self.n + k, keep=self.n)
        with self.scoped():
            self.state.load(particles, offset=self.n)
        self.n += k
        self.merging = True
        cols = self.columns_of(particles["x"])
        self.pending_inserted += int(np.count_nonzero((cols >= self.slab[0]) & (cols < self.slab[1])))

    def columns_of(self, x: np.ndarray) -> np.ndarray:
        """Columns of local positions as this slab's grid build keys them (the ring's images too)."""
        return self.model.grid.window_columns(x, self.window, self.model.ring)

    def column_counts(self) -> np.ndarray:
        """Owned particles per column of the slab, from the grid's column starts."""
        g = self.model.grid
        lo, hi = self.slab
        with self.scoped():
            q = wp.array(np.array([g.column_key(k) for k in range(lo, hi + 1)], np.int64), device=self.device)
            out = wp.zeros(hi - lo + 1, dtype=wp.int32, device=self.device)
            wp.launch(grid_mod.search_keys, dim=hi - lo + 1, inputs=[self.keys, self.n, q], outputs=[out])
            return np.diff(out.numpy().astype(np.int64))
