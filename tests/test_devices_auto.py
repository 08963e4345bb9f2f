"""devices.kind = "auto" and what a machine without CUDA is told (issues 15 item 4, 16).

Every command runs in a subprocess with CUDA hidden (CUDA_VISIBLE_DEVICES=""), so on any
machine it sees what a CPU-only machine sees: "auto" resolves to the CPU and says so, nothing
about CUDA reaches stderr unless a CUDA device was asked for, and kind = "cuda" is bad input.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TWO = ROOT / "scenes" / "two_sphere.toml"
NO_CUDA = dict(os.environ, CUDA_VISIBLE_DEVICES="", PYTHONUNBUFFERED="1")


def dem(*args, cwd):
    return subprocess.run([sys.executable, "-m", "dem_warp", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=240, env=NO_CUDA)


@pytest.fixture(scope="module")
def auto_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("auto")
    r = dem("run", TWO, "--steps", 20, "--set", "simulation.output_every=10", "--out", base / "run", cwd=base)
    assert r.returncode == 0, r.stderr
    return base, r


def test_auto_resolves_to_the_cpu_and_says_so(auto_run):
    base, r = auto_run
    first = r.stdout.splitlines()[0]
    assert first.startswith("dem_warp ") and first.endswith(" on cpu (auto: no CUDA device)"), first
    assert "devices: cpu (auto: no CUDA device); CUDA driver" in r.stdout
    summary = json.loads((base / "run" / "summary.json").read_text())
    devices = summary["devices"]
    assert devices["choice"] == "auto: no CUDA device" and devices["slabs"] == ["cpu"]
    assert devices["names"]["cpu"] and "cuda_driver" in devices
    assert summary["stats"]["devices"][0]["device"] == "cpu"


def test_no_cuda_words_on_any_command(auto_run):
    """run (plain and --quiet), info, keys, render: stderr holds nothing at all."""
    base, r = auto_run
    assert r.stderr == "", r.stderr
    runs = [dem("run", TWO, "--steps", 5, "--quiet", "--out", base / "quiet", cwd=base),
            dem("info", base / "run", cwd=base), dem("info", base / "run" / "checkpoint.h5", cwd=base),
            dem("keys", cwd=base)]
    try:
        import matplotlib  # noqa: F401

        runs.append(dem("render", base / "run", "-o", base / "f.png", cwd=base))
    except ImportError:
        pass
    for p in runs:
        assert p.returncode == 0 and p.stderr == "", (p.args, p.stderr)


def test_info_and_keys_do_not_import_warp(auto_run):
    base, _ = auto_run
    code = ("import sys; from dem_warp.cli import main; "
            f"assert main(['info', {str(base / 'run')!r}]) == 0 and main(['keys']) == 0; "
            "assert 'warp' not in sys.modules, 'warp was imported'")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=NO_CUDA)
    assert p.returncode == 0, p.stderr


@pytest.mark.parametrize("how", [["--set", 'devices.kind="cuda"'], ["--devices", "cuda:0"]])
def test_cuda_asked_for_without_cuda_is_bad_input(tmp_path, how):
    p = dem("run", TWO, "--steps", 5, "--out", tmp_path / "r", *how, cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Warp finds no CUDA device on this machine" in lines[0], p.stderr
    if how[0] == "--set":
        assert 'devices.kind = "cuda"' in lines[0] and 'set devices.kind = "auto" or "cpu"' in lines[0]
    else:
        assert "--devices cuda:0" in lines[0] and "use --devices cpu" in lines[0]
    assert not (tmp_path / "r" / "traj.h5").exists()


# --------------------------------------------------------------------------- the choice itself (no GPU needed)


def scene_with(**devices):
    from dem_warp import load_scene

    return load_scene(TWO, [f"devices.{k}={v!r}".replace("'", '"') for k, v in devices.items()])


@pytest.mark.parametrize("n_gpu, kind, count, names, why", [
    (2, "auto", 3, ["cuda:0", "cuda:1", "cuda:0"], "auto"),  # round robin over the GPUs
    (1, "auto", 2, ["cuda:0", "cuda:0"], "auto"),  # one GPU: every slab on it
    (0, "auto", 2, ["cpu", "cpu"], "auto: no CUDA device"),
    (2, "cpu", 2, ["cpu", "cpu"], 'devices.kind = "cpu"'),  # the CPU when asked for, GPUs or not
    (2, "cuda", 1, ["cuda:0"], 'devices.kind = "cuda"'),
])
def test_choose_devices(monkeypatch, n_gpu, kind, count, names, why):
    import warp as wp

    from dem_warp import _warp, runner
    from dem_warp.simulation import resolve_devices

    monkeypatch.setattr(_warp, "init", lambda: [])
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: n_gpu)
    assert runner.choose_devices(scene_with(kind=kind, count=count), None, None) == (names, why)
    assert resolve_devices(None, kind, count) == names  # the Python API's choice is the same


def test_devices_option_wins_and_cuda_without_gpu_is_refused(monkeypatch):
    import warp as wp

    from dem_warp import _warp, runner

    monkeypatch.setattr(_warp, "init", lambda: ["Warp CUDA warning: Could not find or load the NVIDIA CUDA driver."])
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: 0)
    assert runner.choose_devices(scene_with(kind="auto"), ["cpu", "cpu"], "cpu,cpu") == (["cpu", "cpu"], "--devices cpu,cpu")
    with pytest.raises(runner.UsageError) as info:
        runner.choose_devices(scene_with(kind="cuda"), None, None)
    assert str(info.value) == (f'{TWO}: devices.kind = "cuda": Warp finds no CUDA device on this machine (Could not '
                               'find or load the NVIDIA CUDA driver); set devices.kind = "auto" or "cpu" (or pass '
                               '--devices cpu)')


def test_forced_cpu_says_why(tmp_path, capsys):
    from dem_warp import cli

    for args, why in ((["--devices", "cpu"], "(--devices cpu)"), (["--set", 'devices.kind="cpu"'], '(devices.kind = "cpu")')):
        out = tmp_path / why.strip("()").replace(" ", "_").replace('"', "")
        assert cli.main(["run", str(TWO), "--steps", "5", "--out", str(out), *args]) == 0
        first = capsys.readouterr().out.splitlines()[0]
        assert first.endswith(f" on cpu {why}"), first
