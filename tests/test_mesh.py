"""Triangle-mesh walls (dem_warp/mesh.py, mesh_contact.py, motion.py).

The independent answer is the analytic box of plane walls (contact.py's wall branch): a closed
triangulated box of the domain's size must give the same trajectory as the six box faces, so one
smooth surface must give one contact whatever its triangulation. Two feature sets only (hooke
frictionless, and hooke with friction and history) keep the kernel variants few.
"""

import numpy as np
import pytest
import trimesh

import dem_warp as dw
from dem_warp.mesh_contact import total_loads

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


@pytest.mark.parametrize("where", ["face", "edge", "vertex", "corner"])
def test_triangulated_box_rebounds_like_the_analytic_box(box_file, where):
    """Normal impacts on a floor triangle's interior, a shared edge, a vertex of six triangles, and
    an oblique one into the box's corner (three faces: a concave corner gives one contact per
    face): the same rebound velocity, contact steps and peak overlap as the six planes. Tolerance:
    float32 round-off of the triangle's normal (the mesh computes n from x - q, the plane has it
    exact): 1e-5 of the impact speed, 1e-4 of the peak overlap; the contact steps are equal."""
    if where == "corner":
        x, v, steps = [-0.04, -0.04, -0.04], [-0.3, -0.3, -0.3], 500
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
