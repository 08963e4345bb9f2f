"""Triangle-mesh walls (dem_warp/mesh.py, mesh_contact.py, motion.py).

The independent answer is the analytic box of plane walls (contact.py's wall branch): a closed
triangulated box of the domain's size must give the same trajectory as the six box faces, so one
smooth surface must give one contact whatever its triangulation. Two feature sets only (hooke
frictionless, and hooke with friction and history) keep the kernel variants few.
"""

import math

import numpy as np
import pytest
import trimesh

import dem_warp as dw
from dem_warp.mesh_contact import gather_loads
from dem_warp.state import GATHERED

HALF = 0.05  # the domain is [-HALF, HALF]^3
R = 0.005
FRICTIONLESS = {"model": "hooke", "density": 2500.0, "stiffness": 1e4, "restitution": 0.5}
HISTORY = {**FRICTIONLESS, "friction": 0.3, "tangential": "history"}


@pytest.fixture(scope="module")
def box_file(tmp_path_factory):
    """The domain's box as a closed mesh, each face 2 triangles subdivided once (8 per face): the
    face centre is a vertex of six coplanar triangles."""
    path = tmp_path_factory.mktemp("mesh") / "box.stl"
    trimesh.creation.box(extents=(2 * HALF,) * 3).subdivide().export(path)
    return str(path)


def box_scene(mesh_file, positions, velocities, material=FRICTIONLESS, steps=400, devices=1, **domain):
    """One scene for both: the box faces as planes (mesh_file None) or as the mesh."""
    dom = {"lower": [-HALF] * 3, "upper": [HALF] * 3, **domain}
    if mesh_file is None:
        dom["walls"] = ["x-", "x+", "y-", "y+", "z-", "z+"]
    elif "meshes" not in dom:
        dom["meshes"] = [{"file": mesh_file}]
    return dw.Scene.from_dict({
        "simulation": {"gravity": [0, 0, 0], "steps": steps},
        "domain": dom,
        "material": material,
        "particles": [{"kind": "list", "radius": R, "positions": positions, "velocities": velocities}],
        "devices": {"kind": "cpu", "count": devices},
    })


def trajectory(scene, steps):
    """(steps, 9 or 6) position, velocity[, spin] of particle 0 after every step."""
    sim = dw.Simulation(scene)
    out = []
    for _ in range(steps):
        sim.step(1)
        g = sim.gather()
        out.append(np.concatenate([g["position"][0], g["velocity"][0]]
                                  + ([g["angular_velocity"][0]] if "angular_velocity" in g else [])))
    return np.array(out)


def box_overlap(x):
    """NumPy: the largest overlap of a sphere at x with the six faces of the analytic box."""
    return np.max(R - (HALF - np.abs(x)), axis=-1)


def floor_features(box_file):
    """A point above the interior of a floor triangle, above an edge two coplanar floor triangles
    share, and above a floor vertex shared by six triangles (from trimesh's own adjacency)."""
    m = trimesh.load(box_file)
    floor = np.flatnonzero(np.all(np.isclose(m.vertices[m.faces][:, :, 2], -HALF), axis=1))
    tri = m.vertices[m.faces[floor[0]]]
    interior = tri.mean(axis=0)
    pairs = m.face_adjacency[np.isin(m.face_adjacency, floor).all(axis=1)]
    edge = m.face_adjacency_edges[np.flatnonzero(np.isin(m.face_adjacency, floor).all(axis=1))[0]]
    mid = m.vertices[edge].mean(axis=0)
    assert len(pairs)
    valence = np.bincount(m.faces[floor].reshape(-1), minlength=len(m.vertices))
    vertex = m.vertices[np.flatnonzero(valence == 6)[0]]
    return {"face": interior, "edge": mid, "vertex": vertex}


@pytest.mark.parametrize("where", ["face", "edge", "vertex", "groove", "corner"])
def test_triangulated_box_rebounds_like_the_analytic_box(box_file, where):
    """Normal impacts on a floor triangle's interior, a shared edge, a vertex of six triangles, and
    oblique ones into the groove of two faces and the box's corner (three faces: a concave corner
    gives one contact per face): the same rebound velocity, contact steps and peak overlap as the six planes. Tolerance:
    float32 round-off of the triangle's normal (the mesh computes n from x - q, the plane has it
    exact): 1e-5 of the impact speed, 1e-4 of the peak overlap; the contact steps are equal."""
    if where == "corner":
        x, v, steps = [-0.04, -0.04, -0.04], [-0.3, -0.3, -0.3], 500
    elif where == "groove":  # the inner edge of the faces x- and z-, away from the triangles' corners
        x, v, steps = [-0.04, 0.013, -0.04], [-0.3, 0.0, -0.3], 500
    else:
        p = floor_features(box_file)[where]
        x, v, steps = [p[0], p[1], -0.043], [0.0, 0.0, -0.5], 300
    mesh = trajectory(box_scene(box_file, [x], [v]), steps)
    plane = trajectory(box_scene(None, [x], [v]), steps)
    speed = np.linalg.norm(v)
    assert np.all(box_overlap(plane[:, :3]) < R) and np.any(box_overlap(plane[:, :3]) > 0)  # one whole contact
    np.testing.assert_allclose(mesh[-1, 3:6], plane[-1, 3:6], rtol=0, atol=1e-5 * speed)
    assert np.count_nonzero(box_overlap(mesh[:, :3]) > 0) == np.count_nonzero(box_overlap(plane[:, :3]) > 0)
    peak_mesh, peak_plane = box_overlap(mesh[:, :3]).max(), box_overlap(plane[:, :3]).max()
    assert abs(peak_mesh - peak_plane) <= 1e-4 * peak_plane
    assert plane[-1, 3:6] @ np.asarray(v) < 0  # it did rebound (an independent check of the scene)


