"""Particle generation: radii from size distributions, and where a block's spheres go.

Pure NumPy (no Warp), seeded and deterministic: the same block and seed give the same
particles bit for bit. scene.py validates the keys and calls `build_block`; the insertion
sampler calls `sample_radii`. Errors are `GenerateError`s naming the block key; scene.py adds
the file name.

Dense fills (`random_fill`) run in two stages: random sequential addition (RSA) of the spheres,
largest first, on a hash grid, which stalls at about 0.25 of the box (monodisperse: a round of n
candidates then places under 1 %); the spheres it could not place are put at random and every
overlap is removed by relaxation (each overlapping pair pushed apart along its line of centres,
the smaller sphere moving more). Measured with about 4,000 spheres in a walled cube
(bench/size_ratio.py --fills): 0.60 monodisperse, 0.62 bimodal at size ratio 2, 0.66 at 5.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

__all__ = ["GenerateError", "SphereGrid", "acceptance", "build_block", "candidate_pairs", "number_weights",
           "radius_bounds", "random_fill", "sample_radii"]

#: Relative slack of geometric comparisons (scene.py's), so exactly touching spheres pass.
TOL = 1e-9
#: RSA gives up after this many candidates per requested particle (the pre-relaxation limit).
ATTEMPTS_PER_PARTICLE = 100
#: RSA hands over to relaxation after a round of n candidates placed fewer than this share of n.
RSA_STALL = 0.01
#: Relaxation sweeps at most (the fills of bench/size_ratio.py --fills that succeeded took up to
#: 1,800); and it gives up when the total overlap did not halve over the last RELAX_WINDOW sweeps
#: (converging fills cut it 3.5-8x per 300 sweeps, fills beyond their reach 1.4-1.7x).
RELAX_SWEEPS = 2500
RELAX_WINDOW = 300
#: Each sweep moves a sphere by RELAX_OVERSHOOT x its share of every overlap (over-relaxation:
#: 1.8 converged 2-5x faster than 1 on dense fills, 2 oscillates), to a gap of RELAX_GAP x the
#: contact distance, which leaves room for the next sweep's pushes (1e-6 converged slower at 0.6).
RELAX_OVERSHOOT = 1.8
RELAX_GAP = 1e-4
#: A truncated normal / log-normal must keep at least this share of its mass in [r_min, r_max]
#: (rejection sampling draws 1 / share candidates per radius).
MIN_ACCEPTANCE = 1e-3


class GenerateError(ValueError):
    """A block that cannot be generated: key (e.g. "particles[0].count"), value, what is wrong."""

    def __init__(self, key: str, value, problem: str):
        self.key, self.value, self.problem = key, value, problem
        super().__init__(f"{key} = {value!r}: {problem}")


def _vec(p) -> str:
    return "[" + ", ".join(repr(float(x)) for x in p) + "]"


# --------------------------------------------------------------------------- size distributions


def _phi(z: float) -> float:
    """Standard normal CDF."""
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def _lognormal_params(mean: float, std: float) -> tuple[float, float]:
    """(mu, sigma) of ln r for a log-normal radius of the given mean and standard deviation."""
    s2 = math.log1p((std / mean) ** 2)
    return math.log(mean) - 0.5 * s2, math.sqrt(s2)


def acceptance(spec) -> float:
    """Share of the untruncated normal / log-normal that lies in [r_min, r_max] (1 otherwise)."""
    if spec.distribution == "normal":
        return _phi((spec.r_max - spec.mean) / spec.std) - _phi((spec.r_min - spec.mean) / spec.std)
    if spec.distribution == "lognormal":
        mu, s = _lognormal_params(spec.mean, spec.std)
        return _phi((math.log(spec.r_max) - mu) / s) - _phi((math.log(spec.r_min) - mu) / s)
    return 1.0


def number_weights(spec) -> np.ndarray:
    """Discrete: the probability of each radius by number (mass fractions f_k become f_k / r_k^3,
    normalised: every sphere has the same density)."""
    f = np.asarray(spec.fractions, dtype=np.float64)
    if spec.fraction_of == "mass":
        f = f / np.asarray(spec.radii, dtype=np.float64) ** 3
    return f / f.sum()


def radius_bounds(spec) -> tuple[float, float]:
    """(smallest, largest) radius `spec` can give: the largest sets the voxel, the smallest dt."""
    if isinstance(spec, (int, float)):
        return float(spec), float(spec)
    if spec.distribution == "discrete":
        used = [r for r, f in zip(spec.radii, spec.fractions) if f > 0]
        return min(used), max(used)
    return spec.r_min, spec.r_max


def sample_radii(spec, n: int, rng: np.random.Generator) -> np.ndarray:
    """n radii (float64) drawn independently from `spec`, advancing `rng`.

    spec: a number (a fixed radius; rng is not used) or a scene `SizeDistribution` (the block's
    `size` table, validated): "uniform" in [r_min, r_max]; "normal" / "lognormal" with the given
    mean and std of the radius, truncated to [r_min, r_max] by rejection; "discrete": radii[k]
    with fractions[k] by number or by mass (fraction_of). Deterministic for a given rng state.
    """
    if isinstance(spec, (int, float)):
        return np.full(n, float(spec))
    kind = spec.distribution
    if kind == "uniform":
        return rng.uniform(spec.r_min, spec.r_max, n)
    if kind == "discrete":
        return np.asarray(spec.radii, dtype=np.float64)[rng.choice(len(spec.radii), size=n, p=number_weights(spec))]
    if kind == "lognormal":
        mu, s = _lognormal_params(spec.mean, spec.std)
        draw = lambda m: rng.lognormal(mu, s, m)  # noqa: E731
    elif kind == "normal":
        draw = lambda m: rng.normal(spec.mean, spec.std, m)  # noqa: E731
    else:
        raise ValueError(f"unknown distribution {kind!r}")
    out, have = np.empty(n), 0
    batch = min(max(16, math.ceil(1.2 * n / acceptance(spec))), 1 << 20)  # at most 8 MB of draws at once
    while have < n:
        x = draw(batch)
        x = x[(x >= spec.r_min) & (x <= spec.r_max)][: n - have]
        out[have : have + len(x)] = x
        have += len(x)
    return out


def _radii_for_volume(spec, volume: float, rng) -> np.ndarray:
    """The fewest radii drawn from `spec` whose spheres hold at least `volume`."""
    if isinstance(spec, (int, float)):
        return np.full(max(1, math.ceil(volume / (4.0 / 3.0 * math.pi * spec**3) * (1.0 - TOL))), float(spec))
    radii, total = [], 0.0
    while total < volume:
        r = sample_radii(spec, 1024, rng)
        cum = total + np.cumsum(4.0 / 3.0 * math.pi * r**3)
        k = int(np.searchsorted(cum, volume)) + 1
        radii.append(r[:k])
        total = float(cum[min(k, len(r)) - 1])
    return np.concatenate(radii)


# --------------------------------------------------------------------------- placement


class SphereGrid:
    """Spheres hashed into cubic cells by size: level k has cells of 2 r_max / 2^k and holds the
    spheres that fit one (a single level of one largest diameter when the radii are within a
    factor 2), so a small sphere's test visits 27 cells per level, not the crowd of small spheres
    in 27 cells of the largest diameter."""

    def __init__(self, largest: float):
        self.top = 2.0 * largest  # cell of level 0: the largest diameter that will be added
        self.levels = {}  # k -> {cell index: [(i, centre, radius)]}

    def _level(self, r) -> int:
        k = 0
        while self.top / 2 ** (k + 1) >= 2.0 * r:
            k += 1
        return k

    def find_overlap(self, p, r) -> int | None:
        """Index of a stored sphere that overlaps (touching is fine), or None."""
        for k, cells in self.levels.items():
            cell = self.top / 2**k
            m = math.ceil((r + 0.5 * cell) / cell)  # level k's radii are <= cell / 2
            cx, cy, cz = (math.floor(c / cell) for c in p)
            for dx in range(-m, m + 1):
                for dy in range(-m, m + 1):
                    for dz in range(-m, m + 1):
                        for i, q, rq in cells.get((cx + dx, cy + dy, cz + dz), ()):
                            d2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2
                            if d2 < ((r + rq) * (1.0 - TOL)) ** 2:
                                return i
        return None

    def add(self, i, p, r):
        k = self._level(r)
        cell = self.top / 2**k
        self.levels.setdefault(k, defaultdict(list))[tuple(math.floor(c / cell) for c in p)].append((i, tuple(p), r))


def build_block(key: str, block) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, velocities, radii) of one validated [[particles]] block, or a GenerateError
    when it cannot be placed as asked."""
    if block.kind == "list":
        pos = np.array(block.positions, dtype=np.float64)
        rad = np.broadcast_to(np.asarray(block.radius, dtype=np.float64), (len(pos),)).copy()
        check_list(key, block.positions, rad)
        vel = np.array(block.velocities, dtype=np.float64) if block.velocities else np.zeros_like(pos)
        return pos, vel, rad
    rng = np.random.default_rng(block.seed)
    spec = block.size if block.size is not None else block.radius
    if block.kind == "lattice":
        pos = lattice(key, block)
        if block.jitter > 0.0:
            pos += rng.uniform(-block.jitter * block.largest_radius, block.jitter * block.largest_radius, pos.shape)
        rad = sample_radii(spec, len(pos), rng)
    else:
        lo, hi = np.array(block.lower), np.array(block.upper)
        largest, half = block.largest_radius, float(np.min(hi - lo)) / 2
        if largest > half * (1.0 + TOL):
            where = "radius" if block.size is None else ("size.radii" if block.size.distribution == "discrete"
                                                         else "size.r_max")
            raise GenerateError(f"{key}.{where}", largest, f"must be <= half the smallest box extent {half:g}")
        if block.packing_fraction is not None:
            rad = _radii_for_volume(spec, block.packing_fraction * float(np.prod(hi - lo)), rng)
        else:
            rad = sample_radii(spec, block.count, rng)
        what = "packing_fraction" if block.packing_fraction is not None else "count"
        pos = random_fill(f"{key}.{what}", getattr(block, what), lo, hi, rad, rng)
    return pos, np.tile(np.array(block.velocity), (len(pos), 1)), rad


