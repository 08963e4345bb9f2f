"""Periodic boundaries (domain.periodic): wrap, minimum image, conservation, decomposition.

Along a periodic axis a sphere leaving through one face re-enters through the other, neighbour
cells wrap and pair distances use the minimum image. Periodic x (the slab axis) on several
devices closes the slabs into a ring (domain.py), which equals one device bitwise.
"""

import math

import numpy as np
import pytest

import dem_warp as dw
from dem_warp.state import GATHERED
from conftest import HOOKE, gas_state

R = 0.005


def periodic_scene(particles, lower, upper, periodic, walls=(), material=HOOKE, gravity=(0, 0, 0), devices=None,
                   neighbor=None, **sim):
    return dw.Scene.from_dict({
        "simulation": {"gravity": list(gravity), **sim},
        **({"neighbor": neighbor} if neighbor else {}),
        "domain": {"lower": list(lower), "upper": list(upper), "walls": list(walls), "periodic": list(periodic)},
        "material": material,
        "particles": particles,
        "devices": devices or {"kind": "cpu"},
    })


def gas(n=216, box=(0.0, 0.15), speed=0.3):
    """A frictionless elastic gas in a fully periodic box."""
    x, v = gas_state(n, box, R, 3, speed)
    return periodic_scene([{"kind": "list", "radius": R, "positions": x.tolist(), "velocities": v.tolist()}],
                          (box[0],) * 3, (box[1],) * 3, ["x", "y", "z"], dt_fraction=0.1)


def test_gas_in_a_fully_periodic_box_conserves_momentum_and_wraps():
    # No walls: the momentum changes only by the pair forces, which are exactly antisymmetric
    # (the minimum image of -d is exactly minus that of d). What remains
    # is float32 rounding of each particle's v += F/m dt: at most 2^-24 |v| per particle and step,
    # a zero-mean walk over N = 216 particles and 1e4 steps, sqrt(N * steps) * 2^-24 * max|v|
    # = 1.0e-4 m/s for max|v| = 1.14 m/s; bound 10 times that (measured: 1.8e-6, as most spheres
    # are out of contact on most steps). A contact missing its mirror across the wrap would shift
    # the sum by a whole elastic impulse, 2 v_n ~ 0.5 m/s.
    sim = dw.Simulation(gas())
    s = sim.gather()
    p0 = s["velocity"].astype(np.float64).sum(axis=0)
    v_max = float(np.linalg.norm(s["velocity"], axis=1).max())
    bound = 10 * math.sqrt(216 * 10_000) * 2.0**-24 * v_max
    prev, wraps = s["position"], 0
    for _ in range(100):
        sim.step(100)
        s = sim.gather()
        x = s["position"]
        # wrapped into the box, up to one float32 spacing at the faces (7.5e-9 m here)
        assert np.all((x >= -1e-8) & (x <= 0.15 + 1e-8)), "positions are wrapped into the box"
        # a jump of more than half the box in 100 steps (the fastest sphere moves < 2 cm) is a wrap
        wraps += int((np.abs(x - prev) > 0.075).sum())
        prev = x
        p = s["velocity"].astype(np.float64).sum(axis=0)
        assert np.abs(p - p0).max() < bound
    assert sim.step_count == 10_000
    assert wraps > 100, "spheres must cross the periodic faces"


def periodic_thin(x, r, length):
    """Drop spheres until no overlap, across the faces too, exceeds 0.9 of the smaller radius."""
    keep = []
    for i in range(len(x)):
        if keep:
            k = np.array(keep)
            d = x[k] - x[i]
            d -= length * np.round(d / length)
            if np.any(r[k] + r[i] - np.linalg.norm(d, axis=1) > 0.9 * np.minimum(r[k], r[i])):
                continue
        keep.append(i)
    return x[keep], r[keep]