def test_convex_edge_of_a_mesh_block_is_one_rim_contact(tmp_path):
    """A sphere flying head-on at the outer edge of a mesh block (two faces at 90 degrees, and the
    edge shared by two triangles of each) rebounds exactly as from a plane through that edge
    normal to its path: one rim contact, not two or four (tolerance as for the box)."""
    path = tmp_path / "block.stl"
    trimesh.creation.box(extents=(0.04, 0.04, 0.04)).export(path)
    d = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    x, v = list(np.array([0.02, 0.005, 0.02]) + d * 0.012), list(-0.5 * d)
    edge = box_scene(str(path), [x], [v], meshes=[{"file": str(path)}], walls=[])
    plane = box_scene(str(path), [x], [v], meshes=[], planes=[{"point": [0.02, 0.0, 0.02], "normal": d.tolist()}])
    a, b = trajectory(edge, 500), trajectory(plane, 500)
    assert b[-1, 3:6] @ d > 0.2  # rebounded
    np.testing.assert_allclose(a[:, 3:6], b[:, 3:6], rtol=0, atol=1e-5 * 0.5)


def crossing_start(box_file, speed_t, speed_n, z0=-0.044):
    """(start, velocity) of a sphere whose floor contact is centred on a shared floor edge, moving
    across it (perpendicular to it in the floor plane)."""
    m = trimesh.load(box_file)
    floor = np.all(np.isclose(m.vertices[m.face_adjacency_edges][:, :, 2], -HALF), axis=1)
    coplanar = floor & (m.face_adjacency_angles < 1e-9)
    a, b = m.vertices[m.face_adjacency_edges[np.flatnonzero(coplanar)[0]]]
    along = (b - a) / np.linalg.norm(b - a)
    across = np.cross([0.0, 0.0, 1.0], along)
    duration = 0.5 * np.pi * np.sqrt(4 / 3 * np.pi * R**3 * 2500.0 / 1e4)  # half a contact (sqrt(m/k) pi / 2)
    before = (z0 + HALF - R) / speed_n  # free flight to the floor
    start = 0.5 * (a + b) - across * speed_t * (before + duration)
    return [start[0], start[1], z0], list(across * speed_t + np.array([0.0, 0.0, -speed_n]))


@pytest.mark.parametrize("speed_t", [0.05, 0.5])
def test_oblique_impact_across_a_triangle_edge_matches_the_plane(box_file, speed_t):
    """A frictional impact (history, mu 0.3) whose contact crosses the edge of two coplanar floor
    triangles halfway: 0.05 m/s along the floor sticks (the spring carries the tangential force
    across the edge: a spring restarted at the edge would change the exit spin by ~10 %), 0.5 m/s
    slides. Exit velocity and spin as on the plane within 1e-5 of the impact speed (float32 normals)."""
    x, v = crossing_start(box_file, speed_t, 0.2)
    mesh = trajectory(box_scene(box_file, [x], [v], HISTORY), 300)
    plane = trajectory(box_scene(None, [x], [v], HISTORY), 300)
    assert np.any(box_overlap(plane[:, :3]) > 0) and box_overlap(plane[-1, :3]) < 0
    np.testing.assert_allclose(mesh[-1, 3:6], plane[-1, 3:6], rtol=0, atol=1e-5 * np.linalg.norm(v))
    spin = np.abs(plane[-1, 6:]).max()
    assert spin > 1.0  # friction did act
    np.testing.assert_allclose(mesh[-1, 6:], plane[-1, 6:], rtol=0, atol=1e-5 * spin)


def test_stl_binary_ascii_and_obj_load_the_same_triangles(tmp_path):
    """The same box written by trimesh as binary STL, ASCII STL and OBJ gives the same set of
    triangles (each a sorted triple of vertex coordinates to 1e-8 m: binary STL holds float32, 2e-9 m here)."""
    box = trimesh.creation.box(extents=(0.06, 0.04, 0.02))
    files = {"binary.stl": box.export(file_type="stl"), "ascii.stl": box.export(file_type="stl_ascii"),
             "box.obj": box.export(file_type="obj")}
    sets = []
    for name, data in files.items():
        (tmp_path / name).write_bytes(data if isinstance(data, bytes) else data.encode())
        ms = box_scene(str(tmp_path / name), [[0, 0, 0]], [[0, 0, 0]]).mesh_set
        assert len(ms.faces) == 12 and len(ms.vertices) == 8  # shared vertices merged: 8 corners
        tris = np.sort(np.round(ms.vertices[ms.faces], 8).view([("x", float), ("y", float), ("z", float)])[..., 0],
                       axis=1)
        sets.append(sorted(map(tuple, tris.tolist())))
    assert sets[0] == sets[1] == sets[2]


