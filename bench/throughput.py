"""Particle-steps per second against N: dem_warp against Warp's own DEM example, one process.

The Warp example (warp/examples/core/example_dem.py) is timed with its own kernels
(`apply_forces`, `integrate`) and its HashGrid (cell 5 r), the grid rebuilt every step, on its
own jittered 2r lattice. dem_warp runs the same particles (same positions, radius, mass, k,
gravity, floor, dt) as a Scene. Three dem_warp variants: frictionless (hooke, no spin), with
Coulomb friction mu = 0.5 (spin + torque), which is the like-for-like one: the example has
friction too (viscous k_f = 1 capped by k_mu |F_n|, k_mu = 1e5, and no spin), and the same with
tangential history (12 contact slots per particle): the cost of history.

Also: a per-phase breakdown of one dem_warp step (synchronised after each phase), the radix sort
alone, the device's measured copy bandwidth, the bytes a step moves per particle and the floor
that bandwidth implies.

    python bench/throughput.py [--device cuda:0] [--quick]
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import warp as wp

import common as C

dw = C.dw

# ---- Warp's example -------------------------------------------------------------------------
try:  # the CPU machine's wheel has the examples; the GPU machine's copy of Warp does not
    if os.environ.get("BENCH_VENDORED_EXAMPLE"):
        raise ImportError("vendored copy requested")
    from warp.examples.core import example_dem as _ex

    EX_APPLY, EX_INTEGRATE, EX_SOURCE = _ex.apply_forces, _ex.integrate, "warp.examples.core.example_dem"
except Exception:  # noqa: BLE001
    _ex = None
    EX_SOURCE = "bench/throughput.py: verbatim copy of warp 1.19 examples/core/example_dem.py kernels"

if _ex is None:

    @wp.func
    def contact_force(n: wp.vec3, v: wp.vec3, c: float, k_n: float, k_d: float, k_f: float, k_mu: float):
        vn = wp.dot(n, v)
        jn = c * k_n
        jd = min(vn, 0.0) * k_d
        fn = jn + jd
        vt = v - n * vn
        vs = wp.length(vt)
        if vs > 0.0:
            vt = vt / vs
        ft = wp.min(vs * k_f, k_mu * wp.abs(fn))
        return -n * fn - vt * ft

    @wp.kernel
    def EX_APPLY(grid: wp.uint64, particle_x: wp.array[wp.vec3], particle_v: wp.array[wp.vec3],
                 particle_f: wp.array[wp.vec3], radius: float, k_contact: float, k_damp: float,
                 k_friction: float, k_mu: float):
        tid = wp.tid()
        i = wp.hash_grid_point_id(grid, tid)
        x = particle_x[i]
        v = particle_v[i]
        f = wp.vec3()
        n = wp.vec3(0.0, 1.0, 0.0)
        c = wp.dot(n, x)
        cohesion_ground = 0.02
        cohesion_particle = 0.0075
        if c < cohesion_ground:
            f = f + contact_force(n, v, c, k_contact, k_damp, 100.0, 0.5)
        neighbors = wp.hash_grid_query(grid, x, radius * 5.0)
        for index in neighbors:
            if index != i:
                n = x - particle_x[index]
                d = wp.length(n)
                err = d - radius * 2.0
                if err <= cohesion_particle:
                    n = n / d
                    vrel = v - particle_v[index]
                    f = f + contact_force(n, vrel, err, k_contact, k_damp, k_friction, k_mu)
        particle_f[i] = f

    @wp.kernel
    def EX_INTEGRATE(x: wp.array[wp.vec3], v: wp.array[wp.vec3], f: wp.array[wp.vec3], gravity: wp.vec3,
                     dt: float, inv_mass: float):
        tid = wp.tid()
        v_new = v[tid] + f[tid] * inv_mass * dt + gravity * dt
        x_new = x[tid] + v_new * dt
        v[tid] = v_new
        x[tid] = x_new


EX = dict(radius=0.1, k_contact=8000.0, k_damp=2.0, k_friction=1.0, k_mu=100000.0, inv_mass=64.0,
          dt=1.0 / 60.0 / 64.0, gravity=(0.0, -9.8, 0.0), velocity=(0.0, 0.0, 15.0), lower=(0.0, 0.5, 0.0))

DIMS = {16384: (16, 64, 16), 65536: (32, 64, 32), 262144: (64, 64, 64), 1048576: (64, 256, 64),
        4194304: (128, 256, 128)}


def example_points(dim_x, dim_y, dim_z, lower=EX["lower"], radius=EX["radius"], jitter=0.1):
    """Example.particle_grid, verbatim."""
    rng = np.random.default_rng(42)
    points = np.meshgrid(np.linspace(0, dim_x, dim_x), np.linspace(0, dim_y, dim_y), np.linspace(0, dim_z, dim_z))
    points_t = np.array((points[0], points[1], points[2])).T * radius * 2.0 + np.array(lower)
    points_t = points_t + rng.random(size=points_t.shape) * radius * jitter
    return points_t.reshape((-1, 3))


class WarpExample:
    def __init__(self, points, device):
        self.device = device
        self.x = wp.array(points, dtype=wp.vec3, device=device)
        self.v = wp.array(np.tile(EX["velocity"], (len(points), 1)), dtype=wp.vec3, device=device)
        self.f = wp.zeros_like(self.v)
        self.grid = wp.HashGrid(128, 128, 128, device=device)
        self.n = len(points)
        self.times = {"grid": 0.0, "force": 0.0, "integrate": 0.0}

    def step(self, phases=False):
        e, d = EX, self.device
        t0 = time.perf_counter()
        self.grid.build(self.x, e["radius"] * 5.0)
        if phases:
            C.sync(d)
            t1 = time.perf_counter()
        wp.launch(EX_APPLY, dim=self.n, inputs=[self.grid.id, self.x, self.v, self.f, e["radius"], e["k_contact"],
                                                e["k_damp"], e["k_friction"], e["k_mu"]], device=d)
        if phases:
            C.sync(d)
            t2 = time.perf_counter()
        wp.launch(EX_INTEGRATE, dim=self.n, inputs=[self.x, self.v, self.f, e["gravity"], e["dt"], e["inv_mass"]],
                  device=d)
        if phases:
            C.sync(d)
            t3 = time.perf_counter()
            self.times["grid"] += t1 - t0
            self.times["force"] += t2 - t1
            self.times["integrate"] += t3 - t2


def example_restitution() -> float:
    """e of the example's dashpot (k_d = 2 on m* = m/2, k = 8000): exp(-pi z / sqrt(1 - z^2))."""
    m_eff = 0.5 / EX["inv_mass"]
    z = EX["k_damp"] / (2.0 * math.sqrt(EX["k_contact"] * m_eff))
    return math.exp(-math.pi * z / math.sqrt(1.0 - z * z))


