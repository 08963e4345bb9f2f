"""Insertion during a run: where new spheres go, how many, and which ids they get.

Each [[insertions]] region has insertion events every `interval` seconds from `start`; an event
happens at the end of the first step at or after its time. Event k owes the spheres of the
rate up to the end of its interval, rate (t_k - start + interval) (mass_rate divided by one
sphere's mass), capped by `total` and by `end`; what a full region could not take is owed at
the next event. Candidates are drawn uniformly in the region shrunk by the radius (so a sphere
lies inside it) and accepted when they overlap no present sphere, no sphere accepted before
them and no wall plane; each event draws at most ROUNDS rounds of candidates.

Everything is a function of the gathered global state and of one seeded generator per region
(NumPy PCG64, its state in the checkpoint), in one global order: regions in scene order, new
ids counting up from the largest id ever used. So 1 device, K devices, MPI ranks and a restart
all insert the same spheres with the same ids; Simulation hands each slab those in its window.
This module is NumPy only (no Warp).
"""

from __future__ import annotations

import math

import numpy as np

ROUNDS = 20  # candidate rounds per event before the shortfall is carried over
TOUCH = 1e-6  # relative clearance kept between new and present spheres (float32 rounding of radii)


def sphere_mass(r, density: float):
    return density * 4.0 / 3.0 * math.pi * np.asarray(r, np.float64) ** 3


