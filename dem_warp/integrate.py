"""Time integration and the stability monitor.

Symplectic (semi-implicit) Euler: v += (F/m + g) dt, then x += v dt, and the same for spin
with I = 2/5 m r^2. For forces that depend on position only this is the leapfrog / velocity-
Verlet scheme with v read at half steps: second order in position, symplectic (bounded energy
error, no drift), and it needs one force evaluation and no stored force between steps, so a
migrating particle carries only (x, v, omega, id, r).

The kernel also feeds the monitor: the Courant number max |v| dt / d that the exchange relies
on, and a count of non-finite values, each reduced on the device.
"""

from __future__ import annotations

import functools

import warp as wp

from .contact import sphere_mass

#: monitor slots, one float32 array per device
COURANT, OVERLAP, NONFINITE, SLOTS_NEEDED = 0, 1, 2, 3
MONITOR_SIZE = 4


@functools.cache
def integrate_kernel(rotation: bool):
    @wp.kernel(enable_backward=False, module="unique")
    def integrate_symplectic(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        bounds: wp.array[wp.int32],
        gravity: wp.vec3,
        dt: float,
        density: float,
        dt_over_voxel: float,
        monitor: wp.array[wp.float32],
    ):
        i = wp.tid()
        if i < bounds[0] or i >= bounds[1]:
            return
        r = radius[i]
        m = sphere_mass(r, density)
        vi = v[i] + (f[i] / m + gravity) * dt
        xi = x[i] + vi * dt
        v[i] = vi
        x[i] = xi
        finite = wp.isfinite(xi) and wp.isfinite(vi)
        if wp.static(rotation):
            wi = omega[i] + torque[i] * (dt / (0.4 * m * r * r))
            omega[i] = wi
            finite = finite and wp.isfinite(wi)
        courant = wp.length(vi) * dt_over_voxel
        if courant > monitor[COURANT]:
            wp.atomic_max(monitor, COURANT, courant)
        if not finite:
            wp.atomic_add(monitor, NONFINITE, 1.0)

    return integrate_symplectic
