"""Time integration and the stability monitor.

Symplectic (semi-implicit) Euler: v += (F/m + g) dt, then x += v dt, and the same for spin
with I = 2/5 m r^2. For forces that depend on position only this is the leapfrog / velocity-
Verlet scheme with v read at half steps: second order in position, symplectic (bounded energy
error, no drift), and it needs one force evaluation and no stored force between steps, so a
migrating particle carries only (x, v, omega, id, r).

The kernel also feeds the monitor, each number reduced on the device: the Courant number
max |v| dt / d that the exchange relies on, a count of non-finite values, and, per face of the
domain box, an owned particle whose centre is now outside it (its id + 1; ids are exact in
float32 up to 2^24). The contact kernel fills the overlap and wall slots.
"""

from __future__ import annotations

import functools

import warp as wp

from .contact import minimum_image_of, sphere_mass

#: monitor slots, one float32 array per device (every slot is combined by max, across devices
#: and ranks too, except NONFINITE, a count; an id slot holds id + 1, 0 meaning none)
COURANT, OVERLAP, NONFINITE, SLOTS_NEEDED = 0, 1, 2, 3
WALL_STEP, WALL_STEP_ID = 4, 5  # a particle moving too far per step next to a wall (contact.py):
#   |v| dt / r, and its id + 1
CROSSED, CROSSED_WALL, CROSSED_STEP = 6, 7, 8  # a centre that crossed a wall plane (contact.py):
#   its id + 1, the wall's index + 1, and how far it moved in that step (|v| dt / r)
EXIT = 9  # EXIT + f: an owned particle whose centre left the domain through face f (FACES[f])
FACES = ("x-", "x+", "y-", "y+", "z-", "z+")
#: contact candidates (neighbour.py): the largest displacement of an owned centre since the list
#: was built (m), an outlet removal this step (1), and the row length a list build needed when
#: its rows were too short; the first two decide the next rebuild (zeroed at each list build)
DISPLACEMENT, REMOVED, LIST_NEEDED = EXIT + len(FACES), EXIT + len(FACES) + 1, EXIT + len(FACES) + 2
MESH_SLOTS_NEEDED = LIST_NEEDED + 1  # mesh_contact.py: the most mesh contacts of one particle past its slots
MONITOR_SIZE = MESH_SLOTS_NEEDED + 1


@wp.func
def note_exit(xi: wp.vec3, box_lo: wp.vec3, box_hi: wp.vec3, pid: wp.array[wp.int32], i: int,
              monitor: wp.array[wp.float32]):
    """Record id + 1 of particle i in the EXIT slot of every face of the domain box that xi is
    past (the id is read only then: inside the box this costs six comparisons)."""
    for a in range(3):
        if xi[a] < box_lo[a]:
            wp.atomic_max(monitor, EXIT + 2 * a, float(pid[i]) + 1.0)
        if xi[a] > box_hi[a]:
            wp.atomic_max(monitor, EXIT + 2 * a + 1, float(pid[i]) + 1.0)


@wp.func
def wrap_coordinate(x: float, lower: float, length: float):
    """A coordinate of a periodic axis moved back into [lower, lower + length) (one step moves
    a particle less than a voxel, so one shift suffices)."""
    if x < lower:
        return x + length
    if x >= lower + length:
        return x - length
    return x


@functools.cache
def mass_func(materials: bool):
    """mass(i, r, material, densities, density): entry i's mass, from its material's density with
    several materials (model.tables), else from the scene's."""

    @wp.func
    def mass(i: int, r: float, material: wp.array[wp.int32], densities: wp.array[wp.float32], density: float):
        m = float(0.0)
        if wp.static(materials):
            m = sphere_mass(r, densities[material[i]])
        if wp.static(not materials):
            m = sphere_mass(r, density)
        return m

    return mass


