"""traj.h5 against the rules of the H5MD 1.1.0 specification and its units module 1.0.0.

The rules below are transcribed from the specification text (h5md-1.1.0 "H5MD metadata",
"Time-dependent data", "Simulation box"; modules/units "Unit attribute", "Unit string", "The SI
unit system"), not from the writer: attribute types are read through the low-level HDF5 API
(fixed-length or variable-length string, scalar or simple dataspace), and each unit string is
parsed with the spec's grammar and reduced to SI base dimensions, so a wrong unit is caught
whatever spelling the writer used.
"""

import getpass
import re

import h5py
import numpy as np
import pytest

from dem_warp.io import TrajectoryWriter
from dem_warp.io.h5md import AUTHOR_ENV
from dem_warp.scene import Scene

SCENE = Scene.from_dict({
    "domain": {"lower": [-1, 0, 0], "upper": [0.2, 0.1, 0.1], "walls": ["z-"]},
    "material": {"model": "hooke", "density": 2000, "stiffness": 1000, "friction": 0.3},
    "particles": [{"kind": "random", "radius": 0.01, "lower": [0, 0, 0], "upper": [0.2, 0.1, 0.1], "count": 12}],
})

# units module, "The SI unit system": symbol -> exponents of (m, kg, s, A, K, mol, cd)
BASE = {"m": (1, 0, 0, 0, 0, 0, 0), "kg": (0, 1, 0, 0, 0, 0, 0), "s": (0, 0, 1, 0, 0, 0, 0),
        "A": (0, 0, 0, 1, 0, 0, 0), "K": (0, 0, 0, 0, 1, 0, 0), "mol": (0, 0, 0, 0, 0, 1, 0),
        "cd": (0, 0, 0, 0, 0, 0, 1)}
DERIVED = {  # the spec's conversion column, in base units
    "rad": "", "sr": "", "Hz": "s-1", "N": "m kg s-2", "Pa": "m-1 kg s-2", "J": "m+2 kg s-2",
    "W": "m+2 kg s-3", "C": "A s", "V": "m+2 kg s-3 A-1", "F": "m-2 kg-1 s+4 A+2",
    "ohm": "m+2 kg s-3 A-2", "S": "m-2 kg-1 s+3 A+2", "Wb": "m+2 kg s-2 A-1", "T": "kg s-2 A-1",
    "H": "m+2 kg s-2 A-2", "degC": "K", "lm": "cd", "lx": "m-2 cd", "Bq": "s-1", "Gy": "m+2 s-2",
    "Sv": "m+2 s-2", "kat": "mol s-1",
}
PREFIXES = ("da", "E", "P", "T", "G", "M", "k", "h", "d", "c", "m", "u", "n", "p", "f", "a")
NUMBER = re.compile(r"^\d+(\.\d+)?([+-]\d+)?$")
SYMBOL = re.compile(r"^([A-Za-z]+)([+-][1-9]\d*)?$")


def _symbol_dimension(symbol: str) -> np.ndarray:
    """A unit symbol, whole or as an SI prefix + symbol (kg itself takes no prefix here)."""
    for name in (symbol,) + tuple(symbol[len(p):] for p in PREFIXES if symbol.startswith(p) and len(symbol) > len(p)):
        if name in BASE:
            return np.array(BASE[name])
        if name in DERIVED:
            return unit_dimension(DERIVED[name]) if DERIVED[name] else np.zeros(7, int)
    raise AssertionError(f"unit symbol {symbol!r} is not in the SI system of the units module")


def unit_dimension(unit: str) -> np.ndarray:
    """The spec's unit string -> exponents of the SI base units; asserts the grammar: factors
    separated by one space, at most one number and only first, each symbol at most once, powers
    signed and non-zero."""
    factors = unit.split(" ")
    dim, seen = np.zeros(7, int), set()
    for k, factor in enumerate(factors):
        if NUMBER.match(factor):
            assert k == 0, f"{unit!r}: a numeric factor must come first"
            continue
        m = SYMBOL.match(factor)
        assert m, f"{unit!r}: {factor!r} is neither a number nor a symbol with a signed power"
        assert m.group(1) not in seen, f"{unit!r}: {m.group(1)} occurs twice"
        seen.add(m.group(1))
        dim = dim + _symbol_dimension(m.group(1)) * int(m.group(2) or 1)
    return dim


