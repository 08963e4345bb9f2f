"""Contact candidates with a skin (neighbor.list = "skin", dem_warp/neighbour.py).

Against independent answers: the every-step grid (the method's baseline) on the same scene, a
NumPy brute force of the pairs within reach, one device (K devices must give it bit for bit),
a continuous run (restart) and another skin (a different rebuild schedule must give bitwise the
same trajectory: every force sum runs over the candidates in partner-id order). The scenes are
conftest's dam break (history) and test_lifecycle's / test_periodic's, so few kernels compile.
"""

import copy
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import dem_warp as dw
from conftest import HOOKE, dam_break, scene
from dem_warp.device import OWNED_END, OWNED_START
from dem_warp.state import GATHERED

ROOT = Path(__file__).resolve().parent.parent
FIELDS = ("id", "position", "velocity", "angular_velocity", "contact_partner", "contact_displacement")


def listed(sc, skin=None):
    return sc.with_overrides(["neighbor.list='skin'"] + ([f"neighbor.skin={skin}"] if skin is not None else []))


def every_step(sc):
    """The independent answer: the every-step grid (the method's baseline; skin is the default)."""
    return sc.with_overrides(["neighbor.list='every_step'"])


def history_break(devices=1, selection="grid", rebalance_every=0, skin=None):
    return listed(dam_break(devices, selection, rebalance_every, twin=True, tangential="history"), skin)


def candidates(sim) -> tuple:
    """(rows, ids, x_build) of a one-device run: each owned particle's candidate partner codes
    (ids, walls -2 - w) in row order, its id, and the positions the list was built at."""
    d = sim.devices[0]
    b0, b1 = int(d.host_bounds[OWNED_START]), int(d.host_bounds[OWNED_END])
    cl = d.lists
    ids = d.state.id.numpy()
    cand, count = cl.cand.numpy(), cl.count.numpy()
    row, col = cl.strides
    rows = []
    for i in range(b0, b1):
        codes = [int(cand[i * row + k * col]) for k in range(count[i])]
        rows.append([int(ids[c]) if c >= 0 else c for c in codes])
    return rows, ids[b0:b1], cl.x_build.numpy()[b0:b1]


def pairs_within(x, r, reach):
    """{(id_i, id_j)}, i != j, whose centres are closer than r_i + r_j + reach (float64 brute force)."""
    d = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=-1)
    i, j = np.nonzero(d < r[:, None] + r[None, :] + reach)
    return {(a, b) for a, b in zip(i.tolist(), j.tolist()) if a != b}


def test_list_equals_every_step_and_holds_every_contact():
    """The same dam break (hooke, mu 0.3, history) in both modes: the trajectories agree to float32
    round-off, and at every check every pair in contact (NumPy brute force on the gathered
    positions) is a candidate; each row is in partner-id order with the walls last, and holds
    exactly the pairs within r_i + r_j + skin at the build (up to 1e-3 skin for float32)."""
    ref = dw.Simulation(every_step(dam_break(1, twin=True, tangential="history")))
    sim = dw.Simulation(history_break())
    skin = sim.model.skin
    seen = 0
    for _ in range(8):
        ref.step(50)
        sim.step(50)
        a, g = ref.gather(), sim.gather()
        # Summation in another order changes forces by float32 ulps (1e-7 relative), which the
        # contacts amplify; measured over these 400 steps: 0 in position, 1e-8 m/s in velocity.
        # The bounds are 1e-4 of the 4 mm radius and of the ~0.5 m/s speeds.
        assert np.abs(a["position"] - g["position"]).max() < 4e-7
        assert np.abs(a["velocity"] - g["velocity"]).max() < 5e-5
        rows, ids, x_build = candidates(sim)
        cands = {(int(i), p) for i, row in zip(ids, rows) for p in row if p >= 0}
        touching = pairs_within(g["position"], g["radius"], 0.0)
        assert touching <= cands
        seen += len(touching)
        for row in rows:
            parts = [p for p in row if p >= 0]
            walls = row[len(parts):]
            assert parts == sorted(parts) and all(p < 0 for p in walls) and walls == sorted(walls, reverse=True)
        by_id = np.argsort(ids)
        xb, r = x_build[by_id], g["radius"]
        assert pairs_within(xb, r, 0.999 * skin) <= cands <= pairs_within(xb, r, 1.001 * skin)
    assert seen > 1000  # the column has landed: many contacts were checked
    assert 5 < sim.devices[0].counts["rebuilds"] < 400  # the list was rebuilt, but not every step


