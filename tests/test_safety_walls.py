"""Never silently wrong at walls and domain faces: wall impacts from Courant 0.1 to 2 bounce or
stop with the documented message, a centre that crossed a wall plane stops the run, and a
particle leaving the domain (through a wall or an open face) stops it too."""

import math

import numpy as np
import pytest

import dem_warp as dw
from dem_warp.materials import rayleigh_dt

R = 0.005
VOXEL = 2 * R
HOOKE = {"model": "hooke", "density": 2500.0, "stiffness": 1e4, "restitution": 0.5}
HERTZ = {"model": "hertz", "density": 2500.0, "youngs_modulus": 1e8, "poisson_ratio": 0.3, "restitution": 0.5}
MASS = 2500.0 * 4.0 / 3.0 * math.pi * R**3
# hooke: one step of dt = 1 / w_wall (w_wall = sqrt(k / m), the wall contact's frequency)
# resolves a contact in ~3 steps; hertz: the default-range dt_fraction 0.5 of the Rayleigh step
HOOKE_DT = 1.0 / math.sqrt(1e4 / MASS)
HERTZ_DT = 0.5 * rayleigh_dt(R, 2500.0, 1e8, 0.3)
PHASES = 6  # spheres side by side, start heights 1/6 of a step apart: every entry phase
PLATE = {"point": [0, 0, 0], "normal": [0, 0, 1], "lower": [-0.04, -0.01, -1], "upper": [0.04, 0.01, 1]}
DOCUMENTED = "of its radius per step|an overlap reached|crossed the wall|left the domain"


def impact_scene(courant, geometry, law):
    """PHASES spheres falling on a floor at `courant` voxels per step (no gravity, no friction).

    geometry "face": the z- box face at z = 0; "plate": a bounded plane at z = 0 (x, y within
    PLATE's bounds) in a domain reaching below it, no box walls.
    """
    dt = HOOKE_DT if law == "hooke" else HERTZ_DT
    step = courant * VOXEL  # distance per step
    x = -0.03 + 0.012 * np.arange(PHASES)  # 2.4 r apart: no sphere-sphere contact
    z = R + (1.5 + np.arange(PHASES) / PHASES) * step
    domain = {"lower": [-0.05, -0.05, 0.0], "upper": [0.05, 0.05, 0.3], "walls": ["z-"]}
    if geometry == "plate":
        domain = {"lower": [-0.05, -0.05, -0.05], "upper": [0.05, 0.05, 0.3], "planes": [PLATE]}
    return dw.Scene.from_dict({
        "simulation": {"dt": dt}, "domain": domain, "material": HOOKE if law == "hooke" else HERTZ,
        "particles": [{"kind": "list", "radius": R, "positions": [[float(a), 0.0, float(b)] for a, b in zip(x, z)],
                       "velocities": [[0.0, 0.0, -step / dt]] * PHASES}],
    })


@pytest.mark.parametrize("law", ["hooke", "hertz"])
@pytest.mark.parametrize("geometry", ["face", "plate"])
@pytest.mark.parametrize("courant", [0.1, 0.2, 0.3, 0.45, 0.6, 1.0, 1.5, 2.0])
def test_wall_impact_bounces_or_stops_never_behind(courant, geometry, law):
    sim = dw.Simulation(impact_scene(courant, geometry, law))
    error = None
    for _ in range(60):  # the spheres reach the floor in 2 steps; a contact lasts < 10 here
        try:
            sim.step(1)
        except dw.StabilityError as exc:
            error = str(exc)
        s = sim.gather()
        z, vz = s["position"][:, 2], s["velocity"][:, 2]
        # Centres behind the plane: only allowed at the step the run stops on ("left the
        # domain ... which is a wall", "crossed the wall"), never on a step the run goes on from.
        if error is None:
            assert np.all(z > 0), f"a centre behind the wall at step {sim.step_count} without an error"
        if error is not None or (np.all(vz > 0) and np.all(z > R)):
            break
    if error is None:
        assert np.all(vz > 0) and np.all(z > R), "no rebound within 60 steps"
        # rebound speed against e = 0.5 (hooke: matched to the step, exact in the mean over entry
        # phases; hertz: the Tsuji dashpot, within 10 % at a few steps per contact)
        assert np.mean(vz) / (courant * VOXEL / sim.dt) == pytest.approx(0.5, rel=0.1)
    else:
        assert any(k in error for k in DOCUMENTED.split("|")), error
        assert f"step {sim.step_count}:" in error and "particle " in error
    if courant <= 0.1:
        assert error is None, error  # a resolved impact: 0.2 r per step, overlap below 0.25 r
    if courant > 0.5:
        # more than a radius per step next to a wall: stopped before the contact, by the step check
        assert error is not None and "of its radius per step" in error and "Lower simulation.dt" in error


