"""The stability monitor's host side: thresholds, and errors that say what, where and what to do.

The device kernels reduce, per step (slots in integrate.py): the Courant number max |v| dt / d,
the largest overlap as a fraction of the smaller radius, a count of non-finite values, a
particle moving more than contact.WALL_STEP_LIMIT of its radius per step next to a wall, a
particle whose centre crossed a wall plane (contact.py), and per face of the domain box a
particle whose centre left it. This module judges them and, when a run must stop, names the
particle responsible (from the slots or a gathered snapshot) and what to change.
"""

from __future__ import annotations

import numpy as np

from .contact import WALL_REACH_STEPS, WALL_STEP_LIMIT
from .integrate import (COURANT, CROSSED, CROSSED_STEP, CROSSED_WALL, EXIT, FACES, NONFINITE, OVERLAP, SLOTS_NEEDED,
                        WALL_STEP, WALL_STEP_ID)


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
    if values[CROSSED] > 0:
        _crossed(values, step, model)
    for f, face in enumerate(FACES):
        if values[EXIT + f] > 0:
            _left_domain(int(values[EXIT + f]) - 1, face, step, model, snapshot())
    if values[SLOTS_NEEDED] > model.slots:
        raise StabilityError(
            f"step {step}: a particle had {int(values[SLOTS_NEEDED])} contacts but keeps tangential history for "
            f"material.contact_slots = {model.slots}; the history of the extra contacts would be lost. "
            f"Raise material.contact_slots to at least {int(values[SLOTS_NEEDED])}."
        )
    if courant_limit is not None and values[COURANT] >= courant_limit:
        pid, speed = _fastest(snapshot())
        raise StabilityError(
            f"step {step}: particle {pid} moves {speed * dt / model.grid.voxel:.3g} voxels per step "
            f"(|v| = {speed:.3g} m/s, dt = {dt:.3g} s, voxel {model.grid.voxel:.3g} m); the limit "
            f"is {courant_limit:g}. Lower dt, or set devices.strict_courant = false to let the "
            "exchange fall back to prefix-sum selection on such steps."
        )
    if values[WALL_STEP] > 0:
        _too_fast_for_walls(int(values[WALL_STEP_ID]) - 1, float(values[WALL_STEP]), step, model, snapshot())
    if values[OVERLAP] > model.max_overlap:
        raise StabilityError(
            f"step {step}: an overlap reached {values[OVERLAP]:.3g} of a particle radius "
            f"(limit simulation.max_overlap = {model.max_overlap:g}). Contacts are too soft for the "
            f"loads or dt = {dt:.3g} s is too large: raise the stiffness / Young's modulus, lower "
            "simulation.dt_fraction, or raise simulation.max_overlap."
        )


def _wall_name(model, w: int) -> str:
    faces = len(model.faces)
    return f"domain.walls {model.faces[w]!r}" if w < faces else f"domain.planes[{w - faces}]"


def _lower_dt(model, step_over_radius: float) -> str:
    """What to change when a particle moved too far in a step (step_over_radius = |v| dt / r)."""
    if step_over_radius > WALL_STEP_LIMIT:
        target = model.dt * WALL_STEP_LIMIT / step_over_radius
        return (f"Lower simulation.dt (or simulation.dt_fraction) to at most {target:.3g} s so that no particle "
                f"moves more than {WALL_STEP_LIMIT:g} of its radius per step, or slow the particles down")
    return (f"It went through from a deep contact: lower simulation.dt (or simulation.dt_fraction) below "
            f"{model.dt:.3g} s, or stiffen the contacts (material.stiffness / youngs_modulus) so that overlaps stay small")


def _crossed(values, step: int, model):
    pid, w = int(values[CROSSED]) - 1, int(values[CROSSED_WALL]) - 1
    moved = float(values[CROSSED_STEP])
    raise StabilityError(
        f"step {step}: particle {pid} crossed the wall {_wall_name(model, w)}: its centre passed the plane within "
        f"one step, moving {moved:.3g} of its radius (dt = {model.dt:.3g} s), so the contact never saw the "
        f"impact. {_lower_dt(model, moved)}."
    )


def _left_domain(pid: int, face: str, step: int, model, snap: dict):
    where = ""
    k = np.flatnonzero(snap["id"] == pid)
    if len(k):
        k = int(k[0])
        x = model.to_absolute(snap["position"][k : k + 1])[0]
        speed = float(np.linalg.norm(snap["velocity"][k]))
        moved = speed * model.dt / float(snap["radius"][k])
        where = (f" (centre ({x[0]:.4g}, {x[1]:.4g}, {x[2]:.4g}) m, |v| = {speed:.3g} m/s, "
                 f"{moved:.3g} of its radius per step)")
    else:
        moved = 0.0
    lower, upper = model.box
    box = f"{tuple(round(v, 6) for v in lower)}..{tuple(round(v, 6) for v in upper)}"
    if face in model.faces:
        raise StabilityError(
            f"step {step}: particle {pid} left the domain {box} through the face {face!r}{where}, which is a wall: "
            f"it tunnelled through it. {_lower_dt(model, moved)}."
        )
    raise StabilityError(
        f"step {step}: particle {pid} left the domain {box} through the open face {face!r}{where}. A particle "
        f"outside the domain is outside the grid and would go on unseen: add {face!r} to domain.walls, make it "
        f"an outlet ([[outlets]] kind = \"face\", face = {face!r}) that removes what passes it, or enlarge "
        "domain.lower / domain.upper so that the particles stay inside."
    )


def _too_fast_for_walls(pid: int, moved: float, step: int, model, snap: dict):
    k = np.flatnonzero(snap["id"] == pid)
    speed = f"|v| = {float(np.linalg.norm(snap['velocity'][k[0]])):.3g} m/s, " if len(k) else ""
    raise StabilityError(
        f"step {step}: particle {pid} moves {moved:.3g} of its radius per step ({speed}dt = {model.dt:.3g} s) "
        f"within {WALL_REACH_STEPS:g} steps of a wall; the limit there is {WALL_STEP_LIMIT:g} "
        "(contact.WALL_STEP_LIMIT), above which a wall contact is not resolved. "
        f"{_lower_dt(model, moved)}."
    )
