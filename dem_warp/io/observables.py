"""Per-frame observables computed on the host with NumPy from a gathered frame.

kinetic_energy is translational + rotational (solid spheres: m = rho 4/3 pi r^3, I = 2/5 m r^2).
contact_count and max_overlap count particle-particle contacts only (wall contacts are not
included): pairs with |x_i - x_j| < r_i + r_j, found with a vectorised cell hash whose cell is
the largest diameter, so every contact lies in one of the 27 cells around a particle.
"""

from __future__ import annotations

import math

import numpy as np

def kinetic_energy(frame: dict, density: float) -> float:
    """Translational + rotational kinetic energy [J] of a gathered frame (float64 sums)."""
    r = frame["radius"].astype(np.float64)
    m = density * 4.0 / 3.0 * math.pi * r**3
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


def contacts(position: np.ndarray, radius: np.ndarray) -> tuple[int, float, float]:
    """(contact_count, max_overlap [m], max_overlap / min(r_i, r_j)) over particle pairs; 0 without contacts."""
    i, j, overlap = contact_pairs(position, radius)
    if len(overlap) == 0:
        return 0, 0.0, 0.0
    r = np.asarray(radius, np.float64)
    ratio = overlap / np.minimum(r[i], r[j])
    return int(len(overlap)), float(overlap.max()), float(ratio.max())


def frame_observables(frame: dict, density: float) -> dict:
    count, overlap, ratio = contacts(frame["position"], frame["radius"])
    return {
        "kinetic_energy": kinetic_energy(frame, density),
        "contact_count": count,
        "max_overlap": overlap,
        "max_overlap_ratio": ratio,
    }
