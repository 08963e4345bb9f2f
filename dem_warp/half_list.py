"""Forces from the contact candidates with each pair evaluated once (Newton's third law).

neighbor.newton = true (the default "auto" on CPU devices) splits contact.list_force_kernel's work
over the same rows (neighbour.py) in two launches, with links made once per list build (link_pairs):
- pair_kernel: a pair is evaluated by the row of its lower id (the owned partner's row when the
  other is a ghost: a ghost has no row), always in the orientation of the lower id: the same
  inputs give the same bits on every device, so a pair across a split plane, evaluated on both
  devices, agrees exactly. The row adds what its pairs with higher ids and its walls give it,
  in row order, and puts into a dense slot what the other partner needs (minus the force, its
  torque, the spring): for an owned higher id, or for itself where the lower id is a ghost.
- gather_kernel: each row adds its lower ids' slots in row order and keeps their springs
  (negated) in its entries, so both rows hold the spring that pack_springs carries.
Every force is then (sum over lower ids) + (sum over higher ids and walls), each in partner-id
order, whoever evaluated the pairs: K devices still give one device's trajectory bit for bit,
and a pair's force on the higher id is exactly minus that on the lower id.
It halves the pair evaluations of a dense bed for a gather of 36 bytes per pair. The slots are
dense (one per pair, in row order), not one per entry: on the 2-core CPU machine each per-entry
store into a rows x width array cost about 1.2 ms a step at 10k particles (bench/README.md).
The full list (neighbor.newton = false) stays selectable, and is "auto"'s choice on a GPU, where it
is faster (bench/README.md, GPU results).
"""


from __future__ import annotations

import functools

from . import contact
from ._warp import wp
from .contact import (LawCoef, TableRow, coulomb_friction, end_step_row, history_friction, minimum_image_of,
                      queue_end_step_row, rolling_torque, tangential_spring, wall_geometry)


@functools.cache
def pair_response(law: str, friction: bool, history: bool, rolling: bool, ends: bool = True):
    """respond_pair(n, delta, vn, vc, w_rel, ra, rb, r_eff, coef, k, zeta, mu, mu_r, ct, zeta_t, xi_old, dt)
    -> (F_a, T_a, T_b, xi_a): one pair of contact_response's laws seen from partner a (n towards
    a, vc and w_rel a's relative to b, xi_old a's spring), with the torque that the same
    tangential force and rolling resistance put on b."""
    normal_law = contact.normal_law(law, ends)  # ends = False: contact.PASSES' "plain" pass
    viscous = friction and not history

    @wp.func
    def respond_pair(n: wp.vec3, delta: float, vn: float, vc: wp.vec3, w_rel: wp.vec3, ra: float, rb: float,
                     r_eff: float, coef: LawCoef, k: float, zeta: float, mu: float, mu_r: float, ct: wp.vec2,
                     zeta_t: float, xi_old: wp.vec3, dt: float):
        fk = normal_law(delta, vn, coef, k, zeta)
        force = n * fk[0]
        ta = wp.vec3()
        tb = wp.vec3()
        xi = wp.vec3()
        if wp.static(friction):
            ft = wp.vec3()
            if wp.static(viscous):
                ft = coulomb_friction(vc, n, fk[0], fk[2], mu, zeta_t)
            if wp.static(history):
                kg = tangential_spring(fk, ct)
                ft, xi = history_friction(xi_old, vc, n, fk[0], kg[0], kg[1], mu, dt)
            force = force + ft
            ta = wp.cross(n * (-ra), ft)  # b's contact point is at +n rb, and b feels -ft
            tb = wp.cross(n * (-rb), ft)
            if wp.static(rolling):
                roll = rolling_torque(w_rel, fk[0], r_eff, mu_r)
                ta = ta + roll
                tb = tb - roll
        return force, ta, tb, xi

    return respond_pair