@functools.cache
def advance_func(rotation: bool, periodic: tuple = (), listed: bool = False):
    """advance(i, x, v, omega, f, torque, m, r, ...): entry i moved one step from (x, v, omega) under
    (f, torque), written to (x_out, v_out, omega_out) at i, and the monitor fed. One function for the
    integrate kernel and for the force launches that integrate their own rows (contact.py,
    half_list.py: the sum is in registers there, so the step reads and writes each row once).
    periodic: the axes ("x", "y", "z") whose coordinates are wrapped into the box after the move (the
    exit check's box is unbounded on them: device.py).
    listed: contact candidates (neighbour.py): the largest |x - x_build| (minimum image on the
    wrapped axes, so a wrap is no displacement) goes to the DISPLACEMENT slot."""
    wrap_x = "x" in periodic
    wrap_y = "y" in periodic
    wrap_z = "z" in periodic
    image = minimum_image_of(periodic)

    @wp.func
    def advance(i: int, x_old: wp.vec3, v_old: wp.vec3, w_old: wp.vec3, fi: wp.vec3, ti: wp.vec3, m: float, r: float,
                pid: wp.array[wp.int32], gravity: wp.vec3, dt: float, dt_over_voxel: float, box_lo: wp.vec3,
                box_hi: wp.vec3, wrap_lo: wp.vec3, period: wp.vec3, x_build: wp.array[wp.vec3],
                x_out: wp.array[wp.vec3], v_out: wp.array[wp.vec3], omega_out: wp.array[wp.vec3],
                monitor: wp.array[wp.float32]):
        vi = v_old + (fi / m + gravity) * dt
        xi = x_old + vi * dt
        if wp.static(wrap_x):
            xi = wp.vec3(wrap_coordinate(xi[0], wrap_lo[0], period[0]), xi[1], xi[2])
        if wp.static(wrap_y):
            xi = wp.vec3(xi[0], wrap_coordinate(xi[1], wrap_lo[1], period[1]), xi[2])
        if wp.static(wrap_z):
            xi = wp.vec3(xi[0], xi[1], wrap_coordinate(xi[2], wrap_lo[2], period[2]))
        v_out[i] = vi
        x_out[i] = xi
        finite = wp.isfinite(xi) and wp.isfinite(vi)
        if wp.static(rotation):
            wi = w_old + ti * (dt / (0.4 * m * r * r))
            omega_out[i] = wi
            finite = finite and wp.isfinite(wi)
        courant = wp.length(vi) * dt_over_voxel
        if courant > monitor[COURANT]:  # read before the atomic: almost no particle needs one
            wp.atomic_max(monitor, COURANT, courant)
        if wp.static(listed):
            moved = wp.length(image(xi - x_build[i], period))
            if moved > monitor[DISPLACEMENT]:
                wp.atomic_max(monitor, DISPLACEMENT, moved)
        note_exit(xi, box_lo, box_hi, pid, i, monitor)
        if not finite:
            wp.atomic_add(monitor, NONFINITE, 1.0)

    return advance


@functools.cache
def integrate_kernel(rotation: bool, materials: bool = False, periodic: tuple = (), listed: bool = False):
    """The step's move as a launch of its own (advance_func), where the force launch does not
    integrate (the every-step grid, mesh walls). materials: several materials, the mass from the
    density of each particle's material."""
    advance = advance_func(rotation, periodic, listed)
    mass = mass_func(materials)

    @wp.kernel(enable_backward=False, module="unique")
    def integrate_symplectic(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        pid: wp.array[wp.int32],
        bounds: wp.array[wp.int32],
        gravity: wp.vec3,
        dt: float,
        density: float,
        material: wp.array[wp.int32],
        densities: wp.array[wp.float32],
        dt_over_voxel: float,
        box_lo: wp.vec3,
        box_hi: wp.vec3,
        wrap_lo: wp.vec3,
        period: wp.vec3,
        x_build: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
    ):
        i = wp.tid()
        if i < bounds[0] or i >= bounds[1]:
            return
        r = radius[i]
        m = mass(i, r, material, densities, density)
        wi = wp.vec3()
        ti = wp.vec3()
        if wp.static(rotation):
            wi = omega[i]
            ti = torque[i]
        advance(i, x[i], v[i], wi, f[i], ti, m, r, pid, gravity, dt, dt_over_voxel, box_lo, box_hi, wrap_lo, period,
                x_build, x, v, omega, monitor)

    return integrate_symplectic
