"""Scene parsing and validation: pure host-side, no Warp kernels."""

import copy
import dataclasses
import math

import numpy as np
import pytest

from dem_warp.materials import critical_time_step
from dem_warp.scene import Plane, Scene, SceneError, load_scene

BASE = {
    "domain": {"lower": [0, 0, 0], "upper": [1, 1, 1], "walls": ["z-"]},
    "material": {"model": "hooke", "density": 2500, "youngs_modulus": 1e7},
    "particles": [{"kind": "lattice", "radius": 0.01, "lower": [0, 0, 0], "upper": [0.2, 0.2, 0.2], "count": [4, 4, 4]}],
}


def scene_dict(**sections):
    """BASE with whole sections replaced (a fresh deep copy each time)."""
    d = copy.deepcopy(BASE)
    d.update(copy.deepcopy(sections))
    return d


def error(d) -> SceneError:
    with pytest.raises(SceneError) as info:
        Scene.from_dict(d, source="s.toml")
    return info.value


def assert_message(e: SceneError, *parts):
    text = str(e)
    assert text.startswith("s.toml: "), text
    for part in parts:
        assert part in text, f"{part!r} not in {text!r}"


def block(**keys):
    return {"kind": "lattice", "radius": 0.01, "lower": [0, 0, 0], "upper": [0.2, 0.2, 0.2], "count": [2, 2, 2], **keys}


def no_overlaps(pos, rad):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return np.all(d >= (rad[:, None] + rad[None]) * (1 - 1e-9))


# --------------------------------------------------------------------------- defaults and API


def test_defaults_and_derived_values():
    s = Scene.from_dict(scene_dict())
    assert s.simulation.steps == 1000 and s.n_steps == 1000
    assert s.simulation.gravity == (0.0, 0.0, 0.0) and s.material.poisson_ratio == 0.3
    assert s.material.density == 2500.0 and isinstance(s.material.density, float)
    assert s.devices.count == 1 and s.output.dir is None and s.domain.walls == ("z-",)
    # the default neighbour list is the skin one: the voxel is d (1 + skin), skin 0.1 d by default
    assert s.neighbor.list == "skin" and s.neighbor.skin == 0.1
    assert s.n_particles == 64 and s.radius_min == s.radius_max == 0.01 and s.voxel_size == pytest.approx(0.022)
    assert s.dt == pytest.approx(0.1 * critical_time_step(s.material, 0.01))
    assert s.source == "<dict>"
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.material = None


def test_duration_gives_ceil_steps():
    s = Scene.from_dict(scene_dict(simulation={"duration": 0.01, "dt": 3e-5}))
    assert s.simulation.steps is None and s.n_steps == math.ceil(0.01 / 3e-5)
    assert Scene.from_dict(scene_dict(simulation={"duration": 1e-3, "dt": 1e-5})).n_steps == 100


def test_build_particles_cached_and_read_only():
    s = Scene.from_dict(scene_dict())
    a, b = s.build_particles(), s.build_particles()
    assert a["position"] is b["position"] and a["position"].shape == (64, 3) and a["radius"].dtype == np.float64
    with pytest.raises(ValueError):
        a["position"][0, 0] = 1.0


def test_hooke_with_stiffness_only():
    s = Scene.from_dict(scene_dict(material={"model": "hooke", "density": 1000, "stiffness": 1e4}))
    assert s.material.youngs_modulus is None and s.material.stiffness == 1e4 and s.dt > 0


def test_plane_normal_is_normalised():
    s = Scene.from_dict(scene_dict(domain={**BASE["domain"], "planes": [{"point": [0, 0, 0], "normal": [0, 3, 4]}]}))
    assert s.domain.planes == (Plane(point=(0.0, 0.0, 0.0), normal=(0.0, 0.6, 0.8)),)


# --------------------------------------------------------------------------- lattice / random / list placement


def test_lattice_2x2x1_exact_centres():
    d = scene_dict(particles=[block(radius=0.1, upper=[1, 1, 1], count=[2, 2, 1], spacing=0.3, velocity=[1, 0, 0])])
    p = Scene.from_dict(d).build_particles()
    expected = [[0.1, 0.1, 0.1], [0.4, 0.1, 0.1], [0.1, 0.4, 0.1], [0.4, 0.4, 0.1]]
    np.testing.assert_allclose(p["position"], expected)
    np.testing.assert_array_equal(p["velocity"], [[1, 0, 0]] * 4)
    np.testing.assert_array_equal(p["radius"], [0.1] * 4)


