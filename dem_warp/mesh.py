"""Triangle-mesh walls: scene entries, loading (STL binary / ASCII, OBJ) and the host-side mesh set.

Files are read with trimesh: it reads binary and ASCII STL and OBJ (and more) into numpy arrays,
is maintained, needs only numpy, merges the duplicate vertices of an STL (every facet carries its
own copies), so triangles that share an edge or a vertex share its index (mesh_contact.py finds
one contact per smooth surface through those shared indices), and it can generate the shipped
scenes' meshes (scenes/meshes/).

A [[domain.meshes]] entry places a file in the scene: every vertex p of the file becomes
R (scale p) + translate, R the rotation by the rotation vector `rotate` (axis = its direction,
angle = its length in degrees, about the file's origin). Prescribed motion (motion.py) then moves
it rigidly during the run. All meshes of a scene form one MeshSet: one vertex and one triangle
list (each triangle tagged with its mesh), so the devices hold one wp.Mesh (one BVH) for all.
"""

from __future__ import annotations

import filecmp
import math
import os
import shutil
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: a triangle whose area is below this fraction of the square of its mesh's extent is degenerate
DEGENERATE_AREA = 1e-12
#: a mesh more than this many domain diagonals across is taken for a unit mistake (CAD files in mm)
LARGEST_EXTENT = 100.0
#: the run folder's copies of the mesh files (runner.py), so a moved run folder restarts
RUN_MESHES = "meshes"


@dataclass(frozen=True)
class MeshSpec:
    """One [[domain.meshes]] entry (keys documented in scene.SCHEMA["domain.meshes"])."""

    file: str  # absolute path (resolved against the folder of the scene file or checkpoint when read)
    name: str
    scale: float = 1.0
    rotate: tuple = (0.0, 0.0, 0.0)  # rotation vector: axis * angle in degrees
    translate: tuple = (0.0, 0.0, 0.0)
    material: str | None = None  # None: domain.wall_material
    velocity: tuple = (0.0, 0.0, 0.0)  # motion.py: constant translation [m/s]
    point: tuple | None = None  # rotation axis point and torque reference; None: centre of the bounding box
    axis: tuple = (0.0, 0.0, 1.0)
    angular_velocity: float = 0.0  # [rad/s] about axis (right hand)
    ramp: float = 0.0  # [s] linear spin-up time of angular_velocity
    amplitude: tuple = (0.0, 0.0, 0.0)  # sinusoidal vibration: displacement amplitude vector [m]
    frequency: float = 0.0  # [Hz]

    @property
    def moves(self) -> bool:
        return (any(self.velocity) or self.angular_velocity != 0.0 or (any(self.amplitude) and self.frequency > 0.0))


def copy_into(specs, folder) -> tuple:
    """Copy each entry's file into folder/meshes/ and return the paths to write for them, relative
    to `folder` ("meshes/plate.stl"): the run folder then holds the geometry it ran with, so it can
    be moved to another machine and restarted, and editing the source file later changes nothing.
    A file already there with the same bytes is reused (the run folder's own copy on a restart);
    one with other bytes is never overwritten: the copy takes the next free name (plate_2.stl)."""
    target = os.path.join(folder, RUN_MESHES)
    os.makedirs(target, exist_ok=True)
    written = []
    for spec in specs:
        stem, suffix = os.path.splitext(os.path.basename(spec.file))
        name, k = stem + suffix, 1
        while os.path.exists(os.path.join(target, name)) and not filecmp.cmp(spec.file, os.path.join(target, name),
                                                                              shallow=False):
            k += 1
            name = f"{stem}_{k}{suffix}"
        if not os.path.exists(os.path.join(target, name)):
            shutil.copyfile(spec.file, os.path.join(target, name))
        written.append(f"{RUN_MESHES}/{name}")
    return tuple(written)


def rotation_matrix(rotation_vector_degrees) -> np.ndarray:
    """Rodrigues' rotation matrix of a rotation vector (axis * angle in degrees), float64."""
    v = np.radians(np.asarray(rotation_vector_degrees, np.float64))
    angle = float(np.linalg.norm(v))
    if angle == 0.0:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * kx @ kx


@lru_cache(maxsize=32)
def _read(path: str, mtime: float) -> tuple:
    """(vertices float64, faces int64) of a file with duplicate vertices merged (cached per mtime)."""
    import trimesh

    loaded = trimesh.load(path, force="mesh", process=False)
    mesh = trimesh.Trimesh(vertices=np.asarray(loaded.vertices, np.float64), faces=np.asarray(loaded.faces, np.int64),
                           process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    return np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.faces, np.int64).copy()


def load(spec: MeshSpec, fail) -> tuple:
    """(vertices placed in the scene (absolute, float64), faces) of one entry; `fail(key, value,
    problem)` raises the scene's one-line error."""
    if not os.path.isfile(spec.file):
        fail("file", spec.file, "no such file; give a path to an .stl or .obj file (relative to the scene file's folder)")
    try:
        vertices, faces = _read(spec.file, os.path.getmtime(spec.file))
    except Exception as exc:  # trimesh raises many kinds for a file it cannot parse
        fail("file", spec.file, f"cannot be read as a triangle mesh ({type(exc).__name__}: {exc}); "
             "allowed: binary or ASCII STL, OBJ")
    if len(faces) == 0:
        fail("file", spec.file, "holds no triangles; a mesh wall needs at least one")
    placed = vertices * spec.scale @ rotation_matrix(spec.rotate).T + np.asarray(spec.translate, np.float64)
    return placed, faces