def check_list(key, positions, rad):
    """Given centres must not overlap (touching is fine)."""
    grid = SphereGrid(float(rad.max()))
    for j, (p, r) in enumerate(zip(positions, rad.tolist())):
        other = grid.find_overlap(p, r)
        if other is not None:
            raise GenerateError(f"{key}.positions[{j}]", list(p),
                                f"overlaps {key}.positions[{other}] {_vec(positions[other])}: centres "
                                "must be at least the sum of the radii apart")
        grid.add(j, p, r)


def lattice(key, block) -> np.ndarray:
    """Centres from lower + r*(1 + jitter), pitch centre_spacing, x fastest (r: the largest
    radius, so any radius of the block fits any site), before jitter."""
    r, s, j = block.largest_radius, block.centre_spacing, block.jitter
    lo, extent = np.array(block.lower), np.subtract(block.upper, block.lower)
    reach = 2.0 * r * (1.0 + j)  # what one particle, jittered both ways, occupies on an axis
    fits = [math.floor((e - reach) / s + TOL) + 1 if e >= reach * (1.0 - TOL) else 0 for e in extent]
    if isinstance(block.count, tuple):
        for a, n in enumerate(block.count):
            need = (n - 1) * s + reach
            if need > extent[a] * (1.0 + TOL):
                raise GenerateError(f"{key}.count", list(block.count),
                                    f"{n} particles along {'xyz'[a]} need (n-1)*spacing + 2*radius*(1+jitter) = "
                                    f"{need:g} > the box extent {extent[a]:g}; at most {fits[a]} fit")
        dims, n_total = block.count, math.prod(block.count)
    else:
        n_total = block.count
        if n_total > math.prod(fits):
            raise GenerateError(f"{key}.count", n_total,
                                f"only {math.prod(fits)} lattice sites ({fits[0]} x {fits[1]} x {fits[2]}) fit in the box")
        side = 1  # the smallest cube, clipped by the box, that holds count sites
        while math.prod(min(side, f) for f in fits) < n_total:
            side += 1
        dims = tuple(min(side, f) for f in fits)
    i = np.arange(n_total)
    ijk = np.stack([i % dims[0], (i // dims[0]) % dims[1], i // (dims[0] * dims[1])], axis=1)
    return lo + r * (1.0 + j) + ijk * s


def random_fill(key, value, lower, upper, rad, rng) -> np.ndarray:
    """Non-overlapping centres for spheres of radii `rad` inside the box [lower, upper]: RSA
    (largest first), then relaxation of the rest; a GenerateError on `key` = `value` when the
    packing cannot be reached. Centres are returned in the order of `rad`."""
    n = len(rad)
    box_volume = float(np.prod(upper - lower))
    phi = float(np.sum(4.0 / 3.0 * math.pi * rad**3)) / box_volume
    if phi >= 1.0:
        raise GenerateError(key, value, f"too dense: {n} spheres fill {phi:.3g} of the box volume (more than all of it); "
                            "lower the count or enlarge the box")
    lo = lower + rad[:, None]  # each centre's own box, so that its sphere stays inside
    span = (upper - rad[:, None]) - lo
    pos, placed = _rsa(lo, span, rad, rng)
    if placed.all():
        return pos
    rest = np.flatnonzero(~placed)
    pos[rest] = lo[rest] + span[rest] * rng.random((len(rest), 3))
    pos, left, worst, sweeps = _relax(pos, rad, lo, lo + span)
    if left:
        raise GenerateError(key, value, f"too dense: placed {int(placed.sum())} of {n} spheres at random, and after "
                            f"{sweeps} relaxation sweeps {left} pairs still overlap (by up to {worst:.2g} of the smaller "
                            f"radius) at packing fraction {phi:.3f} of the box; random fills reach about 0.6 "
                            "(monodisperse, large box): lower the count or enlarge the box")
    return pos


def _rsa(lo, span, rad, rng):
    """Random sequential addition, largest sphere first, in rounds of n candidates (uniform in
    each sphere's own box); stops when all are placed, after ATTEMPTS_PER_PARTICLE rounds, or
    after a round that placed fewer than RSA_STALL * n. Returns (centres, placed mask)."""
    n = len(rad)
    order = np.argsort(-rad, kind="stable").tolist()
    lo_l, span_l, rad_l = lo.tolist(), span.tolist(), rad.tolist()
    grid, pos, done = SphereGrid(float(rad.max())), np.zeros((n, 3)), 0
    for _ in range(ATTEMPTS_PER_PARTICLE):
        before = done
        for u in rng.random((n, 3)).tolist():
            k = order[done]
            lk, sk = lo_l[k], span_l[k]
            p = (lk[0] + sk[0] * u[0], lk[1] + sk[1] * u[1], lk[2] + sk[2] * u[2])
            if grid.find_overlap(p, rad_l[k]) is None:
                grid.add(k, p, rad_l[k])
                pos[k] = p
                done += 1
                if done == n:
                    return pos, np.ones(n, dtype=bool)
        if done - before < RSA_STALL * n:
            break
    placed = np.zeros(n, dtype=bool)
    placed[order[:done]] = True
    return pos, placed


def candidate_pairs(pos, rad, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (i < j) with |x_i - x_j| < r_i + r_j + reach. Vectorised cell lists by size
    (as SphereGrid: level k has cells of (2 r_max + reach) / 2^k and the spheres that fit one),
    each level queried by every level over the cells its partners can reach."""
    top = 2.0 * float(rad.max()) + reach
    level = np.maximum(np.floor(np.log2(top / (2.0 * rad + reach))), 0).astype(np.int64)  # any level is correct
    origin = pos.min(axis=0)
    groups = {k: np.flatnonzero(level == k) for k in np.unique(level).tolist()}
    found_i, found_j = [], []
    for b, members in groups.items():
        cell = top / 2**b
        spans = {a: math.ceil((rad[q].max() + rad[members].max() + reach) / cell) for a, q in groups.items()}
        shift = max(spans.values()) + 1  # keeps every neighbour index >= 0
        ijk = np.floor((pos - origin) / cell).astype(np.int64) + shift
        dims = ijk.max(axis=0) + shift + 1
        keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        order = members[np.argsort(keys[members], kind="stable")]
        sorted_keys = keys[order]
        for a, query in groups.items():
            m = spans[a]
            r = np.arange(-m, m + 1)
            off = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
            near = ((ijk[query, None, 0] + off[:, 0]) * dims[1] + ijk[query, None, 1] + off[:, 1]) * dims[2] \
                + ijk[query, None, 2] + off[:, 2]
            start = np.searchsorted(sorted_keys, near, side="left").ravel()
            count = np.searchsorted(sorted_keys, near, side="right").ravel() - start
            total = int(count.sum())
            i = np.repeat(np.repeat(query, len(off)), count)
            j = order[np.repeat(start, count) + np.arange(total) - np.repeat(np.cumsum(count) - count, count)]
            keep = i < j
            i, j = i[keep], j[keep]
            keep = np.sum((pos[j] - pos[i]) ** 2, axis=1) < (rad[i] + rad[j] + reach) ** 2
            found_i.append(i[keep])
            found_j.append(j[keep])
    return np.concatenate(found_i), np.concatenate(found_j)


def _relax(pos, rad, lo, hi):
    """Push overlapping pairs apart until none overlaps (Jacobi sweeps over a Verlet list whose
    skin is half the smallest radius, rebuilt when a centre moved a quarter radius). Returns
    (centres, pairs still overlapping, their worst overlap / smaller radius, sweeps)."""
    n = len(rad)
    skin = 0.5 * float(rad.min())
    vol = rad**3
    totals, sweeps = [], 0
    i = j = ref = None
    for sweeps in range(1, RELAX_SWEEPS + 1):
        if ref is None or np.max(np.sum((pos - ref) ** 2, axis=1)) > (0.5 * skin) ** 2:
            i, j = candidate_pairs(pos, rad, skin)
            ref = pos.copy()
            share_i = vol[j] / (vol[i] + vol[j])  # the smaller sphere moves more
        d = pos[j] - pos[i]
        dist = np.sqrt(np.sum(d * d, axis=1))
        contact = rad[i] + rad[j]
        over = dist < contact
        if not over.any():
            return pos, 0, 0.0, sweeps
        totals.append(float(np.sum(contact[over] - dist[over])))
        if len(totals) > RELAX_WINDOW and totals[-1] > 0.5 * totals[-1 - RELAX_WINDOW]:
            break
        ii, jj, dd, dist_o = i[over], j[over], d[over], dist[over]
        push = (contact[over] * (1.0 + RELAX_GAP) - dist_o) * RELAX_OVERSHOOT
        unit = np.where(dist_o[:, None] > 0.0, dd / np.maximum(dist_o, 1e-300)[:, None], [1.0, 0.0, 0.0])
        step = unit * push[:, None]
        move = np.zeros((n, 3))
        for a in range(3):
            move[:, a] -= np.bincount(ii, step[:, a] * share_i[over], minlength=n)
            move[:, a] += np.bincount(jj, step[:, a] * (1.0 - share_i[over]), minlength=n)
        pos = np.clip(pos + move, lo, hi)
    i, j = candidate_pairs(pos, rad, 0.0)
    gap = (rad[i] + rad[j]) - np.sqrt(np.sum((pos[j] - pos[i]) ** 2, axis=1))
    over = gap > 0.0
    worst = float(np.max(gap[over] / np.minimum(rad[i], rad[j])[over])) if over.any() else 0.0
    return pos, int(over.sum()), worst, sweeps
