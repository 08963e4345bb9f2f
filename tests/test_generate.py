"""Particle generation (dem_warp/generate.py): size distributions against their analytic laws,
dense fills against a brute-force overlap check, determinism, and the errors of bad size keys
and impossible packings. Pure NumPy: no Warp kernel is compiled here."""

import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest

from dem_warp import generate
from dem_warp.scene import Scene, SceneError

#: KS significance: a correct sampler fails a fixed-seed test with probability ALPHA, so the
#: seeds are fixed; the same test must reject a wrong law (the untruncated one) at this level.
ALPHA = 0.01
N_KS = 20000


def ks_critical(n: int, alpha: float = ALPHA) -> float:
    """Asymptotic Kolmogorov critical value sqrt(-ln(alpha / 2) / 2) / sqrt(n); at n = 20000 the
    exact finite-n value differs from it by under 1 %."""
    return math.sqrt(-math.log(alpha / 2.0) / 2.0) / math.sqrt(n)


def ks_statistic(sample: np.ndarray, cdf) -> float:
    """sup |F_n - F| over the sample, from both sides of each step of the empirical CDF."""
    x = np.sort(sample)
    f = cdf(x)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n)))


_erf = np.vectorize(math.erf)


def normal_cdf(z):
    return 0.5 * (1.0 + _erf(np.asarray(z) / math.sqrt(2.0)))


def truncated(cdf, a, b):
    """The CDF of `cdf` restricted to [a, b]."""
    fa, fb = cdf(a), cdf(b)
    return lambda x: (cdf(x) - fa) / (fb - fa)


def lognormal_log_params(mean, std):
    """mu, sigma of ln r from the mean and std of r: E r = exp(mu + s^2/2), Var r = (exp(s^2) - 1) (E r)^2."""
    s2 = math.log(1.0 + (std / mean) ** 2)
    return math.log(mean) - s2 / 2.0, math.sqrt(s2)


def spec(distribution, **keys):
    return SimpleNamespace(distribution=distribution, **keys)


UNIFORM = spec("uniform", r_min=0.002, r_max=0.005)
NORMAL = spec("normal", r_min=0.002, r_max=0.0045, mean=0.003, std=0.001)
LOGNORMAL = spec("lognormal", r_min=0.0015, r_max=0.006, mean=0.003, std=0.0012)


def law(s):
    """The analytic CDF of a spec (truncated to its range) and of its untruncated parent."""
    if s.distribution == "uniform":
        exact = lambda x: np.clip((x - s.r_min) / (s.r_max - s.r_min), 0, 1)  # noqa: E731
        return exact, lambda x: np.clip((x - s.r_min) / (s.r_max * 1.1 - s.r_min), 0, 1)  # a wrong range
    if s.distribution == "normal":
        parent = lambda x: normal_cdf((x - s.mean) / s.std)  # noqa: E731
    else:
        mu, sg = lognormal_log_params(s.mean, s.std)
        parent = lambda x: normal_cdf((np.log(x) - mu) / sg)  # noqa: E731
    return truncated(parent, s.r_min, s.r_max), parent


@pytest.mark.parametrize("s", [UNIFORM, NORMAL, LOGNORMAL], ids=lambda s: s.distribution)
def test_sampled_radii_follow_the_analytic_cdf(s):
    r = generate.sample_radii(s, N_KS, np.random.default_rng(11))
    assert r.shape == (N_KS,) and r.min() >= s.r_min and r.max() <= s.r_max
    exact, wrong = law(s)
    assert ks_statistic(r, exact) < ks_critical(N_KS)
    assert ks_statistic(r, wrong) > ks_critical(N_KS)  # the test has the power to see the truncation


@pytest.mark.parametrize("distribution", ["normal", "lognormal"])
def test_mean_and_std_are_those_of_the_radius(distribution):
    """With a range too wide to truncate anything (beyond 6 std), the sample's mean and std are
    the given ones: the log-normal's parameters are of r, not of ln r. Tolerance: 5 standard
    errors (std / sqrt(n) for the mean; about std / sqrt(n) times sqrt((kurtosis - 1) / 4) for
    the std: < 2 std / sqrt(n) for the log-normal at cv 0.2, taken as 2)."""
    mean, std, n = 0.01, 0.002, N_KS
    s = spec(distribution, r_min=1e-6, r_max=mean + 8 * std, mean=mean, std=std)
    r = generate.sample_radii(s, n, np.random.default_rng(5))
    assert abs(r.mean() - mean) < 5 * std / math.sqrt(n)
    assert abs(r.std() - std) < 5 * 2 * std / math.sqrt(n)