def dem_scene(dims, points, friction: float, tangential: str = "viscous"):
    r = EX["radius"]
    hi = points.max(axis=0)
    m = 1.0 / EX["inv_mass"]
    upper = [float(hi[0] + 1.0), float(hi[1] + 1.0), float(hi[2] + 4.0)]
    d = {
        "simulation": {"dt": EX["dt"], "gravity": list(EX["gravity"]), "steps": 1},
        "domain": {"lower": [-1.0, 0.0, -1.0], "upper": upper, "walls": ["y-"]},
        "material": {"model": "hooke", "density": m / (4.0 / 3.0 * math.pi * r**3), "stiffness": EX["k_contact"],
                     "restitution": example_restitution(), "friction": friction, "tangential": tangential},
        # the block only fixes N, the radius and the id width; the positions are the example's
        "particles": [{"kind": "lattice", "radius": r, "lower": [0.0, 0.5, 0.0], "upper": upper,
                       "count": list(dims), "spacing": 2 * r}],
    }
    scene = dw.Scene.from_dict(d)
    n = len(points)
    initial = {"x": points.astype(np.float32), "v": np.tile(np.float32(EX["velocity"]), (n, 1)),
               "id": np.arange(n, dtype=np.int32), "radius": np.full(n, r, np.float32)}
    if friction > 0:
        initial["omega"] = np.zeros((n, 3), np.float32)
    slots = scene.material.contact_slots
    if tangential == "history":
        initial["hist_id"] = np.full((n, slots), -1, np.int32)
        initial["hist_xi"] = np.zeros((n, slots, 3), np.float32)
    return scene, initial


