"""Several materials (issue 13): mixing rules, two-material impacts against the analytic values
of each pair's constants, the table kernels against the one-material kernels, K devices == 1
device, restart, and the scene errors."""

import copy
import math
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import dem_warp as dw
from conftest import dam_break
from dem_warp import materials as M
from dem_warp.scene import Scene, SceneError

R = 0.005
V = 0.1
PHASES = 8
GLASS = {"name": "glass", "density": 2500.0, "youngs_modulus": 6.3e10, "poisson_ratio": 0.23, "restitution": 0.9,
         "friction": 0.3, "rolling_friction": 0.02}
STEEL = {"name": "steel", "density": 7800.0, "youngs_modulus": 2.0e11, "poisson_ratio": 0.3, "restitution": 0.6,
         "friction": 0.2}


def two_material_dict(materials, contact=None, **sections):
    d = {"domain": {"lower": [-1, -1, -1], "upper": [1, 1, 1]},
         "contact": {"model": "hooke", **(contact or {})}, "materials": copy.deepcopy(materials),
         "particles": [{"kind": "list", "radius": R, "positions": [[0, 0, 0]]}],
         "devices": {"kind": "cpu"}}
    d.update(copy.deepcopy(sections))
    return d


# --------------------------------------------------------------------------- mixing rules (host)


def test_mixing_rules_against_the_formulas():
    s = Scene.from_dict(two_material_dict([GLASS, STEEL], {"pairs": [{"materials": ["steel", "glass"],
                                                                      "restitution": 0.8}]},
                                          domain={"lower": [-1, -1, -1], "upper": [1, 1, 1], "walls": ["z-"],
                                                  "wall_material": "steel",
                                                  "planes": [{"point": [0, 0, 0.9], "normal": [0, 0, -1],
                                                              "material": "rigid"}]}))
    t = s.contact_tables
    g, st = GLASS, STEEL
    # Hertz / Mindlin: 1/E* = sum (1 - nu^2)/E, 1/G* = sum (2 - nu)/G with G = E / (2 (1 + nu))
    e_star = 1 / ((1 - g["poisson_ratio"] ** 2) / g["youngs_modulus"] + (1 - st["poisson_ratio"] ** 2) / st["youngs_modulus"])
    shear = [m["youngs_modulus"] / (2 * (1 + m["poisson_ratio"])) for m in (g, st)]
    g_star = 1 / ((2 - g["poisson_ratio"]) / shear[0] + (2 - st["poisson_ratio"]) / shear[1])
    gs = t.pair("glass", "steel")
    assert gs == t.pair("steel", "glass")
    assert gs.modulus == pytest.approx(e_star, rel=1e-14) and gs.shear == pytest.approx(g_star, rel=1e-14)
    # explicit restitution; friction and rolling friction the smaller of the two
    assert (gs.restitution, gs.friction, gs.rolling_friction) == (0.8, 0.2, 0.0)
    # hooke stiffness derived from E: k_i from the material alone, the pair's the series value,
    # which is the derived stiffness of the pair's own E*
    k = [M.hooke_stiffness_from_modulus(m["youngs_modulus"], m["poisson_ratio"], R) for m in (g, st)]
    assert gs.stiffness == pytest.approx(2 * k[0] * k[1] / (k[0] + k[1]), rel=1e-14)
    assert gs.stiffness == pytest.approx(4 / 3 * e_star * math.sqrt(0.5 * R * 0.01 * 0.5 * R), rel=1e-12)
    # a material with itself: exactly the one-material constants
    one = M.ContactParameters.from_material(s.resolved_materials[0], R)
    gg = t.pair("glass", "glass")
    assert (gg.modulus, gg.shear, gg.stiffness, gg.restitution) == (one.modulus_pair, one.shear_pair, one.stiffness,
                                                                     0.9)
    # walls: the box face is steel (the glass-steel pair), the plane rigid (glass on a rigid half-space)
    assert t.wall("glass", 0) == gs
    rigid = t.wall("glass", 1)
    assert rigid.modulus == one.modulus_wall == pytest.approx(g["youngs_modulus"] / (1 - g["poisson_ratio"] ** 2))
    assert (rigid.restitution, rigid.friction, rigid.rolling_friction) == (0.9, 0.3, 0.02)
    # the device row order is materials.ROW
    row = gs.row()
    assert row[:3] == (gs.stiffness, M.damping_ratio(0.8), math.log(0.8)) and len(row) == M.ROW_WIDTH