@pytest.mark.parametrize("fraction_of", ["number", "mass"])
def test_discrete_fractions_by_number_and_by_mass(fraction_of):
    """A bimodal mixture 30 / 70 (radii 1 and 2 mm): by number, the count of each radius; by mass,
    each radius's share of the mass. Tolerance: the count of the small radius is binomial, so
    within 5 sigma of n q (q its number probability), and the mass share within what that count
    range gives."""
    radii, fractions, n = (0.001, 0.002), (0.3, 0.7), N_KS
    s = spec("discrete", radii=radii, fractions=fractions, fraction_of=fraction_of)
    r = generate.sample_radii(s, n, np.random.default_rng(3))
    assert set(np.unique(r)) == set(radii)
    n_small = int(np.sum(r == radii[0]))
    w = np.array(fractions) / (np.array(radii) ** 3 if fraction_of == "mass" else 1.0)
    q = w[0] / w.sum()  # number probability of the small radius, by hand
    sigma = math.sqrt(n * q * (1 - q))
    assert abs(n_small - n * q) < 5 * sigma
    if fraction_of == "mass":
        share = lambda k: k * radii[0] ** 3 / (k * radii[0] ** 3 + (n - k) * radii[1] ** 3)  # noqa: E731
        got = np.sum(r[r == radii[0]] ** 3) / np.sum(r**3)
        assert share(n * q - 5 * sigma) < got < share(n * q + 5 * sigma)
        assert share(n * q - 5 * sigma) < fractions[0] < share(n * q + 5 * sigma)


def test_fixed_radius_and_the_bounds_the_insertion_sampler_reads():
    rng = np.random.default_rng(0)
    state = copy.deepcopy(rng.bit_generator.state)
    np.testing.assert_array_equal(generate.sample_radii(0.004, 5, rng), [0.004] * 5)
    assert rng.bit_generator.state == state  # a fixed radius draws nothing
    assert generate.radius_bounds(0.004) == (0.004, 0.004)
    assert generate.radius_bounds(UNIFORM) == (0.002, 0.005)
    mix = spec("discrete", radii=(0.001, 0.003, 0.002), fractions=(0.5, 0.0, 0.5), fraction_of="number")
    assert generate.radius_bounds(mix) == (0.001, 0.002)  # a radius with fraction 0 never occurs


# --------------------------------------------------------------------------- dense fills in scenes

BOX = [0.1, 0.1, 0.1]


def fill_scene(size=None, radius=None, **keys):
    block = {"kind": "random", "lower": [0, 0, 0], "upper": BOX, **keys}
    block.update({"size": size} if size is not None else {"radius": radius})
    return {"domain": {"lower": [0, 0, 0], "upper": BOX},
            "material": {"model": "hooke", "density": 2500, "youngs_modulus": 1e7},
            "particles": [block]}


def assert_no_overlap_inside(p):
    """Brute force over all pairs: centres at least r_i + r_j apart (exactly: no tolerance), and
    every sphere inside the box."""
    pos, rad = p["position"], p["radius"]
    d = np.sqrt(np.sum((pos[:, None] - pos[None]) ** 2, axis=-1))
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= rad[:, None] + rad[None])
    assert np.all(pos - rad[:, None] >= 0) and np.all(pos + rad[:, None] <= np.array(BOX))


def solid_fraction(p):
    return float(np.sum(4.0 / 3.0 * math.pi * p["radius"] ** 3)) / math.prod(BOX)


# about 1000-1500 spheres at packing 0.5 in BOX, so the brute force stays small
BIMODAL = {"distribution": "discrete", "radii": [0.003, 0.006], "fractions": [0.5, 0.5], "fraction_of": "mass"}
LOGN = {"distribution": "lognormal", "mean": 0.004, "std": 0.0012, "r_min": 0.0025, "r_max": 0.0065}


@pytest.mark.parametrize("case", ["mono", "bimodal", "lognormal"])
def test_dense_fill_reaches_its_packing_without_overlap(case):
    """packing_fraction 0.5 (beyond what random addition alone reaches, about 0.3): the spheres'
    volume is the requested share of the box (the last sphere overshoots by at most its own
    volume), nothing overlaps."""
    size = {"mono": None, "bimodal": BIMODAL, "lognormal": LOGN}[case]
    s = Scene.from_dict(fill_scene(size=size, radius=0.004 if size is None else None, packing_fraction=0.5, seed=1))
    p = s.build_particles()
    largest = 4.0 / 3.0 * math.pi * p["radius"].max() ** 3 / math.prod(BOX)
    assert 0.5 <= solid_fraction(p) <= 0.5 + largest
    assert_no_overlap_inside(p)
    # the voxel is the largest diameter times 1 + skin (the default candidate list's skin 0.1 d)
    assert s.voxel_size == pytest.approx(2 * p["radius"].max() * 1.1, rel=1e-12)
    if size is not None:
        assert len(np.unique(p["radius"])) > 1


