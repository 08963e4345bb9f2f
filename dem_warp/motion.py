"""Prescribed rigid motion of a wall: where it is and how fast its surface moves at time t.

A motion (a mesh entry's velocity, axis / point / angular_velocity / ramp, amplitude / frequency)
moves a rest point p0 to
    p(t) = R(theta(t)) (p0 - c) + c + s(t),   s(t) = u t + A sin(2 pi f t),
a rotation about the axis through c by theta(t), then a translation at constant velocity u and a
sinusoidal vibration of amplitude vector A. The spin ramps linearly from 0 to w over `ramp`:
theta = w t^2 / (2 ramp) before, w (t - ramp / 2) after. The surface velocity at a point q on the
moved wall is s'(t) + w(t) axis x (q - c - s(t)).

Everything is a function of the simulation time t = step * dt, evaluated in float64 on the host
when a step starts (a restart at step k puts the wall exactly where the uninterrupted run had it).
"""

from __future__ import annotations

import math

import numpy as np

from .mesh import rotation_matrix


def translation(velocity, amplitude, frequency, t: float) -> tuple:
    """(s(t), s'(t)) of the translation u t + A sin(2 pi f t), float64: one wall (vectors) or
    many (velocity, amplitude (n, 3), frequency (n,)). Planes (walls.py) and meshes share it."""
    velocity, amplitude = np.asarray(velocity, np.float64), np.asarray(amplitude, np.float64)
    phase = 2.0 * math.pi * np.asarray(frequency, np.float64) * t
    shift = velocity * t + amplitude * np.sin(phase)[..., None]
    speed = velocity + amplitude * (2.0 * math.pi * np.asarray(frequency, np.float64) * np.cos(phase))[..., None]
    return shift, speed


def spin(spec, t: float) -> tuple:
    """(angle theta [rad], angular speed [rad/s]) of the rotation at time t."""
    w, ramp = spec.angular_velocity, spec.ramp
    if ramp > 0.0 and t < ramp:
        return 0.5 * w * t * t / ramp, w * t / ramp
    return w * (t - 0.5 * ramp), w


def pose(spec, t: float, centre) -> dict:
    """The wall's placement at t (float64): rotation R, the moved axis point c + s(t) ("centre"),
    the angular velocity vector ("omega") and the translation velocity s'(t) ("velocity")."""
    axis = np.asarray(spec.axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    theta, speed = spin(spec, t)
    shift, velocity = translation(spec.velocity, spec.amplitude, spec.frequency, t)
    return {"rotation": rotation_matrix(axis * math.degrees(theta)), "centre": np.asarray(centre, np.float64) + shift,
            "omega": axis * speed, "velocity": velocity, "shift": shift}


def vertices_at(mesh_set, t: float) -> np.ndarray:
    """Every vertex of a MeshSet at time t, absolute float64 (what the output shows; the devices
    move their float32 local copies by the same poses)."""
    out = mesh_set.vertices.copy()
    for m, spec in enumerate(mesh_set.specs):
        if spec.moves:
            sel = mesh_set.vertex_mesh == m
            p = pose(spec, t, mesh_set.points[m])
            out[sel] = (mesh_set.vertices[sel] - mesh_set.points[m]) @ p["rotation"].T + p["centre"]
    return out