def bytes_per_particle(key_bits: int, friction: bool) -> dict:
    """DRAM bytes one dem_warp step must move per particle, if every neighbour read hits cache.

    keys: read x, id; write key, order.  sort: CUB onesweep LSD, 8-bit digits: a histogram pass
    reading the keys, then per pass read + write (int64 key, int32 value).  gather: read order,
    read + write the carried fields.  contact: read own x, v, r (+omega), key; write f (+torque).
    integrate: read x, v, f, r (+omega, torque); write x, v (+omega).
    """
    carried = 32 + (12 if friction else 0)
    passes = math.ceil((key_bits + 1) / 8)
    b = {
        "keys": 12 + 4 + 8 + 4,
        "sort": 8 + passes * 2 * (8 + 4),
        "gather": 4 + 2 * carried,
        "contact": 12 + 12 + 4 + 8 + 12 + (24 if friction else 0),
        "integrate": 12 + 12 + 12 + 4 + 24 + (12 + 12 + 12 if friction else 0),
    }
    b["total"] = sum(b.values())
    b["sort_passes"] = passes
    return b


def choose_steps(step_fn, device, target_s, lo=3, hi=200):
    C.sync(device)
    t0 = time.perf_counter()
    step_fn(1)
    C.sync(device)
    one = time.perf_counter() - t0
    return int(min(hi, max(lo, target_s / max(one, 1e-6))))


def time_dem(sim, device, target_s):
    sim.step(2)  # compile + first grows
    n = choose_steps(sim.step, device, target_s)
    return C.timed_steps(sim, n, device) / n, n


def dem_phases(sim, device, steps):
    """Per-phase time of a one-device step, synchronised after each phase."""
    d = sim.devices[0]
    t = {"grid": 0.0, "force": 0.0, "integrate": 0.0}
    for _ in range(steps):
        with d.scoped():
            for name, fn in (("grid", d.build_grid), ("force", d.compute_forces), ("integrate", d.integrate)):
                C.sync(device)
                t0 = time.perf_counter()
                fn()
                C.sync(device)
                t[name] += time.perf_counter() - t0
    # the radix sort alone, on a copy of this device's keys
    n = d.n
    keys, order = wp.clone(d.keys), wp.clone(d.order)
    end_bit = sim.model.grid.key_bits + 1
    wp.utils.radix_sort_pairs(keys, order, n, end_bit=end_bit)
    C.sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        wp.utils.radix_sort_pairs(keys, order, n, end_bit=end_bit)
    C.sync(device)
    t["sort (in grid)"] = time.perf_counter() - t0
    return {k: v / steps for k, v in t.items()}