def dims(**exps) -> np.ndarray:
    order = ("m", "kg", "s", "A", "K", "mol", "cd")
    return np.array([exps.get(k, 0) for k in order])


def attr_info(obj, name):
    """(is a string, fixed-length, ASCII, scalar dataspace, shape) of an attribute, via HDF5 itself."""
    aid = obj.attrs.get_id(name)
    t, space = aid.get_type(), aid.get_space()
    is_string = isinstance(t, h5py.h5t.TypeStringID)
    return (is_string, is_string and not t.is_variable_str(), is_string and t.get_cset() == h5py.h5t.CSET_ASCII,
            space.get_simple_extent_type() == h5py.h5s.SCALAR, space.shape)


def assert_fixed_scalar_string(obj, name, ascii_only=False):
    is_string, fixed, ascii_, scalar, _ = attr_info(obj, name)
    assert is_string and fixed and scalar, f"{obj.name}@{name}: must be a scalar fixed-length string"
    if ascii_only:
        assert ascii_, f"{obj.name}@{name}: must use the ASCII character set"


def text(obj, name) -> str:
    value = obj.attrs[name]
    return value.decode() if isinstance(value, bytes) else str(value)


def fake_frame(rng, n):
    return {"id": np.arange(n, dtype=np.int32),
            "position": rng.uniform(-1, 0.2, (n, 3)),  # absolute float64, as Simulation.gather()
            "velocity": rng.normal(size=(n, 3)).astype(np.float32),
            "radius": np.full(n, 0.01, np.float32),
            "angular_velocity": rng.normal(size=(n, 3)).astype(np.float32)}


@pytest.fixture(scope="module")
def traj(tmp_path_factory):
    path = tmp_path_factory.mktemp("h5md") / "traj.h5"
    mp = pytest.MonkeyPatch()
    mp.setenv(AUTHOR_ENV, "Ada Lovelace")
    rng = np.random.default_rng(3)
    w = TrajectoryWriter(path, SCENE, n_devices=2, rotation=True, version="1.2.3")
    frames = []
    for k in range(3):
        frames.append(fake_frame(rng, SCENE.n_particles))
        w.write_frame(5 * k, 0.25 * k, frames[-1], [SCENE.n_particles, 0], {"max_overlap_ratio": 0.0})
    w.close()
    mp.undo()
    return path, frames


def test_metadata_group(traj):
    """h5md: version Integer[2] = (1, 1); author/name, creator/name and creator/version
    fixed-length scalar strings; the author is the configured real name."""
    path, _ = traj
    with h5py.File(path, "r") as f:
        h5 = f["h5md"]
        version = h5.attrs["version"]
        assert version.dtype.kind == "i" and version.shape == (2,) and list(version) == [1, 1]
        for group, name in (("author", "name"), ("creator", "name"), ("creator", "version")):
            assert_fixed_scalar_string(h5[group], name)
        assert text(h5["author"], "name") == "Ada Lovelace"
        assert text(h5["creator"], "name") == "dem_warp" and text(h5["creator"], "version") == "1.2.3"


def test_author_default_is_not_the_login_name(tmp_path, monkeypatch):
    """Without DEM_WARP_AUTHOR the name is "unknown": H5MD asks for a real name, never a login."""
    monkeypatch.delenv(AUTHOR_ENV, raising=False)
    w = TrajectoryWriter(tmp_path / "traj.h5", SCENE, n_devices=1, rotation=False, version="0")
    w.close()
    with h5py.File(tmp_path / "traj.h5", "r") as f:
        assert text(f["h5md/author"], "name") == "unknown"
        try:
            login = getpass.getuser()
        except Exception:  # no login name in this container: nothing more to compare
            login = None
        assert login is None or login == "unknown" or text(f["h5md/author"], "name") != login


def test_author_from_the_scene(tmp_path, monkeypatch):
    """output.author names the author when DEM_WARP_AUTHOR is unset (the variable wins)."""
    monkeypatch.delenv(AUTHOR_ENV, raising=False)
    scene = SCENE.with_overrides(['output.author="Grace Hopper"'])
    w = TrajectoryWriter(tmp_path / "traj.h5", scene, n_devices=1, rotation=False, version="0")
    w.close()
    with h5py.File(tmp_path / "traj.h5", "r") as f:
        assert text(f["h5md/author"], "name") == "Grace Hopper"