def region_box(region) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lower, upper) of a box or cylinder region (scene.Region)."""
    if region.kind == "box":
        return np.array(region.lower, np.float64), np.array(region.upper, np.float64)
    a = "xyz".index(region.axis)
    half = np.full(3, float(region.cylinder_radius))
    half[a] = 0.5 * region.height
    return np.array(region.center) - half, np.array(region.center) + half


def sample_in_region(region, r: float, n: int, rng) -> np.ndarray:
    """n centres uniform in the region shrunk by r (the sphere inside the region)."""
    if region.kind == "box":
        lo, hi = region_box(region)
        return rng.uniform(lo + r, hi - r, size=(n, 3))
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


def clear_of_walls(x: np.ndarray, r: float, walls) -> np.ndarray:
    """Which centres keep a sphere of radius r in front of every wall plane (model.Wall,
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


class Inserter:
    """The insertion state of a run: per region the count inserted, the next event and the
    generator; the next id. `state()` / `Inserter(..., state=)` round-trip it through a checkpoint."""

    def __init__(self, specs, density: float, walls, dt: float, next_id: int, state: dict | None = None):
        self.specs = tuple(specs)
        self.density = float(density)
        self.walls = tuple(walls)
        self.dt = float(dt)
        self.next_id = int(next_id)
        self.inserted = [0] * len(self.specs)
        self.next_event = [0] * len(self.specs)
        self.rngs = [np.random.Generator(np.random.PCG64(np.random.SeedSequence([s.seed, j])))
                     for j, s in enumerate(self.specs)]
        if state is not None:
            self.next_id = int(state["next_id"])
            self.inserted = [int(v) for v in state["inserted"]]
            self.next_event = [int(v) for v in state["next_event"]]
            for rng, saved in zip(self.rngs, state["rng"]):
                rng.bit_generator.state = saved

    def __bool__(self):
        return bool(self.specs)

    def state(self) -> dict:
        return {"next_id": self.next_id, "inserted": list(self.inserted), "next_event": list(self.next_event),
                "rng": [rng.bit_generator.state for rng in self.rngs]}

    def mass_of(self, j: int) -> float:
        """Mass [kg] of one sphere of region j."""
        return float(sphere_mass(self.specs[j].radius, self.density))

    def cap(self, j: int) -> float:
        """The most spheres region j will ever insert (inf without total and end)."""
        s = self.specs[j]
        caps = [math.inf if s.total is None else s.total]
        if s.end is not None:
            caps.append(self._owed(j, s.end - s.start))
        return min(caps)

    def _owed(self, j: int, elapsed: float) -> int:
        s = self.specs[j]
        rate = s.rate if s.rate is not None else s.mass_rate / self.mass_of(j)
        return int(math.floor(rate * elapsed * (1.0 + 1e-12)))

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
        boxes = [region_box(s.region) for s in self.specs]
        reach = 2.0 * max(s.radius for s in self.specs)
        return np.min([b[0] for b in boxes], axis=0) - reach, np.max([b[1] for b in boxes], axis=0) + reach

    def insert(self, time: float, present_x: np.ndarray, present_r: np.ndarray) -> dict:
        """New spheres of every region due at `time`: {position (absolute), velocity, radius, id}.

        present_x / present_r: the spheres that exist now near the regions (absolute, any order)."""
        xs, vs, rs, ids = [], [], [], []
        near_x = np.asarray(present_x, np.float64).reshape(-1, 3)
        near_r = np.asarray(present_r, np.float64)
        for j, s in enumerate(self.specs):
            if not self._due(j, time):
                continue
            t_k = s.start + self.next_event[j] * s.interval
            while s.start + self.next_event[j] * s.interval <= time + 1e-9 * self.dt:
                self.next_event[j] += 1  # events that fell within this step are one
            elapsed = min(t_k - s.start + s.interval, (s.end - s.start) if s.end is not None else math.inf)
            owed = min(self._owed(j, elapsed), self.cap(j)) - self.inserted[j]
            if owed <= 0:
                continue
            placed = self._place(j, int(owed), near_x, near_r)
            k = len(placed)
            if not k:
                continue
            xs.append(placed)
            rs.append(np.full(k, s.radius))
            vs.append(self._velocities(j, k))
            ids.append(np.arange(self.next_id, self.next_id + k))
            self.next_id += k
            self.inserted[j] += k
            near_x = np.concatenate([near_x, placed])
            near_r = np.concatenate([near_r, rs[-1]])
        if not xs:
            return {"position": np.zeros((0, 3)), "velocity": np.zeros((0, 3), np.float32),
                    "radius": np.zeros(0, np.float32), "id": np.zeros(0, np.int32)}
        return {"position": np.concatenate(xs), "velocity": np.concatenate(vs).astype(np.float32),
                "radius": np.concatenate(rs).astype(np.float32), "id": np.concatenate(ids).astype(np.int32)}

    def _velocities(self, j: int, k: int) -> np.ndarray:
        s = self.specs[j]
        if s.velocity_max is None:
            return np.tile(np.asarray(s.velocity, np.float64), (k, 1))
        return self.rngs[j].uniform(s.velocity, s.velocity_max, size=(k, 3))

    def _place(self, j: int, n: int, near_x: np.ndarray, near_r: np.ndarray) -> np.ndarray:
        """Up to n non-overlapping centres in region j, candidates in rounds of max(2n, 16)."""
        s = self.specs[j]
        r = float(s.radius)
        lo, hi = region_box(s.region)
        reach = r + (float(near_r.max()) if len(near_r) else r)
        inside = np.all((near_x > lo - reach) & (near_x < hi + reach), axis=1)
        ox, orad = near_x[inside], near_r[inside]
        accepted = np.zeros((0, 3))
        for _ in range(ROUNDS):
            cand = sample_in_region(s.region, r, max(2 * n, 16), self.rngs[j])
            ok = clear_of_walls(cand, r, self.walls)
            for chunk in range(0, len(ox), 4096):  # candidates x present spheres, in chunks
                d = np.linalg.norm(cand[:, None, :] - ox[None, chunk:chunk + 4096], axis=2)
                ok &= np.all(d >= (r + orad[None, chunk:chunk + 4096]) * (1.0 + TOUCH), axis=1)
            for p in cand[ok]:
                if len(accepted) and np.min(np.linalg.norm(accepted - p, axis=1)) < 2.0 * r * (1.0 + TOUCH):
                    continue
                accepted = np.concatenate([accepted, p[None]])
                if len(accepted) == n:
                    return accepted
        return accepted