def test_each_pair_once_equals_both_rows():
    """neighbor.newton (each pair evaluated once, by its lower id's row: dem_warp/half_list.py)
    against the full list (every pair evaluated by both rows, contact.list_force_kernel) on the
    same dam break: the same trajectory to float32 round-off, and the same springs."""
    full = dw.Simulation(history_break().with_overrides(["neighbor.newton=false"]))
    once = dw.Simulation(history_break())
    full.step(400)
    once.step(400)
    a, g = full.gather(), once.gather()
    # As in test_list_equals_every_step_and_holds_every_contact (the same 400 steps): the force
    # sums differ in order (and the higher id gets exactly -F instead of its own evaluation), ulps
    # that the contacts amplify (measured: 2e-8 m at 400 steps, and 3e-6 m at 600 between the full
    # list and the every-step grid too); the bounds are 1e-4 of the 4 mm radius and of the ~0.5 m/s
    # speeds.
    assert np.abs(a["position"] - g["position"]).max() < 4e-7
    assert np.abs(a["velocity"] - g["velocity"]).max() < 5e-5
    assert np.array_equal(a["contact_partner"], g["contact_partner"])
    springs = np.abs(g["contact_displacement"]).max()
    assert springs > 0  # history is in use
    # springs within 1e-3 of the largest (they are ~1e-6 m: rounding is relatively larger)
    assert np.abs(a["contact_displacement"] - g["contact_displacement"]).max() < 1e-3 * springs


def split_run(monkeypatch, devices, split, neighbor, steps=400):
    """history_break on `devices` CPU devices with contact.PASSES' split forced on or off: the
    gathered state, the rows its second launches did again, and the list rebuilds."""
    import dem_warp.device

    monkeypatch.setattr(dem_warp.device, "splits_end_steps", lambda device: split)
    sim = dw.Simulation(history_break(devices).with_overrides([neighbor]))
    queued = 0
    for _ in range(steps):
        sim.step(1)
        queued += sum(int(d.end_count.numpy()[0]) for d in sim.devices) if split else 0
    return sim.gather(), queued, sim.devices[0].counts["rebuilds"]


@pytest.mark.parametrize("neighbor", ["neighbor.newton=true", "neighbor.newton=false", "neighbor.list='every_step'"])
def test_end_steps_in_their_own_launch(monkeypatch, neighbor):
    """contact.PASSES' split (a GPU device's way: the plain law on every row, the rows where a
    contact is due an end step queued and done again with it, from double-buffered springs or
    slots), forced on CPU devices, for either list and the every-step grid: K = 2 devices give 1
    bitwise over 400 steps with list rebuilds (pack_springs reads the buffer the last step wrote),
    migration and hooke end steps (rows queued: counted); and the one pass to round-off. Not
    bitwise there: the split's kernels order and compile the same arithmetic differently (the full
    list's "ends" pass sums its end steps computed ahead; the every-step grid's plain pass differed
    by 1 ulp in a spring at step 156 in a row nobody queued), which the contacts amplify. Bounds:
    those of test_each_pair_once_equals_both_rows (1e-4 of the 4 mm radius and of the ~0.5 m/s
    speeds; measured <= 1.4e-9 m and 5.3e-7 m/s); the split without its second launch (no end
    steps) is 1.6e-5 m and 1.3e-2 m/s off, so the bounds see a queue that does not work."""
    want, _, _ = split_run(monkeypatch, 1, False, neighbor)
    one, _, _ = split_run(monkeypatch, 1, True, neighbor)
    got, queued, rebuilds = split_run(monkeypatch, 2, True, neighbor)
    for key in FIELDS:
        assert np.array_equal(got[key], one[key]), key
    assert queued > 50  # contacts began and ended: the second pass ran
    assert rebuilds > 3 or "every_step" in neighbor
    assert np.abs(got["position"] - want["position"]).max() < 4e-7
    assert np.abs(got["velocity"] - want["velocity"]).max() < 5e-5
    assert np.array_equal(got["contact_partner"], want["contact_partner"])
    assert (want["contact_partner"] >= 0).sum() > 300  # history is in use