def test_units_module(traj):
    """h5md/modules/units: version Integer[2] (the module is 1.0.0), system a fixed-length
    scalar string naming the SI system."""
    path, _ = traj
    with h5py.File(path, "r") as f:
        units = f["h5md/modules/units"]
        version = units.attrs["version"]
        assert version.dtype.kind == "i" and version.shape == (2,) and list(version) == [1, 0]
        assert_fixed_scalar_string(units, "system")
        assert text(units, "system") == "SI"


def test_time_dependent_elements(traj):
    """Every group holding `value`: step Integer[variable] increasing, time Float[variable] of
    the same length and increasing, value's first dimension the number of samples."""
    path, _ = traj
    elements = []
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: elements.append(name)
                     if isinstance(obj, h5py.Group) and "value" in obj else None)
        assert {"particles/all/position", "particles/all/velocity", "particles/all/radius", "particles/all/id",
                "observables/kinetic_energy"} <= set(elements)
        for name in elements:
            g = f[name]
            step, time, value = g["step"], g["time"], g["value"]
            assert step.dtype.kind == "i" and step.ndim == 1, name
            assert time.dtype.kind == "f" and time.shape == step.shape, name
            assert value.shape[0] == step.shape[0] == 3, name
            assert np.all(np.diff(step[()]) > 0) and np.all(np.diff(time[()]) > 0), name


def test_units_on_datasets(traj):
    """`unit` is a scalar fixed-length ASCII string on datasets (value, time, time-independent
    ones), never on groups; every unit parses with the spec's grammar; position, velocity,
    radius, angular velocity, time, box edges and kinetic energy carry their SI dimension."""
    path, _ = traj
    found = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if "unit" in obj.attrs:
                assert isinstance(obj, h5py.Dataset), f"{name}: unit on a group (it belongs on value / time)"
                assert_fixed_scalar_string(obj, "unit", ascii_only=True)
                found[name] = unit_dimension(text(obj, "unit"))
        f.visititems(visit)
        expect = {
            "particles/all/position/value": dims(m=1),
            "particles/all/velocity/value": dims(m=1, s=-1),
            "particles/all/radius/value": dims(m=1),
            "particles/all/angular_velocity/value": dims(s=-1),
            "particles/all/box/edges": dims(m=1),
            "particles/all/position/time": dims(s=1),
            "observables/kinetic_energy/value": dims(m=2, kg=1, s=-2),
            "observables/max_overlap/value": dims(m=1),
        }
        for name, dim in expect.items():
            obj = f[name]
            assert "unit" in obj.attrs, f"{name}: no unit"
            np.testing.assert_array_equal(unit_dimension(text(obj, "unit")), dim, err_msg=name)
        assert "unit" not in f["particles/all/id/value"].attrs  # an identifier has no dimension
        # every time dataset carries seconds (shared ones are one object, hard-linked)
        for name in ("particles/all/velocity/time", "observables/owned/time"):
            np.testing.assert_array_equal(unit_dimension(text(f[name], "unit")), dims(s=1))


def test_box(traj):
    """box: dimension Integer scalar; boundary fixed-length strings, rank 1 of size D, each
    "periodic" or "none"; edges a D-vector (time-independent cuboid) of the domain's size."""
    path, _ = traj
    with h5py.File(path, "r") as f:
        box = f["particles/all/box"]
        d = box.attrs["dimension"]
        assert np.asarray(d).dtype.kind == "i" and np.ndim(d) == 0 and int(d) == 3
        is_string, fixed, _, scalar, shape = attr_info(box, "boundary")
        assert is_string and fixed and not scalar and shape == (3,)
        assert [b.decode() for b in box.attrs["boundary"]] == ["none"] * 3
        edges = box["edges"]
        assert edges.dtype.kind == "f" and edges.shape == (3,)
        np.testing.assert_allclose(edges[()], np.array(SCENE.domain.upper) - np.array(SCENE.domain.lower))


