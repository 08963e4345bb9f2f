"""Output files and observables, without running the engine (host-side NumPy / h5py only)."""

import math
import xml.etree.ElementTree as ET
from collections import namedtuple

import h5py
import numpy as np
import pytest

from dem_warp.io import (TrajectoryWriter, contact_pairs, contacts, kinetic_energy, read_checkpoint, read_frame,
                         write_checkpoint, write_xdmf)
from dem_warp.io.checkpoint import CheckpointError
from dem_warp.io.observables import frame_observables, wall_contacts
from dem_warp.scene import Scene

SCENE = Scene.from_dict({
    "domain": {"lower": [0, 0, 0], "upper": [0.2, 0.1, 0.1], "walls": ["z-"]},
    "material": {"model": "hooke", "density": 2000, "stiffness": 1000, "friction": 0.3},
    "particles": [{"kind": "random", "radius": 0.01, "lower": [0, 0, 0], "upper": [0.2, 0.1, 0.1], "count": 20}],
})


def brute_force(x, r):
    """Every overlapping pair by the O(N^2) definition: |x_i - x_j| < r_i + r_j, i < j."""
    x, r = x.astype(np.float64), r.astype(np.float64)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    overlap = r[:, None] + r[None] - d
    i, j = np.nonzero(np.triu(overlap > 0, k=1))
    return i, j, overlap[i, j], overlap[i, j] / np.minimum(r[i], r[j])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contacts_match_brute_force(seed):
    """Random polydisperse spheres packed densely (many overlaps, some cells empty), and
    coordinates offset far from the origin: the cell hash must find exactly the O(N^2) pairs."""
    rng = np.random.default_rng(seed)
    n = 400
    x = (rng.uniform(0, 0.15, (n, 3)) + [10.0, -3.0, 0.5]).astype(np.float32)
    r = rng.uniform(0.004, 0.012, n).astype(np.float32)
    i, j, ov = contact_pairs(x, r)
    bi, bj, bov, bratio = brute_force(x, r)
    assert len(bi) > 100  # the configuration does exercise many contacts
    got = sorted(zip(i.tolist(), j.tolist()))
    assert got == sorted(zip(bi.tolist(), bj.tolist()))
    count, max_ov, max_ratio = contacts(x, r)
    assert count == len(bi)
    assert max_ov == pytest.approx(bov.max(), rel=1e-12)  # same float64 arithmetic
    assert max_ratio == pytest.approx(bratio.max(), rel=1e-12)


def test_contacts_none_and_touching():
    x = np.array([[0, 0, 0], [0.02, 0, 0], [1, 1, 1]], np.float32)  # exactly touching: no contact
    r = np.array([0.01, 0.01, 0.01], np.float32)
    assert contacts(x, r) == (0, 0.0, 0.0)
    assert contacts(x[:1], r[:1]) == (0, 0.0, 0.0)
    x[1, 0] = 0.019
    count, ov, ratio = contacts(x, r)
    assert count == 1 and ov == pytest.approx(0.001, rel=1e-4) and ratio == pytest.approx(0.1, rel=1e-4)


Wall = namedtuple("Wall", "point normal lo hi")  # duck-types model.Wall (absolute coordinates)
FAR = (1e30,) * 3


def test_wall_contacts_by_geometry():
    """Particle-wall overlaps worked out by hand (r = 0.1): a floor, its back side, touching;
    a bounded plate's rim (nearest point on its edge) and past its reach; a box corner that
    touches two faces at once."""
    floor = Wall((0, 0, 0), (0, 0, 1), tuple(-v for v in FAR), FAR)
    side = Wall((0, 0, 0), (1, 0, 0), tuple(-v for v in FAR), FAR)  # the x- face of a box
    plate = Wall((0, 0, 0.5), (0, 0, 1), (0, 0, 0.5), (1, 1, 0.5))  # a 1 m x 1 m plate at z = 0.5
    cases = [  # position, walls, expected {wall index: overlap}
        ((5, 5, 0.08), [floor], {0: 0.02}),                  # resting on the floor, 2 cm in
        ((5, 5, -0.05), [floor], {}),                        # behind the plane: no contact
        ((5, 5, 0.1), [floor], {}),                          # exactly touching: no contact
        ((1.03, 0.5, 0.54), [plate], {0: 0.1 - math.hypot(0.03, 0.04)}),  # on the rim x = 1
        ((1.2, 0.5, 0.55), [plate], {}),                     # in front of the plane, past the rim's reach
        ((0.5, 0.5, 0.45), [plate], {}),                     # under the plate (behind it)
        ((0.05, 5, 0.07), [side, floor], {0: 0.05, 1: 0.03}),  # in a corner: both faces
    ]
    for x, walls, expect in cases:
        i, w, overlap = wall_contacts(np.array([x], np.float64), np.array([0.1]), walls)
        assert dict(zip(w.tolist(), overlap.tolist())) == pytest.approx(expect, abs=1e-12), x  # float64 arithmetic
        assert np.all(i == 0)


