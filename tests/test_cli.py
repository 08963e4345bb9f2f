"""The dem-warp command end to end: shipped scenes, restart, interrupt, errors, info, render.

Runs go through `python -m dem_warp` in subprocesses (as a user would); error cases that fail
before Warp starts call `cli.main` in-process, which is the same code path and much faster.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from dem_warp import cli, load_scene
from dem_warp import scene as dw_scene
from test_io import check_xdmf
from test_lifecycle import check_lifecycle_run

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
FIXED_COUNT = ["two_sphere", "wall_drop", "settle", "dam_break", "beads_on_plate", "periodic_incline"]
VARYING_COUNT = ["hopper", "pour"]  # insertions / outlets (issue 13): the count changes
SHIPPED = FIXED_COUNT + VARYING_COUNT
G = 9.81


def dem(*args, cwd, timeout=240):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "dem_warp", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=env)


def frames_of(run_dir, name="position"):
    with h5py.File(Path(run_dir) / "traj.h5", "r") as f:
        return f[f"particles/all/{name}/step"][()], f[f"particles/all/{name}/value"][()]


# --------------------------------------------------------------------------- shipped scenes


@pytest.fixture(scope="module")
def shipped_runs(tmp_path_factory):
    """Every shipped scene, shortened to 60 steps with a frame every 20 (dam_break rebalancing
    every 20 steps on its 2 devices)."""
    base = tmp_path_factory.mktemp("shipped")
    out = {}
    for name in SHIPPED:
        extra = ["--set", "devices.rebalance_every=20"] if name == "dam_break" else []
        r = dem("run", SCENES / f"{name}.toml", "--steps", 60, "--set", "simulation.output_every=20", *extra,
                "--out", base / name, cwd=base)
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr
        out[name] = (base / name, r)
    return out


@pytest.mark.parametrize("name", VARYING_COUNT)
def test_shipped_scene_with_insertion_or_outlets(shipped_runs, name):
    """hopper and pour: frames of a varying count that balance (test_lifecycle.check_lifecycle_run),
    and the same files as every scene."""
    run_dir, proc = shipped_runs[name]
    scene = load_scene(run_dir / "scene.toml")
    assert scene.n_steps == 60 and scene.simulation.output_every == 20
    counts = check_lifecycle_run(run_dir, scene, frames=4)
    assert counts[-1] > counts[0]  # the insertion's first event (at step 1) has added spheres
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["frames"] == 4 and summary["stats"]["steps"] == 60
    assert "inserted" in proc.stdout and "present" in proc.stdout


@pytest.mark.parametrize("name", FIXED_COUNT)
def test_shipped_scene_output(shipped_runs, name):
    run_dir, proc = shipped_runs[name]
    scene = load_scene(run_dir / "scene.toml")  # the resolved scene reads back
    assert scene.n_steps == 60 and scene.simulation.output_every == 20
    n = scene.n_particles
    with h5py.File(run_dir / "traj.h5", "r") as f:
        part = f["particles/all"]
        assert list(part["position/step"][()]) == [0, 20, 40, 60]
        np.testing.assert_allclose(part["position/time"][()], np.arange(4) * 20 * scene.dt, rtol=1e-12)
        ids = part["id/value"][()]
        assert ids.shape == (4, n) and np.all(ids == np.arange(n))  # sorted by id, every frame
        for element in ("position", "velocity", "radius"):
            assert np.isfinite(part[f"{element}/value"][()]).all()
        rotation = scene.material.friction > 0
        assert ("angular_velocity" in part) == rotation
        x = part["position/value"][()]
        lo, hi = np.array(scene.domain.lower), np.array(scene.domain.upper)
        assert np.all(x >= lo - 1e-6) and np.all(x <= hi + 1e-6)
        # frame 0 is the scene's lattice as the devices hold it: float32 relative to the domain centre,
        # so within one float32 rounding of the largest relative coordinate (half the box extent)
        np.testing.assert_allclose(x[0], scene.build_particles()["position"], rtol=0,
                                   atol=np.finfo(np.float32).eps * float(np.max(hi - lo)))
        obs = f["observables"]
        ke = obs["kinetic_energy/value"][()]
        owned = obs["owned/value"][()]
        assert owned.shape == (4, scene.devices.count) and np.all(owned.sum(axis=1) == n)
        assert np.all(obs["contact_count/value"][()] >= 0) and np.all(obs["max_overlap_ratio/value"][()] < 0.25)
    # Energy plausibility: kinetic + gravitational potential energy may only fall (contacts
    # store or dissipate energy), within 1 % of the energy scale for the integrator.
    r = scene.build_particles()["radius"]
    density = np.array([mat.density for mat in scene.resolved_materials])[scene.particle_materials]  # per sphere
    m = density * 4 / 3 * np.pi * r**3
    g = np.array(scene.simulation.gravity)
    potential = -(m[None, :, None] * g * x.astype(np.float64)).sum(axis=(1, 2))
    change = (ke - ke[0]) + (potential - potential[0])
    scale = max(ke.max(), np.abs(potential - potential[0]).max(), 1e-30)
    assert np.all(change <= 0.01 * scale), (change, scale)
    if not g.any():
        assert ke[0] > 0  # two_sphere starts moving
    check_xdmf(run_dir / "traj.xdmf", run_dir / "traj.h5", 4)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["frames"] == 4 and summary["stats"]["steps"] == 60
    assert summary["warp_version"] and summary["command"][:2] == ["dem-warp", "run"] and summary["date"]
    assert len(summary["stats"]["devices"]) == scene.devices.count
    log = (run_dir / "log.txt").read_text()
    assert "particle-steps/s" in log and "phase [s]" in log and "particle-steps/s" in proc.stdout
    with h5py.File(run_dir / "checkpoint.h5", "r") as f:
        assert int(f.attrs["step"]) == 60


def test_info_and_render(shipped_runs, tmp_path):
    run_dir, _ = shipped_runs["settle"]
    assert cli.main(["info", str(run_dir)]) == 0
    r = dem("info", run_dir / "traj.h5", cwd=tmp_path)
    assert r.returncode == 0 and "4 frame(s), 1000 particles" in r.stdout and "kinetic_energy" in r.stdout
    r = dem("info", run_dir / "checkpoint.h5", cwd=tmp_path)
    assert r.returncode == 0 and "step 60" in r.stdout
    # plain numbers: settle's 0.12 m have 11 columns of d (1 + skin) = 11 mm
    assert "split columns [0, 11]" in r.stdout and "np." not in r.stdout
    pytest.importorskip("matplotlib")
    png = tmp_path / "f.png"
    assert cli.main(["render", str(run_dir), "--frame", "2", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_existing_run_folder_is_kept_unless_overwrite(shipped_runs, capsys):
    run_dir, _ = shipped_runs["two_sphere"]
    before = (run_dir / "traj.h5").stat().st_mtime_ns
    code = cli.main(["run", str(SCENES / "two_sphere.toml"), "--out", str(run_dir), "--steps", "10"])
    err = capsys.readouterr().err
    assert code == 2 and "already holds a run" in err and "--overwrite" in err
    assert (run_dir / "traj.h5").stat().st_mtime_ns == before


# --------------------------------------------------------------------------- restart


@pytest.mark.parametrize("tangential", ["viscous", "history"])
def test_restart_is_bitwise(tmp_path, tangential):
    """dam_break on 2 devices, rebalancing every 30 steps: 200 steps straight vs 100 + restart
    (into a new folder, and appending to the first folder). Exact equality, no tolerance. With
    tangential history the checkpoint must carry every particle's contact slots."""
    scene = SCENES / "dam_break.toml"
    common = ["--set", "simulation.output_every=50", "--set", "devices.rebalance_every=30",
              "--set", f'material.tangential="{tangential}"', "--set", 'devices.kind="cpu"', "--quiet"]
    r = dem("run", scene, "--steps", 200, "--out", tmp_path / "full", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = dem("run", scene, "--steps", 100, "--out", tmp_path / "half", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    ck = tmp_path / "half" / "checkpoint.h5"
    r = dem("run", scene, "--restart", ck, "--steps", 200, "--out", tmp_path / "other", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = dem("run", "--restart", ck, "--steps", 200, "--quiet", cwd=tmp_path)  # its scene, its folder
    assert r.returncode == 0, r.stderr
    full = {k: frames_of(tmp_path / "full", k) for k in ("position", "velocity", "angular_velocity")}
    assert list(full["position"][0]) == [0, 50, 100, 150, 200]
    for folder, steps in (("half", [0, 50, 100, 150, 200]), ("other", [100, 150, 200])):
        for k, (full_steps, full_values) in full.items():
            got_steps, got = frames_of(tmp_path / folder, k)
            assert list(got_steps) == steps
            for s, value in zip(got_steps, got):
                np.testing.assert_array_equal(value, full_values[list(full_steps).index(s)], err_msg=f"{folder} {k} {s}")
    # summary.json covers the whole run (0 -> 100 -> 200): rebalances at steps 30, 60, 90 and 120,
    # 150, 180, and two segments; the run into another folder also covers it from step 0
    for folder in ("half", "other"):
        summary = json.loads((tmp_path / folder / "summary.json").read_text())
        assert summary["stats"]["rebalances"] == 200 // 30 and summary["stats"]["steps_run"] == 200
        assert [seg["steps"] for seg in summary["segments"]] == [[0, 100], [100, 200]]
        phases = summary["stats"]["devices"][0]["times"]
        assert phases["force"] > 0 and summary["stats"]["wall_time"] >= sum(s["wall_time"] for s in summary["segments"]) - 1e-9
    assert summary["restarted_from"]["step"] == 100
    check_xdmf(tmp_path / "half" / "traj.xdmf", tmp_path / "half" / "traj.h5", 5)


# --------------------------------------------------------------------------- interrupt


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_checkpoints_and_restarts(tmp_path, sig, code):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "dem_warp", "run", str(SCENES / "settle.toml"), "--out", str(out),
                             "--set", "simulation.output_every=100", "--set", 'devices.kind="cpu"', "--quiet"],
                            cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "traj.xdmf").exists():  # written right after the first frame
        assert proc.poll() is None and time.time() < deadline, proc.stderr.read() if proc.poll() is not None else ""
        time.sleep(0.05)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr and "--restart" in stdout
    steps, x = frames_of(out)
    assert len(steps) >= 2 and steps[-1] < 13737 and np.isfinite(x).all()  # frame 0 + the finished frame
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert int(f.attrs["step"]) == steps[-1]
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    check_xdmf(out / "traj.xdmf", out / "traj.h5", len(steps))
    r = dem("run", "--restart", out / "checkpoint.h5", "--steps", int(steps[-1]) + 100, "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert list(frames_of(out)[0]) == list(steps) + [steps[-1] + 100]


# --------------------------------------------------------------------------- errors


def test_unstable_run_exits_3(tmp_path):
    r = dem("run", SCENES / "two_sphere.toml", "--out", tmp_path / "u", "--set",
            "particles[0].velocities=[[60.0,0,0],[-60.0,0,0]]", "--set", "simulation.output_every=1000", cwd=tmp_path)
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr and "overlap" in r.stderr
    assert r.stderr.strip().count("\n") == 0 or "Warp CUDA warning" in r.stderr
    assert json.loads((tmp_path / "u" / "summary.json").read_text())["status"] == "unstable"
    assert frames_of(tmp_path / "u")[0][0] == 0  # the frames written so far stay readable


BAD = {
    "unknown key": (["--set", "material.colour=1"], "material.colour"),
    "bad type": (["--set", "material.density=\"heavy\""], "material.density"),
    "out of range": (["--set", "material.restitution=1.5"], "must be a number in (0, 1]"),
    "bad choice": (["--set", "material.model=\"hertzz\""], "did you mean 'hertz'"),
    "bad override path": (["--set", "nosuch.key=1"], "bad override"),
    "override syntax": (["--set", "material.density"], "expected key.path=value"),
    "overlapping spheres": (["--set", "particles[0].positions=[[0,0,0],[0.001,0,0]]"], "overlaps"),
    "sphere outside domain": (["--set", "particles[0].positions=[[0.049,0,0],[0.01,0,0]]"], "leaves the domain"),
    "dt too large": (["--set", "simulation.dt=1.0"], "exceeds the stability limit"),
    "too many devices": (["--devices", "64"], "devices.count = 64 (from --devices 64): the domain"),
    "bad devices": (["--devices", "gpu0"], "--devices"),
    "missing device": (["--devices", "cuda:7"], "cuda:7"),
    "bad selection": (["--selection", "nearest"], "invalid choice"),
    "bad steps": (["--steps", "-3"], "invalid step count"),
    "missing checkpoint": (["--restart", "nope.h5"], "nope.h5"),
    "unknown option": (["--frobnicate"], "unrecognized arguments"),
    "bad courant_guard": (["--set", "devices.courant_guard=2"], "devices.courant_guard"),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_input_is_one_line_exit_2(kind, tmp_path, capsys):
    args, expect = BAD[kind]
    code = cli.main(["run", str(SCENES / "two_sphere.toml"), "--out", str(tmp_path / "r"), *args])
    out, err = capsys.readouterr()
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip() and "Warp CUDA warning" not in line]
    assert len(lines) == 1 and lines[0].startswith("dem-warp: error: ") and expect in lines[0], err
    assert "Traceback" not in err and not (tmp_path / "r" / "traj.h5").exists()


@pytest.fixture
def bad_scene_files(tmp_path):
    (tmp_path / "broken.toml").write_text("[domain\nlower = 1\n")
    (tmp_path / "nodomain.toml").write_text("[material]\nmodel = \"hooke\"\ndensity = 1.0\nstiffness = 1.0\n")
    (tmp_path / "devices0.toml").write_text("devices = 0\n" + (SCENES / "two_sphere.toml").read_text())
    (tmp_path / "folder").mkdir()
    (tmp_path / "runfolder").mkdir()
    (tmp_path / "runfolder" / "checkpoint.h5").write_bytes(b"")
    return tmp_path


@pytest.mark.parametrize("argv, expect", [
    (["run", "{d}/missing.toml"], "no such scene file"),
    (["run", "{d}/folder"], "folder: is a folder, not a scene file; give a .toml scene file"),
    (["run", "{d}/runfolder"], "runfolder: is a run folder, not a scene file; continue that run with --restart "),
    (["run", "{d}/devices0.toml"], "devices = 0: must be a table ([devices] with keys count, kind, selection"),
    (["run", str(SCENES / "two_sphere.toml"), "--out", "/proc/nope"],
     "/proc/nope: cannot create the run folder (No such file or directory); choose another --out"),
    (["run", "{d}/broken.toml"], "invalid TOML"),
    (["run", "{d}/nodomain.toml"], "domain: missing"),
    (["run"], "give a SCENE"),
    (["info", "{d}/missing.h5"], "no such file"),
    (["info", "{d}/broken.toml"], "not an HDF5 file"),
    (["render", "{d}/missing"], "no such file"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_files_and_commands(bad_scene_files, capsys, argv, expect):
    code = cli.main([a.format(d=bad_scene_files) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and expect in err and "Traceback" not in err, err


def test_subprocess_error_has_no_traceback(tmp_path):
    """The same through the console entry point, as a user sees it."""
    r = dem("run", SCENES / "two_sphere.toml", "--set", "material.restitution=0", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == (f"dem-warp: error: {SCENES / 'two_sphere.toml'}: material.restitution = 0 (from --set): "
                                "must be a number in (0, 1]")


# --------------------------------------------------------------------------- overrides and keys


def test_override_order_and_rescue(tmp_path):
    """--set applies in order (the last wins), then --devices / --steps / --selection; a scene that
    fails alone (dt above the limit) runs with the --set its error suggests."""
    from dem_warp.runner import RunOptions, prepare

    two = str(SCENES / "two_sphere.toml")
    scene = prepare(RunOptions(scene=two, overrides=["simulation.steps=5", "simulation.steps=6"], out=str(tmp_path / "a")))[0]
    assert scene.n_steps == 6
    scene = prepare(RunOptions(scene=two, overrides=["simulation.steps=5", 'devices.selection="grid"'], steps=7,
                               selection="prefix", out=str(tmp_path / "b")))[0]
    assert scene.n_steps == 7 and scene.devices.selection == "prefix"
    fast = tmp_path / "fast.toml"
    fast.write_text((SCENES / "two_sphere.toml").read_text().replace("dt_fraction = 0.05", "dt_fraction = 2.0"))
    with pytest.raises(dw_scene.SceneError, match="exceeds the stability limit"):
        prepare(RunOptions(scene=str(fast), out=str(tmp_path / "c")))
    scene = prepare(RunOptions(scene=str(fast), overrides=["simulation.force_dt=true"], out=str(tmp_path / "c")))[0]
    assert scene.simulation.force_dt and scene.simulation.dt_fraction == 2.0


def test_keys_prints_the_reference(capsys):
    assert cli.main(["keys"]) == 0
    out = capsys.readouterr().out
    assert out == (ROOT / "docs" / "scene-reference.md").read_text()
    assert "| `friction_damping` |" in out and "| `output.dir`" not in out and "## [output]" in out


# --------------------------------------------------------------------------- scale-up recipes


def scale_up_recipes():
    """Every `dem-warp run ...` line in the "Scale up" part of each scene's header comment."""
    recipes = []
    for path in sorted(SCENES.glob("*.toml")):
        header = []
        for line in path.read_text().splitlines():
            if not line.startswith("#"):
                break
            header.append(line)
        start = next(i for i, line in enumerate(header) if line.startswith("# Scale up"))
        commands = [line.split("dem-warp run ", 1)[1] for line in header[start:] if "dem-warp run " in line]
        assert commands, f"{path.name}: no dem-warp run line under Scale up"
        recipes += [pytest.param(c, id=f"{path.stem}-{k}") for k, c in enumerate(commands)]
    return recipes


@pytest.mark.parametrize("command", scale_up_recipes())
def test_scale_up_recipe_runs_as_written(command, tmp_path, capsys):
    """Each recipe is validated as written and runs 3 steps (on the CPU, in this process: the
    shipped scenes' kernels, no new variants)."""
    import shlex

    argv = shlex.split(command)
    assert (ROOT / argv[0]).is_file(), argv[0]
    code = cli.main(["run", str(ROOT / argv[0]), *argv[1:], "--steps", "3", "--set", "simulation.output_every=3",
                     "--set", 'devices.kind="cpu"', "--out", str(tmp_path / "r"), "--quiet"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["stats"]["steps"] == 3 and summary["status"] == "completed"