def minimum_image_forces(x, r, k, length):
    """Hooke forces of every sphere, O(N^2) in float64 with the minimum image on every axis."""
    d = x[:, None, :] - x[None, :, :]
    d -= length * np.round(d / length)
    dist = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(dist, np.inf)
    delta = r[:, None] + r[None, :] - dist
    touching = delta > 0
    n = np.where(touching[..., None], d / np.where(touching, dist, 1)[..., None], 0)
    wrapped = touching & np.any(np.abs(x[:, None, :] - x[None, :, :]) > 0.5 * length, axis=-1)
    return (k * np.where(touching, delta, 0)[..., None] * n).sum(axis=1), touching.sum() // 2, wrapped.sum() // 2


@pytest.mark.parametrize("dense", [True, False], ids=["cell-table", "binary-search"])
def test_contacts_across_the_wrap_match_minimum_image_brute_force(dense, monkeypatch):
    # Fully periodic: x is 5.65 voxels long and y 10.25 (the last cell of the wrap is wider than
    # d), z 3.15 (the fewest allowed); both neighbour searches (grid.DENSE_CELLS forces the choice).
    # Spheres at rest with overlaps: the first step's force is m v1 / dt (e = 1, no damping).
    import dem_warp.grid as grid

    monkeypatch.setattr(grid, "DENSE_CELLS", 10**9 if dense else 0)
    rng = np.random.default_rng(5)
    radius, n = 2 * R, 900
    lower = np.array([-0.0565, -0.1025, -0.0315])
    upper = -lower
    x, r = periodic_thin(rng.uniform(lower, upper, (n, 3)), rng.uniform(0.5 * radius, radius, n), upper - lower)
    sc = periodic_scene([{"kind": "list", "radius": radius, "positions": [list(lower + radius)]}], lower, upper,
                        ["x", "y", "z"], dt=1e-6, max_overlap=1.0,
                        neighbor={"list": "every_step"})  # z is 3.15 voxels of d, under 3 of the list's d (1 + skin)
    length = (upper - lower).astype(np.float32).astype(np.float64)
    ref, pairs, wrapped = minimum_image_forces(x.astype(np.float32).astype(np.float64),
                                               r.astype(np.float32).astype(np.float64), HOOKE["stiffness"], length)
    assert wrapped > 10, "the configuration must contain contacts across the periodic faces"
    m = len(x)
    sim = dw.Simulation(sc, initial={"x": x.astype(np.float32), "v": np.zeros((m, 3), np.float32),
                                     "id": np.arange(m, dtype=np.int32), "radius": r.astype(np.float32)})
    assert sim.model.grid.dense == dense
    sim.step(1)
    s = sim.gather()
    mass = HOOKE["density"] * 4 / 3 * math.pi * s["radius"].astype(np.float64) ** 3
    got = s["velocity"].astype(np.float64) * (mass / sim.dt)[:, None]
    # as in test_grid: float32 positions carry ~1e-7 relative error, an overlap error of ~1e-7 |x|;
    # a missed or doubled contact would be off by a whole contact force (> 1e-3 of the largest)
    tol = HOOKE["stiffness"] * 4e-7 * np.abs(x).max() + 1e-4 * np.abs(ref).max()
    assert np.abs(got - ref).max() < tol


def test_sphere_leaving_through_a_periodic_face_reenters_at_the_other():
    # One sphere flying diagonally in y and z through an empty box: free flight, so its unwrapped
    # position is x0 + v t; wrapped, that modulo the box. Bound: float32 rounding of x + v dt over
    # 3000 steps, half a float32 spacing at 0.05 m (1.9e-9 m) per step = 5.6e-6 m; 1e-5 m.
    x0, v = np.array([0.0, 0.04, -0.045]), np.array([0.0, 1.0, -0.8])
    sc = periodic_scene([{"kind": "list", "radius": R, "positions": [x0.tolist()], "velocities": [v.tolist()]}],
                        (-0.05,) * 3, (0.05,) * 3, ["y", "z"], dt=5e-5)
    sim = dw.Simulation(sc)
    sim.step(3000)
    t = 3000 * sim.dt
    expect = (x0 + v * t + 0.05) % 0.1 - 0.05
    got = sim.gather()["position"][0].astype(np.float64)
    assert abs(v[1] * t) > 0.1 and abs(v[2] * t) > 0.1  # it crossed both periodic axes
    assert np.abs(got - expect).max() < 1e-5
    # the same flight without periodic axes leaves the domain and stops the run
    with pytest.raises(dw.StabilityError, match="left the domain"):
        dw.Simulation(sc.with_overrides(["domain.periodic=[]"])).step(3000)


