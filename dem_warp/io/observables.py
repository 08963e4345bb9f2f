"""Per-frame observables computed on the host with NumPy from a gathered frame.

kinetic_energy is translational + rotational (solid spheres: m = rho 4/3 pi r^3, I = 2/5 m r^2).
contact_count, max_overlap and max_overlap_ratio count particle pairs with
|x_i - x_j| < r_i + r_j (found with a vectorised cell hash whose cell is the largest diameter, so
every contact lies in one of the 27 cells around a particle) and particle-wall contacts with the
geometry of contact.py's wall branch: the centre in front of the plane closer than r
(0 < h < r), then the nearest point q of the bounded plane with 0 < |x - q| < r. All are
samples at the frame; the engine's monitor gives the maximum between frames
(Simulation.take_peaks).
"""

from __future__ import annotations

import math

import numpy as np

def kinetic_energy(frame: dict, density) -> float:
    """Translational + rotational kinetic energy [J] of a gathered frame (float64 sums); density
    is one number, or one per material (indexed by the frame's "material")."""
    r = frame["radius"].astype(np.float64)
    rho = np.asarray(density, np.float64)
    m = (rho[frame["material"]] if rho.ndim else rho) * 4.0 / 3.0 * math.pi * r**3
    v = frame["velocity"].astype(np.float64)
    energy = 0.5 * np.sum(m * np.einsum("ij,ij->i", v, v))
    if "angular_velocity" in frame:
        w = frame["angular_velocity"].astype(np.float64)
        energy += 0.5 * np.sum(0.4 * m * r**2 * np.einsum("ij,ij->i", w, w))
    return float(energy)


def contact_pairs(position: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, overlap) of every overlapping pair i < j; overlap = r_i + r_j - |x_i - x_j| > 0."""
    x = np.asarray(position, np.float64)
    r = np.asarray(radius, np.float64)
    n = len(r)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if n < 2:
        return empty
    cell = 2.0 * float(r.max())
    ijk = np.floor((x - x.min(axis=0)) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 3  # one empty layer each side, so neighbour offsets never wrap
    ijk += 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    ii, jj = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                nkey = key + (dx * dims[1] + dy) * dims[2] + dz
                start = np.searchsorted(sorted_key, nkey, side="left")
                count = np.searchsorted(sorted_key, nkey, side="right") - start
                if not count.any():
                    continue
                i = np.repeat(np.arange(n), count)
                # position inside each particle's run of candidates: 0 .. count-1
                within = np.arange(len(i)) - np.repeat(np.cumsum(count) - count, count)
                j = order[np.repeat(start, count) + within]
                keep = i < j  # each unordered pair once (the 27 offsets visit it from both sides)
                ii.append(i[keep])
                jj.append(j[keep])
    i = np.concatenate(ii)
    j = np.concatenate(jj)
    d = np.linalg.norm(x[i] - x[j], axis=1)
    overlap = r[i] + r[j] - d
    hit = overlap > 0.0
    return i[hit], j[hit], overlap[hit]


def wall_contacts(position: np.ndarray, radius: np.ndarray, walls=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(particle, wall, overlap) of every particle-wall contact; overlap = r - |x - q| > 0.

    walls: model.Wall-like objects (absolute point, unit normal, bounds lo, hi), e.g. Model.walls."""
    walls = tuple(walls or ())
    if not walls:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    x = np.asarray(position, np.float64)[:, None, :]  # (N, 1, 3) against (W, 3)
    r = np.asarray(radius, np.float64)[:, None]
    point, normal, lo, hi = (np.array([getattr(w, k) for w in walls], np.float64)
                             for k in ("point", "normal", "lo", "hi"))
    h = np.einsum("nwk,wk->nw", x - point, normal)
    q = np.minimum(np.maximum(x - normal * h[..., None], lo), hi)  # nearest point of the bounded plane
    dist = np.linalg.norm(x - q, axis=-1)
    hit = (h > 0.0) & (h < r) & (dist > 0.0) & (dist < r)
    i, w = np.nonzero(hit)
    return i, w, (r - dist)[i, w]


def contacts(position: np.ndarray, radius: np.ndarray, walls=()) -> tuple[int, float, float]:
    """(contact_count, max_overlap [m], max overlap / smaller radius) over particle pairs and
    particle-wall contacts (a wall's radius is taken as infinite); 0 without contacts."""
    r = np.asarray(radius, np.float64)
    i, j, overlap = contact_pairs(position, radius)
    k, _, wall_overlap = wall_contacts(position, radius, walls)
    overlaps = np.concatenate([overlap, wall_overlap])
    if len(overlaps) == 0:
        return 0, 0.0, 0.0
    ratios = np.concatenate([overlap / np.minimum(r[i], r[j]), wall_overlap / r[k]])
    return int(len(overlaps)), float(overlaps.max()), float(ratios.max())


def frame_observables(frame: dict, density: float, walls=()) -> dict:
    count, overlap, ratio = contacts(frame["position"], frame["radius"], walls)
    v = np.asarray(frame["velocity"], np.float64)
    return {
        "kinetic_energy": kinetic_energy(frame, density),
        "max_speed": float(np.sqrt(np.einsum("ij,ij->i", v, v).max())) if len(v) else 0.0,
        "contact_count": count,
        "max_overlap": overlap,
        "max_overlap_ratio": ratio,
    }