def test_frame_observables_count_walls():
    """contact_count, max_overlap and max_overlap_ratio include wall contacts: two spheres
    resting on a floor and touching each other give 3 contacts; the largest ratio is the
    small sphere's floor overlap over its own radius."""
    floor = Wall((0, 0, 0), (0, 0, 1), tuple(-v for v in FAR), FAR)
    frame = {"position": np.array([[0.0, 0, 0.095], [0.14, 0, 0.045]]),  # r 0.1 and 0.05
             "radius": np.array([0.1, 0.05]), "velocity": np.array([[0.0, 0, 0], [0, 3, 4]])}
    pair = 0.15 - math.hypot(0.14, 0.05)
    got = frame_observables(frame, 1000.0, [floor])
    assert got["contact_count"] == 3
    assert got["max_overlap"] == pytest.approx(max(0.005, 0.005, pair), abs=1e-12)
    assert got["max_overlap_ratio"] == pytest.approx(max(0.005 / 0.1, 0.005 / 0.05, pair / 0.05), abs=1e-12)
    assert got["max_speed"] == pytest.approx(5.0, rel=1e-12)
    assert frame_observables(frame, 1000.0)["contact_count"] == 1  # without the floor: the pair only


def test_kinetic_energy_by_hand():
    frame = {"radius": np.array([0.01, 0.02], np.float32),
             "velocity": np.array([[1, 0, 0], [0, 2, 0]], np.float32),
             "angular_velocity": np.array([[0, 0, 10], [0, 0, 0]], np.float32)}
    m1, m2 = 1000 * 4 / 3 * math.pi * 0.01**3, 1000 * 4 / 3 * math.pi * 0.02**3
    expect = 0.5 * m1 * 1 + 0.5 * m2 * 4 + 0.5 * 0.4 * m1 * 0.01**2 * 100
    assert kinetic_energy(frame, 1000.0) == pytest.approx(expect, rel=1e-6)  # float32 radii
    del frame["angular_velocity"]
    assert kinetic_energy(frame, 1000.0) == pytest.approx(0.5 * m1 + 2 * m2, rel=1e-6)


def fake_frame(rng, n, step):
    return {"id": np.arange(n, dtype=np.int32),
            "position": rng.uniform(0, 0.1, (n, 3)).astype(np.float32),
            "velocity": rng.normal(size=(n, 3)).astype(np.float32),
            "radius": np.full(n, 0.01, np.float32),
            "angular_velocity": rng.normal(size=(n, 3)).astype(np.float32)}


def check_xdmf(xdmf_path, h5_path, frames):
    """Every HDF DataItem names a dataset that exists with the stated shape, and each
    hyperslab selects one in-range frame with the shape its parent DataItem declares."""
    root = ET.parse(xdmf_path).getroot()
    grids = root.findall("./Domain/Grid/Grid")
    assert len(grids) == frames
    with h5py.File(h5_path, "r") as f:
        for k, grid in enumerate(grids):
            assert grid.find("Topology").get("TopologyType") == "Polyvertex"
            assert grid.find("Geometry").get("GeometryType") == "XYZ"
            assert float(grid.find("Time").get("Value")) == pytest.approx(f["particles/all/position/time"][k])
            slabs = grid.findall(".//DataItem[@ItemType='HyperSlab']")
            assert len(slabs) >= 4  # geometry + velocity, radius, id
            for slab in slabs:
                sel, data = slab.findall("DataItem")
                fname, dset = data.text.strip().split(":")
                assert fname == "traj.h5" and dset in f
                shape = tuple(int(s) for s in data.get("Dimensions").split())
                assert f[dset].shape == shape
                start, stride, count = np.array(sel.text.split(), int).reshape(3, len(shape))
                assert start[0] == k and count[0] == 1 and np.all(stride == 1)
                assert tuple(count[1:]) == tuple(int(s) for s in slab.get("Dimensions").split()) == shape[1:]