def initial_state(x, v):
    n = len(x)
    return {"x": np.asarray(x, np.float64), "v": np.asarray(v, np.float32), "id": np.arange(n, dtype=np.int32),
            "radius": np.full(n, R, np.float32)}


def plate_scene():
    return dw.Scene.from_dict({
        "simulation": {"dt": HOOKE_DT},
        "domain": {"lower": [-0.05, -0.05, -0.05], "upper": [0.05, 0.05, 0.05], "planes": [PLATE]},
        "material": HOOKE,
        "particles": [{"kind": "list", "radius": R, "positions": [[0, 0, 0.02]]}],
    })


def test_centre_that_crossed_a_bounded_plane_stops_the_run():
    # The state right after a step that carried the centre from 0.2 r in front of the plate to
    # 0.1 r behind it (0.3 r per step: below the step limit, so only the crossing test sees it).
    sc = plate_scene()
    step = 0.3 * R / sc.dt
    sim = dw.Simulation(sc, initial=initial_state([[0.0, 0.0, -0.1 * R]], [[0.0, 0.0, -step]]))
    with pytest.raises(dw.StabilityError, match=r"step 1: particle 0 crossed the wall domain\.planes\[0\]: .*"
                                                r"moving 0\.3 of its radius .*from a deep contact: lower simulation\.dt"):
        sim.step(1)


def test_centre_passing_beside_a_bounded_plane_goes_on():
    # The same path 1 cm beyond the plate's x bound: through the hole, no contact, no error; it
    # moves exactly v dt per step (independent answer: straight flight).
    sc = plate_scene()
    v = 0.3 * R / sc.dt
    sim = dw.Simulation(sc, initial=initial_state([[0.05 - 0.005, 0.0, -0.1 * R]], [[0.0, 0.0, -v]]))
    sim.step(3)
    z = sim.gather()["position"][0, 2]
    assert z == pytest.approx(-0.1 * R - 3 * v * sc.dt, abs=1e-7)  # float32 positions: 1e-7 m


def test_tunnelling_through_a_wall_face_stops_the_run():
    # In contact 0.2 r in front of the z- face and moving 0.9 r per step (just under the step
    # limit) with a step short against the contact (w dt = 0.1: the wall takes off ~5 % of that):
    # the next centre is 0.7 r outside the domain, behind the wall.
    sc = dw.Scene.from_dict({
        "simulation": {"dt": 0.1 * HOOKE_DT},
        "domain": {"lower": [-0.05, -0.05, 0.0], "upper": [0.05, 0.05, 0.05], "walls": ["z-"]},
        "material": HOOKE,
        "particles": [{"kind": "list", "radius": R, "positions": [[0, 0, 0.02]]}],
    })
    sim = dw.Simulation(sc, initial=initial_state([[0.0, 0.0, 0.2 * R]], [[0.0, 0.0, -0.9 * R / sc.dt]]))
    with pytest.raises(dw.StabilityError, match=r"step 1: particle 0 left the domain .* through the face 'z-' "
                                                r".*which is a wall: it tunnelled through it\. It went through from a deep "
                                                r"contact: lower simulation\.dt"):
        sim.step(1)


def test_leaving_through_an_open_face_stops_the_run():
    # Drifting at 0.2 r per step towards the open x+ face (a floor wall elsewhere): the centre
    # passes x = 0.05 after (0.05 - x0) / (v dt) = 10.5 steps, so step 11 stops.
    v_step = 0.2 * R
    x0 = 0.05 - 10.5 * v_step
    sc = dw.Scene.from_dict({
        "simulation": {"dt": HOOKE_DT},
        "domain": {"lower": [-0.05, -0.05, 0.0], "upper": [0.05, 0.05, 0.05], "walls": ["z-"]},
        "material": HOOKE,
        "particles": [{"kind": "list", "radius": R, "positions": [[x0, 0, 0.02]], "velocities": [[v_step / HOOKE_DT, 0, 0]]}],
    })
    sim = dw.Simulation(sc)
    sim.step(10)
    assert sim.gather()["position"][0, 0] < 0.05
    with pytest.raises(dw.StabilityError, match=r"step 11: particle 0 left the domain .* through the open face 'x\+' "
                                                r".*add 'x\+' to domain\.walls.*or enlarge domain\.lower / domain\.upper"):
        sim.step(1)
