"""Mesh walls on a GPU: the checks tests/test_mesh.py makes on the CPU, run on --device.

- box: a sphere dropped on a floor triangle's interior, a shared edge and a vertex of six, and
  thrown into the box's corner, in the triangulated box and in the box of planes: the largest
  velocity difference over the run, over the impact speed (the CPU test's bound: 1e-5);
- partitions: the vibrating plate bed (history) on 1 and on 2 partitions of the device, with
  rebalancing: bitwise equal, mesh slots included;
- restart: the same bed, 200 steps against 100 + a restart from the gathered state + 100: bitwise.

    python bench/mesh_gpu_checks.py --device cuda:0 [--quick]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from common import ROOT, Results, dw, parser, table

sys.path.insert(0, str(ROOT / "tests"))
import test_mesh as T  # noqa: E402  (the tests' scene builders)

from dem_warp.state import GATHERED  # noqa: E402


def trajectory(scene, steps, device):
    sim = dw.Simulation(scene, devices=[device])
    out = []
    for _ in range(steps):
        sim.step(1)
        out.append(sim.gather()["velocity"][0])
    return np.array(out)


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = args.device
    res = Results(args, "mesh_gpu_checks")
    tmp = Path(tempfile.mkdtemp(prefix="mesh_checks_"))
    box = tmp / "box.stl"
    T.trimesh.creation.box(extents=(2 * T.HALF,) * 3).subdivide().export(box)
    features = T.floor_features(str(box))
    cases = {k: ([p[0], p[1], -0.043], [0.0, 0.0, -0.5], 300) for k, p in features.items()}
    cases["corner"] = ([-0.04, -0.04, -0.04], [-0.3, -0.3, -0.3], 500)
    for name, (x, v, steps) in cases.items():
        steps = 20 if args.quick else steps
        a = trajectory(T.box_scene(str(box), [x], [v]), steps, dev)
        b = trajectory(T.box_scene(None, [x], [v]), steps, dev)
        diff = float(np.abs(a - b).max() / np.linalg.norm(v))
        res.add({"check": f"box_{name}", "value": diff, "passed": diff < 1e-5})
    steps = 20 if args.quick else 200
    one = dw.Simulation(T.bed_scene(tmp, vibrate=True), devices=[dev])
    two = dw.Simulation(T.bed_scene(tmp, devices=2, rebalance_every=7, vibrate=True), devices=[dev, dev])
    one.step(steps)
    two.step(steps)
    a, b = one.gather(), two.gather()
    res.add({"check": "partitions_1_vs_2", "value": int(np.count_nonzero(a["mesh_contact_mesh"] >= 0)),
             "passed": all(np.array_equal(a[k], b[k]) for k in a)})
    scene = T.bed_scene(tmp, vibrate=True)
    first = dw.Simulation(scene, devices=[dev])
    first.step(steps // 2)
    g = first.gather(local=True)
    initial = {k: g[name] for k, name in GATHERED.items() if name in g} | {"origin": g["origin"]}
    again = dw.Simulation(scene, devices=[dev], initial=initial, step=steps // 2)
    again.step(steps - steps // 2)
    c = again.gather()
    res.add({"check": "restart", "value": steps, "passed": all(np.array_equal(a[k], c[k]) for k in a)})
    table(res.doc["rows"], ["check", "value", "passed"], f"mesh walls on {dev}")
    print(f"-> {res.path}")


if __name__ == "__main__":
    main()