def test_one_material_scenes_keep_the_one_material_kernels():
    """[[materials]] with one entry is the old [material] (same kernels, same dt); a second
    material, or walls both rigid and of the material, switch the tables on."""
    old = Scene.from_dict({"domain": {"lower": [-1, -1, -1], "upper": [1, 1, 1], "walls": ["z-"]},
                           "material": {"model": "hooke", **{k: v for k, v in GLASS.items() if k != "name"}},
                           "particles": [{"kind": "list", "radius": R, "positions": [[0, 0, 0]]}]})
    new = Scene.from_dict(two_material_dict([GLASS], domain={"lower": [-1, -1, -1], "upper": [1, 1, 1],
                                                             "walls": ["z-"]}))
    assert new.contact_tables is None and new.critical_dt == old.critical_dt and new.dt == old.dt
    from dem_warp.model import Model

    assert Model.from_scene(new) == Model.from_scene(old)
    mixed = two_material_dict([GLASS], domain={"lower": [-1, -1, -1], "upper": [1, 1, 1], "walls": ["z-"],
                                               "wall_material": {"z-": "glass"},
                                               "planes": [{"point": [0, 0, 0.9], "normal": [0, 0, -1]}]})
    assert Scene.from_dict(mixed).contact_tables is not None
    assert Scene.from_dict(two_material_dict([GLASS, STEEL])).contact_tables is not None


def test_critical_dt_is_the_stiffest_pair():
    """hooke: the symplectic-Euler limit of the stiffest pair or wall, by hand."""
    a = {"name": "a", "density": 2500.0, "stiffness": 1e4, "restitution": 0.9}
    b = {"name": "b", "density": 7800.0, "stiffness": 3e4, "restitution": 0.5}
    for wall in ("rigid", "b"):
        s = Scene.from_dict(two_material_dict([a, b], domain={"lower": [-1, -1, -1], "upper": [1, 1, 1], "walls": ["z-"],
                                                              "wall_material": wall},
                                              particles=[{"kind": "list", "radius": R, "positions": [[0, 0, 0]],
                                                          "material": "a"},
                                                         {"kind": "list", "radius": R, "positions": [[0.5, 0, 0]],
                                                          "material": "b"}]))
        m = {n: rho * 4 / 3 * math.pi * R**3 for n, rho in (("a", 2500.0), ("b", 7800.0))}
        k = {"a": 1e4, "b": 3e4}
        e = {"a": 0.9, "b": 0.5}

        def limit(kk, m_eff, ee):
            z = -math.log(ee) / math.sqrt(math.pi**2 + math.log(ee) ** 2)
            return 2 / math.sqrt(kk / m_eff) * (math.sqrt(1 + z * z) - z)

        cands = [limit(k[i], m[i] / 2, e[i]) for i in "ab"]
        cands.append(limit(2 * k["a"] * k["b"] / (k["a"] + k["b"]), m["a"] * m["b"] / (m["a"] + m["b"]), 0.5))
        for i in "ab":  # a sphere on the wall: m* = m, the wall pair's k and e
            cands.append(limit(k[i], m[i], e[i]) if wall == "rigid" else
                         limit(2 * k[i] * k["b"] / (k[i] + k["b"]), m[i], min(e[i], e["b"])))
        assert s.critical_dt == pytest.approx(min(cands), rel=1e-12)


# --------------------------------------------------------------------------- two-material impacts

A = {"name": "a", "density": 2500.0, "stiffness": 1e4, "restitution": 0.9}
B = {"name": "b", "density": 7800.0, "stiffness": 3e4, "restitution": 0.5}
E_AB = 0.7  # explicit in [[contact.pairs]]
WALL_X = 0.2


def pair_constants():
    """(k, m*, e) of each pair of the impact scene, from the mixing rules by hand."""
    m = {n: rho * 4 / 3 * math.pi * R**3 for n, rho in (("a", 2500.0), ("b", 7800.0))}
    k_ab = 2 * 1e4 * 3e4 / (1e4 + 3e4)
    return {"aa": (1e4, m["a"] / 2, 0.9), "ab": (k_ab, m["a"] * m["b"] / (m["a"] + m["b"]), E_AB),
            "bb": (3e4, m["b"] / 2, 0.5), "a-wall": (k_ab, m["a"], E_AB)}