def test_lattice_count_n_fills_a_clipped_cube_x_fastest():
    # 0.05 wide in x: 2 sites of pitch 0.02 fit; count 7 -> a 2 x 2 x 2 cube, stopped at 7
    d = scene_dict(particles=[block(upper=[0.05, 0.5, 0.5], count=7)])
    pos = Scene.from_dict(d).build_particles()["position"]
    ijk = np.rint((pos - 0.01) / 0.02).astype(int)
    assert ijk.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1]]
    # count 10 in a large box -> side 3: x runs 0..2 first
    pos = Scene.from_dict(scene_dict(particles=[block(upper=[1, 1, 1], count=10)])).build_particles()["position"]
    np.testing.assert_allclose(pos[:4], [[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.05, 0.01, 0.01], [0.01, 0.03, 0.01]])
    np.testing.assert_allclose(pos[9], [0.01, 0.01, 0.03])


def test_lattice_jitter_inside_box_without_overlap_and_seeded():
    def build(seed):
        d = scene_dict(particles=[block(upper=[0.2, 0.2, 0.2], count=[5, 5, 5], jitter=0.4, seed=seed)])
        return Scene.from_dict(d).build_particles()

    a, b, c = build(1), build(1), build(2)
    np.testing.assert_array_equal(a["position"], b["position"])
    assert not np.array_equal(a["position"], c["position"])
    assert no_overlaps(a["position"], a["radius"])
    assert np.all(a["position"] - 0.01 >= 0) and np.all(a["position"] + 0.01 <= 0.2)


def test_random_block_inside_box_no_overlap_and_seeded():
    def build(seed):
        b = {"kind": "random", "radius": 0.02, "lower": [0.1, 0.1, 0.1], "upper": [0.5, 0.5, 0.5], "count": 300, "seed": seed}
        return Scene.from_dict(scene_dict(particles=[b])).build_particles()

    a, b, c = build(7), build(7), build(8)
    assert a["position"].shape == (300, 3)
    np.testing.assert_array_equal(a["position"], b["position"])
    assert not np.array_equal(a["position"], c["position"])
    assert no_overlaps(a["position"], a["radius"])
    assert np.all(a["position"] - 0.02 >= 0.1) and np.all(a["position"] + 0.02 <= 0.5)


def test_list_block_per_particle_radius_and_velocities():
    b = {"kind": "list", "radius": [0.01, 0.02], "positions": [[0.5, 0.5, 0.5], [0.5, 0.5, 0.53]],
         "velocities": [[0, 0, 1], [0, 0, -1]]}
    s = Scene.from_dict(scene_dict(particles=[BASE["particles"][0], b]))
    p = s.build_particles()
    assert s.n_particles == 66 and s.radius_max == 0.02 and s.voxel_size == pytest.approx(0.044)  # d (1 + skin 0.1)
    np.testing.assert_array_equal(p["radius"][-2:], [0.01, 0.02])
    np.testing.assert_array_equal(p["velocity"][-1], [0, 0, -1])


# --------------------------------------------------------------------------- round trips and overrides


def full_dict():
    return scene_dict(
        simulation={"dt": 2e-5, "duration": 0.01, "gravity": [0, 0, -9.81], "output_every": 7, "force_dt": True},
        domain={**BASE["domain"], "planes": [{"point": [0, 0, 0.1], "normal": [1, 1, 1]},
                                             {"point": [1, 1, 1], "normal": [0, 0, -1]}]},
        material={"model": "hertz", "density": 2500, "youngs_modulus": 1e7, "restitution": 0.9, "friction": 0.4},
        particles=[
            block(count=9, jitter=0.1, seed=4),
            {"kind": "random", "radius": 0.015, "lower": [0.5, 0, 0], "upper": [1, 0.5, 0.5], "count": 40,
             "velocity": [0, 0, -1]},
            {"kind": "list", "radius": [0.01, 0.012], "positions": [[0.3, 0.8, 0.8], [0.3, 0.8, 0.9]],
             "velocities": [[1, 2, 3], [4, 5, 6]]},
        ],
        devices={"count": 2, "kind": "cuda", "selection": "prefix", "rebalance_every": 10, "strict_courant": True},
        output={"dir": 'runs/a "quoted" dir', "checkpoint_every": 3},
    )


def test_dict_round_trip():
    s = Scene.from_dict(full_dict())
    again = Scene.from_dict(s.to_dict())
    assert again == s
    np.testing.assert_array_equal(again.build_particles()["position"], s.build_particles()["position"])
    assert isinstance(s.to_dict()["particles"][2]["positions"], list)


def test_toml_round_trip(tmp_path):
    s = Scene.from_dict(full_dict())
    path = tmp_path / "scene.toml"
    path.write_text(s.to_toml())
    loaded = load_scene(path)
    assert loaded == s and loaded.source == str(path)
    assert Scene.from_toml(path) == s