@functools.cache
def pair_kernel(law: str, friction: bool, walls: bool, slots: int = 0, rolling: bool = False, tables: bool = False,
                periodic: tuple = (), passes: str = "one"):
    """The first launch (module doc): f and torque of each owned row from its walls and its pairs
    with higher ids, and the slots (pair_f, pair_t, pair_xi: the lower id's force, the higher
    id's torque, the lower id's spring) that gather_kernel reads. Arguments as
    contact.list_force_kernel's without slots_cap (gather_kernel checks the springs kept), with the
    links and slots added; passes as contact.list_force_kernel's."""
    history = friction and slots > 0
    rolling = friction and rolling

    ends = passes != "plain"
    pass_code = contact.PASSES.index(passes)
    respond_pair = pair_response(law, friction, history, rolling, ends)
    own_constants, pair_constants, _ = contact.law_constants(law, tables)
    wall_overlap, _, wall_too_fast_any = wall_geometry()
    wall_respond = contact.wall_response(law, friction, history, rolling, tables, ends)
    image = minimum_image_of(periodic)
    ends_due = contact.ends_due_of(law)
    wall_due = contact.wall_ends_due(law, tables)

    @wp.kernel(enable_backward=False, module="unique")
    def list_pairs(
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        pid: wp.array[wp.int32],
        bounds: wp.array[wp.int32],
        density: float,
        stiffness: float,
        zeta: float,
        ln_e: float,
        dt: float,
        modulus_pair: float,
        modulus_wall: float,
        mu: float,
        zeta_t: float,
        shear_pair: float,
        shear_wall: float,
        kt_ratio: float,
        mu_r: float,
        wall_point: wp.array[wp.vec3],
        wall_normal: wp.array[wp.vec3],
        wall_lo: wp.array[wp.vec3],
        wall_hi: wp.array[wp.vec3],
        material: wp.array[wp.int32],
        n_materials: int,
        densities: wp.array[wp.float32],
        pair_table: wp.array[TableRow],
        wall_table: wp.array[TableRow],
        period: wp.vec3,
        wall_velocity: wp.array[wp.vec3],
        load_point: wp.array[wp.vec3],
        load_stride: int,
        loads: int,
        cand: wp.array[wp.int32],
        cand_count: wp.array[wp.int32],
        row_stride: int,
        col_stride: int,
        cand_xi: wp.array[wp.vec3],
        link: wp.array[wp.int32],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        pair_f: wp.array[wp.vec3],
        pair_t: wp.array[wp.vec3],
        pair_xi: wp.array[wp.vec3],
        springs: wp.array[wp.int32],
        monitor: wp.array[wp.float32],
        load_force: wp.array[wp.vec3],
        load_torque: wp.array[wp.vec3],
        end_rows: wp.array[wp.int32],
        end_count: wp.array[wp.int32],
        xi_out: wp.array[wp.vec3],
    ):
        i = end_step_row(wp.static(pass_code), wp.tid(), end_rows, end_count)
        if i < bounds[0] or i >= bounds[1]:
            return
        xi_pos = x[i]
        vi = v[i]
        ri = radius[i]
        pid_i = pid[i]
        own_law, mat_i, mi, coef_same, ct_same = own_constants(
            i, ri, material, n_materials, densities, pair_table, density, stiffness, zeta, ln_e, modulus_pair, mu,
            shear_pair, mu_r, kt_ratio, dt)
        due = bool(False)
        wi = wp.vec3()
        if wp.static(friction):
            wi = omega[i]
        fi = wp.vec3()
        ti = wp.vec3()
        kept = int(0)
        max_overlap = float(0.0)
        row = i * row_stride
        if wp.static(walls):
            wall_too_fast_any(xi_pos, vi, ri, dt, pid_i, wall_point, wall_normal, wall_lo, wall_hi, wall_velocity,
                              monitor)
        for k in range(cand_count[i]):
            e = row + k * col_stride
            c = cand[e]
            if c >= 0:
                slot = link[e]  # link_pairs: >= 0 / -1 a higher id (with / without a slot), <= -2 a lower id
                ghost = c < bounds[0] or c >= bounds[1]
                if slot >= -1 or ghost:  # this row evaluates the pair
                    first = slot >= -1  # this row's particle has the lower id
                    rj = radius[c]
                    rsum = ri + rj
                    xc = x[c]
                    # a: the lower id, b: the other (the orientation of every device)
                    xa = xc
                    xb = xi_pos
                    ra = rj
                    rb = ri
                    if first:
                        xa = xi_pos
                        xb = xc
                        ra = ri
                        rb = rj
                    d = image(xa - xb, period)
                    dist2 = wp.dot(d, d)
                    f_a = wp.vec3()
                    t_a = wp.vec3()
                    t_b = wp.vec3()
                    xi_a = wp.vec3()
                    if dist2 < rsum * rsum and dist2 > 0.0:
                        xi_old = wp.vec3()
                        if wp.static(history):  # the row's spring, as a sees it
                            xi_old = cand_xi[e]
                            if not first:
                                xi_old = -xi_old
                        dist = wp.sqrt(dist2)
                        n = d / dist
                        delta = rsum - dist
                        # symmetric in the partners: the same constants from either row
                        m_eff, r_eff, coef, k_c, zeta_c, mu_c, mu_r_c, ct_c = pair_constants(
                            own_law, mat_i, mi, ri, coef_same, ct_same, c, rj, rsum, material, n_materials,
                            densities, pair_table, density, stiffness, zeta, ln_e, modulus_pair, kt_ratio, dt)
                        va = v[c]
                        vb = vi
                        if first:
                            vb = va
                            va = vi
                        vrel = va - vb
                        vc = vrel
                        w_rel = wp.vec3()
                        if wp.static(friction):
                            wa = omega[c]
                            wb = wi
                            if first:
                                wb = wa
                                wa = wi
                            vc = vrel - wp.cross(wa * ra + wb * rb, n)
                            w_rel = wa - wb
                        vn = wp.dot(vrel, n)
                        if wp.static(passes == "plain"):  # tested first: nothing of it lives through the law
                            due = due or ends_due(delta, vn, coef, zeta_c)
                        f_a, t_a, t_b, xi_a = respond_pair(n, delta, vn, vc, w_rel, ra, rb, r_eff, coef, k_c, zeta_c,
                                                           mu_c, mu_r_c, ct_c, zeta_t, xi_old, dt)
                        max_overlap = wp.max(max_overlap, delta / wp.min(ri, rj))
                    if first:
                        fi = fi + f_a
                        if wp.static(friction):
                            ti = ti + t_a
                        if wp.static(history):
                            xi_out[e] = xi_a
                            if xi_a[0] != 0.0 or xi_a[1] != 0.0 or xi_a[2] != 0.0:
                                kept += 1
                    else:
                        slot = -2 - slot  # the lower id is a ghost: the slot is this row's own
                    if slot >= 0:
                        pair_f[slot] = f_a
                        if wp.static(friction):
                            pair_t[slot] = t_b
                        if wp.static(history):
                            pair_xi[slot] = xi_a
            elif wp.static(walls):
                w = -2 - c
                vw = vi - wall_velocity[w]
                delta, nw = wall_overlap(xi_pos, vw, ri, dt, w, wall_point, wall_normal, wall_lo, wall_hi, pid_i,
                                         monitor)
                xi_new = wp.vec3()
                if delta > 0.0:
                    xi_old = wp.vec3()
                    if wp.static(history):
                        xi_old = cand_xi[e]
                    if wp.static(passes == "plain"):
                        due = due or wall_due(vw, nw, delta, mat_i, mi, ri, w, wall_point.shape[0], wall_table,
                                              stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, dt)
                    fi, ti, xi_new, f_wall, t_wall = wall_respond(
                        fi, ti, xi_pos, nw, delta, vw, wi, ri, mat_i, mi, w, wall_point.shape[0], wall_table,
                        stiffness, zeta, ln_e, modulus_wall, mu, shear_wall, mu_r, kt_ratio, zeta_t, xi_old, dt,
                        load_point[w], loads)
                    if loads != 0:
                        load_force[w * load_stride + i] = f_wall
                        load_torque[w * load_stride + i] = t_wall
                    max_overlap = wp.max(max_overlap, delta / ri)
                if wp.static(history):
                    xi_out[e] = xi_new
                    if xi_new[0] != 0.0 or xi_new[1] != 0.0 or xi_new[2] != 0.0:
                        kept += 1
        if wp.static(passes == "plain"):
            if due:  # the "ends" pass does this row again, from the same springs
                queue_end_step_row(i, end_rows, end_count)
        f[i] = fi
        if wp.static(friction):
            torque[i] = ti
        if wp.static(history):
            springs[i] = kept
        if max_overlap > monitor[1]:
            wp.atomic_max(monitor, 1, max_overlap)

    return list_pairs


