"""The planner's branch kernels (numba; see ``kernels``, whose machinery compiles them): one branch
evaluated straight along it (``domains.BranchFunction._direct``), and the refinement of its domain
(``domains.refine``: roots, zooms, the feasible intervals), each with the numbers of the numpy code
(``test_planner_kernels``)."""
from __future__ import annotations

import math

import numpy as np

from needlerig.planner import kernels
from needlerig.planner.kernels import (
    _clip,
    _div,
    _nmin,
    _plain,
    lower_bound_rows,
    peak_candidates,
    soft_steps,
)
from needlerig.planner.kernels_geometry import _first_bevel, _first_circle, _turn1


@_plain
def _branch1(xi, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
             min_turn_y_mm, margins, i, newest, bcx, bcy, bphi, bsw, bsg):
    """``direct_eval`` at one port ``xi``: its margins into column ``i`` of ``margins`` (and, with a
    ``newest`` of more than one column, its newest arcs into column ``i`` of that); returns the damage.
    ``bcx``.. ``bsg``: scratch (one entry per step)."""
    n_s = visited.shape[0]
    keep_arcs = newest.shape[2] > 1
    s = first_bevel
    far, ox, oy, phi0, sweep0 = _first_circle(xi, tx[visited[0]], ty[visited[0]], r, cc[0])
    hy, heading, sweep, length = _first_bevel(xi, ox, oy, sweep0, r, s)
    margins[0, i] = far
    margins[1, i] = hy
    margins[2, i] = heading - angle_min_rad
    margins[3, i] = angle_max_rad - heading
    margins[4, i] = max_depth_mm - length
    bcx[0], bcy[0], bphi[0], bsw[0], bsg[0] = ox, oy, phi0, sweep, s
    if keep_arcs:
        newest[0, 0, i], newest[0, 1, i], newest[0, 2, i], newest[0, 3, i] = ox, oy, phi0, sweep
    dmg = length
    bevel = s
    row = 5
    for q in range(1, n_s):
        px, py = tx[visited[q]], ty[visited[q]]
        j, c = cj[q], cc[q]
        new_sign = -bevel
        depth_before = 0.0
        for b in range(1, j + 1):
            depth_before = depth_before + r * bsw[b - 1]
        near, far, ox, oy, tyy, pos, on_track, phi0_new, sweep_new, in_tissue = _turn1(
            bcx[j], bcy[j], bphi[j], bsw[j], bsg[j], c, px, py, r, new_sign)
        depth = depth_before + r * pos + r * sweep_new
        margins[row, i] = near
        margins[row + 1, i] = far
        margins[row + 2, i] = on_track
        margins[row + 3, i] = in_tissue
        margins[row + 4, i] = max_depth_mm - depth
        margins[row + 5, i] = tyy - min_turn_y_mm
        row += 6
        bsw[j] = pos
        bcx[j + 1], bcy[j + 1], bphi[j + 1] = ox, oy, phi0_new
        bsw[j + 1], bsg[j + 1] = sweep_new, new_sign
        if keep_arcs:
            newest[q, 0, i], newest[q, 1, i], newest[q, 2, i], newest[q, 3, i] = ox, oy, phi0_new, sweep_new
        dmg = dmg + r * sweep_new
        bevel = new_sign
    return dmg


@_plain
def direct_eval(x, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                min_turn_y_mm):
    """``domains.BranchFunction._direct`` without the clearance: the branch (order ``visited``, per step
    the turning arc ``cj`` and centre ``cc``; step 0's centre is the first arc's) at every port x.
    Returns the damage (lanes,), the margins (5 + 6 (steps - 1), lanes) in ``_direct``'s row order and
    the newest arc of each step (steps, 4: cx, cy, phi0, sweep; lanes)."""
    n = x.shape[0]
    n_s = visited.shape[0]
    damage = np.empty(n)
    margins = np.empty((5 + 6 * (n_s - 1), n))
    newest = np.empty((n_s, 4, max(n, 2)))
    bcx = np.empty(n_s)
    bcy = np.empty(n_s)
    bphi = np.empty(n_s)
    bsw = np.empty(n_s)
    bsg = np.empty(n_s)
    for i in range(n):
        damage[i] = _branch1(x[i], tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad,
                             max_depth_mm, min_turn_y_mm, margins, i, newest, bcx, bcy, bphi, bsw, bsg)
    return damage, margins, newest[:, :, :n]