def test_h5md_layout_append_and_xdmf(tmp_path):
    rng = np.random.default_rng(5)
    n = SCENE.n_particles
    path = tmp_path / "traj.h5"
    w = TrajectoryWriter(path, SCENE, n_devices=2, rotation=True, version="9.9")
    frames = [fake_frame(rng, n, s) for s in range(4)]
    for k in range(3):
        w.write_frame(10 * k, 0.5 * k, frames[k], [n - k, k], {"max_overlap_ratio": 0.01 * k})
        write_xdmf(tmp_path / "traj.xdmf", w.file)
    w.close()
    with h5py.File(path, "r") as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        assert f["h5md/creator"].attrs["name"] == b"dem_warp" and f["h5md/creator"].attrs["version"] == b"9.9"
        assert list(f["observables/peak_overlap_ratio/value"][()]) == [0.0, 0.01, 0.02]  # as handed in
        box = f["particles/all/box"]
        assert box.attrs["dimension"] == 3 and [b.decode() if isinstance(b, bytes) else b
                                                for b in box.attrs["boundary"]] == ["none"] * 3
        np.testing.assert_allclose(box["edges"][()], [0.2, 0.1, 0.1])
        for name, shape in (("position", (3, n, 3)), ("velocity", (3, n, 3)), ("angular_velocity", (3, n, 3)),
                            ("id", (3, n)), ("radius", (3, n))):
            g = f["particles/all"][name]
            assert g["value"].shape == shape and g["value"].maxshape[0] is None
            assert list(g["step"][()]) == [0, 10, 20] and list(g["time"][()]) == [0.0, 0.5, 1.0]
        np.testing.assert_array_equal(f["particles/all/position/value"][1], frames[1]["position"])
        assert f["observables/owned/value"].shape == (3, 2)
        np.testing.assert_array_equal(f["observables/owned/value"][2], [n - 2, 2])
        ke = f["observables/kinetic_energy/value"][()]
        assert ke[0] == pytest.approx(kinetic_energy(frames[0], 2000.0), rel=1e-12)
        assert list(f["observables/kinetic_energy/step"][()]) == [0, 10, 20]
    check_xdmf(tmp_path / "traj.xdmf", path, 3)

    # reopen to append after step 10: the frame at step 20 (written after that checkpoint) goes
    w = TrajectoryWriter(path, SCENE, n_devices=2, rotation=True, version="9.9", append_after_step=10)
    assert w.n_frames == 2 and w.last_step == 10
    w.write_frame(20, 1.0, frames[3], [n, 0], {"max_overlap_ratio": 0.5})
    write_xdmf(tmp_path / "traj.xdmf", w.file)
    w.close()
    got = read_frame(path, -1)
    assert got["step"] == 20 and got["frame"] == 2
    np.testing.assert_array_equal(got["position"], frames[3]["position"])
    check_xdmf(tmp_path / "traj.xdmf", path, 3)
    with pytest.raises(ValueError, match="out of range"):
        read_frame(path, 3)
    with pytest.raises(ValueError, match="does not match"):
        TrajectoryWriter(path, SCENE, n_devices=3, rotation=True, version="9.9", append_after_step=10)


def test_checkpoint_round_trip_is_bitwise(tmp_path):
    rng = np.random.default_rng(7)
    frame = fake_frame(rng, 50, 0)
    p = tmp_path / "checkpoint.h5"
    write_checkpoint(p, frame, 1234, 0.1234, 1e-4, (0, 7, 12), SCENE.to_toml(), tmp_path, "0.1.0")
    assert not (tmp_path / "checkpoint.h5.tmp").exists()
    ck = read_checkpoint(p)
    assert ck["step"] == 1234 and ck["time"] == 0.1234 and ck["dt"] == 1e-4 and ck["splits"] == (0, 7, 12)
    assert ck["scene_toml"] == SCENE.to_toml() and ck["run_dir"] == str(tmp_path.resolve())
    for key, name in (("x", "position"), ("v", "velocity"), ("id", "id"), ("radius", "radius"),
                      ("omega", "angular_velocity")):
        assert ck["initial"][key].dtype == frame[name].dtype
        np.testing.assert_array_equal(ck["initial"][key], frame[name])
    with pytest.raises(CheckpointError, match="no such"):
        read_checkpoint(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(CheckpointError, match="cannot read"):
        read_checkpoint(tmp_path / "junk.h5")