@wp.kernel(enable_backward=False)
def count_slots(pid: wp.array[wp.int32], bounds: wp.array[wp.int32], cand: wp.array[wp.int32],
                cand_count: wp.array[wp.int32], row_stride: int, col_stride: int, counts: wp.array[wp.int32]):
    """link_pairs, 1: the slots each row fills (its owned higher ids, and its ghost lower ids)."""
    i = wp.tid()
    filled = int(0)
    if i >= bounds[0] and i < bounds[1]:
        pid_i = pid[i]
        row = i * row_stride
        for k in range(cand_count[i]):
            c = cand[row + k * col_stride]
            if c >= 0:
                owned = c >= bounds[0] and c < bounds[1]
                if owned == (pid[c] > pid_i):
                    filled += 1
    counts[i] = filled


@wp.kernel(enable_backward=False)
def assign_slots(pid: wp.array[wp.int32], bounds: wp.array[wp.int32], cand: wp.array[wp.int32],
                 cand_count: wp.array[wp.int32], row_stride: int, col_stride: int, first: wp.array[wp.int32],
                 link: wp.array[wp.int32]):
    """link_pairs, 2: each entry's link: its slot s for an owned higher id, -1 for a ghost higher id
    or a wall, -2 - s for a ghost lower id (the row fills its own slot s), -2 for now for an owned
    lower id (link_mirrors)."""
    i = wp.tid()
    if i < bounds[0] or i >= bounds[1]:
        return
    pid_i = pid[i]
    row = i * row_stride
    s = first[i]
    for k in range(cand_count[i]):
        e = row + k * col_stride
        c = cand[e]
        code = int(-1)
        if c >= 0:
            owned = c >= bounds[0] and c < bounds[1]
            higher = pid[c] > pid_i
            if owned and higher:
                code = s
                s += 1
            elif not owned and not higher:
                code = -2 - s
                s += 1
            elif owned:
                code = -2
        link[e] = code