def test_eager_partner_reads_are_the_same_arithmetic(monkeypatch):
    """contact.list_gathers' "eager" reads (a CUDA device's choice with history: each candidate's
    partner and spring read with its position, touching or not), forced on CPU devices with the
    split (the GPU's way), against the lazy reads (only a touching pair's): the same arithmetic, so
    over 400 steps with rebuilds, migration and end steps the same state bit for bit and the same
    rows queued; and K = 2 devices give 1 bitwise with them. (On CUDA the compiler contracts the two
    differently: bench/registers.py measures that apart.)"""
    import dem_warp.device

    neighbor = "neighbor.newton=false"
    want, queued_lazy, _ = split_run(monkeypatch, 1, True, neighbor)
    monkeypatch.setattr(dem_warp.device, "list_gathers", lambda cuda, history: "eager")
    one, queued, _ = split_run(monkeypatch, 1, True, neighbor)
    two, _, _ = split_run(monkeypatch, 2, True, neighbor)
    for key in FIELDS:
        assert np.array_equal(one[key], want[key]), key
        assert np.array_equal(two[key], one[key]), key
    assert queued == queued_lazy > 50
    assert (one["contact_partner"] >= 0).sum() > 300  # history is in use


@pytest.mark.parametrize("neighbor, split", [("neighbor.newton=true", False), ("neighbor.newton=false", False),
                                             ("neighbor.newton=false", True)])
def test_force_launches_that_integrate_move_as_the_integrate_launch(monkeypatch, neighbor, split):
    """device.fuses_integration: the force launches move their rows (the half list's second launch
    in place, the full list into double-buffered x, v, omega; with the split, the queued rows in
    the "ends" pass) against the force launch that writes f and torque and integrate_kernel's launch
    of its own: the same arithmetic, so over 400 steps with rebuilds, migration, end steps and wall
    contacts the same state bit for bit, on 1 device and on 2."""
    import dem_warp.device

    monkeypatch.setattr(dem_warp.device, "FUSE_INTEGRATION", False)
    want, _, _ = split_run(monkeypatch, 1, split, neighbor)
    monkeypatch.setattr(dem_warp.device, "FUSE_INTEGRATION", True)
    one, queued, rebuilds = split_run(monkeypatch, 1, split, neighbor)
    two, _, _ = split_run(monkeypatch, 2, split, neighbor)
    for key in FIELDS:
        assert np.array_equal(one[key], want[key]), key
        assert np.array_equal(two[key], want[key]), key
    assert rebuilds > 3 and (queued > 50 or not split)
    assert (one["contact_partner"] >= 0).sum() > 300  # history is in use


@pytest.mark.parametrize("failing", [0, 1])
def test_a_device_that_fails_stops_the_step_with_its_error(failing):
    """CPU devices step in threads (device 0 in the caller's, Simulation._map) and wait for each
    other before refreshing ghosts: a device whose step raises (here its force launches, at the 30th
    step) stops the step with its own error, whichever thread it runs in, and the other device
    does not wait for it past the refresh's barrier (no hang: the test ends in seconds)."""
    sim = dw.Simulation(history_break(2))
    sim.step(29)
    d = sim.devices[failing]

    def broken(loads=False):
        raise RuntimeError(f"device {failing} broke")
    d.compute_forces = broken
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=f"device {failing} broke"):
        sim.step(1)
    assert time.perf_counter() - t0 < 10.0
    sim.close()


@pytest.fixture(scope="module")
def reference():
    sim = dw.Simulation(history_break())
    sim.step(600)
    return sim.gather(), sim.devices[0].counts["rebuilds"]


@pytest.mark.parametrize("devices,selection,rebalance_every,skin", [
    (2, "grid", 0, None), (3, "prefix", 50, None), (2, "grid", 50, None), (1, "grid", 0, 0.3), (1, "grid", 0, 1.0)])
