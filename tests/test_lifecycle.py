"""Insertion during a run, outlets and a changing particle count (issue 13, part B).

One small flow scene (FLOW: an initial bed, a cylinder feeding spheres with a velocity range,
an open floor that is an outlet face and a box outlet) serves the bitwise, balance and restart
tests, with one material throughout so that the kernels compile once.
"""

import copy
import json
import os
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

import dem_warp as dw
from dem_warp import SceneError, lifecycle
from dem_warp.io import read_frame
from dem_warp.model import Wall
from dem_warp.simulation import ParticleLossError

ROOT = Path(__file__).resolve().parents[1]
R = 0.002
MATERIAL = {"model": "hooke", "density": 2500.0, "stiffness": 2.0e3, "restitution": 0.3, "friction": 0.5,
            "tangential": "history", "contact_slots": 16}  # pour.toml's: the same kernels
FLOW = {
    "simulation": {"steps": 1500, "gravity": [0.0, 0.0, -9.81], "output_every": 100},
    "domain": {"lower": [0.0, 0.0, 0.0], "upper": [0.06, 0.03, 0.08], "walls": ["x-", "x+", "y-", "y+"]},
    "material": MATERIAL,
    "particles": [{"kind": "random", "lower": [0.0, 0.0, 0.0], "upper": [0.06, 0.03, 0.03], "radius": R,
                   "count": 60, "seed": 3}],
    "insertions": [{"kind": "cylinder", "center": [0.03, 0.015, 0.065], "axis": "z", "cylinder_radius": 0.012,
                    "height": 0.02, "radius": R, "rate": 20000.0, "interval": 0.002, "total": 250,
                    "velocity": [-0.2, -0.1, -0.8], "velocity_max": [0.2, 0.1, -0.4], "seed": 7}],
    "outlets": [{"kind": "face", "face": "z-", "name": "floor"},
                {"kind": "box", "lower": [0.0, 0.0, 0.0], "upper": [0.02, 0.03, 0.012], "name": "corner"}],
    "devices": {"kind": "cpu"},
}
MASS = 2500.0 * 4.0 / 3.0 * np.pi * np.float64(np.float32(R)) ** 3  # one sphere (float32 radius, as stored)


def flow(**devices) -> dw.Scene:
    d = copy.deepcopy(FLOW)
    d["devices"].update(devices)
    return dw.Scene.from_dict(d)


