"""Outlets on the device: remove the owned particles whose centre is in an outlet region.

Run right after integration, on the particles this device just integrated (its owned run), so
every particle is judged exactly once, by its owner, on the step it arrives. A removed entry
gets id -1: the exchange may still carry it as a ghost, but the next grid build gives any
entry with a negative id the dead key (grid.compute_cell_keys) and the sort compacts it away,
on every device that holds a copy. Per outlet the kernel adds (count, sum of mix(id), mass
in fixed point) to `tallies`: integer sums, so the totals do not depend on thread order and
the census (census.py) can take the removed ids out of the expected checksum exactly.

Regions are boxes (open bounds; a domain face outlet is the half-space past that face, a box
unbounded elsewhere) and axis-aligned cylinders, all in the devices' float32 frame.
"""

from __future__ import annotations

import math

import numpy as np

from ._warp import wp  # Warp with dem_warp's settings, before the first kernel is defined
from .census import mix_id
from .integrate import REMOVED

BOX, CYLINDER = 0, 1
COUNT, CHECKSUM, MASS = 0, 1, 2
TALLY = 3  # uint64 slots per outlet
MASS_BITS = 40  # r^3 / r_max^3 in units of 2^-40: exact integer sums, 1e6 spheres of r_max in 2^60
MASS_SCALE = float(2**MASS_BITS)
UNBOUNDED = 1e30


@wp.func
def in_region(x: wp.vec3, kind: int, lo: wp.vec3, hi: wp.vec3, axis: int, radius: float) -> bool:
    """Box: lo < x < hi. Cylinder: centre lo, |x_axis - lo_axis| < hi[0] (half height), distance
    from the axis < radius."""
    if kind == BOX:
        return x[0] > lo[0] and x[0] < hi[0] and x[1] > lo[1] and x[1] < hi[1] and x[2] > lo[2] and x[2] < hi[2]
    d = x - lo
    along = d[axis]
    return wp.abs(along) < hi[0] and wp.length_sq(d) - along * along < radius * radius


@wp.kernel(enable_backward=False)
def remove_in_outlets(
    x: wp.array[wp.vec3],
    pid: wp.array[wp.int32],
    radius: wp.array[wp.float32],
    bounds: wp.array[wp.int32],
    kind: wp.array[wp.int32],
    lo: wp.array[wp.vec3],
    hi: wp.array[wp.vec3],
    axis: wp.array[wp.int32],
    cyl_radius: wp.array[wp.float32],
    mass_scale: wp.array[wp.float32],
    inv_radius_max: float,
    material: wp.array[wp.int32],
    tallies: wp.array[wp.uint64],
    monitor: wp.array[wp.float32],
):
    i = wp.tid()
    if i < bounds[0] or i >= bounds[1] or pid[i] < 0:
        return
    xi = x[i]
    for k in range(kind.shape[0]):
        if in_region(xi, kind[k], lo[k], hi[k], axis[k], cyl_radius[k]):
            s = wp.float64(radius[i] * inv_radius_max)
            s3 = s * s * s
            if mass_scale.shape[0] > 1:  # several materials: density / the largest density (<= 1)
                s3 = s3 * wp.float64(mass_scale[material[i]])
            wp.atomic_add(tallies, TALLY * k + COUNT, wp.uint64(1))
            wp.atomic_add(tallies, TALLY * k + CHECKSUM, mix_id(pid[i]))
            wp.atomic_add(tallies, TALLY * k + MASS, wp.uint64(s3 * wp.float64(MASS_SCALE) + wp.float64(0.5)))
            pid[i] = -1
            monitor[REMOVED] = 1.0  # the particle set changed: contact candidates are rebuilt
            return


class OutletArrays:
    """The outlets of a scene as kernel inputs in the devices' frame (built once per Simulation)."""

    def __init__(self, outlets, model):
        self.names = tuple(o.name for o in outlets)
        self.faces = tuple(o.face for o in outlets if o.kind == "face")
        lower, upper = (np.asarray(c, np.float64) for c in model.box)
        origin = np.asarray(model.origin, np.float64)
        rows = []
        for reg in outlets:
            if reg.kind == "face":
                a, upper_face = "xyz".index(reg.face[0]), reg.face[1] == "+"
                lo, hi = np.full(3, -UNBOUNDED), np.full(3, UNBOUNDED)
                if upper_face:
                    lo[a] = float(np.float32(upper[a] - origin[a]))
                else:
                    hi[a] = float(np.float32(lower[a] - origin[a]))
                rows.append((BOX, lo, hi, 0, 0.0))
            elif reg.kind == "box":
                rows.append((BOX, np.asarray(reg.lower) - origin, np.asarray(reg.upper) - origin, 0, 0.0))
            else:
                centre = np.asarray(reg.center) - origin
                rows.append((CYLINDER, centre, np.array([0.5 * reg.height, 0.0, 0.0]), "xyz".index(reg.axis),
                             reg.cylinder_radius))
        self.host = {
            "kind": np.array([r[0] for r in rows], np.int32),
            "lo": np.array([r[1] for r in rows], np.float32).reshape(-1, 3),
            "hi": np.array([r[2] for r in rows], np.float32).reshape(-1, 3),
            "axis": np.array([r[3] for r in rows], np.int32),
            "cyl_radius": np.array([r[4] for r in rows], np.float32),
        }
        self.radius_max = float(np.float32(model.radius_max))
        self.density = float(max(model.densities))  # a MASS tally counts r^3 rho / (r_max^3 rho_max)
        self.host["mass_scale"] = np.array(model.densities, np.float64) / self.density

    def __len__(self):
        return len(self.names)

    def to_device(self, device) -> list:
        """The kernel's region arrays on `device`."""
        h = self.host
        return [wp.array(h["kind"], dtype=wp.int32, device=device), wp.array(h["lo"], dtype=wp.vec3, device=device),
                wp.array(h["hi"], dtype=wp.vec3, device=device), wp.array(h["axis"], dtype=wp.int32, device=device),
                wp.array(h["cyl_radius"], dtype=wp.float32, device=device),
                wp.array(h["mass_scale"].astype(np.float32), dtype=wp.float32, device=device)]

    def mass(self, fixed: int) -> float:
        """Mass [kg] of a MASS tally."""
        volume = 4.0 / 3.0 * math.pi * self.radius_max ** 3
        return self.density * volume * float(fixed) / MASS_SCALE


def empty_tallies(n_outlets: int) -> np.ndarray:
    return np.zeros(TALLY * n_outlets, np.uint64)


def combine_tallies(parts: list) -> np.ndarray:
    """Sum per-device tallies (uint64, wrapping like the device's)."""
    out = np.zeros_like(parts[0]) if parts else np.zeros(0, np.uint64)
    with np.errstate(over="ignore"):
        for p in parts:
            out = out + np.asarray(p, np.uint64)
    return out
