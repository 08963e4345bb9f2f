"""Insertion during a run: where new spheres go, how many, and which ids they get.

Each [[insertions]] region has insertion events every `interval` seconds from `start`; an event
happens at the end of the first step at or after its time. Event k owes what the rate gives up
to the end of its interval, rate (t_k - start + interval) spheres (or mass_rate times that in
kg), capped by `total` (spheres) and by `end`, minus what was inserted before: so what a full
region could not take is owed at the next event, and a sphere that passed the mass owed is
taken off the next. Candidates get a radius (fixed, or generate.sample_radii of the size
distribution) and a centre uniform in the region shrunk by it (the sphere inside the region),
and are accepted when they overlap no present sphere, no sphere accepted before them and no
wall plane; each event draws at most ROUNDS rounds of candidates.

Everything is a function of the gathered global state and of one seeded generator per region
(NumPy PCG64, its state in the checkpoint), in one global order: regions in scene order, new
ids counting up from the largest id ever used. So 1 device, K devices, MPI ranks and a restart
all insert the same spheres with the same ids; Simulation hands each slab those in its window.
This module is NumPy only (no Warp).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import generate

ROUNDS = 20  # candidate rounds per event before the shortfall is carried over
TOUCH = 1e-6  # relative clearance kept between new and present spheres (float32 rounding of radii)


def sphere_mass(r, density: float):
    return density * 4.0 / 3.0 * math.pi * np.asarray(r, np.float64) ** 3


def region_box(region) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lower, upper) of a box or cylinder region (an InsertionSpec or OutletSpec)."""
    if region.kind == "box":
        return np.array(region.lower, np.float64), np.array(region.upper, np.float64)
    a = "xyz".index(region.axis)
    half = np.full(3, float(region.cylinder_radius))
    half[a] = 0.5 * region.height
    return np.array(region.center) - half, np.array(region.center) + half


def sample_in_region(region, r: np.ndarray, rng) -> np.ndarray:
    """A centre per radius in r, uniform in the region shrunk by that radius (the sphere inside it)."""
    n = len(r)
    if region.kind == "box":
        lo, hi = region_box(region)
        return lo + r[:, None] + rng.uniform(size=(n, 3)) * (hi - lo - 2.0 * r[:, None])
    a = "xyz".index(region.axis)
    u, w, s = rng.uniform(size=(3, n))
    rho = (region.cylinder_radius - r) * np.sqrt(u)
    phi = 2.0 * math.pi * w
    b, c = [k for k in range(3) if k != a]
    out = np.empty((n, 3))
    out[:, a] = region.center[a] + (s - 0.5) * (region.height - 2.0 * r)
    out[:, b] = region.center[b] + rho * np.cos(phi)
    out[:, c] = region.center[c] + rho * np.sin(phi)
    return out


def clear_of_walls(x: np.ndarray, r: np.ndarray, walls) -> np.ndarray:
    """Which centres keep their sphere (radii r) in front of every wall plane (model.Wall,
    absolute): a centre less than r in front of a plane, or behind it, is refused where its
    projection lies within r of the plane's bounded part."""
    ok = np.ones(len(x), bool)
    for w in walls:
        normal = np.asarray(w.normal, np.float64)
        h = (x - np.asarray(w.point)) @ normal
        proj = x - np.outer(h, normal)
        gap = np.linalg.norm(proj - np.clip(proj, w.lo, w.hi), axis=1)
        ok &= ~((h < r) & (gap < r))
    return ok


def walls_at(walls, t: float) -> tuple:
    """The wall planes (model.Wall) where their prescribed motion (walls.py) has them at time t."""
    from .motion import translation

    out = []
    for w in walls:
        if not w.moving:
            out.append(w)
            continue
        shift = translation(w.velocity, w.amplitude, w.frequency, t)[0]
        out.append(dataclasses.replace(w, point=tuple(np.asarray(w.point) + shift), lo=tuple(np.asarray(w.lo) + shift),
                                       hi=tuple(np.asarray(w.hi) + shift)))
    return tuple(out)