@wp.kernel(enable_backward=False)
def link_mirrors(pid: wp.array[wp.int32], bounds: wp.array[wp.int32], cand: wp.array[wp.int32],
                 cand_count: wp.array[wp.int32], row_stride: int, col_stride: int, link: wp.array[wp.int32]):
    """link_pairs, 3: an owned lower id's entry gets -2 - (the slot of that partner's entry for this
    row). A list is symmetric (a pair within reach is in both rows), so the entry exists."""
    i = wp.tid()
    if i < bounds[0] or i >= bounds[1]:
        return
    pid_i = pid[i]
    row = i * row_stride
    for k in range(cand_count[i]):
        e = row + k * col_stride
        c = cand[e]
        if c >= bounds[0] and c < bounds[1]:
            if pid[c] < pid_i:
                partner_row = c * row_stride
                for q in range(cand_count[c]):
                    m = partner_row + q * col_stride
                    if cand[m] == i:
                        link[e] = -2 - link[m]


def link_pairs(lists, pid, bounds, n: int):
    """After a list build (device.build_list): the links and slots the two launches use (module
    doc). Three launches and a scan, once per build: the search for a partner's entry was most of
    a gather's time when it ran every step."""
    wp.launch(count_slots, dim=n, inputs=[pid, bounds, lists.cand, lists.count, *lists.strides],
              outputs=[lists.slot_count])
    wp.utils.array_scan(lists.slot_count[:n], lists.slot_first[:n], inclusive=False)
    args = [pid, bounds, lists.cand, lists.count, *lists.strides]
    wp.launch(assign_slots, dim=n, inputs=[*args, lists.slot_first], outputs=[lists.link])
    wp.launch(link_mirrors, dim=n, inputs=args, outputs=[lists.link])