def test_overrides():
    s = Scene.from_dict(scene_dict(simulation={"duration": 0.5}))
    t = s.with_overrides(["material.friction=0.3", "particles[0].count=[4,4,2]", "simulation.steps=50", "devices.kind=cuda"])
    assert t.material.friction == 0.3 and t.particles[0].count == (4, 4, 2) and t.n_particles == 32
    assert t.simulation.steps == 50 and t.simulation.duration is None and t.devices.kind == "cuda"
    assert s.material.friction == 0.0 and s.simulation.duration == 0.5  # the original is untouched
    # a radius override re-derives the default lattice spacing
    assert t.with_overrides(["particles[0].radius=0.02"]).particles[0].centre_spacing == 0.04


@pytest.mark.parametrize(
    "override, parts",
    [
        ("particles[3].count=2", ["particles[3].count = 2", "particles[3].count=2", "particles has 1 entries"]),
        ("nosuch.key=1", ["nosuch.key = 1", "has no table 'nosuch'"]),
        ("material..x", ["material..x", "expected key.path=value"]),
        ("material.restitutoin=0.3", ["material.restitutoin = 0.3 (from --set)", "did you mean 'restitution'?"]),
        ("material.restitution=2", ["material.restitution = 2 (from --set)", "(0, 1]"]),
    ],
)
def test_bad_overrides(override, parts):
    with pytest.raises(SceneError) as info:
        Scene.from_dict(scene_dict(), source="s.toml").with_overrides([override])
    assert_message(info.value, *parts)


# --------------------------------------------------------------------------- errors


def test_unknown_key_suggests_closest():
    e = error(scene_dict(material={**BASE["material"], "restitutoin": 0.5}))
    assert_message(e, "material.restitutoin = 0.5", "unknown key", "did you mean 'restitution'?")
    assert (e.source, e.key, e.value) == ("s.toml", "material.restitutoin", 0.5)


def test_unknown_section_suggests_closest():
    assert_message(error(scene_dict(simulaton={})), "simulaton", "unknown section", "did you mean 'simulation'?")


def test_unknown_key_in_block_and_key_of_another_kind():
    assert_message(error(scene_dict(particles=[block(jiter=0.1)])), "particles[0].jiter = 0.1", "did you mean 'jitter'?")
    rnd = {"kind": "random", "radius": 0.01, "lower": [0, 0, 0], "upper": [1, 1, 1], "count": 3, "spacing": 0.1}
    assert_message(error(scene_dict(particles=[rnd])), "particles[0].spacing = 0.1", "not used by kind 'random'")


def test_missing_required():
    d = scene_dict()
    del d["domain"]
    assert_message(error(d), "domain", "required")
    assert_message(error(scene_dict(material={"model": "hooke", "youngs_modulus": 1e7})),
                   "material.density", "required", "a number > 0")
    assert_message(error(scene_dict(material={"model": "hertz", "density": 1.0})), "material.youngs_modulus", "required")
    assert_message(error(scene_dict(particles=[])), "particles = []", "non-empty array of tables")


@pytest.mark.parametrize(
    "section, key, value, allowed",
    [
        ("material", "density", True, "a number > 0"),  # bool is not a number
        ("material", "density", "2500", "a number > 0"),
        ("simulation", "steps", 10.0, "an integer >= 0"),  # a float where an int is required
        ("simulation", "gravity", [0, 0], "a list of 3 numbers"),
        ("simulation", "force_dt", 1, "true or false"),
        ("output", "dir", 3, "a string"),
    ],
)
def test_wrong_types(section, key, value, allowed):
    d = scene_dict()
    d.setdefault(section, {})[key] = value
    e = error(d)
    assert e.key == f"{section}.{key}" and e.value == value
    assert_message(e, f"{section}.{key} = ", allowed)


@pytest.mark.parametrize(
    "section, key, value, shown, allowed",
    [
        ("material", "restitution", 1.5, "1.5", "(0, 1]"),
        ("material", "restitution", 0, "0", "(0, 1]"),
        ("material", "poisson_ratio", 0.5, "0.5", "(-1, 0.5)"),
        ("material", "friction", -0.1, "-0.1", ">= 0"),
        ("material", "friction_damping", 0, "0", "> 0"),
        ("simulation", "dt_fraction", 0, "0", "> 0"),
        ("simulation", "steps", -1, "-1", ">= 0"),
        ("simulation", "duration", 0, "0", "> 0"),
        ("simulation", "output_every", 0, "0", ">= 1"),
        ("simulation", "max_overlap", 1.5, "1.5", "(0, 1]"),
        ("devices", "count", 0, "0", ">= 1"),
        ("devices", "rebalance_every", -1, "-1", ">= 0"),
        ("output", "checkpoint_every", -2, "-2", ">= 0"),
    ],
)
def test_out_of_range(section, key, value, shown, allowed):
    d = scene_dict()
    d.setdefault(section, {})[key] = value
    assert_message(error(d), f"{section}.{key} = {shown}: must be ", allowed)