def check(spec: MeshSpec, vertices, faces, lower, upper, radius_min: float, fail):
    """Refuse degenerate triangles, a mesh outside the domain, and an absurd scale."""
    extent = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    bad = np.flatnonzero(area <= DEGENERATE_AREA * max(extent, 1e-300) ** 2)
    if len(bad):
        fail("file", spec.file, f"{len(bad)} degenerate (zero-area) triangle(s), the first is triangle {int(bad[0])} "
             f"with vertices {np.round(tri[bad[0]], 9).tolist()}; every triangle needs three distinct, non-collinear "
             "corners (repair the mesh)")
    diagonal = float(np.linalg.norm(np.subtract(upper, lower)))
    if extent > LARGEST_EXTENT * diagonal:
        fail("scale", spec.scale, f"makes the mesh {extent:.4g} m across, over {LARGEST_EXTENT:g} x the domain's "
             f"diagonal ({diagonal:.4g} m): a unit mistake? (a CAD file in mm needs scale = 0.001)")
    if extent < radius_min:
        fail("scale", spec.scale, f"makes the mesh {extent:.4g} m across, smaller than the smallest particle radius "
             f"({radius_min:.4g} m): a unit mistake? (a file in m read with scale = 0.001?)")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    if np.any(hi < np.asarray(lower)) or np.any(lo > np.asarray(upper)):
        fail("translate", list(spec.translate), f"puts the mesh at {np.round(lo, 9).tolist()}..{np.round(hi, 9).tolist()}, "
             f"outside the domain {list(lower)}..{list(upper)}; a mesh wall must reach into the domain")


@dataclass(frozen=True, eq=False)
class MeshSet:
    """Every mesh of a scene as one triangle list (absolute float64 vertices; `tri_mesh` gives the
    mesh of each triangle) with the vertex -> triangles table (CSR) that tells which triangles
    share a vertex or an edge, the mesh contact constants and each mesh's motion."""

    specs: tuple
    vertices: np.ndarray  # (V, 3) float64, absolute
    faces: np.ndarray  # (T, 3) int32, indices into vertices
    tri_mesh: np.ndarray  # (T,) int32
    vertex_mesh: np.ndarray  # (V,) int32
    vertex_start: np.ndarray  # (V + 1,) int32: the triangles of vertex v are vertex_tris[start[v]:start[v+1]]
    vertex_tris: np.ndarray  # (3 T,) int32, ascending per vertex
    rows: np.ndarray  # (n_materials * n_meshes, 8) float32 contact constants (materials.ROW order)
    points: np.ndarray  # (n_meshes, 3) float64 absolute: rotation axis point, torque reference

    @property
    def n(self) -> int:
        return len(self.specs)

    @property
    def moving(self) -> bool:
        return any(s.moves for s in self.specs)

    @property
    def names(self) -> tuple:
        return tuple(s.name for s in self.specs)

    @staticmethod
    def build(specs, placed: list, rows: np.ndarray) -> "MeshSet":
        """specs and their (vertices, faces) as load() placed them."""
        offsets = np.cumsum([0] + [len(v) for v, _ in placed])
        vertices = np.concatenate([v for v, _ in placed])
        faces = np.concatenate([f + o for (_, f), o in zip(placed, offsets)]).astype(np.int32)
        tri_mesh = np.concatenate([np.full(len(f), k, np.int32) for k, (_, f) in enumerate(placed)])
        vertex_mesh = np.concatenate([np.full(len(v), k, np.int32) for k, (v, _) in enumerate(placed)])
        flat = faces.reshape(-1)
        order = np.argsort(flat, kind="stable")  # triangles ascending within each vertex
        vertex_tris = (order // 3).astype(np.int32)
        counts = np.bincount(flat, minlength=len(vertices))
        vertex_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        points = np.array([s.point if s.point is not None else 0.5 * (v.min(axis=0) + v.max(axis=0))
                           for s, (v, _) in zip(specs, placed)], np.float64)
        return MeshSet(tuple(specs), vertices, faces, tri_mesh, vertex_mesh, vertex_start, vertex_tris,
                       np.asarray(rows, np.float32), points)


def from_scene(scene):
    """The scene's MeshSet (None without meshes); errors name the entry's key."""
    from .scene import SceneError

    specs = scene.domain.meshes
    if not specs:
        return None
    placed = []
    for i, spec in enumerate(specs):
        def fail(key, value, problem, i=i):
            raise SceneError(scene.source, f"domain.meshes[{i}].{key}", value, problem)

        vertices, faces = load(spec, fail)
        check(spec, vertices, faces, scene.domain.lower, scene.domain.upper, scene.radius_min, fail)
        placed.append((vertices, faces))
    return MeshSet.build(specs, placed, scene.wall_tables(scene.mesh_materials).rows("walls"))