def sliding_beds(devices=1, selection="grid", rebalance_every=0):
    """Two frictional beds with tangential history on a floor, y periodic, sliding in +y and -y
    across the wrap while they collapse along x (so spheres cross the slab planes too)."""
    radius, width, height = 0.004, 0.08, 0.12
    n = [int(width / (2.2 * radius)), int(0.032 / (2.2 * radius)), int(height / (2.2 * radius))]
    block = {"kind": "lattice", "radius": radius, "lower": [0, 0, 0], "upper": [width, 0.032, height],
             "count": n, "spacing": 2.2 * radius, "jitter": 0.05, "seed": 2, "velocity": [0.3, 0.3, 0.0]}
    # the right bed is narrower: a balanced split then cuts the left one, which spreads across it
    blocks = [block, {**block, "lower": [0.4 - 0.5 * width, 0, 0], "upper": [0.4, 0.032, height], "seed": 3,
                      "count": [n[0] // 2] + n[1:], "velocity": [-0.3, -0.3, 0.0]}]
    material = {"model": "hooke", "density": 2500.0, "stiffness": 500.0, "restitution": 0.5, "friction": 0.3,
                "tangential": "history"}
    return periodic_scene(blocks, (0, 0, 0), (0.4, 0.032, 0.2), ["y"], walls=["x-", "x+", "z-"], material=material,
                          gravity=(0, 0, -9.81), dt_fraction=0.1,
                          devices={"count": devices, "kind": "cpu", "selection": selection,
                                   "rebalance_every": rebalance_every})


@pytest.mark.parametrize("devices,selection", [(2, "grid"), (3, "prefix")])
def test_decomposition_invariance_with_periodic_y(devices, selection):
    ref = dw.Simulation(sliding_beds())
    start = ref.gather()["position"][:, 1].copy()
    ref.step(400)
    sim = dw.Simulation(sliding_beds(devices, selection, rebalance_every=50))
    sim.step(400)
    a, b = ref.gather(), sim.gather()
    for key in ("position", "velocity", "angular_velocity", "contact_partner", "contact_displacement"):
        assert np.array_equal(a[key], b[key]), key
    assert (a["contact_partner"] >= 0).sum() > 300  # history is in use
    # in 400 steps (0.034 s) at 0.3 m/s a sphere moves < 11 mm in y, so a jump of more than 16 mm
    # (half the period) is a wrap
    jump = a["position"][:, 1] - start
    assert (jump < -0.016).sum() > 10 and (jump > 0.016).sum() > 10, "spheres must cross the wrap both ways"
    assert sum(d["migrated"] for d in sim.stats["devices"]) > 0


@pytest.mark.parametrize("domain,match", [
    ({"periodic": ["y"], "walls": ["y+"]}, r"domain\.periodic\[0\].*'y\+' is in domain\.walls"),
    ({"periodic": ["z", "z"]}, r"domain\.periodic.*duplicate axis"),
    ({"periodic": ["w"]}, r"domain\.periodic\[0\].*must be one of 'x', 'y', 'z'"),
    ({"periodic": "y"}, r"domain\.periodic.*must be an array"),
])
def test_bad_periodic_input(domain, match):
    with pytest.raises(dw.SceneError, match=match):
        dw.Scene.from_dict({"domain": {"lower": [0, 0, 0], "upper": [1, 1, 1], **domain}, "material": HOOKE,
                            "particles": [{"kind": "list", "radius": 0.01, "positions": [[0.5, 0.5, 0.5]]}]})


def ring_beds(devices=1, selection="grid", rebalance_every=0, listed=False):
    """x and y periodic over a floor: two frictional beds with tangential history side by side in y,
    each straddling the x wrap and sliding through it past the other (-x and +x), pressed together
    along their common face. With several devices the slabs form a ring (domain.py)."""
    radius, spacing, length, depth = 0.004, 0.0088, 0.32, 0.032
    rng = np.random.default_rng(2)
    g = np.stack(np.meshgrid(np.arange(9), np.arange(3), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
    blocks = []
    for x0, y0, vx in ((-0.02, 0.0, -0.4), (0.28, 0.027, 0.4)):  # the rows face each other 1.6 mm apart
        x = np.array([x0, y0, 0.001]) + (g + 0.5) * spacing + rng.uniform(-0.05, 0.05, g.shape) * spacing
        x[:, 0] %= length
        blocks.append({"kind": "list", "radius": radius, "positions": x.tolist(),
                       "velocities": [[vx, -0.25 * vx, 0.0]] * len(x)})  # and press together
    material = {"model": "hooke", "density": 2500.0, "stiffness": 500.0, "restitution": 0.5, "friction": 0.3,
                "tangential": "history"}
    return periodic_scene(blocks, (0, 0, 0), (length, 2 * depth, 0.2), ["x", "y"], walls=["z-"], material=material,
                          gravity=(0, 0, -9.81), dt_fraction=0.1,
                          devices={"count": devices, "kind": "cpu", "selection": selection,
                                   "rebalance_every": rebalance_every},
                          neighbor={"list": "skin" if listed else "every_step"})


RING_STEPS = 300
STATE = ("position", "velocity", "angular_velocity", "contact_partner", "contact_displacement")


@pytest.fixture(scope="module")
def ring_reference():
    """One device (periodic x wraps its own columns) for each neighbour list: (start, end) states."""
    out = {}
    for listed in (False, True):
        sim = dw.Simulation(ring_beds(listed=listed))
        start = sim.gather()
        sim.step(RING_STEPS)
        out[listed] = start, sim.gather()
    return out


@pytest.mark.parametrize("devices,selection,rebalance_every,listed", [
    (2, "grid", 0, False), (3, "prefix", 50, False), (2, "prefix", 0, True), (4, "grid", 40, True)],
    ids=["2-grid", "3-prefix-rebalanced", "2-prefix-list", "4-grid-list-rebalanced"])
def test_ring_of_slabs_along_periodic_x_equals_one_device(ring_reference, devices, selection, rebalance_every,
                                                          listed):
    # The ring's slabs see the ghosts across the wrap in the padding columns and sum forces in
    # the one device's order, so the trajectories are bitwise equal: positions, velocities, spins
    # and the tangential springs of every contact (2 slabs: both neighbours are the same slab).
    start, a = ring_reference[listed]
    sim = dw.Simulation(ring_beds(devices, selection, rebalance_every, listed))
    sim.step(RING_STEPS)
    b = sim.gather()
    for key in STATE:
        assert np.array_equal(a[key], b[key]), key
    # what the comparison must cover: contacts across the x wrap (a partner more than half the
    # period away in x; 4 such pairs at the end), in use by history, and spheres wrapping both ways (a sphere moves < 15 mm
    # in the 0.033 s, so a jump of more than half the 0.32 m period is a wrap)
    x = a["position"][:, 0]
    partners = a["contact_partner"]
    i, k = np.nonzero(partners >= 0)
    across = np.abs(x[i] - x[np.searchsorted(a["id"], partners[i, k])]) > 0.16
    assert across.sum() >= 8, "contacts across the wrap with tangential history"
    jump = x - start["position"][:, 0]
    assert (jump < -0.16).sum() > 5 and (jump > 0.16).sum() > 5, "spheres must cross the wrap both ways"
    assert sum(d["migrated"] for d in sim.stats["devices"]) > 0
    if rebalance_every:
        assert sim.counters["rebalances"] == RING_STEPS // rebalance_every


def test_ring_restart_is_bitwise(ring_reference):
    # A checkpoint (the gathered local state, with the springs) of a 2-slab ring with contact
    # candidates, restarted halfway on a ring of 3, ends where one device does.
    first = dw.Simulation(ring_beds(2, listed=True))
    first.step(RING_STEPS // 2)
    while first._rebuild_next:  # the checkpoint falls between two rebuilds (springs in the list)
        first.step(1)
    snap = first.gather(local=True)
    state = {k: snap[g] for k, g in GATHERED.items() if g in snap} | {"origin": snap["origin"]}
    second = dw.Simulation(ring_beds(3, listed=True), initial=state, step=first.step_count)
    second.step(RING_STEPS - first.step_count)
    a, b = ring_reference[True][1], second.gather()
    for key in STATE:
        assert np.array_equal(a[key], b[key]), key


def test_ring_gas_conserves_momentum_and_equals_one_device():
    # The fully periodic gas of the first test on a ring of 3 slabs (grid) and of 2 (prefix): the
    # same trajectory as one device, bitwise, over 2000 steps (so the momentum bound holds too).
    steps = 2000
    ref = dw.Simulation(gas())
    start = ref.gather()
    ref.step(steps)
    a = ref.gather()
    for devices, selection in ((3, "grid"), (2, "prefix")):
        sim = dw.Simulation(gas(), devices=["cpu"] * devices, selection=selection)
        sim.step(steps)
        b = sim.gather()
        for key in ("position", "velocity"):
            assert np.array_equal(a[key], b[key]), (devices, selection, key)
    jump = a["position"][:, 0] - start["position"][:, 0]  # the fastest sphere moves < 4 cm in 2000 steps
    assert (jump < -0.075).sum() > 10 and (jump > 0.075).sum() > 10, "spheres must cross the x wrap both ways"


def test_fast_sphere_across_the_wrap_reaches_its_slab():
    # A sphere at 2.5 voxels per step (dt forced) flying -x out of slab 0 through the wrap into the
    # last slab (past a 2-column slab in the first split): the fallback sends within reach around
    # the ring (domain.py reaches), the census holds, and every step equals one device.
    dt = 2e-4
    x = [[0.5 * 2 * R, 0.075, 0.075], [0.09, 0.03, 0.075]]
    v = [[-2.5 * 2 * R / dt, 0, 0], [0, 0, 0]]
    sc = periodic_scene([{"kind": "list", "radius": R, "positions": x, "velocities": v}], (0,) * 3, (0.15,) * 3,
                        ["x", "y", "z"], dt=dt, force_dt=True,
                        neighbor={"list": "every_step"})  # the splits and the speed are in columns of d
    ref = dw.Simulation(sc)
    sims = [dw.Simulation(sc, devices=["cpu"] * 3, splits=splits) for splits in ((0, 2, 8, 15), (0, 7, 13, 15))]
    for step in range(3):
        ref.step(1)
        a = ref.gather()
        if step == 0:
            assert a["position"][0, 0] > 0.12, "the sphere crossed the wrap (from x = 5 mm, 25 mm per step)"
        for sim in sims:
            sim.step(1)
            b = sim.gather()
            assert np.array_equal(a["position"], b["position"]) and np.array_equal(a["velocity"], b["velocity"])
    assert all(sim.counters["fallbacks"] == 3 for sim in sims)


def test_ring_splits_need_two_columns_per_slab():
    # a one-column slab's window would be as wide as a 3-column ring (domain.py): refused, clearly
    sc = gas()
    n = dw.Simulation(sc).model.grid.n_columns
    with pytest.raises(ValueError, match=rf"splits = \(0, 1, {n}\).*at least 2 column\(s\) wide with periodic x"):
        dw.Simulation(sc, devices=["cpu", "cpu"], splits=(0, 1, n))


def test_periodic_axis_shorter_than_three_voxels_and_periodic_outlet_face_are_refused():
    with pytest.raises(dw.SceneError, match=r"domain\.periodic.*the periodic axis 'y' is 0\.025 m long, less than 3 voxels"):
        periodic_scene([{"kind": "list", "radius": R, "positions": [[0.05, 0.012, 0.05]]}], (0, 0, 0),
                       (0.1, 0.025, 0.1), ["y"])
    with pytest.raises(dw.SceneError, match=r"outlets\[0\]\.face.*periodic axis 'z'"):
        dw.Scene.from_dict({"domain": {"lower": [0, 0, 0], "upper": [1, 1, 1], "periodic": ["z"]}, "material": HOOKE,
                            "particles": [{"kind": "list", "radius": 0.01, "positions": [[0.5, 0.5, 0.5]]}],
                            "outlets": [{"name": "out", "kind": "face", "face": "z-"}]})