@pytest.mark.parametrize(
    "section, key, value, allowed",
    [
        ("material", "model", "hook", "did you mean 'hooke'?"),
        ("simulation", "integrator", "rk4", "'symplectic_euler'"),
        ("devices", "kind", "gpu", "'cpu', 'cuda'"),
        ("devices", "selection", "all", "'grid', 'prefix'"),
        ("devices", "split_axis", "y", "'x'"),
    ],
)
def test_bad_choices(section, key, value, allowed):
    d = scene_dict()
    d.setdefault(section, {})[key] = value
    assert_message(error(d), f'{section}.{key} = "{value}": must be one of', allowed)


def test_block_value_errors():
    assert_message(error(scene_dict(particles=[block(jitter=0.5)])), "particles[0].jitter = 0.5", "[0, 0.5)")
    assert_message(error(scene_dict(particles=[block(spacing=0.015)])), "particles[0].spacing = 0.015", ">= 2 * radius")
    assert_message(error(scene_dict(particles=[block(count=[2, 2.0, 2])])), "particles[0].count[1] = 2.0", "an integer >= 1")
    assert_message(error(scene_dict(particles=[block(kind="grid")])),
                   'particles[0].kind = "grid"', "'lattice', 'random', 'list'")
    assert_message(error(scene_dict(particles=[block(upper=[0.2, 0, 0.2])])),
                   "particles[0].upper = [0.2, 0, 0.2]", "must be > particles[0].lower")
    lst = {"kind": "list", "radius": [0.01], "positions": [[0.5, 0.5, 0.5], [0.7, 0.5, 0.5]]}
    assert_message(error(scene_dict(particles=[lst])), "particles[0].radius = [0.01]", "one per position")
    lst = {"kind": "list", "radius": 0.01, "positions": [[0.5, 0.5, 0.5]], "velocities": []}
    assert_message(error(scene_dict(particles=[lst])), "particles[0].velocities = []", "must hold 1")


def test_steps_and_duration_together():
    assert_message(error(scene_dict(simulation={"steps": 10, "duration": 1.0})), "simulation.duration = 1.0", "not both")


def test_material_stiffness_only_for_hooke():
    d = scene_dict(material={"model": "hertz", "density": 1.0, "youngs_modulus": 1e7, "stiffness": 1e4})
    assert_message(error(d), "material.stiffness = 10000.0", "only allowed for model 'hooke'")


def test_domain_errors():
    dom = BASE["domain"]
    assert_message(error(scene_dict(domain={**dom, "upper": [1, 0, 1]})), "domain.upper = [1, 0, 1]", "must be > domain.lower")
    assert_message(error(scene_dict(domain={**dom, "walls": ["x-", "x-"]})), 'domain.walls = ["x-", "x-"]', "duplicate")
    assert_message(error(scene_dict(domain={**dom, "walls": ["x"]})), 'domain.walls[0] = "x"', "'x-', 'x+'")
    zero = {**dom, "planes": [{"point": [0, 0, 0], "normal": [0, 0, 0]}]}
    assert_message(error(scene_dict(domain=zero)), "domain.planes[0].normal = [0, 0, 0]", "non-zero")


def test_particles_outside_domain():
    assert_message(error(scene_dict(particles=[block(lower=[0.9, 0, 0], upper=[1.1, 0.2, 0.2], count=[10, 1, 1])])),
                   "particles[0] = [1.01, 0.01, 0.01]", "leaves the domain", "[0.0, 0.0, 0.0]..[1.0, 1.0, 1.0]")
    lst = {"kind": "list", "radius": 0.1, "positions": [[0.5, 0.5, 0.5], [0.5, 0.5, 0.95]]}
    assert_message(error(scene_dict(particles=[lst])), "particles[0].positions[1] = [0.5, 0.5, 0.95]", "leaves the domain")


def test_blocks_overlap_but_may_touch():
    touching = scene_dict(particles=[block(), block(lower=[0.04, 0, 0], upper=[0.2, 0.2, 0.2])])
    assert Scene.from_dict(touching).n_particles == 16  # first block's spheres end at x = 0.04
    overlapping = scene_dict(particles=[block(), block(lower=[0.03, 0, 0], upper=[0.2, 0.2, 0.2])])
    assert_message(error(overlapping), "particles[1] = [[0.03, 0.0, 0.0], [0.07", "overlaps that of particles[0]")


def test_list_particles_overlap():
    lst = {"kind": "list", "radius": 0.1, "positions": [[0.2, 0.2, 0.2], [0.4, 0.2, 0.2], [0.5, 0.2, 0.2]]}
    assert_message(error(scene_dict(particles=[lst])),
                   "particles[0].positions[2] = [0.5, 0.2, 0.2]", "overlaps particles[0].positions[1]")