def contact_time(k, m_eff, e):
    zeta = -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2)
    return math.pi / (math.sqrt(k / m_eff) * math.sqrt(1 - zeta**2))


def impacts(materials, contact, dt, duration):
    """Head-on A-A, A-B, B-B pairs and A spheres on a plane of material b, PHASES entry phases
    each (test_contact.py's approach: a contact starts after 1 + phase steps). Returns per group
    (restitution per collision, contact time per collision, largest overlap per collision)."""
    blocks = []
    for row, (left, right) in enumerate((("a", "a"), ("a", "b"), ("b", "b"))):
        lpos, rpos = [], []
        for p in range(PHASES):
            half_gap = V * dt * (1.0 + (p + 0.5) / PHASES)
            y, z = -0.2 + 0.05 * p, -0.15 + 0.1 * row
            lpos.append([-R - half_gap, y, z])
            rpos.append([R + half_gap, y, z])
        if left == right:
            pos = [q for pair in zip(lpos, rpos) for q in pair]
            blocks.append({"kind": "list", "radius": R, "positions": pos, "velocities": [[V, 0, 0], [-V, 0, 0]] * PHASES,
                           "material": left})
        else:
            blocks.append({"kind": "list", "radius": R, "positions": lpos, "velocities": [[V, 0, 0]] * PHASES,
                           "material": left})
            blocks.append({"kind": "list", "radius": R, "positions": rpos, "velocities": [[-V, 0, 0]] * PHASES,
                           "material": right})
    wpos = [[WALL_X - R - V * dt * (1.0 + (p + 0.5) / PHASES), -0.2 + 0.05 * p, 0.15] for p in range(PHASES)]
    blocks.append({"kind": "list", "radius": R, "positions": wpos, "velocities": [[V, 0, 0]] * PHASES, "material": "a"})
    d = two_material_dict(materials, contact,
                          domain={"lower": [-0.25, -0.25, -0.25], "upper": [0.25, 0.25, 0.25],
                                  "planes": [{"point": [WALL_X, 0, 0], "normal": [-1, 0, 0], "material": "b"}]},
                          particles=blocks, simulation={"dt": dt})
    sim = dw.Simulation(Scene.from_dict(d))
    n = PHASES
    # ids in block order: aa pairs interleaved (0..15), ab left (16..23) and right (24..31), bb
    # interleaved (32..47), wall spheres (48..55)
    left = {"aa": np.arange(0, 2 * n, 2), "ab": np.arange(2 * n, 3 * n), "bb": np.arange(4 * n, 6 * n, 2)}
    right = {"aa": left["aa"] + 1, "ab": left["ab"] + n, "bb": left["bb"] + 1}
    wall = np.arange(6 * n, 7 * n)
    gaps = {g: [] for g in ("aa", "ab", "bb", "a-wall")}
    for _ in range(int(duration / dt)):
        sim.step(1)
        x = sim.gather()["position"].astype(np.float64)
        for g in left:
            gaps[g].append(x[right[g], 0] - x[left[g], 0] - 2 * R)
        gaps["a-wall"].append(WALL_X - x[wall, 0] - R)
    v = sim.gather()["velocity"].astype(np.float64)
    rest = {g: (v[right[g], 0] - v[left[g], 0]) / (2 * V) for g in left}
    rest["a-wall"] = -v[wall, 0] / V
    out = {}
    for g, gap_steps in gaps.items():
        times = []
        for gap in np.array(gap_steps).T:
            inside = np.flatnonzero(gap < 0)
            a, b = inside[0], inside[-1]
            assert b + 1 < len(gap), f"{g}: the contact outlasts the run"
            t_in = (a - 1) + gap[a - 1] / (gap[a - 1] - gap[a])  # linear interpolation of the crossings
            t_out = b + gap[b] / (gap[b] - gap[b + 1])
            times.append((t_out - t_in) * dt)
        out[g] = (rest[g], np.array(times), -np.array(gap_steps).min(axis=0))
    return out


