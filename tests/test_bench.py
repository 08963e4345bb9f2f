"""The benchmark scripts keep working: each runs its --quick case on the CPU and writes a JSON
whose rows hold the ratio against its in-run baseline. (Speeds are not asserted here: timing
belongs to the benchmarks, not to tests.)"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.mark.parametrize("script,check", [
    # both scenes, each method timed against the example at its interaction range in the same run
    ("throughput", lambda d: {(r["scene"], r["method"]) for r in d["rows"] if r["ratio_vs_example"] > 0}
     == {(s, m) for s in ("bed", "lattice") for m in ("warp_example", "warp_example_5r", "dem_warp_frictionless",
                                                     "dem_warp_friction", "dem_warp_history")}),
    # 1 and 2 devices timed, the 2-device bed counted against the same lattice (no particle lost)
    ("dense_bed", lambda d: {r["procs"] for r in d["rows"] if r["code"] == "dem_warp"} == {1, 2}
     and all(r["n_final"] == d["n"] for r in d["rows"]) and d["summary"]["ratio_window_vs_quoted_np1"] > 0),
    ("exchange", lambda d: {r["selection"] for r in d["rows"]} == {"grid", "prefix"}),
    # every particle owned exactly once, and slabs beyond the first hold ghosts
    ("scaling", lambda d: all(sum(r["owned"]) == r["N"] and (r["K"] == 1) == (r["ghosts"] == 0) for r in d["rows"])),
    ("accuracy", lambda d: min(r["restitution_error_mean"] for r in d["rows"]) < 0.01 and d["oblique"]),
    ("stability", lambda d: not {r.get("outcome") for r in d["rows"]} & {"blown_up", "undetected"}),
    ("gpu_checks", lambda d: all(r["bitwise_equal"] for r in d["rows"])),
])
def test_benchmark_runs_quick(tmp_path, script, check):
    done = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), "--quick", "--device", "cpu", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    (path,) = tmp_path.glob(f"{script}_*.json")
    doc = json.loads(path.read_text())
    assert doc["machine"]["warp_version"] and doc["rows"] and check(doc)