@functools.cache
def gather_kernel(friction: bool, history: bool, integrate: bool = False, tables: bool = False, periodic: tuple = ()):
    """The second launch (module doc): each row's lower ids from their slots, added to f and
    torque; with history their springs into the row's entries, and the springs the row keeps
    (more than slots_cap: the monitor's SLOTS_NEEDED: pack_springs would drop one).
    integrate: the row's particle then moves (integrate.advance_func, in place: this launch reads
    no partner's x, v or omega) instead of writing f and torque for a launch of its own; tables
    and periodic as integrate_kernel's materials and periodic."""
    from .integrate import SLOTS_NEEDED, advance_func, mass_func
    advance = advance_func(friction, periodic, True)
    mass = mass_func(tables)

    @wp.kernel(enable_backward=False, module="unique")
    def list_gather(
        bounds: wp.array[wp.int32],
        cand_count: wp.array[wp.int32],
        row_stride: int,
        col_stride: int,
        slots_cap: int,
        link: wp.array[wp.int32],
        pair_f: wp.array[wp.vec3],
        pair_t: wp.array[wp.vec3],
        pair_xi: wp.array[wp.vec3],
        springs: wp.array[wp.int32],
        x: wp.array[wp.vec3],
        v: wp.array[wp.vec3],
        omega: wp.array[wp.vec3],
        radius: wp.array[wp.float32],
        pid: wp.array[wp.int32],
        density: float,
        material: wp.array[wp.int32],
        densities: wp.array[wp.float32],
        gravity: wp.vec3,
        dt: float,
        dt_over_voxel: float,
        box_lo: wp.vec3,
        box_hi: wp.vec3,
        wrap_lo: wp.vec3,
        period: wp.vec3,
        x_build: wp.array[wp.vec3],
        cand_xi: wp.array[wp.vec3],
        f: wp.array[wp.vec3],
        torque: wp.array[wp.vec3],
        monitor: wp.array[wp.float32],
    ):
        i = wp.tid()
        if i < bounds[0] or i >= bounds[1]:
            return
        fi = wp.vec3()
        ti = wp.vec3()
        kept = int(0)
        row = i * row_stride
        for k in range(cand_count[i]):
            e = row + k * col_stride
            code = link[e]
            if code <= -2:  # a lower id: its slot
                s = -2 - code
                fi = fi - pair_f[s]
                if wp.static(friction):
                    ti = ti + pair_t[s]
                if wp.static(history):
                    xi = pair_xi[s]
                    cand_xi[e] = -xi
                    if xi[0] != 0.0 or xi[1] != 0.0 or xi[2] != 0.0:
                        kept += 1
        fi = fi + f[i]
        if wp.static(friction):
            ti = ti + torque[i]
        if wp.static(integrate):
            r = radius[i]
            m = mass(i, r, material, densities, density)
            wi = wp.vec3()
            if wp.static(friction):
                wi = omega[i]
            advance(i, x[i], v[i], wi, fi, ti, m, r, pid, gravity, dt, dt_over_voxel, box_lo, box_hi, wrap_lo, period,
                    x_build, x, v, omega, monitor)
        else:
            f[i] = fi
            if wp.static(friction):
                torque[i] = ti
        if wp.static(history):
            kept += springs[i]
            if kept > slots_cap:
                wp.atomic_max(monitor, SLOTS_NEEDED, float(kept))

    return list_gather