def test_two_material_impacts_restitution_and_contact_time():
    """hooke: the mean restitution of each group within 1 % of its pair's e and every contact
    time within 1 % of pi / w_d of its pair's (k, m*, zeta), the constants by hand from the
    mixing rules (pair_constants): the law is matched to dt, exact in the mean over entry phases
    (test_contact's tolerances at >= 19 steps per contact; the stiffest pair here has 19.37)."""
    consts = pair_constants()
    t_c = {g: contact_time(*c) for g, c in consts.items()}
    dt = min(t_c.values()) / 19.37
    got = impacts([A, B], {"pairs": [{"materials": ["a", "b"], "restitution": E_AB}]}, dt, 2.5 * max(t_c.values()))
    for g, (k, m_eff, e) in consts.items():
        rest, times, _ = got[g]
        assert abs(rest.mean() - e) / e < 0.01, (g, rest)
        assert np.all(np.abs(times - t_c[g]) / t_c[g] < 0.01), (g, times / t_c[g])


def test_two_material_hertz_impacts_follow_the_mixed_modulus():
    """hertz, elastic (e = 1), glass-like a and steel-like b (E 6.3e7 / 2e8 Pa, nu 0.23 / 0.3):
    each group's contact time and largest overlap against Hertz's analytic impact with its pair's
    E* = 1 / sum (1 - nu^2)/E (by hand), m* and R* (R/2 for pairs, R on the wall):
    delta_max = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5), t_c = c delta_max / v with
    c = 2 int_0^1 dx / sqrt(1 - x^(5/2)) = 2.9432 (NumPy quadrature here). At >= 150 steps per
    contact both are within 0.5 % (the crossing interpolation and the step's sampling of the
    overlap peak are O((pi / steps)^2) and O(1 / steps)); e within 1e-3 in the mean over the
    entry phases and 3e-3 per collision (the force is sampled at step ends: an entry-phase error
    of O(1 / steps) = 7e-3 at most, zero-mean over phases; symplectic Euler keeps the elastic
    energy to O(dt^2))."""
    a = {"name": "a", "density": 2500.0, "youngs_modulus": 6.3e7, "poisson_ratio": 0.23, "restitution": 1.0}
    b = {"name": "b", "density": 7800.0, "youngs_modulus": 2.0e8, "poisson_ratio": 0.3, "restitution": 1.0}
    u = (np.arange(100_000) + 0.5) / 100_000  # x = 1 - u^2 removes the end singularity; midpoint rule
    c = 2.0 * np.mean(2.0 * u / np.sqrt(1.0 - (1.0 - u**2) ** 2.5))
    assert abs(c - 2.9432) < 1e-4
    m = {n: mat["density"] * 4 / 3 * math.pi * R**3 for n, mat in (("a", a), ("b", b))}

    def e_star(p, q):
        return 1.0 / ((1 - p["poisson_ratio"] ** 2) / p["youngs_modulus"] + (1 - q["poisson_ratio"] ** 2) / q["youngs_modulus"])

    groups = {"aa": (m["a"] / 2, e_star(a, a), R / 2, 2 * V), "ab": (m["a"] * m["b"] / (m["a"] + m["b"]), e_star(a, b),
              R / 2, 2 * V), "bb": (m["b"] / 2, e_star(b, b), R / 2, 2 * V), "a-wall": (m["a"], e_star(a, b), R, V)}
    expect = {}
    for g, (m_eff, es, r_eff, v) in groups.items():
        delta = (15 * m_eff * v**2 / (16 * es * math.sqrt(r_eff))) ** 0.4
        expect[g] = (delta, c * delta / v)
    dt = min(t for _, t in expect.values()) / 150.37
    got = impacts([a, b], {"model": "hertz"}, dt, 1.2 * max(t for _, t in expect.values()) + 4 * dt)
    for g, (delta, t_c) in expect.items():
        rest, times, overlap = got[g]
        assert abs(rest.mean() - 1.0) < 1e-3 and np.all(np.abs(rest - 1.0) < 3e-3), (g, rest)
        assert np.all(np.abs(times - t_c) / t_c < 0.005), (g, times / t_c)
        assert np.all(np.abs(overlap - delta) / delta < 0.005), (g, overlap / delta)


# --------------------------------------------------------------------------- exactness

FRICTIONAL = {"density": 2500.0, "stiffness": 500.0, "restitution": 0.5, "friction": 0.3}