def test_k_devices_and_another_skin_give_one_device_bitwise(reference, devices, selection, rebalance_every, skin):
    """K devices (both selections, rebalancing, history) and a skin of 0.3 d or 1 d instead of
    0.1 d (a third, an eighth of the rebuilds, at other steps; at 1 d the rows outgrow their first
    width and are grown and rebuilt) give bitwise the one-device trajectory."""
    sim = dw.Simulation(history_break(devices, selection, rebalance_every, skin))
    sim.step(600)
    got, (want, rebuilds) = sim.gather(), reference
    for key in FIELDS:
        assert np.array_equal(got[key], want[key]), key
    assert (want["contact_partner"] >= 0).sum() > 300  # history is in use
    if devices > 1:
        assert sum(d["migrated"] for d in sim.stats["devices"]) > 0
        assert sim.stats["rebalances"] == (600 // rebalance_every if rebalance_every else 0)
    if skin is not None:
        assert sim.devices[0].counts["rebuilds"] < 0.6 * rebuilds
    if skin == 1.0:
        assert sim.devices[0].counts["list_grows"] > 0


@pytest.mark.parametrize("devices", [1, 2])
def test_restart_between_rebuilds_is_bitwise(devices):
    """A run restarted from a gathered state (what a checkpoint holds: the springs packed into the
    slots) continues bit for bit, though the restart rebuilds the list at once."""
    whole = dw.Simulation(history_break(devices))
    whole.step(400)
    first = dw.Simulation(history_break(devices))
    first.step(230)
    while first._rebuild_next:  # the checkpoint falls between two rebuilds
        first.step(1)
    snap = first.gather(local=True)
    state = {k: snap[g] for k, g in GATHERED.items() if g in snap} | {"origin": snap["origin"]}
    second = dw.Simulation(history_break(devices), initial=state, step=first.step_count)
    second.step(400 - first.step_count)
    a, b = whole.gather(), second.gather()
    for key in FIELDS:
        assert np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("skin, per_step", [(0.01, 0.02), (0.5, 0.02)])
def test_a_fast_pair_is_never_missed(skin, per_step):
    """Two spheres closing at 2 % of a radius per step each: with a skin of 1 % of d (skin / 2 is
    1 % of r: a rebuild every step) and of 50 % (one every 25 steps) the collision is the
    every-step grid's, bitwise (one contact per sphere: the same sums)."""
    r = 0.01
    base = scene([{"kind": "list", "radius": r, "positions": [[-0.05, 0, 0], [0.05, 0, 0]]}], HOOKE,
                 dt_fraction=0.2, duration=1.0)
    dt = base.dt
    v = per_step * r / dt
    sc = base.with_overrides([f"particles[0].velocities=[[{v}, 0, 0], [{-v}, 0, 0]]"])
    ref, sim = dw.Simulation(every_step(sc)), dw.Simulation(listed(sc, skin))
    steps = int(0.08 / (2 * v * dt)) + 200  # through the contact and out again
    ref.step(steps)
    sim.step(steps)
    a, b = ref.gather(), sim.gather()
    assert a["velocity"][0, 0] < -0.99 * v  # it bounced (elastic)
    assert np.array_equal(a["position"], b["position"]) and np.array_equal(a["velocity"], b["velocity"])
    rebuilds = sim.devices[0].counts["rebuilds"]
    if per_step > skin:  # a step moves a sphere per_step r, more than skin / 2 = skin r, but in the
        assert rebuilds >= 0.95 * steps  # middle of the contact, where it stops and turns
    else:
        assert rebuilds < steps / 10


def test_lifecycle_and_periodic_y_on_k_devices_bitwise():
    """Insertion and outlets (test_lifecycle's flow: every one forces a rebuild), and beds sliding
    across a periodic y (test_periodic's): 2 and 3 devices give the one-device run bit for bit."""
    import test_lifecycle as L
    import test_periodic as P

    def flow(**devices):
        d = copy.deepcopy(L.FLOW)
        d["devices"].update(devices)
        d["neighbor"] = {"list": "skin"}
        return dw.Scene.from_dict(d)

    runs = {}
    for k, selection in ((1, "grid"), (2, "grid"), (3, "prefix")):
        sim = dw.Simulation(flow(rebalance_every=0 if k == 1 else 130), devices=["cpu"] * k, selection=selection)
        runs[k] = []
        for _ in range(3):
            sim.step(300)
            runs[k].append((sim.lifecycle_totals(), sim.gather()))
    totals = runs[1][-1][0]
    assert totals["inserted"][0] > 50 and totals["removed"]["corner"][0] > 0, totals
    for k in (2, 3):
        for (t1, g1), (tk, gk) in zip(runs[1], runs[k]):
            assert t1 == tk
            for name in g1:
                assert np.array_equal(g1[name], gk[name]), (k, name)
    ref = dw.Simulation(listed(P.sliding_beds()))
    ref.step(300)
    sim = dw.Simulation(listed(P.sliding_beds(3, "prefix", 50)))
    sim.step(300)
    a, b = ref.gather(), sim.gather()
    for key in FIELDS:
        assert np.array_equal(a[key], b[key]), key


MPIRUN = shutil.which("mpirun", path=str(Path(sys.executable).parent)) or shutil.which("mpirun")


@pytest.mark.skipif(MPIRUN is None, reason="no mpirun")
def test_mpi_ranks_equal_one_device_in_list_mode(tmp_path):
    """2 MPI ranks (ghost refreshes through MpiTransport, x, v, omega only) equal one device."""
    pytest.importorskip("mpi4py")
    out = {}
    for name, prefix in (("one", []), ("two", [MPIRUN, "-n", "2"])):
        cmd = prefix + [str(Path(sys.executable).parent / "dem-warp"), "run", str(ROOT / "scenes" / "dam_break.toml"),
                        "--steps", "300", "--devices", "1", "--set", "neighbor.list='skin'", "--out",
                        str(tmp_path / name), "--quiet"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        with h5py.File(tmp_path / name / "traj.h5") as f:
            out[name] = {k: f["particles/all"][k]["value"][-1] for k in ("position", "velocity", "angular_velocity")}
    for key in out["one"]:
        assert np.array_equal(out["one"][key], out["two"][key]), key


@pytest.mark.parametrize("override, match", [
    ("neighbor.list='verlet'", r"neighbor\.list = \"verlet\".*must be one of 'every_step', 'skin'"),
    ("neighbor.skin=0", r"neighbor\.skin = 0 .*must be a number in \(0, 1\]"),
    ("neighbor.skin=1.5", r"neighbor\.skin = 1\.5 .*must be a number in \(0, 1\]"),
    ("neighbor.newton='sometimes'", r"neighbor\.newton = \"sometimes\".*must be true, false or \"auto\""),
])
def test_bad_neighbor_keys_are_one_line(override, match):
    with pytest.raises(dw.SceneError, match=match) as e:
        dam_break().with_overrides([override])
    assert "\n" not in str(e.value)


def test_fast_particles_across_narrow_slabs_equal_one_device():
    """test_fast_exchange's lanes (speeds up to 3 voxels per step, colliding pairs) with contact
    candidates: 20 random decompositions (K = 2..4, slabs down to one column, both selections,
    rebalancing every 1-3 steps or never) give the one-device run bitwise; fast steps rebuild and
    send within reach (the fallback's Courant number is the displacement since the build)."""
    from test_fast_exchange import assert_same, lanes_state

    rng = np.random.default_rng(5)
    fallbacks = 0
    for state in range(4):
        sc = listed(lanes_state(100 + state, rng.uniform(0.3, 3.0)))
        one = dw.Simulation(sc)
        one.step(4)
        columns = one.model.grid.n_columns
        for _ in range(5):
            k = int(rng.integers(2, 5))
            splits = (0, *sorted(int(c) for c in rng.choice(np.arange(11, columns - 11), size=k - 1, replace=False)),
                      columns)
            selection = str(rng.choice(["grid", "prefix"]))
            sim = dw.Simulation(sc.with_overrides([f"devices.count={k}"]), selection=selection, splits=splits,
                                rebalance_every=int(rng.choice([0, 0, 1, 2, 3])))
            sim.step(4)
            assert_same(one.gather(), sim.gather(), (state, splits, selection))
            fallbacks += sim.stats["fallbacks"]
            sim.close()
    assert fallbacks > 10


def test_cli_restart_from_a_checkpoint_is_bitwise(tmp_path):
    """dam_break.toml with the list on 2 devices (history, rebalancing every 30 steps): 200 steps
    straight equal 100 + a restart from the checkpoint (whose slots hold the packed springs)."""
    common = ["--set", "neighbor.list='skin'", "--set", 'material.tangential="history"', "--set",
              "devices.rebalance_every=30", "--set", 'devices.kind="cpu"', "--set", "simulation.output_every=100",
              "--quiet"]

    def dem(*args):
        done = subprocess.run([sys.executable, "-m", "dem_warp", "run", str(ROOT / "scenes" / "dam_break.toml"),
                               *map(str, args), *common], capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert done.returncode == 0, done.stderr

    dem("--steps", 200, "--out", tmp_path / "full")
    dem("--steps", 100, "--out", tmp_path / "half")
    dem("--restart", tmp_path / "half" / "checkpoint.h5", "--steps", 200, "--out", tmp_path / "other")
    frames = {}
    for name in ("full", "other"):
        with h5py.File(tmp_path / name / "traj.h5") as f:
            frames[name] = {k: f["particles/all"][k]["value"][-1] for k in ("position", "velocity", "angular_velocity")}
            assert f["particles/all/position/step"][-1] == 200
    for key in frames["full"]:
        assert np.array_equal(frames["full"][key], frames["other"][key]), key