def triangle_distance(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(N, T) distance from each point to each triangle (T, 3, 3): the face's plane where the
    point projects inside the triangle, else the nearest of its three edges."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rel = x[:, None, :] - a[None]  # (N, T, 3)
    h = np.einsum("ntk,tk->nt", rel, n)
    proj = x[:, None, :] - h[..., None] * n[None]
    inside = np.ones(h.shape, bool)
    for p0, p1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ntk,tk->nt", np.cross(p1 - p0, proj - p0[None]), n) >= 0.0
    dist = np.where(inside, np.abs(h), np.inf)
    for p0, p1 in ((a, b), (b, c), (c, a)):
        edge = p1 - p0
        t = np.clip(np.einsum("ntk,tk->nt", x[:, None, :] - p0[None], edge) / np.sum(edge * edge, axis=1), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(x[:, None, :] - (p0[None] + t[..., None] * edge[None]), axis=2))
    return dist


def clear_of_meshes(x: np.ndarray, r: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Which centres keep their sphere (radii r) clear of every triangle (T, 3, 3), absolute."""
    ok = np.ones(len(x), bool)
    for c0 in range(0, len(x), 256):  # (256, T) distances at a time
        ok[c0:c0 + 256] = np.all(triangle_distance(x[c0:c0 + 256], tris) >= r[c0:c0 + 256, None], axis=1)
    return ok


class Inserter:
    """The insertion state of a run: per region the count and mass inserted, the next event and
    the generator; the next id. `state()` / `Inserter(..., state=)` round-trip it through a
    checkpoint."""

    def __init__(self, specs, density: float, walls, dt: float, next_id: int, state: dict | None = None,
                 meshes=None):
        self.specs = tuple(specs)
        # one density for every region, or one per region (several materials)
        self.densities = [float(d) for d in density] if isinstance(density, (list, tuple)) else \
            [float(density)] * len(self.specs)
        self.walls = tuple(walls)
        self.meshes = meshes  # mesh.MeshSet (None: no mesh walls): new spheres keep clear of them too
        self.dt = float(dt)
        self.next_id = int(next_id)
        self.inserted = [0] * len(self.specs)
        self.inserted_mass = [0.0] * len(self.specs)
        self.next_event = [0] * len(self.specs)
        self.rngs = [np.random.Generator(np.random.PCG64(np.random.SeedSequence([s.seed, j])))
                     for j, s in enumerate(self.specs)]
        if state is not None:
            self.next_id = int(state["next_id"])
            self.inserted = [int(v) for v in state["inserted"]]
            self.inserted_mass = [float(v) for v in state["inserted_mass"]]
            self.next_event = [int(v) for v in state["next_event"]]
            for rng, saved in zip(self.rngs, state["rng"]):
                rng.bit_generator.state = saved

    def __bool__(self):
        return bool(self.specs)

    def state(self) -> dict:
        return {"next_id": self.next_id, "inserted": list(self.inserted), "inserted_mass": list(self.inserted_mass),
                "next_event": list(self.next_event), "rng": [rng.bit_generator.state for rng in self.rngs]}

    def _size(self, j: int):
        s = self.specs[j]
        return s.size if s.size is not None else s.radius

    def owed(self, j: int, elapsed: float) -> tuple[float, float]:
        """(count, mass) region j owes `elapsed` seconds after its start: the rate's, within total
        (the count only) and end; what is not given is inf."""
        s = self.specs[j]
        if s.end is not None:
            elapsed = min(elapsed, s.end - s.start)
        count = math.inf if s.total is None else float(s.total)
        if s.rate is not None:
            return min(count, math.floor(s.rate * elapsed * (1.0 + 1e-12))), math.inf
        return count, s.mass_rate * elapsed

    def count_bound(self, j: int, elapsed: float) -> int:
        """At most how many spheres region j inserts in `elapsed` seconds (a mass rate counts
        spheres of its smallest radius)."""
        count, mass = self.owed(j, elapsed)
        if math.isfinite(mass):
            count = min(count, math.ceil(mass / float(sphere_mass(self.specs[j].radius_range[0], self.densities[j]))) + 1)
        return int(count)

    def _due(self, j: int, time: float) -> bool:
        s = self.specs[j]
        t_k = s.start + self.next_event[j] * s.interval
        if s.end is not None and t_k >= s.end:
            return False
        if s.total is not None and self.inserted[j] >= s.total:
            return False
        return time >= t_k - 1e-9 * self.dt

    def due(self, time: float) -> bool:
        """Whether an event of any region falls on the step ending at `time`."""
        return any(self._due(j, time) for j in range(len(self.specs)))

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """A box around every region, widened by twice the largest radius: the present spheres
        that can touch a new one lie in it."""
        boxes = [region_box(s) for s in self.specs]
        reach = 2.0 * max(s.radius_range[1] for s in self.specs)
        return np.min([b[0] for b in boxes], axis=0) - reach, np.max([b[1] for b in boxes], axis=0) + reach

    def insert(self, time: float, present_x: np.ndarray, present_r: np.ndarray) -> dict:
        """New spheres of every region due at `time`: {position (absolute), velocity, radius, id,
        region (the index of the insertion each came from)}.

        present_x / present_r: the spheres that exist now near the regions (absolute, any order)."""
        xs, vs, rs, js = [], [], [], []
        near_x = np.asarray(present_x, np.float64).reshape(-1, 3)
        near_r = np.asarray(present_r, np.float64)
        for j, s in enumerate(self.specs):
            if not self._due(j, time):
                continue
            t_k = s.start + self.next_event[j] * s.interval
            while s.start + self.next_event[j] * s.interval <= time + 1e-9 * self.dt:
                self.next_event[j] += 1  # events that fell within this step are one
            count, mass = self.owed(j, t_k - s.start + s.interval)
            count, mass = count - self.inserted[j], mass - self.inserted_mass[j]
            if count <= 0 or mass <= 0:
                continue
            x, r = self._place(j, count, mass, near_x, near_r, time)
            if not len(r):
                continue
            xs.append(x)
            rs.append(r)
            vs.append(self._velocities(j, len(r)))
            js.append(np.full(len(r), j, np.int32))
            self.inserted[j] += len(r)
            self.inserted_mass[j] += float(np.sum(sphere_mass(r.astype(np.float32), self.densities[j])))
            near_x, near_r = np.concatenate([near_x, x]), np.concatenate([near_r, r])
        k = sum(len(r) for r in rs)
        ids = np.arange(self.next_id, self.next_id + k, dtype=np.int32)
        self.next_id += k
        if not k:
            return {"position": np.zeros((0, 3)), "velocity": np.zeros((0, 3), np.float32),
                    "radius": np.zeros(0, np.float32), "id": ids, "region": np.zeros(0, np.int32)}
        return {"position": np.concatenate(xs), "velocity": np.concatenate(vs).astype(np.float32),
                "radius": np.concatenate(rs).astype(np.float32), "id": ids, "region": np.concatenate(js)}

    def _velocities(self, j: int, k: int) -> np.ndarray:
        s = self.specs[j]
        if s.velocity_max is None:
            return np.tile(np.asarray(s.velocity, np.float64), (k, 1))
        return self.rngs[j].uniform(s.velocity, s.velocity_max, size=(k, 3))

    def _place(self, j: int, count: float, mass: float, near_x: np.ndarray, near_r: np.ndarray, time: float = 0.0):
        """Non-overlapping spheres (centres, radii) in region j until `count` spheres or `mass`
        (whichever comes first; the last sphere may pass the mass, which the next event owes
        less), candidates in rounds of max(2 * the spheres owed, 16); clear of the walls and
        meshes where their motion has them at `time`."""
        s = self.specs[j]
        r_big = s.radius_range[1]
        lo, hi = region_box(s)
        walls = walls_at(self.walls, time)
        tris = np.zeros((0, 3, 3))
        if self.meshes is not None:  # the triangles whose box meets the region's, at `time`
            from .motion import vertices_at

            tris = vertices_at(self.meshes, time)[self.meshes.faces]
            near = np.all((tris.min(axis=1) < hi + r_big) & (tris.max(axis=1) > lo - r_big), axis=1)
            tris = tris[near]
        reach = r_big + (float(near_r.max()) if len(near_r) else r_big)
        inside = np.all((near_x > lo - reach) & (near_x < hi + reach), axis=1)
        ox, orad = near_x[inside], near_r[inside]
        want = count if math.isfinite(count) else mass / float(sphere_mass(s.radius_range[0], self.densities[j])) + 1
        batch = int(min(max(2 * want, 16), 100000))
        px, pr = np.empty((batch * ROUNDS, 3)), np.empty(batch * ROUNDS)
        m, placed_mass = 0, 0.0
        for _ in range(ROUNDS):
            r = generate.sample_radii(self._size(j), batch, self.rngs[j])
            cand = sample_in_region(s, r, self.rngs[j])
            ok = clear_of_walls(cand, r, walls)
            if len(tris):
                ok &= clear_of_meshes(cand, r, tris)
            for c0 in range(0, len(ox), 4096):  # candidates x present spheres, in chunks
                d = np.linalg.norm(cand[:, None, :] - ox[None, c0:c0 + 4096], axis=2)
                ok &= np.all(d >= (r[:, None] + orad[None, c0:c0 + 4096]) * (1.0 + TOUCH), axis=1)
            for p, rp in zip(cand[ok], r[ok]):
                if m and np.any(np.linalg.norm(px[:m] - p, axis=1) < (pr[:m] + rp) * (1.0 + TOUCH)):
                    continue
                px[m], pr[m] = p, rp
                m += 1
                placed_mass += float(sphere_mass(np.float32(rp), self.densities[j]))
                if m >= count or placed_mass >= mass:
                    return px[:m], pr[:m]
        return px[:m], pr[:m]