@_plain
def _branch_at(xi, row, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
               min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi, bsw, bsg):
    """The branch at one port: margin ``row`` of it (``row`` < 0: the damage where every margin is >= 0,
    else inf: ``domains._Points.damage``). ``m1``: scratch (rows, 1)."""
    d = _branch1(xi, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                 min_turn_y_mm, m1, 0, no_arcs, bcx, bcy, bphi, bsw, bsg)
    if row >= 0:
        return m1[row, 0]
    for k in range(m1.shape[0]):
        if not (m1[k, 0] >= 0):
            return math.inf
    return d


@_plain
def branch_roots(lo, hi, f_lo, f_hi, rows, u, v, root_tol_mm, iterations, focus, tx, ty, visited, cj, cc,
                 first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains._roots`` on a branch without clearance rows (``direct_eval``'s margins): every bracket
    (lo, hi, f_lo, f_hi, margin row) narrowed by the same multisection, point for point; lo .. f_hi are
    updated in place."""
    n_s = visited.shape[0]
    m1 = np.empty((5 + 6 * (n_s - 1), 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    n_u, n_v = u.shape[0], v.shape[0]
    n_p = n_u + n_v
    xs = np.empty(n_p)
    fs = np.empty(n_p)
    for q in range(lo.shape[0]):
        row = rows[q]
        for _it in range(iterations):
            a, b, fa, fb = lo[q], hi[q], f_lo[q], f_hi[q]
            if not (b - a > root_tol_mm):
                break
            w = b - a
            est = a + w * _div(fa, fa - fb)
            if est - est == 0.0:
                est = _clip(est, a, b)
            else:
                est = a + 0.5 * w
            wf = w / focus
            for k in range(n_u):
                xs[k] = a + w * u[k]
            for k in range(n_v):
                xs[n_u + k] = _clip(est + wf * v[k], a, b)
            xs.sort()
            pos_a = fa >= 0
            k_first = n_p
            for k in range(n_p):
                fs[k] = _branch_at(xs[k], row, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad,
                                   angle_max_rad, max_depth_mm, min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi,
                                   bsw, bsg)
                if (fs[k] >= 0) != pos_a:
                    k_first = k
                    break
            if k_first > 0:
                lo[q], f_lo[q] = xs[k_first - 1], fs[k_first - 1]
            if k_first < n_p:
                hi[q], f_hi[q] = xs[k_first], fs[k_first]


@_plain
def branch_zoom(a, b, tol, u_first, u_next, row, stop_at_zero, best_x, best_v, width, tx, ty, visited, cj, cc,
                first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains._zoom_rows`` on a branch without clearance rows: per candidate the minimum over [a, b]
    of its damage where feasible (``row`` < 0) or of minus margin ``row`` (with ``stop_at_zero``: a
    candidate stops once its best is <= 0), zoomed the same way point for point (the points of
    ``u_first`` in the first round, of ``u_next`` after); a, b and the results (best_x, best_v,
    width) updated in place."""
    n_s = visited.shape[0]
    m1 = np.empty((5 + 6 * (n_s - 1), 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    xs = np.empty(max(u_first.shape[0], u_next.shape[0]))
    for q in range(a.shape[0]):
        r_q = row[q]
        u = u_first
        while True:
            n_z = u.shape[0]
            aq, bq = a[q], b[q]
            i_best = -1
            v = math.inf
            for k in range(n_z):
                xs[k] = aq + (bq - aq) * u[k]
                f = _branch_at(xs[k], r_q, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad,
                               angle_max_rad, max_depth_mm, min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi,
                               bsw, bsg)
                if r_q >= 0:
                    f = -f
                if i_best < 0 or (v == v and (f < v or f != f)):  # np.argmin: the first minimum, NaN first
                    i_best, v = k, f
            if v < best_v[q]:
                best_v[q] = v
                best_x[q] = xs[i_best]
            width[q] = bq - aq
            a[q] = xs[max(i_best - 1, 0)]
            b[q] = xs[min(i_best + 1, n_z - 1)]
            if width[q] <= tol or not (v - v == 0.0):
                break
            if stop_at_zero and best_v[q] <= 0:
                break
            u = u_next


@_plain
def refine_core(grid_x, lo_l, hi_l, threshold_mm, margin_mm, slack_mm, root_u, root_v, root_tol_mm,
                iterations, focus, zoom_u, zoom_next_u, tx, ty, visited, cj, cc, first_bevel, r,
                angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains.refine`` up to the zoom on its candidates, on a branch without clearance rows, in one
    call and with the same numbers: the grid points lo_l .. hi_l - 1 where the damage may be within
    ``threshold_mm``, their steps where every condition may hold (``soft_steps``), every sign change
    and every peak (``peak_candidates`` zoomed by ``branch_zoom``) bracketed and narrowed
    (``branch_roots``), and the feasible intervals' local minima. Returns (found: the bound left any
    point, candidate a, b, their interval's edges lo, hi)."""
    n_s = visited.shape[0]
    n_m = 5 + 6 * (n_s - 1)
    x0 = grid_x[lo_l:hi_l].copy()
    lane0 = np.arange(lo_l, hi_l)
    d0, m0, _arcs = direct_eval(x0, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad,
                                max_depth_mm, min_turn_y_mm)
    n0 = x0.shape[0]
    lb = lower_bound_rows(lane0, d0.reshape(1, n0), margin_mm, slack_mm)
    near = np.zeros(n0, np.bool_)
    for i in range(n0):
        if lb[0, i] <= threshold_mm:
            for q in range(max(i - 2, 0), min(i + 3, n0)):
                near[q] = True
    n = 0
    for i in range(n0):
        if near[i]:
            n += 1
    empty = np.empty(0)
    if n == 0:
        return False, empty, empty, empty, empty
    idx = np.empty(n, np.int64)
    xs = np.empty(n)
    damage = np.empty(n)
    margins = np.empty((n_m, n))
    q = 0
    for i in range(n0):
        if near[i]:
            idx[q], xs[q], damage[q] = lane0[i], x0[i], d0[i]
            for k in range(n_m):
                margins[k, q] = m0[k, i]
            q += 1
    # the steps where every condition may hold somewhere (``chains.steps``)
    exist = np.empty((1, n))
    for i in range(n):
        v = margins[0, i]
        for k in range(n_s - 1):
            v = _nmin(v, margins[5 + 6 * k, i])
            v = _nmin(v, margins[6 + 6 * k, i])
        exist[0, i] = v
    adj = np.zeros(max(n - 1, 0), np.bool_)
    if n >= 2:
        st = soft_steps(idx, margins.reshape(n_m, 1, n), exist, True)
        for i in range(n - 1):
            adj[i] = idx[i + 1] == idx[i] + 1 and st[0, i]
    # brackets: sign changes (rows outer, as np.nonzero), then peaks (their left halves, then right)
    n_b = 0
    for k in range(n_m):
        for i in range(n - 1):
            if adj[i] and ((margins[k, i] >= 0) != (margins[k, i + 1] >= 0)):
                n_b += 1
    n_pk = 0
    cand = np.zeros((n_m, max(n - 2, 0)), np.bool_)
    if n >= 3:
        cand = peak_candidates(margins, adj)
        for k in range(n_m):
            for i in range(n - 2):
                if cand[k, i]:
                    n_pk += 1
    pa = np.empty(n_pk)
    pb = np.empty(n_pk)
    prow = np.empty(n_pk, np.int64)
    pcol = np.empty(n_pk, np.int64)
    q = 0
    for k in range(n_m):
        for i in range(n - 2):
            if cand[k, i]:
                pa[q], pb[q], prow[q], pcol[q] = xs[i], xs[i + 2], k, i
                q += 1
    top_x = pa.copy()
    top_v = np.full(n_pk, math.inf)
    top_w = pb - pa
    za, zb = pa.copy(), pb.copy()
    if n_pk:
        branch_zoom(za, zb, root_tol_mm, zoom_u, zoom_next_u, prow, True, top_x, top_v, top_w, tx, ty,
                    visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                    min_turn_y_mm)
    n_hit = 0
    for q in range(n_pk):
        if top_v[q] <= 0:
            n_hit += 1
    n_all = n_b + 2 * n_hit
    lo = np.empty(n_all)
    hi = np.empty(n_all)
    f_lo = np.empty(n_all)
    f_hi = np.empty(n_all)
    rows = np.empty(n_all, np.int64)
    q = 0
    for k in range(n_m):
        for i in range(n - 1):
            if adj[i] and ((margins[k, i] >= 0) != (margins[k, i + 1] >= 0)):
                lo[q], hi[q], rows[q] = xs[i], xs[i + 1], k
                f_lo[q], f_hi[q] = margins[k, i], margins[k, i + 1]
                q += 1
    for half in range(2):
        for p in range(n_pk):
            if not (top_v[p] <= 0):
                continue
            k, i = prow[p], pcol[p]
            if half == 0:
                lo[q], hi[q], f_lo[q], f_hi[q] = pa[p], top_x[p], margins[k, i], -top_v[p]
            else:
                lo[q], hi[q], f_lo[q], f_hi[q] = top_x[p], pb[p], -top_v[p], margins[k, i + 2]
            rows[q] = k
            q += 1
    if n_all:
        branch_roots(lo, hi, f_lo, f_hi, rows, root_u, root_v, root_tol_mm, iterations, focus, tx, ty,
                     visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                     min_turn_y_mm)
    # every point: the grid's and both ends of every root's bracket (all lo, then all hi)
    n_x = n + 2 * n_all
    all_x = np.empty(n_x)
    all_d = np.empty(n_x)
    all_ok = np.empty(n_x, np.bool_)
    for i in range(n):
        all_x[i], all_d[i] = xs[i], damage[i]
        ok = True
        for k in range(n_m):
            if not (margins[k, i] >= 0):
                ok = False
                break
        all_ok[i] = ok
    m1 = np.empty((n_m, 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    for q in range(2 * n_all):
        xq = lo[q] if q < n_all else hi[q - n_all]
        all_x[n + q] = xq
        d = _branch1(xq, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                     min_turn_y_mm, m1, 0, no_arcs, bcx, bcy, bphi, bsw, bsg)
        ok = True
        for k in range(n_m):
            if not (m1[k, 0] >= 0):
                ok = False
                break
        all_d[n + q], all_ok[n + q] = d, ok
    # runs of grid points (a gap: lanes never met, or beyond the threshold), points sorted by (run, x)
    run_of = np.zeros(n, np.int64)
    for i in range(1, n):
        run_of[i] = run_of[i - 1] + (0 if adj[i - 1] else 1)
    run = np.empty(n_x, np.int64)
    for q in range(n_x):
        c = np.searchsorted(xs, all_x[q], side="right") - 1
        c = min(max(c, 0), n - 1)
        run[q] = run_of[c]
    order = np.arange(n_x)
    for a in range(1, n_x):  # a stable insertion sort (np.lexsort's order)
        o = order[a]
        b = a - 1
        while b >= 0 and (run[order[b]] > run[o] or (run[order[b]] == run[o] and all_x[order[b]] > all_x[o])):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = o
    sx = all_x[order]
    sd = all_d[order]
    sok = all_ok[order]
    srun = run[order]
    # feasible intervals (consecutive feasible points of one run) and their local minima
    ca = np.empty(n_x)
    cb = np.empty(n_x)
    el = np.empty(n_x)
    eh = np.empty(n_x)
    n_c = 0
    for s0 in range(n_x):
        if not sok[s0] or (s0 > 0 and sok[s0 - 1] and srun[s0] == srun[s0 - 1]):
            continue
        e = s0
        while e + 1 < n_x and sok[e + 1] and srun[e + 1] == srun[s0]:
            e += 1
        for q in range(e - s0 + 1):
            dq = sd[s0 + q]
            if (q > 0 and dq > sd[s0 + q - 1]) or (q < e - s0 and dq > sd[s0 + q + 1]):
                continue
            ca[n_c] = sx[s0 + max(q - 1, 0)]
            cb[n_c] = sx[s0 + min(q + 1, e - s0)]
            el[n_c] = sx[s0]
            eh[n_c] = sx[e]
            n_c += 1
    return True, ca[:n_c].copy(), cb[:n_c].copy(), el[:n_c].copy(), eh[:n_c].copy()


kernels.register(["_branch1", "_branch_at"], ["direct_eval", "branch_roots", "branch_zoom", "refine_core"])