def test_same_seed_same_particles_another_seed_others():
    def build(seed):
        return Scene.from_dict(fill_scene(size=LOGN, count=300, seed=seed)).build_particles()

    a, b, c = build(4), build(4), build(5)
    for name in ("position", "radius", "velocity"):
        np.testing.assert_array_equal(a[name], b[name])
    assert not np.array_equal(a["radius"], c["radius"]) and not np.array_equal(a["position"], c["position"])


def test_lattice_with_a_size_distribution_uses_the_largest_radius_for_the_pitch():
    d = fill_scene(size={"distribution": "uniform", "r_min": 0.002, "r_max": 0.004}, count=[5, 5, 5], seed=2)
    d["particles"][0]["kind"] = "lattice"
    s = Scene.from_dict(d)
    p = s.build_particles()
    assert s.particles[0].centre_spacing == 0.008
    np.testing.assert_allclose(p["position"][:2], [[0.004, 0.004, 0.004], [0.012, 0.004, 0.004]])
    assert p["radius"].min() >= 0.002 and p["radius"].max() <= 0.004 and len(np.unique(p["radius"])) == 125
    assert_no_overlap_inside(p)


def test_a_size_table_round_trips_through_toml(tmp_path):
    s = Scene.from_dict(fill_scene(size=BIMODAL, count=200, seed=3))
    path = tmp_path / "s.toml"
    path.write_text(s.to_toml())
    t = Scene.from_toml(path)
    assert t.particles == s.particles
    np.testing.assert_array_equal(t.build_particles()["position"], s.build_particles()["position"])


def test_a_size_sub_table_after_the_block_reads_like_the_inline_table(tmp_path):
    """TOML's [particles.size] after a [[particles]] block is that block's size table."""
    path = tmp_path / "s.toml"
    path.write_text("""
[domain]
lower = [0.0, 0.0, 0.0]
upper = [0.1, 0.1, 0.1]
[material]
model = "hooke"
density = 2500.0
youngs_modulus = 1e7
[[particles]]
kind = "random"
lower = [0.0, 0.0, 0.0]
upper = [0.1, 0.1, 0.1]
count = 200
[particles.size]
distribution = "discrete"
radii = [0.003, 0.006]
fractions = [0.5, 0.5]
fraction_of = "mass"
""")
    assert Scene.from_toml(path).particles == Scene.from_dict(fill_scene(size=BIMODAL, count=200)).particles


def error(d) -> str:
    with pytest.raises(SceneError) as info:
        Scene.from_dict(d, source="s.toml")
    return str(info.value)


def test_an_impossible_packing_is_the_documented_error():
    """0.66 of a box with monodisperse spheres: beyond random close packing (0.64), so relaxation
    cannot remove the overlaps; the error says how far it got and what to change."""
    text = error(fill_scene(radius=0.005, packing_fraction=0.66))
    assert text.startswith("s.toml: particles[0].packing_fraction = 0.66: too dense: placed ")
    assert "relaxation sweeps" in text and "pairs still overlap" in text and "lower the count or enlarge the box" in text
    text = error(fill_scene(radius=0.005, count=3000))  # more sphere volume than box
    assert "particles[0].count = 3000: too dense: 3000 spheres fill 1.57 of the box volume" in text