def main():
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="", help="comma-separated N (default: by device)")
    args = ap.parse_args()
    wp.init()
    cuda = wp.get_device(args.device).is_cuda
    if args.sizes:
        sizes = [int(s) for s in args.sizes.split(",")]
    elif args.quick:
        sizes = [16384]
    else:
        sizes = [65536, 262144, 1048576, 4194304] if cuda else [16384, 65536]
    target = 0.1 if args.quick else (0.4 if cuda else 1.5)
    bw = C.measure_copy_bandwidth(args.device, (1 << 28) if cuda else (1 << 26))
    res = C.Results(args, "throughput", example_source=EX_SOURCE, sizes=sizes, copy_bandwidth_Bps=bw,
                    example_restitution=example_restitution(),
                    note="dem_warp 'friction' (mu=0.5, spin) is like-for-like with the example, which has friction")
    print(f"device {args.device} ({res.doc['machine']['device_name']}), copy bandwidth {bw / 1e9:.1f} GB/s (read+write)")
    rows = []
    for n in sizes:
        if res.over_budget():
            print(f"budget reached: skipping N >= {n}")
            break
        dims = DIMS.get(n) or C.lattice_dims(n, (1, 2, 1))
        points = example_points(*dims)
        n_real = len(points)
        ex = WarpExample(points, args.device)
        steps = choose_steps(lambda k: [ex.step() for _ in range(k)], args.device, target)
        ex.step()
        C.sync(args.device)
        t0 = time.perf_counter()
        for _ in range(steps):
            ex.step()
        C.sync(args.device)
        t_ex = (time.perf_counter() - t0) / steps
        ph_steps = max(2, min(steps, 10))
        for _ in range(ph_steps):
            ex.step(phases=True)
        ex_ph = {k: v / ph_steps for k, v in ex.times.items()}
        base = {"N": n_real, "method": "warp_example", "steps": steps, "s_per_step": t_ex,
                "particle_steps_per_s": n_real / t_ex, "ratio_vs_example": 1.0, "phases_s": ex_ph}
        res.add(base)
        rows.append(base)
        del ex
        for label, mu, tangential in (("dem_warp_frictionless", 0.0, "viscous"), ("dem_warp_friction", 0.5, "viscous"),
                                      ("dem_warp_history", 0.5, "history")):
            scene, initial = dem_scene(dims, points, mu, tangential)
            sim = dw.Simulation(scene, devices=[args.device], initial=initial)
            t_step, k = time_dem(sim, args.device, target)
            phases = dem_phases(sim, args.device, max(2, min(k, 10)))
            bpp = bytes_per_particle(sim.model.grid.key_bits, mu > 0)
            floor = n_real * bpp["total"] / bw
            row = {"N": n_real, "method": label, "steps": k, "s_per_step": t_step,
                   "particle_steps_per_s": n_real / t_step, "ratio_vs_example": t_ex / t_step,
                   "phases_s": phases, "bytes_per_particle_step": bpp, "bandwidth_floor_s": floor,
                   "floor_particle_steps_per_s": n_real / floor, "x_above_floor": t_step / floor,
                   "key_bits": sim.model.grid.key_bits, "max_courant": sim.counters["max_courant"],
                   "ghosts": sim.stats["devices"][0]["ghosts"]}
            res.add(row)
            rows.append(row)
            sim.close()
            del sim
    for r in rows:
        r["ms/step"] = r["s_per_step"] * 1e3
        r["Mps/s"] = r["particle_steps_per_s"] / 1e6
        ph = r["phases_s"]
        r["phases ms (grid/force/int)"] = "/".join(f"{ph[k] * 1e3:.3g}" for k in ("grid", "force", "integrate"))
        if "sort (in grid)" in ph:
            r["sort ms"] = ph["sort (in grid)"] * 1e3
        if "bytes_per_particle_step" in r:
            r["B/p"] = r["bytes_per_particle_step"]["total"]
            r["floor Mps/s"] = r["floor_particle_steps_per_s"] / 1e6
    res.doc["table"] = C.table(rows, ["N", "method", "steps", "ms/step", "Mps/s", "ratio_vs_example",
                                      "phases ms (grid/force/int)", "sort ms", "B/p", "floor Mps/s", "x_above_floor"],
                               f"throughput on {args.device} ({res.doc['machine']['device_name']})")
    res.save()
    plot(res, rows)
    print(f"wrote {res.path}")


def plot(res, rows):
    plt = C.plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for m, style in (("warp_example", "s--"), ("dem_warp_frictionless", "o-"), ("dem_warp_friction", "^-"),
                     ("dem_warp_history", "v-")):
        rs = [r for r in rows if r["method"] == m]
        if rs:
            a.plot([r["N"] for r in rs], [r["particle_steps_per_s"] for r in rs], style, label=m)
    fl = [r for r in rows if r["method"] == "dem_warp_frictionless"]
    if fl:
        a.plot([r["N"] for r in fl], [r["floor_particle_steps_per_s"] for r in fl], ":", color="gray",
               label="bandwidth floor (frictionless)")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("particles N")
    a.set_ylabel("particle-steps / s")
    a.set_title(f"throughput, {res.doc['machine']['device_name']}")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    big = max(r["N"] for r in rows)
    rs = [r for r in rows if r["N"] == big]
    names = [r["method"].replace("dem_warp_", "dw ") for r in rs]
    bottom = np.zeros(len(rs))
    for ph in ("grid", "force", "integrate"):
        vals = np.array([r["phases_s"][ph] * 1e3 for r in rs])
        b.bar(names, vals, bottom=bottom, label=ph)
        bottom += vals
    b.set_ylabel("ms per step (synchronised per phase)")
    b.set_title(f"phases at N = {big}")
    b.legend()
    fig.tight_layout()
    fig.savefig(res.png())
    plt.close(fig)


if __name__ == "__main__":
    main()
