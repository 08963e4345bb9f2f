"""The exchange: ghost sets, conservation under many crossings, the Courant guard.

Harada's exchange of the every-step grid (the method's own form): every scene here pins
neighbor.list = "every_step", whose voxel is d, since ghost sets are checked against the
positions of each step and speeds are given in voxels of d. The list's exchange (at rebuilds,
ghosts refreshed in between) is tested in test_neighbor_list.py."""

import numpy as np
import pytest

import dem_warp as dw
from conftest import HOOKE, gas_state, scene

R = 0.005
BOX = (0.0, 0.2)
WALLS = ["x-", "x+", "y-", "y+", "z-", "z+"]


def gas(devices, selection="grid", n=300, speed=0.5, seed=3, **devices_keys):
    x, v = gas_state(n, BOX, R, seed, speed)
    sc = scene([{"kind": "list", "radius": R, "positions": x.tolist(), "velocities": v.tolist()}], HOOKE,
               lower=(BOX[0],) * 3, upper=(BOX[1],) * 3, walls=WALLS)
    return sc.with_overrides([f"devices.count={devices}", f"devices.selection='{selection}'", "neighbor.list='every_step'"]
                             + [f"devices.{k}={str(v).lower()}" for k, v in devices_keys.items()])


@pytest.mark.parametrize("selection", ["grid", "prefix"])
def test_ghosts_are_exactly_the_particles_within_g_of_the_slab(selection):
    sim = dw.Simulation(gas(3, selection))
    d, lower = sim.model.grid.voxel, sim.model.grid.lower[0]
    for steps in (1, 40, 200):
        sim.step(steps)
        snap = sim.gather(local=True)  # the devices' frame, as the grid's lower and held() are
        x = snap["position"][:, 0].astype(np.float64)
        for dev in sim.devices:
            lo, hi = (lower + d * k for k in dev.slab)
            held = dev.held()
            ghosts = set(held["id"][(held["cols"] < dev.slab[0]) | (held["cols"] >= dev.slab[1])].tolist())
            # Brute force by distance to the slab [lo, hi), with the domain's edges excluded.
            near = ((x >= lo - d) & (x < lo) & (dev.slab[0] > 0)) | ((x >= hi) & (x < hi + d) & (dev.slab[1] < sim.model.grid.n_columns))
            assert ghosts == set(snap["id"][near].tolist()), (steps, dev.index)
            # ghost copies are exact
            by_id = {i: k for k, i in enumerate(snap["id"])}
            for k, i in enumerate(held["id"]):
                assert np.array_equal(held["x"][k], snap["position"][by_id[i]])


def lanes(devices, courant, steps_offset=0, rebalance_every=0):
    """Particles each in its own (y, z) lane flying along x between the x walls at up to
    `courant` voxels per step: no particle-particle contacts, many plane crossings both ways.

    Wall contacts at such speeds need a stiff wall relative to the step: dt_fraction 0.6 keeps
    the wall overlap near 0.35 of a radius at courant 0.15 (at 0.3-0.45 a centre can end just
    behind an x wall after many collisions, which stops the run: the monitor's domain-exit check).
    """
    rng = np.random.default_rng(11)
    ny = nz = 6
    y, z = np.meshgrid(0.015 + 0.03 * np.arange(ny), 0.015 + 0.03 * np.arange(nz), indexing="ij")
    n = ny * nz
    x = rng.uniform(0.01, 0.39, n)
    pos = np.stack([x, y.ravel(), z.ravel()], 1)
    sc = scene([{"kind": "list", "radius": R, "positions": pos.tolist()}], HOOKE, lower=(0, 0, 0),
               upper=(0.4, 0.18, 0.18), walls=["x-", "x+"], dt_fraction=0.6, max_overlap=1.0)
    vx = rng.uniform(-1, 1, n) * courant * 2 * R / sc.dt
    sc = sc.with_overrides([f"particles[0].velocities={[[float(v), 0.0, 0.0] for v in vx]}",
                            f"devices.count={devices}", f"devices.rebalance_every={rebalance_every}",
                            "neighbor.list='every_step'"])
    return sc


def test_ids_are_conserved_over_ten_thousand_steps_of_crossings():
    sim = dw.Simulation(lanes(3, 0.15, rebalance_every=100))
    ref = dw.Simulation(lanes(1, 0.15))
    n = sim.model.n_particles
    for _ in range(20):
        sim.step(500)
        ref.step(500)
        s = sim.gather()
        assert np.array_equal(s["id"], np.arange(n))  # none lost, none duplicated
    assert sim.step_count == 10_000
    assert sum(d["migrated"] for d in sim.stats["devices"]) > 1000
    assert 0.1 < sim.stats["max_courant"] < 1.0 and sim.stats["fallbacks"] == 0
    assert np.array_equal(s["position"], ref.gather()["position"])


def fast_particle(devices, courant_guard):
    """One particle at 2.5 voxels per step heading for the only split plane, others at rest."""
    sc = lanes(devices, 0.0)
    p = dw.Simulation(sc.with_overrides(["devices.count=1"])).gather()
    two = dw.Simulation(sc.with_overrides(["devices.count=2"])).decomposition.splits
    splits = two if devices == 2 else None
    v = p["velocity"].copy()
    x = p["position"].copy()
    plane = two[1]
    x[0, 0] = (plane - 2.5) * 2 * R  # in column plane - 3, outside the two columns sent
    v[0, 0] = 2.5 * 2 * R / sc.dt
    initial = {"x": x, "v": v, "id": p["id"], "radius": p["radius"]}
    return dw.Simulation(sc, initial=initial, courant_guard=courant_guard, splits=splits)


def test_courant_guard_falls_back_to_prefix_and_matches_one_device():
    one = fast_particle(1, True)
    one.step(3)
    guarded = fast_particle(2, True)
    guarded.step(3)
    assert guarded.stats["fallbacks"] >= 1
    a, b = one.gather(), guarded.gather()
    assert np.array_equal(a["id"], b["id"]) and np.array_equal(a["position"], b["position"])


def test_grid_selection_without_the_guard_stops_on_the_lost_particle():
    # The method's assumption fails: the particle jumps from column m-3 (not sent) past the
    # plane, so the left device drops it and the right device never receives it. The census
    # (count + id checksum over the devices) catches the loss at the next monitor read.
    unguarded = fast_particle(2, False)
    with pytest.raises(dw.StabilityError, match=r"step 2: the devices own 35 particles, 36 are expected \(missing ids \[0\]"), \
            pytest.warns(RuntimeWarning, match="2.5 voxels with devices.courant_guard off"):
        unguarded.step(3)
    assert unguarded.stats["fallbacks"] == 0


def test_strict_courant_stops_the_run():
    sim = fast_particle(2, True)
    sim.strict_courant = True
    with pytest.raises(dw.StabilityError, match="particle 0 moves 2.5"):
        sim.step(3)