@pytest.mark.parametrize("size, parts", [
    ({"distribution": "uniform", "r_min": 0.004, "r_max": 0.002},
     ["particles[0].size.r_max = 0.002: must be > particles[0].size.r_min = 0.004"]),
    ({"distribution": "gamma", "r_min": 0.001, "r_max": 0.002},
     ['particles[0].size.distribution = "gamma": must be one of', "'lognormal', 'discrete'"]),
    ({"distribution": "uniform", "r_min": 0.001, "r_max": 0.002, "mean": 0.0015},
     ["particles[0].size.mean = 0.0015: not used by distribution 'uniform'; its keys are distribution, r_min, r_max"]),
    ({"distribution": "normal", "r_min": 0.001, "r_max": 0.002, "mean": 0.01, "std": 0.001},
     ["particles[0].size.std = 0.001: [r_min, r_max] = [0.001, 0.002] holds", "at least 0.001"]),
    ({"distribution": "lognormal", "r_min": 0.001, "r_max": 0.002, "mean": 0.0015},
     ["particles[0].size.std: missing; required: a number > 0"]),
    ({**BIMODAL, "fractions": [0.7, 0.7]}, ["particles[0].size.fractions = [0.7, 0.7]: must sum to 1", "1.4"]),
    ({**BIMODAL, "fractions": [-0.5, 1.5]}, ["particles[0].size.fractions[0] = -0.5: must be a number >= 0"]),
    ({**BIMODAL, "fractions": [1.0]}, ["particles[0].size.fractions = [1.0]: must hold 2 numbers"]),
    ({**BIMODAL, "radii": [0.002, 0.002]}, ["particles[0].size.radii = [0.002, 0.002]: must be a list of distinct"]),
    ({**BIMODAL, "radii": [0.002, -0.004]}, ["particles[0].size.radii[1] = -0.004: must be a number > 0"]),
    ({**BIMODAL, "fraction_of": "volume"}, ['particles[0].size.fraction_of = "volume": must be one of \'number\', \'mass\'']),
    ({"radii": [0.002]}, ["particles[0].size.distribution: missing; required: one of 'uniform'"]),
    (0.003, ["particles[0].size = 0.003: must be a table ([particles.size] with a distribution and its keys)"]),
    ({"distribution": "uniform", "r_min": 0.001, "r_max": 0.06},
     ["particles[0].size.r_max = 0.06: must be <= half the smallest box extent 0.05"]),
])
def test_bad_size_keys_are_one_line_errors(size, parts):
    text = error(fill_scene(size=size, count=10))
    assert text.startswith("s.toml: ") and "\n" not in text
    for part in parts:
        assert part in text, (part, text)


def test_radius_and_size_or_count_and_packing_fraction_not_both():
    d = fill_scene(size=BIMODAL, count=10)
    d["particles"][0]["radius"] = 0.003
    assert "particles[0].size = {" in error(d) and "give particles[0].radius or particles[0].size, not both" in error(d)
    text = error(fill_scene(radius=0.003, count=10, packing_fraction=0.2))
    assert "particles[0].packing_fraction = 0.2: give particles[0].count or particles[0].packing_fraction, not both" in text
    d = fill_scene(radius=0.003, packing_fraction=0.2)
    d["particles"][0]["kind"] = "lattice"
    assert "particles[0].packing_fraction = 0.2: not used by kind 'lattice'" in error(d)


@pytest.mark.parametrize("reach", [0.0, 0.02])
def test_candidate_pairs_equal_a_brute_force(reach):
    """The fill's vectorised pair search (cell levels by size) against all pairs: radii from 0.002
    to 0.05 (several levels), centres clustered so that cells are crowded and empty."""
    rng = np.random.default_rng(9)
    rad = np.concatenate([rng.uniform(0.002, 0.006, 700), rng.uniform(0.03, 0.05, 30)])
    pos = np.concatenate([rng.normal(0.0, 0.05, (400, 3)), rng.uniform(-0.3, 0.3, (330, 3))])
    i, j = generate.candidate_pairs(pos, rad, reach)
    d = np.sqrt(np.sum((pos[:, None] - pos[None]) ** 2, axis=-1))
    bi, bj = np.nonzero(np.triu(d < rad[:, None] + rad[None] + reach, k=1))
    assert len(bi) > 100 and np.all(i < j)
    assert sorted(zip(i.tolist(), j.tolist())) == sorted(zip(bi.tolist(), bj.tolist()))


def test_sphere_grid_finds_every_overlap_across_size_levels():
    """SphereGrid (RSA and list checks) against a brute force: each query sphere, small or large,
    reports an overlap exactly when one exists."""
    rng = np.random.default_rng(2)
    rad = rng.choice([0.002, 0.005, 0.02], 400)
    pos = rng.uniform(0, 0.3, (400, 3))
    grid = generate.SphereGrid(0.02)
    for k in range(300):
        grid.add(k, pos[k].tolist(), float(rad[k]))
    for k in range(300, 400):
        d = np.sqrt(np.sum((pos[:300] - pos[k]) ** 2, axis=1))
        expected = np.any(d < (rad[:300] + rad[k]) * (1 - generate.TOL))
        assert (grid.find_overlap(pos[k].tolist(), float(rad[k])) is not None) == expected
