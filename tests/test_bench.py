"""The benchmark scripts keep working: each runs its --quick case on the CPU and writes a JSON
whose rows hold the ratio against its in-run baseline. (Speeds are not asserted here: timing
belongs to the benchmarks, not to tests.)"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.mark.parametrize("script,check", [
    # both scenes, each method (every-step grid and contact candidates) timed against the example at
    # its interaction range in the same run; the list rows say how often they rebuilt
    ("throughput", lambda d: {(r["scene"], r["method"]) for r in d["rows"] if r["ratio_vs_example"] > 0}
     == {(s, m) for s in ("bed", "lattice") for m in ("warp_example", "warp_example_5r") + tuple(
         v + suffix for v in ("dem_warp_frictionless", "dem_warp_friction", "dem_warp_history") for suffix in ("", "_list"))}
     and all(r["rebuild_interval"] >= 1 for r in d["rows"] if r["method"].endswith("_list"))),
    # 1 and 2 devices timed, both ways of finding contacts and the full list, the 2-device bed counted
    # against the same lattice (no particle lost)
    ("dense_bed", lambda d: {(r["code"], r["procs"]) for r in d["rows"]}
     == {(c, k) for c in ("dem_warp", "dem_warp list", "dem_warp list full") for k in (1, 2)}
     and all(r["n_final"] == d["n"] for r in d["rows"]) and d["summary"]["ratio_window_vs_quoted_np1"] > 0
     and d["summary"]["list_vs_grid_window_1dev"] > 0 and d["summary"]["newton_vs_full_list_window_1dev"] > 0),
    # both builds timed in the same run, and the trajectories agree to float32 rounding (positions
    # within 1e-3 d after the quick window on the settled bed)
    ("cpu_flags", lambda d: {r["build"] for r in d["rows"]} == {"dem_warp", "warp_default"}
     and all(r["speedup"] > 0 and r["max_dx_d"] < 1e-3 for r in d["rows"])),
    # the half and the full list timed in the same run, and their trajectories agree to float32
    # rounding (positions within 1e-3 d after the quick window on the settled bed; measured 6e-6 d)
    ("half_list", lambda d: {r["list"] for r in d["rows"]} == {"half (newton)", "full"}
     and all(r["speedup"] > 0 and r["max_dx_d"] < 1e-3 for r in d["rows"])),
    # the end steps inline, split into their own launch and absent timed in one run; the split queued rows
    ("end_steps", lambda d: all(r["one ms"] > 0 and r["split ms"] > 0 and r["no end steps ms"] > 0 for r in d["rows"])
     and sum(r["queued_rows"] for r in d["rows"]) > 0),
    # the ends pass timed with its queue whole, cut and sorted; a queue there was
    ("ends_latency", lambda d: all(r["all ms"] > 0 and r["1 row ms"] > 0 for r in d["rows"])
     and sum(r["queued"] for r in d["rows"]) > 0),
    # the step's wall time (and on CUDA its device work) per case
    ("step_profile", lambda d: all(r["wall ms"] > 0 and r["Mps/s"] > 0 for r in d["rows"])),
    # each register cap's step timed beside the uncapped one, the same positions after the same steps
    ("registers", lambda d: {r["cap"] for r in d["rows"]} == {0, 64} and all(r["bitwise"] and r["speedup"] > 0
                                                                         for r in d["rows"])),
    # the force launches that integrate timed beside the launch apart, the same positions after the same steps
    ("fused", lambda d: {r["integration"] for r in d["rows"]} == {"fused", "apart"}
     and all(r["bitwise"] and r["speedup"] > 0 for r in d["rows"])),
    # the phases of 1 and 2 devices account for every owned particle
    ("cpu_work", lambda d: {r["K"] for r in d["rows"]} == {1, 2} and all(sum(r["owned"]) == d["n"] for r in d["rows"])),
    # each case: the grid columns and the prefix baseline every step, and the grid with contact candidates
    ("exchange", lambda d: {r["selection"] for r in d["rows"]} == {"grid", "prefix", "grid+list"}),
    # the settled bed with history on 2 slabs: both selections with the list, each against one device
    ("exchange --scene bed", lambda d: {(r["K"], r["selection"]) for r in d["rows"]} == {(2, "grid+list"), (2, "prefix+list")}
     and all(r["step_ratio_vs_one"] > 0 and sum(r["owned"]) == r["N"] for r in d["rows"])),
    # every particle owned exactly once, and slabs beyond the first hold ghosts
    ("scaling", lambda d: all(sum(r["owned"]) == r["N"] and (r["K"] == 1) == (r["ghosts"] == 0) for r in d["rows"])),
    # the settled bed with the list on 1 and 2 devices, likewise
    ("scaling --scene bed", lambda d: {r["K"] for r in d["rows"]} == {1, 2}
     and all(sum(r["owned"]) == r["N"] and (r["K"] == 1) == (r["ghosts"] == 0) for r in d["rows"])),
    ("accuracy", lambda d: min(r["restitution_error_mean"] for r in d["rows"]) < 0.01 and d["oblique"]),
    # old and new hooke scheme timed in one run; the new one's rebound holds at every entry phase
    ("entry_phase", lambda d: {r["scheme"] for r in d["rows"]} == {"old", "new", "hertz old", "hertz new"}
     and d["step_time_ratio_new_over_old"] > 0 and all(r["e_worst"] < 1e-3 for r in d["rows"] if r["scheme"] == "new")),
    ("stability", lambda d: not {r.get("outcome") for r in d["rows"]} & {"blown_up", "undetected"}),
    ("gpu_checks", lambda d: all(r["bitwise_equal"] for r in d["rows"])),
    # the drum and the triangulated box timed against the box of planes in the same run
    ("mesh_walls", lambda d: {r["case"] for r in d["rows"]} == {"box", "drum", "mesh_box"}
     and all(r["ratio_vs_box"] > 0 for r in d["rows"])),
    ("mesh_gpu_checks", lambda d: all(r["passed"] for r in d["rows"])),
    # the refilled mesh silo keeps its spheres (the insertion runs) and reports the Beverloo ratio
    ("silo_beverloo", lambda d: d["rows"][0]["present_end"] > 0 and d["rows"][0]["beverloo_kg_s"] > 0),
    # monodisperse and ratio 2 timed in one run; the voxel of the larger spheres puts more candidates around each
    ("size_ratio", lambda d: [r["ratio"] for r in d["rows"]] == [1, 2] and all(r["step_ratio_vs_mono"] > 0 for r in d["rows"])
     and d["rows"][1]["candidates_per_particle"] > d["rows"][0]["candidates_per_particle"]),
])
def test_benchmark_runs_quick(tmp_path, script, check):
    script, *extra = script.split()  # "script --option value": a variant of one script
    # the smoke test does not depend on what else the machine has installed (LIGGGHTS, its MPI)
    extra += ["--no-liggghts"] if script == "dense_bed" else []
    done = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), "--quick", "--device", "cpu", "--out", str(tmp_path),
                           *extra],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    (path,) = tmp_path.glob(f"{script}_*.json")
    doc = json.loads(path.read_text())
    assert doc["machine"]["warp_version"] and doc["rows"] and check(doc)


def test_tiled_bed_contacts_match_a_direct_count():
    """The tiled bed's contacts per particle, assembled from four small tilings (tile, x seam,
    y seam, corner), equal a direct count over the whole 3 x 2 tiling; and the copies meet at
    their walls without overlapping deeper than two wall contacts."""
    sys.path.insert(0, str(BENCH))
    try:
        import beds
        from dem_warp.io.observables import contact_pairs
    finally:
        sys.path.remove(str(BENCH))
    pos, upper = beds.tiled(3, 2)
    i, _, overlap = contact_pairs(pos, np.full(len(pos), beds.RADIUS))
    assert beds.tiled_contacts_per_particle(3, 2) == pytest.approx(2.0 * len(i) / len(pos), rel=1e-12)
    tile, tile_upper = beds.tiled(1, 1)
    inside = contact_pairs(tile, np.full(len(tile), beds.RADIUS))[2].max()
    # a seam pair is two particles each pressed into its own tile's side wall: its overlap is at
    # most the sum of two wall overlaps (r - distance to the nearest side wall)
    wall = beds.RADIUS - min(tile[:, 0].min(), tile[:, 1].min(), (tile_upper[0] - tile[:, 0]).min(),
                             (tile_upper[1] - tile[:, 1]).min())
    assert overlap.max() <= max(inside, 2.0 * wall) * (1 + 1e-9)
    assert np.all(pos <= np.asarray(upper)) and np.all(pos >= 0.0)