def test_position_keeps_float64(traj):
    """Absolute positions are stored as gathered (float64): far from the origin a float32 file
    would round them to its spacing (1.2e-7 m at 1 m)."""
    path, frames = traj
    with h5py.File(path, "r") as f:
        x = f["particles/all/position/value"]
        assert x.dtype == np.float64
        np.testing.assert_array_equal(x[2], frames[2]["position"])


def test_unit_grammar_rejects():
    """The checker itself: the spec's examples parse, malformed strings do not."""
    np.testing.assert_array_equal(unit_dimension("nm+3"), dims(m=3))
    np.testing.assert_array_equal(unit_dimension("um+2 s-1"), dims(m=2, s=-1))
    np.testing.assert_array_equal(unit_dimension("60 s"), dims(s=1))
    np.testing.assert_array_equal(unit_dimension("10+3 m"), dims(m=1))
    for bad in ("m/s", "s-1 60", "m m", "m2", "furlong", "m  s-1"):
        with pytest.raises(AssertionError):
            unit_dimension(bad)


RESTING = """
[simulation]
duration = 0.15
gravity = [0.0, 0.0, -9.81]
output_every = 100

[domain]
lower = [0.0, 0.0, 0.0]
upper = [0.1, 0.1, 0.1]
walls = ["z-"]

[material]
model = "hooke"
density = 2500.0
stiffness = 10000.0
restitution = 0.3

[[particles]]
kind = "list"
radius = 0.01
positions = [[0.05, 0.05, 0.01]]
"""


def test_real_run_counts_the_floor_and_the_peak_between_frames(tmp_path):
    """A run's traj.h5 keeps the spec's rules, and its contact observables see a wall: a sphere
    released at rest just touching a floor sinks to the static overlap m g / k' and stays there,
    k' being the hooke law's discrete-matched stiffness (contact.py's module doc:
    k' = m ((1 - rho)^2 + 4 rho sin^2(theta / 2)) / dt^2, theta = w0 dt sqrt(1 - zeta^2),
    rho = e^(theta / pi), 3.6 % below k at this step). Frame samples then read one contact and
    overlap / r = m g / (k' r); peak_overlap_ratio, the largest over the steps between frames,
    exceeds that static value in the first interval (the sphere overshoots as it sinks) but stays
    below twice it (released at rest onto a spring-dashpot, it can reach no further).
    Tolerance 1 %: float32 positions resolve the 1e-5 m overlap to ~4e-9 m, the bounce has died
    out after ~45 contact times at restitution 0.3, and the dashpot's pull on the residual
    float32-stuck velocity is ~0.04 % of m g."""
    from dem_warp import cli

    scene = tmp_path / "resting.toml"
    scene.write_text(RESTING)
    assert cli.main(["run", str(scene), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    with h5py.File(tmp_path / "run" / "traj.h5", "r") as f:
        assert_fixed_scalar_string(f["h5md/author"], "name")
        np.testing.assert_array_equal(unit_dimension(text(f["particles/all/position/value"], "unit")), dims(m=1))
        dt = f["particles/all/position/time"][1] / f["particles/all/position/step"][1]
        obs = f["observables"]
        count = obs["contact_count/value"][()]
        sampled = obs["max_overlap_ratio/value"][()]
        peak = obs["peak_overlap_ratio/value"][()]
    m, k, e, r = 2500.0 * 4.0 / 3.0 * np.pi * 0.01**3, 10000.0, 0.3, 0.01
    zeta = -np.log(e) / np.hypot(np.log(e), np.pi)
    theta = np.sqrt(k / m) * dt * np.sqrt(1.0 - zeta**2)
    rho = np.exp(theta * np.log(e) / np.pi)
    k_step = m * ((1.0 - rho) ** 2 + 4.0 * rho * np.sin(0.5 * theta) ** 2) / dt**2
    static = m * 9.81 / k_step / r
    assert len(count) >= 5
    assert np.all(count[1:] == 1)  # the floor, at every frame after the release
    assert sampled[-1] == pytest.approx(static, rel=0.01)
    assert peak[-1] == pytest.approx(static, rel=0.01)
    assert static * 1.05 < peak[1] <= 2.0 * static * 1.01  # 1 % on the bound: float32 overlaps
    assert peak[0] == 0.0  # nothing stepped before the first frame
