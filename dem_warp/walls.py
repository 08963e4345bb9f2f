"""Moving wall planes and wall loads.

Motion: a plane's prescribed motion is a function of the simulation time only,
x(t) = x0 + velocity t + A sin(2 pi f t) (motion.translation), so a restart at step n puts it exactly where the
uninterrupted run had it (restart stays bitwise), and every device places it identically
(K devices == 1 device). `place_walls` evaluates it on the device, in float64, before each
step's forces: no host round trip, no per-step copy. The plane keeps its orientation; its
bounds move with it; its surface velocity velocity + 2 pi f A cos(2 pi f t) enters each
contact's relative velocity (contact.py: the kernels' `wall_velocity` argument, zeros for a still wall).

Loads: on a step whose loads are wanted, the contact kernel's `loads` variant writes every owned
particle's force on every wall, and its torque about the wall's load point, to one row per wall;
`sum_loads` reduces each row's owned range (a reduction of fixed order: the same on every run) and
Simulation adds the devices in index order in float64. The trajectory is untouched, so K devices
still equal one device bitwise; the loads themselves agree to float32 summation round-off.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .motion import translation

TWO_PI = 6.283185307179586


@wp.kernel(enable_backward=False)
def place_walls(
    t: wp.float64,
    rest_point: wp.array[wp.vec3],
    rest_lo: wp.array[wp.vec3],
    rest_hi: wp.array[wp.vec3],
    velocity: wp.array[wp.vec3d],
    amplitude: wp.array[wp.vec3d],
    frequency: wp.array[wp.float64],
    point: wp.array[wp.vec3],
    lo: wp.array[wp.vec3],
    hi: wp.array[wp.vec3],
    surface_velocity: wp.array[wp.vec3],
):
    w = wp.tid()
    phase = wp.float64(TWO_PI) * frequency[w] * t
    offset = velocity[w] * t + amplitude[w] * wp.sin(phase)
    speed = velocity[w] + amplitude[w] * (wp.float64(TWO_PI) * frequency[w] * wp.cos(phase))
    shift = wp.vec3(wp.float32(offset[0]), wp.float32(offset[1]), wp.float32(offset[2]))
    point[w] = rest_point[w] + shift
    lo[w] = rest_lo[w] + shift
    hi[w] = rest_hi[w] + shift
    surface_velocity[w] = wp.vec3(wp.float32(speed[0]), wp.float32(speed[1]), wp.float32(speed[2]))


class WallMotion:
    """One device's moving walls: the rest planes and the motion, placed each step into the wall
    arrays the contact kernel reads."""

    def __init__(self, model, rest: list, device):
        motion = model.wall_motion()
        self.rest = rest  # point, normal, lo, hi at t = 0 (Device.walls keeps the placed copies)
        self.velocity = wp.array(motion["velocity"], dtype=wp.vec3d, device=device)
        self.amplitude = wp.array(motion["amplitude"], dtype=wp.vec3d, device=device)
        self.frequency = wp.array(motion["frequency"], dtype=wp.float64, device=device)
        self.surface_velocity = wp.zeros(len(model.walls), dtype=wp.vec3, device=device)

    def place(self, t: float, walls: list):
        """Move `walls` (point, normal, lo, hi) to time t."""
        point, _, lo, hi = walls
        wp.launch(place_walls, dim=len(self.frequency),
                  inputs=[wp.float64(t), self.rest[0], self.rest[2], self.rest[3], self.velocity, self.amplitude,
                          self.frequency],
                  outputs=[point, lo, hi, self.surface_velocity])


def wall_displacement(motion: dict, t0: float, t1: float) -> float:
    """The largest distance any wall moved between times t0 and t1 (Model.wall_motion, float64):
    with contact candidates a rebuild is due when it exceeds skin / 2, like a particle's."""
    moved = [translation(motion["velocity"], motion["amplitude"], motion["frequency"], t)[0] for t in (t0, t1)]
    return float(np.max(np.linalg.norm(moved[1] - moved[0], axis=1), initial=0.0))


def sum_loads(load_force, load_torque, stride: int, n_walls: int, begin: int, end: int) -> np.ndarray:
    """(n_walls, 2, 3) float64: the force and torque rows' sums over the owned range [begin, end)."""
    out = np.zeros((n_walls, 2, 3), np.float64)
    if end > begin:
        for w in range(n_walls):
            for k, rows in enumerate((load_force, load_torque)):
                out[w, k] = np.asarray(wp.utils.array_sum(rows[w * stride + begin: w * stride + end]), np.float64)
    return out