def test_placement_scale_rotate_translate(tmp_path):
    """scale, then the rotation vector (degrees), then translate: a unit-mm box 20 x 40 x 60 mm
    turned 90 degrees about z spans 40 x 20 x 60 mm around its new centre."""
    path = tmp_path / "mm.stl"
    trimesh.creation.box(extents=(20.0, 40.0, 60.0)).export(path)
    dom = {"meshes": [{"file": str(path), "scale": 0.001, "rotate": [0.0, 0.0, 90.0], "translate": [0.01, 0.0, 0.0]}]}
    v = box_scene(str(path), [[-0.04, 0, 0]], [[0, 0, 0]], **dom).mesh_set.vertices
    np.testing.assert_allclose(v.min(axis=0), [-0.01, -0.01, -0.03], atol=1e-15)
    np.testing.assert_allclose(v.max(axis=0), [0.03, 0.01, 0.03], atol=1e-15)


@pytest.mark.parametrize("case, match", [
    ("missing", r"domain\.meshes\[0\]\.file = .*nope\.stl.*no such file"),
    ("garbage", r"domain\.meshes\[0\]\.file = .*cannot be read as a triangle mesh"),
    ("empty", r"domain\.meshes\[0\]\.file = .*holds no triangles"),
    ("degenerate", r"domain\.meshes\[0\]\.file = .*1 degenerate \(zero-area\) triangle"),
    ("outside", r"domain\.meshes\[0\]\.translate = \[1\.0, 0\.0, 0\.0\].*outside the domain"),
    ("huge", r"domain\.meshes\[0\]\.scale = 1000\.0.*a unit mistake"),
    ("tiny", r"domain\.meshes\[0\]\.scale = 1e-05.*smaller than the smallest particle radius"),
    ("name", r'domain\.meshes\[0\]\.name = "a b".*letters, digits and _'),
    ("axis", r"domain\.meshes\[0\]\.axis = \[0, 0, 0\].*non-zero"),
])
def test_bad_mesh_input_is_one_clear_line(tmp_path, case, match):
    good = tmp_path / "good.stl"
    trimesh.creation.box(extents=(0.02,) * 3).export(good)
    entry = {"file": str(good)}
    if case == "missing":
        entry["file"] = str(tmp_path / "nope.stl")
    elif case == "garbage":
        (tmp_path / "bad.step").write_text("ISO-10303-21;\n")  # a CAD format trimesh does not read
        entry["file"] = str(tmp_path / "bad.step")
    elif case == "empty":
        (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\n")
        entry["file"] = str(tmp_path / "empty.obj")
    elif case == "degenerate":
        (tmp_path / "flat.obj").write_text("v 0 0 0\nv 0.01 0 0\nv 0 0.01 0\nv 0.02 0 0\nf 1 2 3\nf 1 2 4\n")
        entry["file"] = str(tmp_path / "flat.obj")
    elif case == "outside":
        entry["translate"] = [1.0, 0.0, 0.0]
    elif case == "huge":
        entry["scale"] = 1000.0
    elif case == "tiny":
        entry["scale"] = 1e-5
    elif case == "name":
        entry["name"] = "a b"
    elif case == "axis":
        entry["axis"] = [0, 0, 0]
    with pytest.raises(dw.SceneError, match=match) as err:
        box_scene(str(good), [[-0.04, 0, 0]], [[0, 0, 0]], meshes=[entry])
    assert "\n" not in str(err.value)


def bed_scene(tmp_path, devices=1, rebalance_every=0, vibrate=False, steps=300, periodic=False, selection="grid"):
    """Spheres falling on a mesh plate (history), two slabs' worth of columns; the plate may
    vibrate; periodic: x and y wrap instead of being walls."""
    path = tmp_path / "plate.obj"
    plate = trimesh.creation.box(extents=(0.12, 0.04, 0.004))
    plate.apply_translation([0.06, 0.02, 0.004])
    plate.subdivide().export(path)
    mesh = {"file": str(path), "name": "plate"}
    if vibrate:
        mesh.update({"amplitude": [0.0, 0.0, 0.0005], "frequency": 40.0})
    return dw.Scene.from_dict({
        "simulation": {"gravity": [0, 0, -9.81], "steps": steps},
        "domain": {"lower": [0, 0, 0], "upper": [0.12, 0.04, 0.06], "meshes": [mesh],
                   **({"periodic": ["x", "y"]} if periodic else {"walls": ["x-", "x+", "y-", "y+"]})},
        "material": {**HISTORY, "stiffness": 1e3},
        "particles": [{"kind": "lattice", "radius": 0.004, "lower": [0.005, 0.005, 0.012], "upper": [0.115, 0.035, 0.05],
                       "count": [12, 3, 3], "spacing": 0.0092, "jitter": 0.1, "seed": 3,
                       "velocity": [0.0, 0.0, -0.5]}],
        "devices": {"kind": "cpu", "count": devices, "rebalance_every": rebalance_every, "selection": selection},
    })


@pytest.mark.parametrize("vibrate, selection", [(False, "grid"), (True, "prefix")])
def test_two_devices_equal_one_bitwise_with_a_mesh(tmp_path, vibrate, selection):
    """A bed landing on a (static / vibrating) mesh plate across the split plane: 2 devices with
    rebalancing (grid / prefix selection) give bitwise one device's state, mesh slots included."""
    one = dw.Simulation(bed_scene(tmp_path, vibrate=vibrate))
    two = dw.Simulation(bed_scene(tmp_path, devices=2, rebalance_every=7, vibrate=vibrate, selection=selection))
    for sim in (one, two):
        sim.step(200)  # the bed's first landing
    a, b = one.gather(), two.gather()
    assert np.count_nonzero(a["mesh_contact_mesh"] >= 0) > 10  # the bed is on the plate
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_mesh_load_balances_the_particles_momentum(tmp_path):
    """Over one step the plate's force is minus the sum of what the particles received from it:
    pair forces cancel, so -sum m (dv/dt - g) (NumPy, from two gathered states; 2e-4 of the
    weight: float32 velocities). Its torque about the plate's point likewise balances the
    particles' angular momentum change, sum (x - c) x m (dv/dt - g) + I dw/dt (1e-3 of weight x size)."""
    sim = dw.Simulation(bed_scene(tmp_path))
    sim.step(180)
    before = sim.gather()
    sim.step(1)
    after = sim.gather()
    force, torque = gather_loads(sim)["plate"]
    m = 2500.0 * 4 / 3 * np.pi * before["radius"].astype(np.float64) ** 3
    g = np.array([0, 0, -9.81])
    received = m[:, None] * ((after["velocity"] - before["velocity"]).astype(np.float64) / sim.dt - g)
    weight = m.sum() * 9.81
    assert np.abs(received.sum(axis=0)).max() > 0.5 * weight  # the bed is landing on the plate
    np.testing.assert_allclose(force, -received.sum(axis=0), rtol=0, atol=2e-4 * weight)
    c = sim.model.meshes.points[0]
    spin = 0.4 * m * before["radius"].astype(np.float64) ** 2
    moment = np.cross(before["position"] - c, received) + spin[:, None] * (
        after["angular_velocity"] - before["angular_velocity"]).astype(np.float64) / sim.dt
    np.testing.assert_allclose(torque, -moment.sum(axis=0), rtol=0, atol=1e-3 * weight * 0.12)


def test_resting_bed_floor_force_is_its_weight(tmp_path):
    """A bed settled on the mesh plate (x and y periodic: no side wall carries weight by friction):
    the plate's vertical force equals the bed's weight within 1 % (the bed's residual motion: at
    8000 steps the mean speed is 2.5e-4 m/s and the force within 2e-5 of the weight, measured)."""
    sim = dw.Simulation(bed_scene(tmp_path, periodic=True))
    sim.step(8000)
    g = sim.gather()
    weight = (2500.0 * 4 / 3 * np.pi * g["radius"].astype(np.float64) ** 3).sum() * 9.81
    force, _ = gather_loads(sim)["plate"]
    assert np.linalg.norm(g["velocity"], axis=1).mean() < 2e-3  # at rest (a sphere or two may still roll)
    assert abs(-force[2] - weight) < 0.01 * weight, (force, weight)


DRUM_R = 0.04


def drum_run(tmp_path, friction, ramp, seconds):
    """One sphere resting at the bottom of a mesh drum (256 facets, axis y) that turns at 5 rad/s
    (after `ramp`); returns the simulation, its time series of (t, gathered) and the drum's
    inner distance below the axis."""
    path = tmp_path / "drum.stl"
    trimesh.creation.cylinder(radius=DRUM_R, height=0.06, sections=256).export(path)
    r, k, rho = 0.003, 1e4, 2500.0
    mass = rho * 4 / 3 * np.pi * r**3
    # turned about x, the cylinder's vertex at angle -90 degrees is the bottom: the sphere rests in the
    # crease of two facets tilted by pi / 256, each pushing k delta at its equilibrium overlap
    tilt = np.cos(np.pi / 256)
    delta = mass * 9.81 / (2 * k * tilt)
    floor = DRUM_R - (r - delta) / tilt  # the centre's depth below the axis
    z0 = -floor
    scene = dw.Scene.from_dict({
        "simulation": {"gravity": [0, 0, -9.81], "duration": seconds, "output_every": 50},
        "domain": {"lower": [-0.05, -0.035, -0.05], "upper": [0.05, 0.035, 0.05],
                   "meshes": [{"file": str(path), "name": "drum", "rotate": [90.0, 0.0, 0.0], "point": [0, 0, 0],
                               "axis": [0.0, 1.0, 0.0], "angular_velocity": 5.0, "ramp": ramp}]},
        "material": {"model": "hooke", "density": rho, "stiffness": k, "restitution": 0.5, "friction": friction,
                     "tangential": "history"},
        "particles": [{"kind": "list", "radius": r, "positions": [[0.0, 0.0, z0]], "velocities": [[0, 0, 0]]}],
        "devices": {"kind": "cpu"},
    })
    sim = dw.Simulation(scene)
    series = []
    while sim.step_count < scene.n_steps:
        sim.step(20)
        series.append((sim.time, sim.gather()))
    return sim, series, DRUM_R * tilt


def test_rotating_drum_drags_a_resting_sphere_until_it_sticks(tmp_path):
    """The drum (axis y, 5 rad/s: its wall moves at w x (0, 0, -R) = -0.2 m/s along x at the
    bottom) drags the sphere. mu = 0.5 and a 0.05 s ramp: the contact sticks, so its point moves with the wall
    (slip below 1 % of the wall speed at the end of the ramp; history). mu = 0.05 and no ramp:
    it slides at the Coulomb limit: the sphere's acceleration is mu g along the wall and its spin-up
    2.5 mu g / r (within 3 % and 2 %: the facets' corners lift it a little as they pass, which
    modulates the normal force)."""
    w = np.array([0.0, 5.0, 0.0])
    sim, series, floor = drum_run(tmp_path, 0.5, 0.05, 0.05)
    t, g = series[-1]
    x, v, spin, r = g["position"][0], g["velocity"][0], g["angular_velocity"][0], g["radius"][0]
    n = x / np.linalg.norm(x)  # outward, towards the contact
    point = v + np.cross(spin, r * n)  # the sphere's contact point velocity
    wall = np.cross(w, n * floor)
    assert np.linalg.norm(wall) > 0.19
    slip = point - wall
    slip -= n * (slip @ n)  # tangential (the facet, flat, moves the surface along n too)
    assert np.linalg.norm(slip) < 0.01 * np.linalg.norm(wall), (point, wall)
    sim, series, _ = drum_run(tmp_path, 0.05, 0.0, 0.012)
    (t1, g1), (t2, g2) = series[5], series[-1]
    accel = (g2["velocity"][0] - g1["velocity"][0]) / (t2 - t1)
    wall = np.cross(w, [0, 0, -floor])
    assert np.dot(accel, wall) > 0  # dragged along the wall's motion
    np.testing.assert_allclose(abs(accel[0]), 0.05 * 9.81, rtol=0.03)
    # the friction torque mu m g r spins it up at 2.5 mu g / r (I = 0.4 m r^2), whatever the climb
    spin_up = (g2["angular_velocity"][0, 1] - g1["angular_velocity"][0, 1]) / (t2 - t1)
    np.testing.assert_allclose(spin_up * g1["radius"][0] / 2.5, 0.05 * 9.81, rtol=0.02)


def test_restart_with_a_moving_mesh_is_bitwise(tmp_path):
    """The vibrating plate stands where its motion puts it at step k, so a run restarted from a
    gathered state at step 100 continues bitwise (mesh contact slots included)."""
    scene = bed_scene(tmp_path, vibrate=True)
    whole = dw.Simulation(scene)
    whole.step(200)
    first = dw.Simulation(scene)
    first.step(100)
    g = first.gather(local=True)  # renamed back to the carried fields, as a checkpoint stores them
    initial = {k: g[name] for k, name in GATHERED.items() if name in g} | {"origin": g["origin"]}
    again = dw.Simulation(scene, initial=initial, step=100)
    again.step(100)
    a, b = whole.gather(), again.gather()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_cli_run_writes_mesh_loads_and_moving_meshes(tmp_path):
    """A scene with a vibrating mesh runs through the CLI; traj.h5 holds the plate's force and
    torque per frame (the last frame's force is gather_loads' at that step: the same run's numbers)
    and its vertices per frame, where the motion puts them (NumPy: the rest shape shifted by
    amplitude sin(2 pi f t)); meshes.xdmf points ParaView at them."""
    import xml.etree.ElementTree as ET

    import h5py

    from dem_warp.cli import main

    scene = bed_scene(tmp_path, steps=200, vibrate=True)
    path = tmp_path / "bed.toml"
    path.write_text(scene.to_toml())
    assert main(["run", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    with h5py.File(tmp_path / "run" / "traj.h5") as f:
        force = f["observables/mesh_plate_force/value"][()]
        assert f["observables/mesh_plate_torque/value"].shape == force.shape == (3, 3)
        points, times = f["meshes/points/value"][()], f["meshes/points/time"][()]
        triangles = f["meshes/triangles"][()]
    rest = scene.mesh_set.vertices
    for p, t in zip(points, times):
        np.testing.assert_allclose(p, rest + [0.0, 0.0, 0.0005 * np.sin(2 * np.pi * 40.0 * t)], rtol=0, atol=1e-15)
    assert len(set(points[:, 0, 2])) == 3  # it moved between frames
    np.testing.assert_array_equal(triangles, scene.mesh_set.faces)
    grids = ET.parse(tmp_path / "run" / "meshes.xdmf").getroot().findall(".//Grid[@GridType='Uniform']")
    assert len(grids) == 3 and grids[2].find("Topology").get("TopologyType") == "Triangle"
    assert grids[2].find("Time").get("Value") == repr(float(times[2]))
    sim = dw.Simulation(scene)
    sim.step(200)
    np.testing.assert_array_equal(force[-1], gather_loads(sim)["plate"][0])


def test_a_sphere_too_fast_for_a_mesh_stops_the_run(box_file):
    """1.5 radii per step towards the floor (over contact.WALL_STEP_LIMIT): the run stops before
    the contact, naming the particle, as with plane walls (test_safety_walls.py)."""
    scene = box_scene(box_file, [[0.0, 0.0, -0.03]], [[0.0, 0.0, -1.0]])
    sim = dw.Simulation(scene)
    speed = 1.5 * R / sim.dt
    sim = dw.Simulation(box_scene(box_file, [[0.0, 0.0, -0.03]], [[0.0, 0.0, -speed]]))
    with pytest.raises(dw.StabilityError, match="particle 0"):
        sim.step(20)
    assert sim.gather()["position"][0, 2] > -HALF + R  # stopped in front of the floor


def test_more_mesh_contacts_than_slots_warn(tmp_path):
    """A sphere resting in the apex of a concave 8-sided cone touches its 8 faces at once (one
    contact per face of a concave corner), 2 more than the 6 mesh slots: the run warns once, naming
    the count, instead of silently restarting two springs each step."""
    import math

    sides, r = 8, R
    ring = [[0.02 * math.cos(2 * math.pi * k / sides), 0.02 * math.sin(2 * math.pi * k / sides), 0.02]
            for k in range(sides)]
    cone = trimesh.Trimesh(vertices=[[0.0, 0.0, 0.0]] + ring,
                           faces=[[0, 1 + k, 1 + (k + 1) % sides] for k in range(sides)])
    path = tmp_path / "cone.stl"
    cone.export(path)
    scene = dw.Scene.from_dict({
        "simulation": {"gravity": [0, 0, -9.81], "steps": 400},
        "domain": {"lower": [-0.03, -0.03, -0.01], "upper": [0.03, 0.03, 0.05], "meshes": [{"file": str(path)}]},
        "material": HISTORY,
        "particles": [{"kind": "list", "radius": r, "positions": [[0.0, 0.0, 0.012]]}],
        "devices": {"kind": "cpu"},
    })
    sim = dw.Simulation(scene)
    with pytest.warns(RuntimeWarning, match="touched 8 mesh surfaces at once"):
        sim.step(int(0.1 / sim.dt))  # it lands after 0.03 s


@pytest.mark.parametrize("name", ["silo", "drum", "vibrated"])
def test_mesh_scene_runs_through_the_cli(tmp_path, name):
    """The shipped mesh scenes at a small size (60 steps, a frame every 20): they complete, the
    mesh observables are finite and every mesh's loads are written per frame, meshes.xdmf lists
    the frames, and every sphere is still inside the domain."""
    import h5py

    from dem_warp.cli import main

    scenes = __import__("pathlib").Path(__file__).resolve().parents[1] / "scenes"
    out = tmp_path / name
    assert main(["run", str(scenes / f"{name}.toml"), "--steps", "60", "--set", "simulation.output_every=20",
                 "--set", 'devices.kind="cpu"', "--out", str(out), "--quiet"]) == 0
    scene = dw.load_scene(scenes / f"{name}.toml")
    with h5py.File(out / "traj.h5") as f:
        for m in scene.domain.meshes:
            for what in ("force", "torque"):
                v = f[f"observables/mesh_{m.name}_{what}/value"][()]
                assert v.shape == (4, 3) and np.isfinite(v).all()
        x = f["particles/all/position/value"][-1]
        assert np.all(x >= np.array(scene.domain.lower) - 1e-6) and np.all(x <= np.array(scene.domain.upper) + 1e-6)
    assert (out / "meshes.xdmf").read_text().count('GridType="Uniform"') == 4


def test_two_mpi_ranks_equal_one_device_with_a_moving_mesh(tmp_path):
    """mpirun -n 2 (the mesh slots travel through MpiTransport's host buffers) gives bitwise the
    one-device trajectory and mesh loads of the vibrating plate."""
    import shutil
    import subprocess
    import sys

    import h5py

    pytest.importorskip("mpi4py")
    bin_dir = __import__("pathlib").Path(sys.executable).parent
    mpirun = shutil.which("mpirun", path=str(bin_dir)) or shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("no mpirun")
    path = tmp_path / "bed.toml"
    path.write_text(bed_scene(tmp_path, steps=300, vibrate=True).to_toml())
    runs = {}
    for name, prefix in (("one", []), ("two", [mpirun, "-n", "2"])):
        done = subprocess.run(prefix + [str(bin_dir / "dem-warp"), "run", str(path), "--devices", "1", "--out",
                                        str(tmp_path / name), "--quiet"], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        with h5py.File(tmp_path / name / "traj.h5") as f:
            runs[name] = {k: f[k][()] for k in ("particles/all/position/value", "particles/all/angular_velocity/value",
                                                "observables/mesh_plate_force/value", "observables/owned/value")}
    assert runs["two"]["observables/owned/value"].shape[1] == 2
    for k in ("particles/all/position/value", "particles/all/angular_velocity/value", "observables/mesh_plate_force/value"):
        np.testing.assert_array_equal(runs["one"][k], runs["two"][k], err_msg=k)


def test_render_draws_the_mesh_walls(tmp_path):
    """dem-warp render of a run with a mesh draws its triangles: the PNG differs from the same
    frame rendered from a copy of traj.h5 without /meshes."""
    import shutil

    import h5py

    pytest.importorskip("matplotlib")
    from dem_warp.cli import main
    from dem_warp.report import render

    path = tmp_path / "bed.toml"
    path.write_text(bed_scene(tmp_path, steps=20).to_toml())
    assert main(["run", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(tmp_path / "run" / "traj.h5", bare / "traj.h5")
    with h5py.File(bare / "traj.h5", "a") as f:
        del f["meshes"]
    a = render(tmp_path / "run", out=tmp_path / "mesh.png")
    b = render(bare, out=tmp_path / "bare.png")
    assert a.read_bytes() != b.read_bytes()


def test_cli_restart_with_a_moving_mesh_is_bitwise(tmp_path):
    """dem-warp run --restart from a checkpoint at step 100 of the vibrating plate continues to step
    200 bitwise as the uninterrupted run (the plate's phase is a function of the step)."""
    import h5py

    from dem_warp.cli import main

    path = tmp_path / "bed.toml"
    path.write_text(bed_scene(tmp_path, steps=200, vibrate=True).to_toml())
    assert main(["run", str(path), "--out", str(tmp_path / "whole"), "--quiet"]) == 0
    assert main(["run", str(path), "--steps", "100", "--out", str(tmp_path / "part"), "--quiet"]) == 0
    assert main(["run", "--restart", str(tmp_path / "part" / "checkpoint.h5"), "--steps", "200", "--quiet"]) == 0
    with h5py.File(tmp_path / "whole" / "traj.h5") as a, h5py.File(tmp_path / "part" / "traj.h5") as b:
        for k in ("particles/all/position/value", "particles/all/velocity/value", "observables/mesh_plate_force/value",
                  "meshes/points/value"):
            np.testing.assert_array_equal(a[k][-1], b[k][-1], err_msg=k)
        assert b["particles/all/position/step"][-1] == 200


def test_hertz_and_two_materials_on_a_mesh_floor_match_the_plane(box_file):
    """Several materials (the table kernels) with the hertz law: a glass and a steel sphere
    dropped on the triangulated box's floor of material steel (a vertex of six and a triangle's
    interior) rebound as from the box face z- of material steel: the mesh's row is the wall's
    (materials.ContactTables), 1e-5 of the impact speed as for the box."""
    p = floor_features(box_file)
    materials = [{"name": "glass", "density": 2500.0, "youngs_modulus": 1e7, "poisson_ratio": 0.25,
                  "restitution": 0.6},
                 {"name": "steel", "density": 7800.0, "youngs_modulus": 2e7, "poisson_ratio": 0.3, "restitution": 0.8}]

    def scene(mesh):
        dom = {"lower": [-HALF] * 3, "upper": [HALF] * 3}
        if mesh:
            dom["meshes"] = [{"file": box_file, "material": "steel"}]
        else:
            dom.update(walls=["z-"], wall_material="steel")
        return dw.Scene.from_dict({
            "simulation": {"gravity": [0, 0, 0], "steps": 300, "dt": 2e-5},
            "domain": dom, "contact": {"model": "hertz"}, "materials": materials,
            "particles": [{"kind": "list", "radius": R, "material": name, "positions": [[q[0], q[1], -0.043]],
                           "velocities": [[0.0, 0.0, -0.5]]} for name, q in (("glass", p["vertex"]), ("steel", p["face"]))],
            "devices": {"kind": "cpu"},
        })

    runs = []
    for mesh in (True, False):
        sim = dw.Simulation(scene(mesh))
        sim.step(300)
        runs.append(sim.gather()["velocity"])
    mesh_v, plane_v = runs
    assert np.all(plane_v[:, 2] > 0.2)  # both rebounded, each with its pair's restitution
    assert abs(plane_v[0, 2] - plane_v[1, 2]) > 0.01
    np.testing.assert_allclose(mesh_v, plane_v, rtol=0, atol=1e-5 * 0.5)


def test_critical_dt_includes_each_mesh_materials_contact(box_file):
    """A sphere of a soft material a (hooke k = 1e4, e = 0.9) inside the triangulated box of a
    stiffer, lossier material b (k = 3e4, e = 0.5): the sphere-mesh contact is a wall contact of
    the pair (a, b), k_ab = 2 k_a k_b / (k_a + k_b) (springs in series), m* = m_a (the mesh is
    fixed), e = min(e_a, e_b), and its symplectic-Euler limit 2/w0 (sqrt(1 + z^2) - z) is below
    the a-a pair's (by 3.5 %: its damping; k_ab / m_a < 2 k_a / m_a), so it sets dt. Both limits by
    hand here; rel 1e-12 is float64 round-off of the same formula evaluated in another order.
    Without the mesh (or with a rigid one, whose contact has a's own k and e at m* = m_a) the a-a
    pair sets it."""
    a = {"name": "a", "density": 2500.0, "stiffness": 1e4, "restitution": 0.9}
    b = {"name": "b", "density": 7800.0, "stiffness": 3e4, "restitution": 0.5}

    def scene(meshes):
        return dw.Scene.from_dict({
            "domain": {"lower": [-HALF] * 3, "upper": [HALF] * 3, "meshes": meshes},
            "contact": {"model": "hooke"}, "materials": [a, b],
            "particles": [{"kind": "list", "radius": R, "positions": [[0, 0, 0]], "material": "a"}],
            "devices": {"kind": "cpu"}})

    def limit(k, m_eff, e):
        z = -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2)
        return 2.0 / math.sqrt(k / m_eff) * (math.sqrt(1.0 + z * z) - z)

    m_a = 2500.0 * 4.0 / 3.0 * math.pi * R**3
    pair = limit(1e4, m_a / 2, 0.9)
    on_mesh = limit(2 * 1e4 * 3e4 / (1e4 + 3e4), m_a, 0.5)
    assert on_mesh < 0.97 * pair  # the case this test is for: the mesh's material sets the step
    assert scene([]).critical_dt == pytest.approx(pair, rel=1e-12)
    assert scene([{"file": box_file, "material": "rigid"}]).critical_dt == pytest.approx(pair, rel=1e-12)
    assert scene([{"file": box_file, "material": "b"}]).critical_dt == pytest.approx(on_mesh, rel=1e-12)
    assert scene([{"file": box_file, "material": "rigid"},  # every mesh counts, not only the first
                  {"file": box_file, "material": "b"}]).critical_dt == pytest.approx(on_mesh, rel=1e-12)


def test_a_moved_run_folder_restarts_with_its_own_mesh_copies(tmp_path):
    """A run folder holds copies of its mesh files (meshes/) and names them relative to itself in
    scene.toml and the checkpoint, so it restarts after being moved to where neither the scene file,
    its mesh nor the original folder exist (another machine), appending to the moved folder.
    Independent answer: the uninterrupted 200-step run, bitwise (the vibrating plate's phase is a
    function of the step). Also: an older checkpoint with absolute paths still restarts, and the
    scene file given beside the checkpoint is accepted by the mesh's bytes, not its path."""
    import shutil

    import h5py

    from dem_warp.cli import main

    src = tmp_path / "project"
    src.mkdir()
    scene = bed_scene(src, steps=200, vibrate=True)  # writes project/plate.obj
    (src / "bed.toml").write_text(scene.to_toml())

    def run(*args):
        return main(["run", *map(str, args), "--quiet"])

    def assert_same_end(folder):
        with h5py.File(tmp_path / "whole" / "traj.h5") as a, h5py.File(folder / "traj.h5") as b:
            assert b["particles/all/position/step"][-1] == 200
            for k in ("particles/all/position/value", "particles/all/velocity/value",
                      "observables/mesh_plate_force/value", "meshes/points/value"):
                np.testing.assert_array_equal(a[k][-1], b[k][-1], err_msg=f"{folder.name}: {k}")

    assert run(src / "bed.toml", "--out", tmp_path / "whole") == 0
    part = tmp_path / "machine_a" / "run"
    assert run(src / "bed.toml", "--steps", 100, "--out", part) == 0
    assert 'file = "meshes/plate.obj"' in (part / "scene.toml").read_text()
    assert (part / "meshes" / "plate.obj").read_bytes() == (src / "plate.obj").read_bytes()
    with h5py.File(part / "checkpoint.h5") as f:
        assert 'file = "meshes/plate.obj"' in f.attrs["scene_toml"] and f.attrs["run_dir"] == "."

    # an older checkpoint: absolute mesh path and run folder
    old = tmp_path / "old" / "run"
    shutil.copytree(part, old)
    with h5py.File(old / "checkpoint.h5", "a") as f:
        f.attrs["scene_toml"] = scene.to_toml()
        f.attrs["run_dir"] = str(old.resolve())
    assert run("--restart", old / "checkpoint.h5", "--steps", 200) == 0
    assert_same_end(old)

    # the scene file beside the checkpoint: its mesh path differs from the run folder's copy, its bytes do not
    assert run(src / "bed.toml", "--restart", part / "checkpoint.h5", "--steps", 200, "--out", tmp_path / "given") == 0
    assert_same_end(tmp_path / "given")
    other = tmp_path / "other"
    other.mkdir()
    trimesh.creation.box(extents=(0.12, 0.04, 0.004)).apply_translation([0.06, 0.02, 0.004]).export(other / "plate.obj")
    (other / "bed.toml").write_text((src / "bed.toml").read_text().replace(str(src), str(other)))
    assert run(other / "bed.toml", "--restart", part / "checkpoint.h5", "--steps", 200, "--out", tmp_path / "x") == 2

    # move the run folder alone; the scene, its mesh and the first folder are gone
    moved = tmp_path / "machine_b" / "run"
    shutil.copytree(part, moved)
    shutil.rmtree(tmp_path / "machine_a")
    shutil.rmtree(src)
    assert run("--restart", moved / "checkpoint.h5", "--steps", 200) == 0
    assert not (tmp_path / "machine_a").exists()  # it appended to the moved folder, not to the old path
    assert_same_end(moved)
    assert dw.load_scene(moved / "scene.toml").mesh_set.vertices.shape == scene.mesh_set.vertices.shape


def test_a_failed_mesh_copy_is_one_line_of_error(tmp_path, monkeypatch, capsys):
    """A run folder that cannot take the mesh copies (here: a full disk, as shutil reports it) stops
    the run before any step with exit status 2 and one line naming the file and what happened, not
    a traceback."""
    import errno
    import shutil

    from dem_warp.cli import main

    scene = bed_scene(tmp_path, steps=2)
    (tmp_path / "bed.toml").write_text(scene.to_toml())

    def full_disk(src, dst, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(dst))

    monkeypatch.setattr(shutil, "copyfile", full_disk)
    assert main(["run", str(tmp_path / "bed.toml"), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "plate.obj" in err[0], err
    assert "Traceback" not in "\n".join(err) and not (tmp_path / "run" / "traj.h5").exists()