def dem(*args, cwd):
    return subprocess.run([sys.executable, "-m", "dem_warp", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def check_lifecycle_run(run_dir, scene, frames: int) -> np.ndarray:
    """What every run with insertions / outlets must satisfy; returns the per-frame counts.

    Per frame: the rows read back are the frame's particle_count, ids strictly increasing (sorted,
    unique), values finite, centres inside the domain, the owned counts summing to it; the count
    balances: present = present at frame 0 + inserted - removed (observables summed since frame 0);
    an id that left never comes back and new ids are larger than every id seen before; outlet
    masses are their counts times the sphere masses of the ids they took (taken from the frames);
    the XDMF selects exactly each frame's rows; summary.json's totals agree."""
    path = Path(run_dir) / "traj.h5"
    with h5py.File(path, "r") as f:
        obs = f["observables"]
        counts = obs["particle_count/value"][()]
        assert len(counts) == frames
        inserted = np.cumsum(obs["inserted_count/value"][()])
        removed = sum(np.cumsum(obs[f"outlet_{o.name}_count/value"][()]) for o in scene.outlets) \
            if scene.outlets else np.zeros(frames, np.int64)
        owned = obs["owned/value"][()]
        removed_mass = sum(obs[f"outlet_{o.name}_mass/value"][()] for o in scene.outlets) \
            if scene.outlets else np.zeros(frames)
        inserted_mass = obs["inserted_mass/value"][()]
    np.testing.assert_array_equal(counts, counts[0] + inserted - removed)  # exact: integer counts
    np.testing.assert_array_equal(owned.sum(axis=1), counts)
    lo, hi = np.array(scene.domain.lower), np.array(scene.domain.upper)
    seen, previous = set(), None
    rho = scene.material.density
    for k in range(frames):
        fr = read_frame(path, k)
        ids = fr["id"]
        assert len(ids) == counts[k] and np.all(np.diff(ids) > 0) and np.all(ids >= 0)
        for name in ("position", "velocity", "radius"):
            assert np.isfinite(fr[name]).all()
        assert np.all(fr["position"] >= lo - 1e-9) and np.all(fr["position"] <= hi + 1e-9)
        if previous is not None:
            gone = set(previous["id"].tolist()) - set(ids.tolist())
            new = set(ids.tolist()) - set(previous["id"].tolist())
            assert not (new & seen), "an id came back"
            assert not new or not seen or min(new) > max(seen), "a new id is not above every id before it"
            # mass removed in this frame: the gone spheres' masses (nothing inserted since the previous
            # frame can leave before this one here, the outlets being far from the regions), to float64
            # rounding of sums of a few hundred terms plus the tallies' 2^-40 fixed point: 1e-9 relative
            m_gone = float(np.sum(rho * 4 / 3 * np.pi * previous["radius"][np.isin(previous["id"], list(gone))]
                                  .astype(np.float64) ** 3))
            np.testing.assert_allclose(removed_mass[k], m_gone, rtol=1e-9, atol=1e-15)
            m_new = float(np.sum(rho * 4 / 3 * np.pi * fr["radius"][np.isin(ids, list(new))].astype(np.float64) ** 3))
            np.testing.assert_allclose(inserted_mass[k], m_new, rtol=1e-9, atol=1e-15)
        seen |= set(ids.tolist())
        previous = {"id": ids, "radius": fr["radius"]}
    check_xdmf_rows(Path(run_dir) / "traj.xdmf", counts)
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    assert summary["stats"]["lifecycle"]["present"] == counts[-1]
    assert summary["stats"]["lifecycle"]["inserted"]["count"] == inserted[-1]  # frame 0 is step 0
    with h5py.File(Path(run_dir) / "checkpoint.h5", "r") as f:
        assert "lifecycle" in f.attrs and len(f["id"]) == counts[-1]
    return counts


def check_xdmf_rows(xdmf_path, counts):
    """Each frame's Grid selects exactly that frame's first counts[k] rows (ParaView reads those)."""
    grids = ET.parse(xdmf_path).getroot().findall("./Domain/Grid/Grid")
    assert len(grids) == len(counts)
    for k, grid in enumerate(grids):
        assert int(grid.find("Topology").get("NumberOfElements")) == counts[k]
        for slab in grid.findall(".//DataItem[@ItemType='HyperSlab']"):
            sel = slab.findall("DataItem")[0]
            rank = len(slab.get("Dimensions").split()) + 1
            start, _, count = np.array(sel.text.split(), int).reshape(3, rank)
            assert start[0] == k and start[1] == 0 and count[0] == 1 and count[1] == counts[k]


# --------------------------------------------------------------------------- K devices == 1 device


def test_k_devices_equal_one_device_bitwise_with_insertion_and_outlets():
    """1 device (grid), 2 devices (grid, rebalancing) and 3 devices (prefix, rebalancing) give the
    same particles bit for bit, and the same inserted / removed totals, at every comparison."""
    runs = {}
    for k, selection in ((1, "grid"), (2, "grid"), (3, "prefix")):
        sim = dw.Simulation(flow(rebalance_every=0 if k == 1 else 130), devices=["cpu"] * k, selection=selection)
        runs[(k, selection)] = []
        for _ in range(6):
            sim.step(250)
            runs[(k, selection)].append((sim.lifecycle_totals(), sim.gather()))
        if k > 1:
            assert sim.counters["rebalances"] >= 10
        assert sum(d["grows"] for d in sim.stats["devices"]) > 0  # the arrays grew as spheres arrived
        sim.close()
    base = runs[(1, "grid")]
    totals = base[-1][0]
    # the comparison is meaningful: spheres were inserted and both outlets removed some
    assert totals["inserted"][0] > 100 and all(c > 0 for c, _ in totals["removed"].values()), totals
    for key, frames in runs.items():
        for (t1, g1), (tk, gk) in zip(base, frames):
            assert t1 == tk, key
            assert g1.keys() == gk.keys()
            for name in g1:
                assert np.array_equal(g1[name], gk[name]), (key, name)


# --------------------------------------------------------------------------- through the CLI


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory):
    """FLOW on 2 devices through the CLI, a frame every 100 steps."""
    base = tmp_path_factory.mktemp("flow")
    scene_file = base / "flow.toml"
    scene_file.write_text(flow().to_toml())
    r = dem("run", scene_file, "--devices", 2, "--out", base / "run", cwd=base)
    assert r.returncode == 0, r.stderr
    return base / "run", r


def test_mass_balance_and_ids_at_every_frame(flow_run):
    run_dir, proc = flow_run
    scene = dw.load_scene(run_dir / "scene.toml")
    counts = check_lifecycle_run(run_dir, scene, frames=16)
    assert counts[0] == 60 and counts.max() > 60  # the bed, then the feed
    with h5py.File(run_dir / "traj.h5", "r") as f:
        for o in scene.outlets:  # every outlet took some (else the balance proves little)
            assert f[f"observables/outlet_{o.name}_count/value"][()].sum() > 0
            np.testing.assert_allclose(f[f"observables/outlet_{o.name}_mass/value"][()],
                                       f[f"observables/outlet_{o.name}_count/value"][()] * MASS, rtol=1e-9)
    assert "outlet floor removed" in proc.stdout and "outlet corner removed" in proc.stdout
    r = dem("info", run_dir, cwd=run_dir)
    assert r.returncode == 0 and "particles (insertion / outlets)" in r.stdout and "outlet_floor_mass" in r.stdout


def test_render_reads_a_frame_of_the_varying_count(flow_run, tmp_path):
    pytest.importorskip("matplotlib")
    run_dir, _ = flow_run
    from dem_warp import cli

    assert cli.main(["render", str(run_dir), "--frame", "5", "-o", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_restart_is_bitwise_in_the_middle_of_an_insertion(tmp_path):
    """A run straight through on 1 device == the same run stopped at step 600 (insertion going
    on: inserted 0 < n < total) on 2 devices and restarted from its checkpoint: every frame and
    observable, and the final checkpoint."""
    scene_file = tmp_path / "flow.toml"
    scene_file.write_text(flow().to_toml())
    a = dem("run", scene_file, "--steps", 1200, "--out", tmp_path / "a", cwd=tmp_path)
    assert a.returncode == 0, a.stderr
    b = dem("run", scene_file, "--steps", 600, "--devices", 2, "--out", tmp_path / "b", cwd=tmp_path)
    assert b.returncode == 0, b.stderr
    with h5py.File(tmp_path / "b" / "checkpoint.h5", "r") as f:
        state = json.loads(f.attrs["lifecycle"])
    assert 0 < state["insertion"]["inserted"][0] < 250  # in the middle of the insertion
    b2 = dem("run", "--restart", tmp_path / "b" / "checkpoint.h5", "--steps", 1200, cwd=tmp_path)
    assert b2.returncode == 0, b2.stderr
    with h5py.File(tmp_path / "a" / "traj.h5", "r") as fa, h5py.File(tmp_path / "b" / "traj.h5", "r") as fb:
        def values(f):  # every element's and observable's values but owned (1 vs 2 devices)
            names = []
            f.visit(lambda name: names.append(name) if name.endswith("/value") and "owned" not in name else None)
            return {name: f[name][()] for name in names}
        va, vb = values(fa), values(fb)
        assert va.keys() == vb.keys() and len(va) > 10
        for name in va:
            assert np.array_equal(va[name], vb[name], equal_nan=True), name
    with h5py.File(tmp_path / "a" / "checkpoint.h5", "r") as ca, h5py.File(tmp_path / "b" / "checkpoint.h5", "r") as cb:
        for key in ca:
            assert np.array_equal(ca[key][()], cb[key][()]), key
        assert json.loads(ca.attrs["lifecycle"]) == json.loads(cb.attrs["lifecycle"])


# --------------------------------------------------------------------------- outlets and open faces


def at_rest(positions, outlets, walls=("x-", "y-", "y+", "z-", "z+"), velocities=None):
    d = {"simulation": {"steps": 2}, "material": MATERIAL,
         "domain": {"lower": [0.0, 0.0, 0.0], "upper": [0.1, 0.05, 0.05], "walls": list(walls)},
         "particles": [{"kind": "list", "radius": R, "positions": positions,
                        **({"velocities": velocities} if velocities else {})}],
         "outlets": outlets, "devices": {"kind": "cpu"}}
    return dw.Scene.from_dict(d)


def test_outlets_remove_exactly_the_centres_inside():
    """Spheres at rest without gravity: after a step the ones left are exactly those whose centre
    lies outside every outlet region (NumPy on the given centres); the box's and the cylinder's
    tallies count theirs."""
    rng = np.random.default_rng(11)
    pos = np.stack([np.linspace(0.005, 0.095, 10).repeat(4), np.tile([0.01, 0.02, 0.03, 0.04], 10),
                    np.full(40, 0.025)], axis=1) + rng.uniform(-0.001, 0.001, (40, 3))
    box = {"kind": "box", "lower": [0.0, 0.0, 0.0], "upper": [0.03, 0.025, 0.05], "name": "b"}
    cyl = {"kind": "cylinder", "center": [0.07, 0.03, 0.025], "axis": "x", "cylinder_radius": 0.012,
           "height": 0.03, "name": "c"}
    scene = at_rest(pos.tolist(), [box, cyl, {"kind": "face", "face": "x+", "name": "end"}])
    in_box = np.all((pos > [0, 0, 0]) & (pos < [0.03, 0.025, 0.05]), axis=1)
    d = pos - [0.07, 0.03, 0.025]
    in_cyl = (np.abs(d[:, 0]) < 0.015) & (d[:, 1] ** 2 + d[:, 2] ** 2 < 0.012**2)
    assert in_box.any() and in_cyl.any() and not (in_box & in_cyl).any()
    sim = dw.Simulation(scene, devices=["cpu"])
    sim.step(1)
    left = sim.gather()["id"]
    np.testing.assert_array_equal(left, np.flatnonzero(~(in_box | in_cyl)))
    totals = sim.lifecycle_totals()
    assert totals["removed"]["b"][0] == in_box.sum() and totals["removed"]["c"][0] == in_cyl.sum()
    assert totals["removed"]["end"] == (0, 0.0) and totals["present"] == len(left)


def test_an_outlet_face_removes_and_an_open_face_that_is_not_one_stops_the_run():
    """A sphere moving out through the outlet face x+ is removed (counted) and the run goes on; one
    moving out through x- (open, not an outlet) stops the run naming the face (today's rule)."""
    fast = 2.0  # m/s: a few hundred steps to cross the 3 mm to the face
    scene = at_rest([[0.097, 0.025, 0.025], [0.05, 0.025, 0.025]], [{"kind": "face", "face": "x+", "name": "end"}],
                    velocities=[[fast, 0, 0], [0, 0, 0]])
    sim = dw.Simulation(scene, devices=["cpu"])
    sim.step(400)
    assert sim.gather()["id"].tolist() == [1] and sim.lifecycle_totals()["removed"]["end"][0] == 1
    scene = at_rest([[0.003, 0.025, 0.025]], [{"kind": "face", "face": "x+", "name": "end"}],
                    walls=("y-", "y+", "z-", "z+"), velocities=[[-fast, 0, 0]])
    sim = dw.Simulation(scene, devices=["cpu"])
    with pytest.raises(dw.StabilityError, match=r"open face 'x-'.*outlet"):
        sim.step(400)


def test_census_catches_a_loss_while_inserting_and_removing():
    """With insertion and outlets changing the count, a particle that vanishes without an outlet
    (here: its id cleared on the device behind the tallies' back) still stops the run."""
    sim = dw.Simulation(flow(), devices=["cpu"] * 2)
    sim.step(400)
    d = sim.devices[0]
    d.read_back()
    ids = d.state.id.numpy()
    k = int(d.host_bounds[0])
    assert ids[k] >= 0
    ids[k] = -1
    d.state.id.assign(ids)
    with pytest.raises(ParticleLossError, match="expected"):
        sim.step(2)


# --------------------------------------------------------------------------- the sampler


def test_insertion_keeps_clear_of_mesh_walls_and_of_moving_planes(tmp_path):
    """The sampler alone (NumPy): a box region cut by a horizontal mesh plate (two triangles over the
    whole region, z = 0.07) and by a floor plane rising at 0.1 m/s (z = 0.03 at t = 0, 0.05 at the
    event's t = 0.2 s): every new sphere is clear of the plate (|z - 0.07| >= r: the plate's plane,
    inside its span) and in front of the floor where it is at that time (z - 0.05 >= r), and both
    sides of the plate get spheres."""
    import trimesh

    plate = tmp_path / "plate.stl"
    trimesh.Trimesh(vertices=[[-0.01, -0.01, 0.07], [0.07, -0.01, 0.07], [0.07, 0.04, 0.07], [-0.01, 0.04, 0.07]],
                    faces=[[0, 1, 2], [0, 2, 3]]).export(plate)
    d = copy.deepcopy(FLOW)
    d["domain"]["meshes"] = [{"file": str(plate), "name": "plate"}]
    d["insertions"] = [{"kind": "box", "lower": [0.0, 0.0, 0.04], "upper": [0.06, 0.03, 0.08], "rate": 1e5,
                        "interval": 0.01, "radius": R, "seed": 4}]
    scene = dw.Scene.from_dict(d)
    floor = Wall((0.0, 0.0, 0.03), (0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.1))
    ins = lifecycle.Inserter(scene.insertions, 2500.0, [floor], 1e-5, next_id=0, meshes=scene.mesh_set)
    new = ins.insert(0.2, np.zeros((0, 3)), np.zeros(0))
    z, r = new["position"][:, 2], new["radius"].astype(np.float64)
    assert len(z) > 100
    slack = 1e-9  # float32 radii and float64 rounding
    assert np.all(np.abs(z - 0.07) >= r - slack)
    assert np.all(z - 0.05 >= r - slack)
    assert np.any(z < 0.07) and np.any(z > 0.07)


def test_insertion_never_overlaps_spheres_or_walls_and_is_deterministic():
    """The sampler alone (NumPy): a box region half filled with present spheres and cut by a
    bounded wall plate; every new sphere lies inside the region, clear of the plate, and overlaps
    no present sphere and no other new one (brute force over all pairs); ids count up from
    next_id; the same state gives the same spheres, also after a JSON round trip of the state."""
    rng = np.random.default_rng(2)
    spec = dw.Scene.from_dict({**copy.deepcopy(FLOW), "insertions": [
        {"kind": "box", "lower": [0.0, 0.0, 0.04], "upper": [0.06, 0.03, 0.08], "rate": 1e5, "interval": 0.01,
         "size": {"distribution": "uniform", "r_min": 0.0015, "r_max": 0.0025}, "seed": 4}]}).insertions
    present = rng.uniform([0, 0, 0.04], [0.06, 0.03, 0.06], (150, 3))
    present_r = np.full(150, 0.001)
    plate = Wall((0.0, 0.0, 0.07), (0.0, 0.0, -1.0), (-1.0, -1.0, -1.0), (0.03, 1.0, 1.0))
    ins = lifecycle.Inserter(spec, 2500.0, [plate], 1e-5, next_id=1000)
    saved = json.loads(json.dumps(ins.state()))
    new = ins.insert(0.0, present, present_r)
    n = len(new["id"])
    assert 50 < n <= 1000 and new["id"].tolist() == list(range(1000, 1000 + n))
    x, r = new["position"], new["radius"].astype(np.float64)
    slack = 1e-9  # float32 radii (6e-8 relative of 2.5 mm) and the sampler's float64 rounding
    assert np.all(x - r[:, None] >= np.array([0, 0, 0.04]) - slack) and np.all(x + r[:, None] <= np.array([0.06, 0.03, 0.08]) + slack)
    all_x, all_r = np.concatenate([x, present]), np.concatenate([r, present_r])
    dist = np.linalg.norm(all_x[:, None] - all_x[None], axis=2) + np.eye(len(all_r)) * 1.0
    # touching allowed: float32 radii round by 6e-8 relative
    assert np.all(dist[:n] >= (all_r[:n, None] + all_r[None]) * (1 - 1e-6))
    by_plate = x[:, 0] < 0.03 + r  # a sphere reaching over the plate (x <= 0.03, facing down) is below it
    assert by_plate.any() and np.all(0.07 - x[by_plate, 2] >= r[by_plate] - slack)
    again = lifecycle.Inserter(spec, 2500.0, [plate], 1e-5, next_id=0, state=saved).insert(0.0, present, present_r)
    for key in new:
        assert np.array_equal(new[key], again[key])


def test_rate_total_end_and_carry_over():
    """Counts per event against the rate by hand: events every 0.01 s owe rate (t_k + 0.01),
    capped by total; with an end, nothing from it on; a mass rate owes mass_rate (t_k + 0.01) / m."""
    base = copy.deepcopy(FLOW)
    base["insertions"][0].update(rate=1000.0, total=35, interval=0.01)
    spec = dw.Scene.from_dict(base).insertions
    ins = lifecycle.Inserter(spec, 2500.0, [], 1e-4, next_id=0)
    got = [len(ins.insert(t, np.zeros((0, 3)), np.zeros(0))["id"]) if ins.due(t) else 0 for t in (0.0, 0.01, 0.02, 0.03, 0.04)]
    assert got == [10, 10, 10, 5, 0]  # 1000/s x 0.01 s each, the total 35 reached at the fourth
    for key in ("total", "rate"):
        del base["insertions"][0][key]
    base["insertions"][0].update(end=0.025, mass_rate=99.9 * MASS)  # 99.9 spheres' mass per second
    ins = lifecycle.Inserter(dw.Scene.from_dict(base).insertions, 2500.0, [], 1e-4, next_id=0)
    got = [len(ins.insert(t, np.zeros((0, 3)), np.zeros(0))["id"]) if ins.due(t) else 0 for t in (0.0, 0.01, 0.02, 0.03)]
    # owed by each event's end 0.999, 1.998, 2.4975 (the end) spheres' mass: a sphere while any is
    # owed (the last passes it; the next event owes that much less), none from the end on
    assert got == [1, 1, 1, 0]
    assert ins.inserted_mass[0] == pytest.approx(3 * MASS, rel=1e-12)


# --------------------------------------------------------------------------- a poured packing


def test_poured_packing_fraction_of_monodisperse_frictional_spheres():
    """scenes/pour.toml with monodisperse spheres (r = 2 mm, mu 0.5 with the tangential spring):
    1000 poured at 8000/s; after settling (0.3 s) the solid fraction of the interior, 2 diameters
    from the side walls, the floor and the bed top (99.5th percentile of z + r), measured by 40^3
    sample points, lies in the 0.58-0.62 of random poured packings. The sample points' error is
    ~0.2 % (1/sqrt(64000) of a fraction ~0.6)."""
    d = tomllib.loads((ROOT / "scenes" / "pour.toml").read_text())
    ins = d["insertions"][0]
    for key in ("size", "mass_rate", "end"):
        ins.pop(key)
    ins.update(radius=R, rate=8000.0, total=1000)
    d["devices"] = {"kind": "cpu"}
    sim = dw.Simulation(dw.Scene.from_dict(d), devices=["cpu"])
    sim.step(sim.scene.n_steps)
    g = sim.gather()
    x, r = g["position"], g["radius"].astype(np.float64)
    assert len(r) == 1000
    top = np.percentile(x[:, 2] + r, 99.5)
    m = 4 * R  # 2 diameters
    lo, hi = np.array([m, m, m]), np.array([0.04 - m, 0.04 - m, top - m])
    axes = [lo[a] + (np.arange(40) + 0.5) * (hi[a] - lo[a]) / 40 for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = np.zeros(len(pts), bool)
    for k in range(0, len(r), 64):
        inside |= np.any(((pts[:, None] - x[None, k:k + 64]) ** 2).sum(-1) < r[None, k:k + 64] ** 2, axis=1)
    assert 0.58 <= inside.mean() <= 0.62, inside.mean()


# --------------------------------------------------------------------------- bad input


BAD = [
    ("insertions[0].rate=-5.0", "insertions[0].rate = -5.0", "must be a number > 0"),
    ("insertions[0].center=[0.03,0.015,0.075]", "insertions[0].center", "leaves the domain"),
    ("insertions[0].cylinder_radius=0.0015", "insertions[0].radius = 0.002", "too small for one sphere"),
    ("insertions[0].height=0.003", "insertions[0].radius = 0.002", "too small for one sphere"),
    ("outlets[0].face='top'", "outlets[0].face = \"top\"", "must be one of 'x-', 'x+', 'y-', 'y+', 'z-', 'z+'"),
    ("outlets[0].face='x-'", "outlets[0].face = \"x-\"", "is in domain.walls"),
    ("outlets[1].lower=[0.1,0.0,0.0]", "outlets[1].upper", "must be > outlets[1].lower"),
    ("outlets[1].name='floor'", "outlets[1].name = \"floor\"", "must be unique"),
    ("outlets[1].name='a b'", "outlets[1].name = \"a b\"", "letters, digits and _"),
    ("insertions[0].mass_rate=0.1", "insertions[0].rate", "give exactly one of rate"),
    ("insertions[0].end=0.0", "insertions[0].end = 0.0", "must be a number > 0"),
    ("insertions[0].velocity_max=[0.2,0.1,-0.9]", "insertions[0].velocity_max", "must be >= insertions[0].velocity"),
    ("insertions[0].kind='sphere'", "insertions[0].kind", "must be one of 'box', 'cylinder'"),
    ("insertions[0].lower=[0.0,0.0,0.0]", "insertions[0].lower", "not used by kind 'cylinder'"),
    ("outlets[0].axis='z'", "outlets[0].axis", "not used by kind 'face'"),
]


@pytest.mark.parametrize("override, key, problem", BAD)
def test_bad_values_are_one_line_naming_file_key_value_and_what_is_allowed(override, key, problem, tmp_path):
    path = tmp_path / "flow.toml"
    path.write_text(flow().to_toml())
    with pytest.raises(SceneError) as info:
        dw.load_scene(path, [override])
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{path}: {key}") and problem in text, text


def test_region_inside_a_wall_and_outlet_outside_the_domain(tmp_path):
    d = copy.deepcopy(FLOW)
    d["domain"]["planes"] = [{"point": [0.0, 0.0, 0.05], "normal": [0.0, 0.0, -1.0]}]  # a lid under the feed
    with pytest.raises(SceneError, match=r"insertions\[0\]\.center = .*within one radius .* domain.planes\[0\]"):
        dw.Scene.from_dict(d, "f.toml")
    d = copy.deepcopy(FLOW)
    d["outlets"][1].update(lower=[0.0, 0.0, -0.05], upper=[0.02, 0.03, -0.01])
    with pytest.raises(SceneError, match=r"outlets\[1\]\.lower = .*lies outside the domain"):
        dw.Scene.from_dict(d, "f.toml")
    d = copy.deepcopy(FLOW)
    del d["particles"]
    assert dw.Scene.from_dict(d).n_particles == 0  # insertions alone are a scene
    del d["insertions"]
    with pytest.raises(SceneError, match=r"particles: missing; the \[particles\] section is required \(or"):
        dw.Scene.from_dict(d, "f.toml")


PVPYTHON = __import__("shutil").which("pvpython")
COUNT_POINTS = """
import sys
from paraview.simple import XDMFReader
src = XDMFReader(FileNames=[sys.argv[1]])
src.UpdatePipelineInformation()
counts = []
for t in src.TimestepValues:
    src.UpdatePipeline(t)
    counts.append(src.GetDataInformation().GetNumberOfPoints())
print("RESULT", " ".join(map(str, counts)))
"""


@pytest.mark.skipif(PVPYTHON is None, reason="ParaView's pvpython is not installed")
def test_paraview_reads_each_frame_with_its_own_count(flow_run, tmp_path):
    """ParaView's XDMF reader finds exactly each frame's particle_count points."""
    run_dir, _ = flow_run
    (tmp_path / "count.py").write_text(COUNT_POINTS)
    proc = subprocess.run([PVPYTHON, "--force-offscreen-rendering", str(tmp_path / "count.py"),
                           str(run_dir / "traj.xdmf")], capture_output=True, text=True, timeout=120)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT")), None)
    assert line is not None, proc.stdout + proc.stderr
    with h5py.File(run_dir / "traj.h5", "r") as f:
        expected = f["observables/particle_count/value"][()].tolist()
    assert [int(v) for v in line.split()[1:]] == expected


MPIRUN = __import__("shutil").which("mpirun", path=str(Path(sys.executable).parent)) or \
    __import__("shutil").which("mpirun")


@pytest.mark.skipif(MPIRUN is None, reason="no mpirun")
def test_mpi_ranks_insert_and_remove_as_one_process(flow_run, tmp_path):
    """FLOW on 2 MPI ranks (a slab each) writes the same traj.h5 values, bit for bit, as on 2
    slabs in one process: every rank draws the same spheres from the gathered state."""
    pytest.importorskip("mpi4py")
    run_dir, _ = flow_run
    done = subprocess.run([MPIRUN, "-n", "2", str(Path(sys.executable).parent / "dem-warp"), "run",
                           str(run_dir / "scene.toml"), "--devices", "1", "--out", str(tmp_path / "mpi"), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    with h5py.File(run_dir / "traj.h5", "r") as fa, h5py.File(tmp_path / "mpi" / "traj.h5", "r") as fb:
        names = []
        fa.visit(lambda name: names.append(name) if name.endswith("/value") else None)
        assert len(names) > 10
        for name in names:
            assert np.array_equal(fa[name][()], fb[name][()], equal_nan=True), name
