"""The stability monitor's host side: thresholds, and errors that say what, where and what to do.

The device kernels reduce three numbers per step (integrate.py): the Courant number
max |v| dt / d, the largest overlap as a fraction of the smaller radius, and a count of
non-finite values. This module judges them and, when a run must stop, finds the particle
responsible from a gathered snapshot.
"""

from __future__ import annotations

import numpy as np

from .integrate import COURANT, NONFINITE, OVERLAP, SLOTS_NEEDED


class StabilityError(RuntimeError):
    """The run became unstable or left the method's validity; the message says how to fix it."""


def _fastest(snap: dict):
    speed = np.linalg.norm(snap["velocity"], axis=1)
    k = int(np.nanargmax(np.where(np.isfinite(speed), speed, np.inf)))
    return int(snap["id"][k]), float(speed[k])


def check(values: np.ndarray, step: int, model, snapshot, courant_limit: float | None) -> None:
    """Raise StabilityError if this step's monitor values break a limit.

    `snapshot` is a callable returning gathered particles, used only to name the culprit.
    courant_limit None means Courant violations are tolerated here (handled by the exchange).
    """
    dt = model.dt
    if values[NONFINITE] > 0:
        snap = snapshot()
        bad = ~(np.isfinite(snap["position"]).all(axis=1) & np.isfinite(snap["velocity"]).all(axis=1))
        ids = snap["id"][bad][:5].tolist()
        raise StabilityError(
            f"step {step}: non-finite position or velocity for {int(values[NONFINITE])} particle(s) "
            f"(ids {ids}). The time step dt = {dt:.3g} s is probably too large: lower simulation.dt "
            "or simulation.dt_fraction."
        )
    if values[SLOTS_NEEDED] > model.slots:
        raise StabilityError(
            f"step {step}: a particle had {int(values[SLOTS_NEEDED])} contacts but keeps tangential history for "
            f"material.contact_slots = {model.slots}; the history of the extra contacts would be lost. "
            f"Raise material.contact_slots to at least {int(values[SLOTS_NEEDED])}."
        )
    if values[OVERLAP] > model.max_overlap:
        raise StabilityError(
            f"step {step}: an overlap reached {values[OVERLAP]:.3g} of a particle radius "
            f"(limit simulation.max_overlap = {model.max_overlap:g}). Contacts are too soft for the "
            f"loads or dt = {dt:.3g} s is too large: raise the stiffness / Young's modulus, lower "
            "simulation.dt_fraction, or raise simulation.max_overlap."
        )
    if courant_limit is not None and values[COURANT] >= courant_limit:
        pid, speed = _fastest(snapshot())
        raise StabilityError(
            f"step {step}: particle {pid} moves {speed * dt / model.grid.voxel:.3g} voxels per step "
            f"(|v| = {speed:.3g} m/s, dt = {dt:.3g} s, voxel d = {model.grid.voxel:.3g} m); the limit "
            f"is {courant_limit:g}. Lower dt, or set devices.strict_courant = false to let the "
            "exchange fall back to prefix-sum selection on such steps."
        )
