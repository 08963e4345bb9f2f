"""The MPI transport: ranks exchange the same buffers, so R ranks equal one device bitwise;
a failing rank stops the whole job within a bounded time."""

import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("mpi4py")
BIN = Path(sys.executable).parent
MPIRUN = shutil.which("mpirun", path=str(BIN)) or shutil.which("mpirun")
pytestmark = pytest.mark.skipif(MPIRUN is None, reason="no mpirun (pip install 'dem-warp[test]' brings MPICH)")
ROOT = Path(__file__).resolve().parent.parent
STEPS = "300"


def run_cli(tmp: Path, name: str, ranks: int | None, scene: Path = ROOT / "scenes" / "dam_break.toml",
            steps: str = STEPS):
    cmd = [str(BIN / "dem-warp"), "run", str(scene), "--steps", steps,
           "--devices", "1", "--out", str(tmp / name), "--quiet"]
    if ranks:
        cmd = [MPIRUN, "-n", str(ranks)] + cmd
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    with h5py.File(tmp / name / "traj.h5") as f:
        a = f["particles/all"]
        return {k: a[k]["value"][-1] for k in ("position", "velocity", "angular_velocity", "id")}, \
            f["observables/owned"]["value"][-1]


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return run_cli(tmp_path_factory.mktemp("mpi"), "one", None)[0]


@pytest.mark.parametrize("ranks", [2, 3])
def test_ranks_equal_one_device_bitwise(tmp_path, one_device, ranks):
    got, owned = run_cli(tmp_path, f"ranks{ranks}", ranks)
    assert len(owned) == ranks and owned.sum() == len(got["id"])
    for key, value in one_device.items():
        assert np.array_equal(got[key], value), key


def test_ring_of_ranks_along_periodic_x_equals_one_device(tmp_path):
    # periodic x on 2 ranks: the ring's two slabs are on different ranks, each the other's left
    # and right neighbour (the transport's keys keep the two runs apart); bitwise one device
    from test_periodic import ring_beds

    scene = tmp_path / "ring.toml"
    scene.write_text(ring_beds(listed=True).to_toml())
    one, _ = run_cli(tmp_path, "one", None, scene, "150")
    got, owned = run_cli(tmp_path, "ranks2", 2, scene, "150")
    assert len(owned) == 2 and owned.sum() == len(got["id"])
    for key, value in one.items():
        assert np.array_equal(got[key], value), key


@pytest.mark.parametrize("how", ["raise", "die"])
def test_a_failing_rank_stops_every_rank(how):
    # Bound: 60 s (bounded waits abort after 10 s of silence; MPICH usually kills at once).
    t0 = time.monotonic()
    done = subprocess.run([MPIRUN, "-n", "2", sys.executable, str(ROOT / "tests" / "mpi_fault.py"), how],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert time.monotonic() - t0 < 60
    if how == "raise":
        assert "error on rank 1: RuntimeError: injected failure" in done.stderr


def test_checkpoint_restart_across_ranks_is_bitwise(tmp_path, one_device):
    run = tmp_path / "restart"
    base = [MPIRUN, "-n", "2", str(BIN / "dem-warp"), "run"]
    first = subprocess.run(base + [str(ROOT / "scenes" / "dam_break.toml"), "--steps", "150", "--devices", "1",
                                   "--out", str(run), "--quiet"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    second = subprocess.run(base + ["--restart", str(run / "checkpoint.h5"), "--steps", STEPS, "--quiet"],
                            capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    with h5py.File(run / "traj.h5") as f:
        a = f["particles/all"]
        assert list(a["position"]["step"][:]) == [0, 150, 300]  # appended to the same trajectory
        for key, value in one_device.items():
            assert np.array_equal(a[key]["value"][-1], value), key