def column_pair(b_density=2500.0, devices=1, selection="grid", rebalance_every=0, tangential="viscous"):
    """dam_break's two frictional columns (conftest), the left of material a, the right of b,
    moved to meet at the middle of the box (x = 0.2, the split plane of 2 devices) and thrown
    at each other at 0.5 m/s: a-b contacts across the plane, ghosts of both materials."""
    d = dam_break(twin=True, devices=devices, selection=selection, rebalance_every=rebalance_every).to_dict()
    d.pop("material")
    d["simulation"] = {"dt": 2e-5, "gravity": [0, 0, -9.81], "steps": 100}
    d["contact"] = {"model": "hooke", "tangential": tangential}
    surface = {**FRICTIONAL, **({"rolling_friction": 0.02} if tangential == "history" else {})}
    d["materials"] = [{"name": "a", **surface}, {"name": "b", **surface, "density": b_density}]
    left, right = d["particles"]
    left = dict(left, lower=[0.12, 0, 0], upper=[0.2, 0.032, left["upper"][2]], velocity=[0.5, 0, 0], material="a")
    right = dict(right, lower=[0.2, 0, 0], upper=[0.28, 0.032, right["upper"][2]], velocity=[-0.5, 0, 0], material="b")
    d["particles"] = [left, right]
    d["domain"]["wall_material"] = "b"
    return d


def gathered(d, steps, **kw):
    sim = dw.Simulation(Scene.from_dict(d), **kw)
    sim.step(steps)
    return sim, sim.gather()


@pytest.mark.parametrize("tangential", ["viscous", "history"])
def test_identical_materials_through_the_tables_equal_one_material_bitwise(tangential):
    """Two materials with the same values (so the tables kernel, since there are two) give
    exactly the one-material run: every mix returns its input for identical materials, and a
    partner of the same material and radius reuses the particle's own coefficients. The box
    walls are of material b: one material whose walls are of that material (not rigid) is the
    one-material kernel with the pair's E*. With history (and rolling resistance) the contact
    slots follow the same constants."""
    one = column_pair(tangential=tangential)
    one["materials"] = one["materials"][:1]
    one["domain"]["wall_material"] = "a"
    for block in one["particles"]:
        block["material"] = "a"
    sim1, g1 = gathered(one, 300)
    sim2, g2 = gathered(column_pair(tangential=tangential), 300)
    assert sim1.model.tables is None and sim2.model.tables is not None
    assert g1["velocity"].any() and set(g2["material"]) == {0, 1}
    for k in g1:
        np.testing.assert_array_equal(g1[k], g2[k], err_msg=k)