def test_large_list_overlap_found():
    g = np.stack(np.meshgrid(*[np.arange(14) * 0.05 + 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)  # 2744 > 2000
    lst = {"kind": "list", "radius": 0.025, "positions": g.tolist()}
    assert Scene.from_dict(scene_dict(particles=[lst])).n_particles == 2744  # a touching grid is fine
    lst["positions"][2000] = [g[1999][0], g[1999][1], g[1999][2] + 0.04]
    assert_message(error(scene_dict(particles=[lst])), "particles[0].positions[2000]", "overlaps particles[0].positions[1999]")


def test_impossible_lattice_counts():
    # 0.2 box, pitch 0.02: (n-1)*0.02 + 0.02 <= 0.2 -> at most 10 per axis
    assert_message(error(scene_dict(particles=[block(count=[10, 11, 1])])),
                   "particles[0].count = [10, 11, 1]", "11 particles along y", "0.22 > the box extent 0.2", "at most 10 fit")
    assert_message(error(scene_dict(particles=[block(count=1001)])), "particles[0].count = 1001", "only 1000 lattice sites")


def test_random_too_dense():
    b = {"kind": "random", "radius": 0.05, "lower": [0, 0, 0], "upper": [0.2, 0.2, 0.2], "count": 100}
    e = error(scene_dict(particles=[b]))
    assert_message(e, "particles[0].count = 100", "too dense: 100 spheres fill 6.54 of the box volume")


def test_dt_above_stability_limit():
    s = Scene.from_dict(scene_dict())
    limit = critical_time_step(s.material, 0.01)
    e = error(scene_dict(simulation={"dt": 2 * limit}))
    assert_message(e, f"simulation.dt = {2 * limit!r}", f"{limit:.6g}", "lower simulation.dt", "simulation.force_dt = true")
    assert_message(error(scene_dict(simulation={"dt_fraction": 1.5})), "simulation.dt_fraction = 1.5", "stability limit")
    forced = Scene.from_dict(scene_dict(simulation={"dt": 2 * limit, "force_dt": True}))
    assert forced.dt == 2 * limit


def test_too_many_devices():
    # x extent 1, voxel d (1 + skin) = 0.022 (the default skin 0.1 d) -> 45 whole columns -> at most 22
    # devices; the every-step grid's voxel 0.02 -> 50 columns -> at most 25
    assert Scene.from_dict(scene_dict(devices={"count": 22})).devices.count == 22
    assert_message(error(scene_dict(devices={"count": 23})), "devices.count = 23", "45 voxel columns", "at most 22")
    every_step = {"neighbor": {"list": "every_step"}}
    assert Scene.from_dict(scene_dict(devices={"count": 25}, **every_step)).devices.count == 25
    assert_message(error(scene_dict(devices={"count": 26}, **every_step)), "50 voxel columns", "at most 25")


def test_toml_syntax_error_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[material\nmodel = 1\n")
    with pytest.raises(SceneError, match=r"bad\.toml: invalid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match=r"nope\.toml: cannot read scene file"):
        load_scene(tmp_path / "nope.toml")


def test_error_from_toml_names_file(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text(Scene.from_dict(scene_dict()).to_toml().replace("restitution = 0.5", "restitution = 1.5"))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value) == f"{path}: material.restitution = 1.5: must be a number in (0, 1]"


# --------------------------------------------------------------------------- issue 4 extensions


def test_courant_guard_default_and_values():
    assert Scene.from_dict(scene_dict()).devices.courant_guard is True
    assert Scene.from_dict(scene_dict(devices={"courant_guard": False})).devices.courant_guard is False
    assert_message(error(scene_dict(devices={"courant_guard": 1})), "devices.courant_guard = 1", "must be true or false")


def test_bounded_plane_parses_round_trips_and_reaches_the_model():
    from dem_warp.model import UNBOUNDED, Model

    planes = [{"point": [0, 0, 0.1], "normal": [0, 0, 1], "upper": [0.4, 1, 1]},
              {"point": [0, 0, 0.1], "normal": [0, 0, 1], "lower": [0.6, 0, 0], "upper": [1, 1, 1]}]
    s = Scene.from_dict(scene_dict(domain={**BASE["domain"], "planes": planes}))
    left, right = s.domain.planes
    assert left.lower is None and left.upper == (0.4, 1.0, 1.0)
    assert right.lower == (0.6, 0.0, 0.0) and right.upper == (1.0, 1.0, 1.0)
    assert Scene.from_dict(__import__("tomllib").loads(s.to_toml())) == s  # None bounds stay absent
    walls = Model.from_scene(s).walls[1:]  # after the z- box wall
    assert walls[0].lo == (-UNBOUNDED,) * 3 and walls[0].hi == (0.4, 1.0, 1.0)
    assert walls[1].lo == (0.6, 0.0, 0.0) and walls[1].hi == (1.0, 1.0, 1.0)
    assert Scene.from_dict(scene_dict(domain={**BASE["domain"], "planes": planes[:1]})).domain.planes[0] == Plane(
        point=(0.0, 0.0, 0.1), normal=(0.0, 0.0, 1.0), upper=(0.4, 1.0, 1.0))


def test_bounded_plane_errors():
    bad = [{"point": [0, 0, 0], "normal": [0, 0, 1], "lower": [0.5, 0, 0], "upper": [0.4, 1, 1]}]
    assert_message(error(scene_dict(domain={**BASE["domain"], "planes": bad})),
                   "domain.planes[0].upper = [0.4, 1, 1]", "must be >= domain.planes[0].lower")
    bad = [{"point": [0, 0, 0], "normal": [0, 0, 1], "lower": [0.5, 0]}]
    assert_message(error(scene_dict(domain={**BASE["domain"], "planes": bad})),
                   "domain.planes[0].lower", "must be a list of 3 numbers")
    bad = [{"point": [0, 0, 0], "normal": [0, 0, 1], "uper": [1, 1, 1]}]
    assert_message(error(scene_dict(domain={**BASE["domain"], "planes": bad})), "did you mean 'upper'?")


def test_output_section():
    s = Scene.from_dict(scene_dict(output={"dir": "runs/x", "checkpoint_every": 5, "overwrite": True}))
    assert (s.output.dir, s.output.checkpoint_every, s.output.overwrite) == ("runs/x", 5, True)
    assert Scene.from_dict(scene_dict()).output.overwrite is False
    assert_message(error(scene_dict(output={"overwrite": "yes"})), "output.overwrite", "must be true or false")
    assert_message(error(scene_dict(output={"dir": " "})), "output.dir", "non-empty path")
    assert_message(error(scene_dict(output={"checkpoint_every": -1})), "output.checkpoint_every", ">= 0")


# --------------------------------------------------------------------------- issue 15: overrides, reference, messages


def test_an_override_rescues_a_file_that_fails_alone(tmp_path):
    """The dt error's own advice given as --set works: overrides apply to the raw file, then the
    scene is validated once."""
    limit = critical_time_step(Scene.from_dict(scene_dict()).material, 0.01)
    path = tmp_path / "fast.toml"
    path.write_text(Scene.from_dict(scene_dict()).to_toml().replace("[simulation]\n", f"[simulation]\ndt = {2 * limit!r}\n"))
    with pytest.raises(SceneError, match="exceeds the stability limit"):
        load_scene(path)
    assert load_scene(path, ["simulation.force_dt=true"]).dt == 2 * limit
    # an optional section the file lacks is created by the override
    assert Scene.from_dict(scene_dict(), overrides=["devices.count=2"]).devices.count == 2


def test_override_order_later_wins_and_steps_duration_switch():
    d = scene_dict(simulation={"duration": 0.5})
    s = Scene.from_dict(d, overrides=["material.friction=0.1", "material.friction=0.2", "simulation.steps=7"])
    assert s.material.friction == 0.2 and s.simulation.steps == 7 and s.simulation.duration is None
    s = Scene.from_dict(d, overrides=["simulation.steps=7", "simulation.duration=0.01"])
    assert s.simulation.steps is None and s.simulation.duration == 0.01
    assert d["simulation"] == {"duration": 0.5}  # the caller's mapping is untouched


def test_override_errors_name_their_origin():
    e = error_with(["material.friction=0.1", ("devices.count=26", "--devices 26")])
    assert_message(e, "devices.count = 26 (from --devices 26)", "at most 22")  # test_too_many_devices
    e = error_with(["material.restitution=0.3", "material.restitution=7"])
    assert_message(e, "material.restitution = 7 (from --set)", "(0, 1]")
    # a file value that fails: no "(from ...)" on it, and the overrides applied are listed
    e = error_with(["material.friction=0.1"], scene_dict(material={**BASE["material"], "density": -1}))
    assert "density = -1:" in str(e) and str(e).endswith("(with --set material.friction=0.1)")
    # an override that writes a whole table owns the errors inside it
    e = error_with(["particles[0].count=[4,4,-1]"])
    assert_message(e, "particles[0].count[2] = -1 (from --set)")


def error_with(overrides, d=None) -> SceneError:
    with pytest.raises(SceneError) as info:
        Scene.from_dict(d or scene_dict(), source="s.toml", overrides=overrides)
    return info.value


def test_a_section_that_is_a_value_says_what_goes_in_the_table():
    assert_message(error(scene_dict(devices=0)), "devices = 0: must be a table ([devices] with keys count, kind, "
                   "selection, split_axis, rebalance_every, strict_courant, courant_guard)")
    assert_message(error(scene_dict(material=3)), "material = 3: must be a table ([material] with keys model, density")


def test_a_folder_as_the_scene_file(tmp_path):
    with pytest.raises(SceneError) as info:
        load_scene(tmp_path)
    assert str(info.value) == f"{tmp_path}: is a folder, not a scene file; give a .toml scene file"
    (tmp_path / "scene.toml").write_text("")
    with pytest.raises(SceneError, match=r"did you mean .*scene\.toml\?"):
        load_scene(tmp_path)


def test_devices_kind_auto_is_the_default():
    from dem_warp.scene import DeviceSpec

    assert Scene.from_dict(scene_dict()).devices.kind == "auto" == DeviceSpec().kind
    assert_message(error(scene_dict(devices={"kind": "gpu"})), "devices.kind = \"gpu\"", "'auto', 'cpu', 'cuda'")


# --------------------------------------------------------------------------- the key reference

from dem_warp import scene as scene_mod  # noqa: E402

SPECS = {"simulation": scene_mod.SimulationSpec, "domain": scene_mod.DomainSpec, "domain.planes": Plane,
         "material": scene_mod.Material, "particles": scene_mod.ParticleBlock, "devices": scene_mod.DeviceSpec,
         "neighbor": scene_mod.NeighborSpec,
         "output": scene_mod.OutputSpec, "particles.size": scene_mod.SizeDistribution,
         "insertions": scene_mod.InsertionSpec, "outlets": scene_mod.OutletSpec,
         "materials": scene_mod.MaterialSpec, "contact": scene_mod.ContactSpec, "contact.pairs": scene_mod.PairSpec,
         "domain.meshes": __import__("dem_warp.mesh", fromlist=["MeshSpec"]).MeshSpec}
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_every_key_is_in_the_schema_with_the_dataclass_default():
    """Each section's dataclass fields are exactly its schema keys (the readers refuse any other
    key, so a new key must get a schema entry, and with it a line in the reference), and the
    Python API's defaults (the dataclass defaults) are the documented ones."""
    assert set(SPECS) == set(scene_mod.SCHEMA)
    for section, cls in SPECS.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        assert set(fields) == set(scene_mod._keys_of(section)), section
        for k in scene_mod.SCHEMA[section]:
            assert k.meaning and k.example, (section, k.name)
            f = fields[k.name]
            # a ParticleBlock holds None for the keys its kind does not use, whatever their default
            if section != "particles" and f.default is not dataclasses.MISSING and k.default is not scene_mod._MISSING:
                assert f.default == k.default, (section, k.name, f.default, k.default)


def test_the_reference_file_is_the_generated_one():
    text = (ROOT / "docs" / "scene-reference.md").read_text()
    assert text == scene_mod.reference() + "\n", "regenerate it: dem-warp keys > docs/scene-reference.md"
    for section, keys in scene_mod.SCHEMA.items():
        for k in keys:
            assert f"| `{k.name}` |" in text


EXAMPLE_BLOCKS = {
    "lattice": {"kind": "lattice", "radius": 0.003, "lower": [0, 0, 0], "upper": [0.08, 0.03, 0.17],
                "count": [12, 4, 25], "spacing": 0.0066, "jitter": 0.05},
    "random": {"kind": "random", "radius": 0.003, "lower": [0, 0, 0], "upper": [0.08, 0.03, 0.17], "count": 50},
    "list": {"kind": "list", "radius": 0.005, "positions": [[-0.01, 0, 0], [0.01, 0, 0]]},
}
EXAMPLE_SIZES = {
    "uniform": {"distribution": "uniform", "r_min": 0.002, "r_max": 0.003},
    "normal": {"distribution": "normal", "r_min": 0.002, "r_max": 0.004, "mean": 0.003, "std": 0.0005},
    "lognormal": {"distribution": "lognormal", "r_min": 0.002, "r_max": 0.004, "mean": 0.003, "std": 0.0005},
    "discrete": {"distribution": "discrete", "radii": [0.002, 0.003], "fractions": [0.5, 0.5], "fraction_of": "mass"},
}
REPLACES = {"size": "radius", "packing_fraction": "count", "mass_rate": "rate"}  # a key given instead of another
EXAMPLE_LIFECYCLE = {  # issue 13: an insertion / outlet of each kind inside example_scene's domain
    "insertions": {"box": {"kind": "box", "lower": [0.0, 0.0, 0.1], "upper": [0.1, 0.05, 0.2], "radius": 0.003,
                           "rate": 100.0},
                   "cylinder": {"kind": "cylinder", "center": [0.2, 0.03, 0.15], "axis": "z", "cylinder_radius": 0.02,
                                "height": 0.03, "radius": 0.003, "rate": 100.0}},
    "outlets": {"face": {"kind": "face", "face": "z-"},
                "box": {"kind": "box", "lower": [0.0, 0.0, 0.1], "upper": [0.1, 0.1, 0.15]},
                "cylinder": {"kind": "cylinder", "center": [0.05, 0.05, 0.12], "axis": "z", "cylinder_radius": 0.02,
                             "height": 0.03}},
}


def example_scene(section, k):
    """A small valid scene with the key's documented example value put in."""
    value = __import__("tomllib").loads(k.example)[k.name]
    kind = k.kinds[0] if section == "particles" else "lattice"
    d = {"domain": {"lower": [-0.05, -0.05, -0.05], "upper": [0.45, 0.1, 0.25]},
         "material": {"model": "hooke", "density": 2500.0, "youngs_modulus": 1e6},
         "particles": [copy.deepcopy(EXAMPLE_BLOCKS[kind])]}
    if section in ("materials", "contact", "contact.pairs") or k.name in ("material", "wall_material"):
        del d["material"]  # issue 13: two materials, glass and steel, named by the example values
        d["contact"] = {"model": "hooke"}
        d["materials"] = [{"name": "glass", "density": 2500.0, "youngs_modulus": 1e6},
                          {"name": "steel", "density": 7800.0, "youngs_modulus": 2e6}]
        if k.name == "wall_material":
            d["domain"]["walls"] = ["z-"]
    plate = str(ROOT / "scenes" / "meshes" / "plate.stl")  # the examples' file names are relative to scenes/
    if section == "domain.planes":
        d["domain"]["planes"] = [{"point": [0, 0, 0], "normal": [0, 0, 1], k.name: value}]
        if k.name == "amplitude":  # a vibration needs a frequency
            d["domain"]["planes"][0]["frequency"] = 30.0
    elif section == "domain.meshes":
        d["domain"]["meshes"] = [{"file": plate, k.name: str(ROOT / "scenes" / value) if k.name == "file" else value}]
    elif k.name == "meshes":
        d["domain"]["meshes"] = [{**m, "file": str(ROOT / "scenes" / m["file"])} for m in value]
    elif section == "particles":
        d["particles"][0].pop(REPLACES.get(k.name), None)
        d["particles"][0][k.name] = value
    elif section in ("insertions", "outlets"):  # the kind the key belongs to, with its required keys
        d[section] = [copy.deepcopy(EXAMPLE_LIFECYCLE[section][k.kinds[0] if k.name != "kind" else value])]
        d[section][0].pop(REPLACES.get(k.name), None)
        d[section][0][k.name] = value
    elif section in ("materials", "contact", "contact.pairs"):
        if section == "contact":
            d["contact"][k.name] = value
        elif section == "materials":
            d["materials"][0][k.name] = value
        else:
            d["contact"]["pairs"] = [{"materials": ["glass", "steel"], k.name: value}]
    elif section == "particles.size":
        base = EXAMPLE_SIZES[value if k.name == "distribution" else k.kinds[0]]
        d["particles"] = [{**EXAMPLE_BLOCKS["random"], "size": {**base, k.name: value}}]
        del d["particles"][0]["radius"]
    else:
        d.setdefault(section, {})[k.name] = value
    return d


@pytest.mark.parametrize("section, name", [(s, k.name) for s, ks in scene_mod.SCHEMA.items() for k in ks])
def test_each_documented_example_is_accepted_and_each_bound_enforced(section, name):
    k = {x.name: x for x in scene_mod.SCHEMA[section]}[name]
    d = example_scene(section, k)
    Scene.from_dict(d)
    if k.type not in ("number", "integer") or not k.bounds:
        return
    for bound, limit in k.bounds.items():  # a value just outside each documented bound is refused
        step = 1 if k.type == "integer" else 0.0
        outside = {"gt": limit, "ge": limit - (step or 1e-9 * max(1.0, abs(limit))), "lt": limit, "le": limit + (step or 1e-3)}
        bad = type(limit)(outside[bound]) if k.type == "integer" else float(outside[bound])
        target = d["domain"]["planes"][0] if section == "domain.planes" else d["domain"]["meshes"][0] if (
            section == "domain.meshes") else d["materials"][0] if (
            section == "materials") else d["contact"]["pairs"][0] if section == "contact.pairs" else (
            d["particles"][0] if section == "particles" else d["particles"][0]["size"] if section == "particles.size"
            else d[section][0] if section in ("insertions", "outlets") else d[section])
        target[k.name] = bad
        with pytest.raises(SceneError) as info:
            Scene.from_dict(d)
        assert k.name in info.value.key and k.allowed_text() in str(info.value), str(info.value)
