"""Sphere-triangle contact with mesh walls through Warp's wp.Mesh (BVH), and the meshes' motion.

Per owned particle, every triangle whose box meets the sphere's (wp.mesh_query_aabb) gives its
nearest point q to the centre x: inside the face, on an edge or at a vertex (Ericson's regions).
A sphere touching one smooth surface gets one contact, however it is triangulated, by one rule:
a contact at an edge or a vertex is kept only when it is the nearest point of every triangle
sharing that edge or vertex (the vertex -> triangles table of mesh.MeshSet), and among those the
triangle of smallest index reports it. So a sphere above the shared edge of two coplanar
triangles, or the vertex of six, gets one contact (any other triangle's nearest point lies on an
edge it shares with the face the sphere is over, which is nearer); a convex edge (two faces
meeting at an angle away from the sphere) gives one rim contact; a concave corner gives one
contact per face (each face's nearest point is inside it). The distance is a convex function on
a triangle, so a feature point some sharing triangle beats is no local minimum of the distance
to the surface, and a point every sharing triangle agrees on is one. Edge points are computed
on the edge in ascending vertex order and vertex points are the vertex itself, so the triangles
sharing a feature compute it bit for bit alike.

A contact (normal n = (x - q) / |x - q|, overlap r - |x - q|) takes the plane walls' laws with
m* = m, R* = r and the mesh's material row (mesh.MeshSet.rows), the relative velocity being the
particle's minus the wall's surface velocity at q (motion.py). The thread that owns a particle
adds the forces to its f and torque (after contact.py's kernel wrote them), so K devices give
bitwise one device's result. With tangential history each particle keeps MESH_SLOTS mesh slots
(mesh index, contact normal, spring xi), carried with the particle like the pair slots
(state.py): a contact continues the slot of its mesh whose normal is nearest (at least
MATCH_COS), not that of a triangle, so its spring survives sliding from one triangle to the
next. Contacts past MESH_SLOTS start from zero spring each step. As for plane walls, a particle
moving more than contact.WALL_STEP_LIMIT radii per step within WALL_REACH_STEPS such steps of a
mesh stops the run (the monitor's WALL_STEP slot), so no centre passes through a triangle between
two steps; a deep overlap is caught by simulation.max_overlap first.

Each particle also records, per mesh, the force and torque it exerts on the mesh (about the
mesh's point, moved with it): mesh loads are summed from these on the host in id order
(gather_loads), so they do not depend on the devices either.
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

from . import motion
from .contact import (K_N, LN_E, MODULUS, MU, MU_R, SHEAR, WALL_REACH_STEPS, WALL_STEP_LIMIT, ZETA, TableRow,
                      contact_response, hertz_coefficients, hertz_tangential_constants, hooke_coefficients,
                      hooke_tangential_constants, sphere_mass)

#: mesh contact slots per particle (tangential history): a sphere in a box corner has three
MESH_SLOTS = 6
#: a contact continues a slot whose normal is within 60 degrees of its own (the nearest one)
MATCH_COS = 0.5
FACE, VERTEX, EDGE = 0, 1, 2
#: a face point this close to an edge (barycentric) may be the face point of the triangle across
#: too (rounding): of two such within COINCIDE radii of each other the smaller triangle reports it
EDGE_BAND = 1e-5
COINCIDE = 1e-4
EMPTY = -1

SlotTags = wp.types.vector(length=MESH_SLOTS, dtype=wp.int32)
SlotVectors = wp.types.matrix(shape=(MESH_SLOTS, 3), dtype=wp.float32)

#: carried per-particle fields with history (state.State `extra`): (name, dtype, width, fill)
SLOT_FIELDS = (("mesh_tag", wp.int32, MESH_SLOTS, EMPTY), ("mesh_normal", wp.vec3, MESH_SLOTS, 0),
               ("mesh_xi", wp.vec3, MESH_SLOTS, 0))


@wp.func
def on_segment(p: wp.vec3, a: wp.vec3, b: wp.vec3):
    """The point of segment ab nearest to p."""
    ab = b - a
    s = wp.clamp(wp.dot(p - a, ab) / wp.dot(ab, ab), 0.0, 1.0)
    return a + ab * s


@wp.func
def triangle_region(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Where the point of triangle abc nearest to p lies (Ericson, Real-Time Collision Detection
    5.1.5): (FACE, barycentric v, w) inside, (VERTEX, k, 0) at corner k, (EDGE, k, 0) on the edge
    from corner k to corner k + 1 (mod 3)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    region = wp.vec3(float(FACE), 0.0, 0.0)
    if d1 <= 0.0 and d2 <= 0.0:
        region = wp.vec3(float(VERTEX), 0.0, 0.0)
    elif d3 >= 0.0 and d4 <= d3:
        region = wp.vec3(float(VERTEX), 1.0, 0.0)
    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        region = wp.vec3(float(EDGE), 0.0, 0.0)
    elif d6 >= 0.0 and d5 <= d6:
        region = wp.vec3(float(VERTEX), 2.0, 0.0)
    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        region = wp.vec3(float(EDGE), 2.0, 0.0)
    elif va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        region = wp.vec3(float(EDGE), 1.0, 0.0)
    else:
        denom = 1.0 / (va + vb + vc)
        region = wp.vec3(float(FACE), vb * denom, vc * denom)
    return region


@wp.func
def nearest_on_triangle(p: wp.vec3, t: int, points: wp.array[wp.vec3], indices: wp.array[wp.int32]):
    """(q, feature) of triangle t: q its point nearest to p, feature (VERTEX, v, -1) or (EDGE, lower
    vertex, higher vertex) in global vertex indices, with the feature point computed from the
    feature alone (bitwise alike for every triangle sharing it); or (FACE, lo, hi) inside, naming
    the edge the point is within EDGE_BAND of (barycentric), else (FACE, -1, -1)."""
    g = wp.vec3i(indices[3 * t], indices[3 * t + 1], indices[3 * t + 2])
    a = points[g[0]]
    b = points[g[1]]
    c = points[g[2]]
    region = triangle_region(p, a, b, c)
    kind = int(region[0])
    k = int(region[1])
    q = a + (b - a) * region[1] + (c - a) * region[2]
    feature = wp.vec3i(FACE, -1, -1)
    if kind == FACE:  # the edge opposite the smallest barycentric coordinate, if it is that close
        bary = wp.vec3(1.0 - region[1] - region[2], region[1], region[2])
        k = 1  # bc: u small
        if bary[2] < bary[0] and bary[2] <= bary[1]:
            k = 0  # ab: w small
        elif bary[1] < bary[0]:
            k = 2  # ca: v small
        if wp.min(bary) < EDGE_BAND:
            feature = wp.vec3i(FACE, wp.min(g[k], g[(k + 1) % 3]), wp.max(g[k], g[(k + 1) % 3]))
    elif kind == VERTEX:
        q = points[g[k]]
        feature = wp.vec3i(VERTEX, g[k], -1)
    else:
        lo = wp.min(g[k], g[(k + 1) % 3])
        hi = wp.max(g[k], g[(k + 1) % 3])
        q = on_segment(p, points[lo], points[hi])
        feature = wp.vec3i(EDGE, lo, hi)
    return q, feature


@wp.func
def reports_feature(p: wp.vec3, t: int, q: wp.vec3, feature: wp.vec3i, dist: float, tol: float,
                    points: wp.array[wp.vec3], indices: wp.array[wp.int32], vertex_start: wp.array[wp.int32],
                    vertex_tris: wp.array[wp.int32]):
    """Whether triangle t reports its contact at q (module doc): a face point always, unless it lies
    on a shared edge within rounding (EDGE_BAND) where the triangle across, of smaller index, also
    has it inside within tol; an edge / vertex point when no triangle sharing the feature has its
    nearest point inside its face or nearer, and none of smaller index as near."""
    keep = bool(True)
    if feature[1] >= 0:
        v = feature[1]
        for k in range(vertex_start[v], vertex_start[v + 1]):
            s = vertex_tris[k]
            shares = s != t
            if feature[2] >= 0 and shares:  # an edge: s must hold its other vertex too
                w = feature[2]
                shares = indices[3 * s] == w or indices[3 * s + 1] == w or indices[3 * s + 2] == w
            if shares:
                qs, fs = nearest_on_triangle(p, s, points, indices)
                if feature[0] == FACE:
                    if fs[0] == FACE and s < t and wp.length(qs - q) <= tol:
                        keep = False
                elif fs[0] == FACE:
                    keep = False
                else:
                    ds = wp.length(p - qs)
                    if ds < dist or (ds == dist and s < t):
                        keep = False
    return keep


@wp.func
def matching_slot(tags: SlotTags, normals: SlotVectors, claimed: SlotTags, m: int, n: wp.vec3):
    """The unclaimed slot of mesh m whose normal is nearest n (at least MATCH_COS), or -1."""
    best = int(-1)
    best_cos = float(MATCH_COS)
    for k in range(MESH_SLOTS):
        if tags[k] == m and claimed[k] == 0:
            c = wp.dot(normals[k], n)
            if c >= best_cos:
                best = k
                best_cos = c
    return best


@functools.cache
def mesh_kernel(law: str, friction: bool, history: bool, rolling: bool, tables: bool):
    """The mesh_forces kernel for one feature set (cached: one module per variant)."""
    from .integrate import MESH_SLOTS_NEEDED, WALL_STEP, WALL_STEP_ID  # monitor slots (integrate.py imports contact.py)

    coefficients = hooke_coefficients if law == "hooke" else hertz_coefficients
    tangential_constants = hooke_tangential_constants if law == "hooke" else hertz_tangential_constants
    history = friction and history
    rolling = friction and rolling
    respond = contact_response(law, friction, history, rolling)

    @wp.kernel(enable_backward=False, module="unique")
    def mesh_forces(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        material: wp.array[wp.int32],
        pid: wp.array[wp.int32],
        bounds: wp.array[wp.int32],
        mesh: wp.uint64,
        points: wp.array[wp.vec3],
        indices: wp.array[wp.int32],
        vertex_start: wp.array[wp.int32],
        vertex_tris: wp.array[wp.int32],
        tri_mesh: wp.array[wp.int32],
        rows: wp.array[TableRow],
        n_meshes: int,
        mesh_centre: wp.array[wp.vec3],
        mesh_omega: wp.array[wp.vec3],
        mesh_velocity: wp.array[wp.vec3],
        density: float,
        densities: wp.array[wp.float32],
        dt: float,
        kt_ratio: float,
        zeta_t: float,
        slot_tag: wp.array[wp.int32],
        slot_normal: wp.array[wp.vec3],
        slot_xi: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        load_force: wp.array[wp.vec3],
        load_torque: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
    ):
        i = wp.tid()
        if i < bounds[0] or i >= bounds[1]:
            return
        xi_pos = x[i]
        vi = v[i]
        ri = radius[i]
        mat_i = int(0)
        if wp.static(tables):
            mat_i = material[i]
            mi = sphere_mass(ri, densities[mat_i])
        else:
            mi = sphere_mass(ri, density)
        fi = f[i]
        ti = wp.vec3()
        wi = wp.vec3()
        if wp.static(friction):
            ti = torque[i]
            wi = omega[i]
        for m in range(n_meshes):
            load_force[i * n_meshes + m] = wp.vec3()
            load_torque[i * n_meshes + m] = wp.vec3()
        base = i * MESH_SLOTS
        tags = SlotTags()
        normals = SlotVectors()
        springs = SlotVectors()
        claimed = SlotTags()
        if wp.static(history):
            for k in range(MESH_SLOTS):
                tags[k] = slot_tag[base + k]
                normals[k] = slot_normal[base + k]
                springs[k] = slot_xi[base + k]
        used = int(0)
        max_overlap = float(0.0)
        step_r = wp.length(vi) * dt / ri
        ahead = float(0.0)  # as contact.py's walls: a step this long is checked this far ahead of a contact
        if step_r > WALL_STEP_LIMIT:
            ahead = WALL_REACH_STEPS * step_r * ri
        reach = wp.vec3(ri + ahead, ri + ahead, ri + ahead)
        query = wp.mesh_query_aabb(mesh, xi_pos - reach, xi_pos + reach)
        t = int(0)
        while wp.mesh_query_aabb_next(query, t):
            q, feature = nearest_on_triangle(xi_pos, t, points, indices)
            gap = xi_pos - q
            dist = wp.length(gap)
            if ahead > 0.0 and dist < ri + ahead:  # too fast this close to a mesh: the monitor stops the run
                wp.atomic_max(monitor, WALL_STEP, step_r)
                wp.atomic_max(monitor, WALL_STEP_ID, float(pid[i]) + 1.0)
            if dist < ri and dist > 0.0:
                if reports_feature(xi_pos, t, q, feature, dist, COINCIDE * ri, points, indices, vertex_start, vertex_tris):
                    n = gap / dist
                    delta = ri - dist
                    m = tri_mesh[t]
                    row = rows[mat_i * n_meshes + m]
                    arm = q - mesh_centre[m]
                    vrel = vi - (mesh_velocity[m] + wp.cross(mesh_omega[m], arm))
                    coef = coefficients(mi, ri, row[MODULUS], row[K_N], row[ZETA], row[LN_E], dt)
                    ct = tangential_constants(row[SHEAR], row[MODULUS], kt_ratio, row[ZETA])
                    xi_old = wp.vec3()
                    if wp.static(history):
                        best = matching_slot(tags, normals, claimed, m, n)
                        if best >= 0:
                            xi_old = springs[best]
                            claimed[best] = 1
                    vc = vrel
                    w_rel = wi
                    if wp.static(friction):
                        vc = vrel - wp.cross(wi * ri, n)
                        w_rel = wi - mesh_omega[m]
                    # the plane walls' and pairs' law sequence (contact.contact_response), on its own sums
                    fc, tc, xi_new = respond(wp.vec3(), wp.vec3(), n, delta, wp.dot(vrel, n), vc, w_rel, ri, ri, coef,
                                             row[K_N], row[ZETA], row[MU], row[MU_R], ct, zeta_t, xi_old, dt)
                    if wp.static(history):
                        if used < MESH_SLOTS:
                            slot_tag[base + used] = m
                            slot_normal[base + used] = n
                            slot_xi[base + used] = xi_new
                        used += 1
                    fi = fi + fc
                    ti = ti + tc
                    # on the mesh: -fc at q and the rolling couple's reaction (tc less the lever's part),
                    # torque about the mesh's point
                    roll = tc - wp.cross(n * (-ri), fc)
                    load_force[i * n_meshes + m] = load_force[i * n_meshes + m] - fc
                    load_torque[i * n_meshes + m] = load_torque[i * n_meshes + m] - wp.cross(arm, fc) - roll
                    max_overlap = wp.max(max_overlap, delta / ri)
        f[i] = fi
        if wp.static(friction):
            torque[i] = ti
        if wp.static(history):
            for k in range(used, MESH_SLOTS):
                slot_tag[base + k] = EMPTY
                slot_normal[base + k] = wp.vec3()
                slot_xi[base + k] = wp.vec3()
            if used > MESH_SLOTS:  # the extra contacts' springs restart from zero: Simulation warns
                wp.atomic_max(monitor, MESH_SLOTS_NEEDED, float(used))
        if max_overlap > monitor[1]:
            wp.atomic_max(monitor, 1, max_overlap)

    return mesh_forces


@wp.kernel(enable_backward=False)
def place_mesh(rest: wp.array[wp.vec3], offset: int, rotation: wp.mat33, centre: wp.vec3, shift: wp.vec3,
               omega: wp.vec3, velocity: wp.vec3, m: int, points: wp.array[wp.vec3], mesh_centre: wp.array[wp.vec3],
               mesh_omega: wp.array[wp.vec3], mesh_velocity: wp.array[wp.vec3]):
    """Points of one mesh at time t from its rest shape: R (p0 - c) + c + s (motion.py)."""
    k = wp.tid()
    points[offset + k] = rotation * (rest[offset + k] - centre) + centre + shift
    if k == 0:
        mesh_centre[m] = centre + shift
        mesh_omega[m] = omega
        mesh_velocity[m] = velocity


class MeshWalls:
    """One device's copy of a model's meshes: the wp.Mesh (BVH), the feature table, the motion
    of each mesh and the per-particle load records; `apply` adds the mesh contacts of a step."""

    def __init__(self, model, device):
        ms = model.meshes
        self.model, self.set, self.device = model, ms, device
        self.step = 0  # the steps done (Simulation sets it on a restart): the meshes stand at step * dt
        rest = model.to_local(ms.vertices)
        self.rest = wp.array(rest, dtype=wp.vec3, device=device)
        self.points = wp.array(rest, dtype=wp.vec3, device=device)
        self.indices = wp.array(ms.faces.reshape(-1), dtype=wp.int32, device=device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices, support_winding_number=False)
        self.vertex_start = wp.array(ms.vertex_start, dtype=wp.int32, device=device)
        self.vertex_tris = wp.array(ms.vertex_tris, dtype=wp.int32, device=device)
        self.tri_mesh = wp.array(ms.tri_mesh, dtype=wp.int32, device=device)
        self.rows = wp.array(ms.rows, dtype=TableRow, device=device)
        self.centres = model.to_local(ms.points)  # rotation axis points in the local frame (float32)
        self.mesh_centre = wp.array(self.centres, dtype=wp.vec3, device=device)
        self.mesh_omega = wp.zeros(ms.n, dtype=wp.vec3, device=device)
        self.mesh_velocity = wp.zeros(ms.n, dtype=wp.vec3, device=device)
        self.offsets = np.concatenate([[0], np.cumsum(np.bincount(ms.vertex_mesh, minlength=ms.n))]).astype(int)
        self.densities = wp.array(np.array(model.densities, np.float32), dtype=wp.float32, device=device)
        self.no_tags = wp.zeros(1, dtype=wp.int32, device=device)  # the slot arguments without history
        self.no_vectors = wp.zeros(1, dtype=wp.vec3, device=device)
        self.load_force = self.load_torque = None
        self._grow(64)

    def _grow(self, capacity: int):
        if self.load_force is None or self.load_force.shape[0] < capacity * self.set.n:
            self.load_force = wp.zeros(capacity * self.set.n, dtype=wp.vec3, device=self.device)
            self.load_torque = wp.zeros(capacity * self.set.n, dtype=wp.vec3, device=self.device)

    def place(self):
        """Move every moving mesh to its pose at step * dt and refit the BVH (on the device)."""
        t = self.step * self.model.dt
        for m, spec in enumerate(self.set.specs):
            if not spec.moves:
                continue
            p = motion.pose(spec, t, self.centres[m].astype(np.float64))
            lo, hi = self.offsets[m], self.offsets[m + 1]
            wp.launch(place_mesh, dim=hi - lo, device=self.device,
                      inputs=[self.rest, int(lo), wp.mat33(*p["rotation"].astype(np.float32).reshape(-1)),
                              wp.vec3(*self.centres[m]), wp.vec3(*p["shift"].astype(np.float32)),
                              wp.vec3(*p["omega"].astype(np.float32)), wp.vec3(*p["velocity"].astype(np.float32)), m],
                      outputs=[self.points, self.mesh_centre, self.mesh_omega, self.mesh_velocity])
        self.mesh.refit()

    def apply(self, state, bounds, n: int, monitor):
        """Add this step's mesh contacts to the owned particles' f and torque (after contact.py)."""
        m, c = self.model, self.model.contact
        self._grow(state.capacity)
        if self.set.moving:
            self.place()
        slots = (state.mesh_tag, state.mesh_normal, state.mesh_xi) if m.slots else (
            self.no_tags, self.no_vectors, self.no_vectors)
        wp.launch(
            mesh_kernel(m.law, m.rotation, m.slots > 0, c.rolling_friction > 0, m.tables is not None),
            dim=n,
            inputs=[state.x, state.v, state.omega, state.radius, state.material, state.id, bounds, self.mesh.id, self.points,
                    self.indices, self.vertex_start, self.vertex_tris, self.tri_mesh, self.rows, self.set.n,
                    self.mesh_centre, self.mesh_omega, self.mesh_velocity, c.density, self.densities, m.dt,
                    c.tangential_ratio, c.friction_damping, *slots],
            outputs=[state.f, state.torque, self.load_force, self.load_torque, monitor],
            device=self.device,
        )
        self.step += 1

    def owned_loads(self, state, begin: int, end: int) -> dict:
        """Host copies of the owned particles' ids and their (force, torque) records per mesh (zero
        before the first step)."""
        nm = self.set.n
        self._grow(state.capacity)
        out = {"id": state.id[begin:end].numpy()}
        for name in ("load_force", "load_torque"):
            a = getattr(self, name)[begin * nm:end * nm].numpy() if end > begin else np.zeros((0, 3), np.float32)
            out[name] = a.reshape(end - begin, nm, 3)
        return out


def total_loads(parts: list) -> dict:
    """Per mesh force and torque [N, N m] from every device's owned records: float64 sums in id
    order, so the result does not depend on how the particles are spread over devices."""
    ids = np.concatenate([p["id"] for p in parts])
    order = np.argsort(ids, kind="stable")
    out = {}
    for name in ("load_force", "load_torque"):
        values = np.concatenate([p[name] for p in parts]).astype(np.float64)[order]
        out[name] = np.sum(values, axis=0) if len(values) else np.zeros((0, 3))
    return out


def gather_loads(sim) -> dict:
    """{mesh name: (force, torque)} on each mesh at the last force evaluation, from every device's
    owned particles (collective under MPI; total_loads sums them in id order)."""
    parts = []
    for d in sim.devices:
        d.read_back()
        state, begin, count = d.owned_run()
        with d.scoped():
            parts.append(d.meshes.owned_loads(state, begin, begin + count))
    merged = sim._collect(parts)
    total = total_loads([merged])
    return {name: (total["load_force"][m], total["load_torque"][m]) for m, name in enumerate(sim.model.meshes.names)}