@pytest.mark.parametrize("selection", ["grid", "prefix"])
def test_two_materials_k_devices_equal_one_device(selection):
    """Glass-like and steel-like densities (2500 / 7800), 1 device against 2: bitwise."""
    _, one = gathered(column_pair(7800.0), 300)
    sim, two = gathered(column_pair(7800.0, devices=2, selection=selection, rebalance_every=100), 300)
    assert sum(d["received"] for d in sim.stats["devices"]) > 0  # ghosts and migrants crossed the plane
    for k in one:
        np.testing.assert_array_equal(one[k], two[k], err_msg=k)
    assert np.array_equal(two["material"], (two["id"] >= len(two["id"]) // 2).astype(np.int32))


@pytest.fixture(scope="module")
def two_material_run(tmp_path_factory):
    """column_pair with steel-like b as a scene file, and its 200-step CLI run (1 device)."""
    from test_cli import dem

    base = tmp_path_factory.mktemp("two")
    scene = Scene.from_dict(column_pair(7800.0))
    path = base / "two.toml"
    path.write_text(scene.to_toml())
    r = dem("run", path, "--steps", 200, "--out", base / "full", *COMMON, cwd=base)
    assert r.returncode == 0, r.stderr
    return scene, path, base / "full"


COMMON = ["--set", "simulation.output_every=50", "--quiet"]
ELEMENTS = ("position", "velocity", "angular_velocity", "id", "radius", "material")


def same_frames(a, b):
    from test_cli import frames_of

    for k in ELEMENTS:
        steps, full = frames_of(a, k)
        got_steps, got = frames_of(b, k)
        assert list(got_steps) == list(steps) == [0, 50, 100, 150, 200]
        np.testing.assert_array_equal(got, full, err_msg=k)


def test_two_materials_restart_is_bitwise(two_material_run, tmp_path):
    """CLI: 200 steps straight against 100 + a restart from the checkpoint; the checkpoint keeps
    every sphere's material."""
    from test_cli import dem
    from test_io import check_xdmf

    scene, path, full = two_material_run
    with h5py.File(full / "traj.h5") as f:  # traj.h5 names each sphere's material
        assert list(f["parameters"].attrs["material_names"]) == ["a", "b"]
        ids = f["particles/all/id/value"][()]
        np.testing.assert_array_equal(f["particles/all/material/value"][()], scene.particle_materials[ids])
    check_xdmf(full / "traj.xdmf", full / "traj.h5", 5)
    assert 'Attribute Name="material"' in (full / "traj.xdmf").read_text()
    r = dem("run", path, "--steps", 100, "--out", tmp_path / "half", *COMMON, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "half" / "checkpoint.h5") as f:
        np.testing.assert_array_equal(f["material"][()], scene.particle_materials[f["id"][()]])
    r = dem("run", "--restart", tmp_path / "half" / "checkpoint.h5", "--steps", 200, "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    same_frames(full, tmp_path / "half")


MPIRUN = __import__("shutil").which("mpirun", path=str(Path(sys.executable).parent)) or \
    __import__("shutil").which("mpirun")


@pytest.mark.skipif(MPIRUN is None, reason="no mpirun")
def test_two_materials_on_mpi_ranks_equal_one_device(two_material_run, tmp_path):
    """2 MPI ranks (a slab each; the material index travels in the host buffers) against the
    1-device run: the same frames, bit for bit."""
    pytest.importorskip("mpi4py")
    import subprocess

    _, path, full = two_material_run
    done = subprocess.run([MPIRUN, "-n", "2", str(Path(sys.executable).parent / "dem-warp"), "run", str(path),
                           "--devices", "1", "--steps", "200", "--out", str(tmp_path / "mpi"), *COMMON],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    same_frames(full, tmp_path / "mpi")


# --------------------------------------------------------------------------- bad values

BAD = [
    # (what to change, key named, text of the problem)
    (lambda d: d["particles"][0].update(material="glas"), "particles[0].material = \"glas\"",
     "unknown material; the scene's are 'glass', 'steel'; did you mean 'glass'?"),
    (lambda d: d["domain"].update(walls=["z-"], wall_material="iron"), "domain.wall_material = \"iron\"",
     "unknown material; the scene's are 'glass', 'steel', 'rigid'"),
    (lambda d: d["domain"].update(planes=[{"point": [0, 0, 0.9], "normal": [0, 0, -1], "material": "wood"}]),
     "domain.planes[0].material = \"wood\"", "unknown material"),
    (lambda d: d["contact"].update(pairs=[{"materials": ["glass", "brass"], "restitution": 0.5}]),
     "contact.pairs[0].materials = \"brass\"", "unknown material; the scene's are 'glass', 'steel'"),
    (lambda d: d["contact"].update(pairs=[{"materials": ["glass"]}]), "contact.pairs[0].materials = [\"glass\"]",
     "must be a list of 2 material names"),
    (lambda d: d["contact"].update(pairs=[{"materials": ["glass", "steel"], "restitution": 1.5}]),
     "contact.pairs[0].restitution = 1.5", "must be a number in (0, 1]"),
    (lambda d: d["contact"].update(pairs=[{"materials": ["glass", "steel"], "friction": -0.1}]),
     "contact.pairs[0].friction = -0.1", "must be a number >= 0"),
    (lambda d: d["contact"].update(pairs=[{"materials": ["glass", "steel"]}, {"materials": ["steel", "glass"]}]),
     "contact.pairs[1].materials = [\"steel\", \"glass\"]", "this pair is already given"),
    (lambda d: d["materials"][1].update(name="glass"), "materials[1].name = \"glass\"", "must be unique"),
    (lambda d: d["materials"][1].update(name="rigid"), "materials[1].name = \"rigid\"", "not 'rigid'"),
    (lambda d: d["materials"][0].update(density=-1.0), "materials[0].density = -1.0", "must be a number > 0"),
    (lambda d: d["materials"][0].update(restitution=0.0), "materials[0].restitution = 0.0", "must be a number in (0, 1]"),
    (lambda d: d["materials"][1].pop("youngs_modulus"), "materials[1].youngs_modulus", "missing; required"),
    (lambda d: d["contact"].update(model="hertz") or d["materials"][0].update(stiffness=1e4),
     "materials[0].stiffness = 10000.0", "only allowed for contact.model 'hooke'"),
    (lambda d: d["materials"][0].update(model="hooke"), "materials[0].model = \"hooke\"", "unknown key"),
    (lambda d: d.update(material={"model": "hooke", "density": 1.0, "stiffness": 1.0}), "materials",
     "give [material] (one material) or [[materials]]"),
    (lambda d: d.pop("contact"), "contact", "missing; [[materials]] needs a [contact] section"),
    (lambda d: d["insertions"][0].update(material="sand"), "insertions[0].material = \"sand\"", "unknown material"),
    (lambda d: d["domain"].update(walls=["z-"], wall_material={"x+": "steel"}), "domain.wall_material.x+ = \"x+\"",
     "must be one of 'z-'"),
    (lambda d: d["domain"].update(walls=["z-"], wall_material=3), "domain.wall_material = 3",
     'must be a material name or "rigid", or a table {face = name}'),
    (lambda d: d.pop("materials") and d.pop("contact"), "material", "missing; the [material] section is required "
     "(or [[materials]] with [contact])"),
]


@pytest.mark.parametrize("change, key, problem", BAD, ids=[b[1] for b in BAD])
def test_bad_material_values_are_one_line(change, key, problem):
    d = two_material_dict([GLASS, STEEL], insertions=[{"kind": "box", "lower": [0.5, 0.5, 0.5], "upper": [0.6, 0.6, 0.6],
                                                       "radius": R, "rate": 10.0}])
    Scene.from_dict(d, source="m.toml")  # valid before the change
    change(d)
    with pytest.raises(SceneError) as info:
        Scene.from_dict(d, source="m.toml")
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"m.toml: {key}"), text
    assert problem in text, text


def test_outlet_mass_counts_each_material_density():
    """Spheres of densities 2500 and 7800 leave through an open face: the outlet's mass is the sum
    of m = rho 4/3 pi r^3 by NumPy, within 1e-6 (the tally's float32 density ratio, 6e-8 relative,
    and its fixed point, 2^-40 of a largest sphere each)."""
    radii = [R, 0.6 * R, 0.8 * R]
    blocks = [{"kind": "list", "radius": radii, "positions": [[-0.5 + 0.1 * j, 0, -0.9] for j in range(3)],
               "velocities": [[0, 0, -1.0]] * 3, "material": "a"},
              {"kind": "list", "radius": radii, "positions": [[0.2 + 0.1 * j, 0, -0.9] for j in range(3)],
               "velocities": [[0, 0, -1.0]] * 3, "material": "b"}]
    d = two_material_dict([A, B], particles=blocks, simulation={"dt": 1e-4, "steps": 2000},
                          outlets=[{"kind": "face", "face": "z-", "name": "floor"}])
    sim = dw.Simulation(Scene.from_dict(d))
    sim.step(2000)
    count, mass = sim.lifecycle_totals()["removed"]["floor"]
    expected = sum(rho * 4 / 3 * math.pi * np.sum(np.float32(radii).astype(np.float64) ** 3) for rho in (2500.0, 7800.0))
    assert count == 6 and mass == pytest.approx(expected, rel=1e-6)


def test_insertion_of_a_material():
    """An insertion of material b (mass rate) adds spheres that carry b's index, and its mass is
    counted with b's density (by NumPy from the inserted radii, to float32 radius rounding)."""
    blocks = [{"kind": "list", "radius": R, "positions": [[-0.5, 0, 0]], "material": "a"}]
    d = two_material_dict([A, B], particles=blocks, simulation={"dt": 1e-4, "steps": 10},
                          insertions=[{"kind": "box", "lower": [0.0, 0.0, 0.0], "upper": [0.2, 0.2, 0.2], "radius": R,
                                       "mass_rate": 100.0, "interval": 0.0005, "material": "b", "seed": 4}])
    sim = dw.Simulation(Scene.from_dict(d))
    sim.step(10)
    g = sim.gather()
    new = g["id"] >= 1
    assert new.sum() > 1 and np.all(g["material"][new] == 1) and g["material"][~new].tolist() == [0]
    count, mass = sim.lifecycle_totals()["inserted"]
    assert count == new.sum()
    expected = 7800.0 * 4 / 3 * math.pi * np.sum(g["radius"][new].astype(np.float64) ** 3)
    assert mass == pytest.approx(expected, rel=1e-6)
