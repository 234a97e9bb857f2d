"""Compiled kernels of stage 4 (:mod:`gapplanner.decision`) after the pre-checks: the vectors of a
candidate's QP, the checks of a round of the branch and bound, and what the records need
(:mod:`gapplanner.assembly`).

The conventions of :mod:`gapplanner._kernels` (its constants, buffers ``sva``/``aux`` and
per-row helpers): plain arrays, ``fastmath`` off, every candidate from its own row alone.
"""

from __future__ import annotations

import numba
import numpy as np

from gapplanner._kernels import (
    AUX_COST,
    AUX_FIT,
    AUX_JERK,
    AUX_SPEED,
    AUX_THW,
    AUX_TTC,
    AUX_VIOL,
    COLLISION,
    CONSTRAINT,
    OK,
    P_CLEAR_LAT,
    P_CLEAR_LON,
    P_MIN_THW,
    P_MIN_TTC,
    P_TOL,
    P_V_DES,
    THW,
    TTC,
    refresh_row,
)
from gapplanner._numerics import BoolArray, IntArray
from gapplanner.records import FloatArray

_jit = numba.njit(cache=True, nogil=True)


@_jit
def qp_vectors(
    c: int,
    x0: FloatArray,
    s_target: FloatArray,
    lead_upper: FloatArray,
    follow_lower: FloatArray,
    ttc_upper: FloatArray,
    ttc_lower: FloatArray,
    lon_lower: FloatArray,
    lon_upper: FloatArray,
    G: FloatArray,
    B: FloatArray,
    par: FloatArray,
) -> FloatArray:
    """(11N,) = [q (N,) | l (5N,) | u (5N,)]: the linear term and row bounds of candidate ``c``'s
    QP (:class:`~gapplanner.qp.LongitudinalQP`: ``l - B x0 <= A u <= u - B x0``, rows
    [acc, vel, lead, fol, ttc]; ``lon_lower``/``lon_upper`` (5N,) the constant limits, ``G``
    (N, 5), ``B`` (5N, 3))."""
    n = lead_upper.shape[1]
    out = np.empty(11 * n)
    p = (x0[0], x0[1], x0[2], par[P_V_DES], 0.0)
    st = s_target[c]
    for i in range(n):
        acc = 0.0
        for q in range(5):
            acc += G[i, q] * p[q]
        out[i] = acc + st * G[i, 4]
    lo = out[n : 6 * n]
    up = out[6 * n :]
    for r in range(5 * n):
        off = B[r, 0] * x0[0] + B[r, 1] * x0[1] + B[r, 2] * x0[2]
        block, k = divmod(r, n)
        if block == 2:
            lo[r] = lon_lower[r] - off
            up[r] = lead_upper[c, k] - off
        elif block == 3:
            lo[r] = follow_lower[c, k] - off
            up[r] = lon_upper[r] - off
        elif block == 4:
            lo[r] = ttc_lower[c, k] - off
            up[r] = ttc_upper[c, k] - off
        else:
            lo[r] = lon_lower[r] - off
            up[r] = lon_upper[r] - off
    return out


@_jit
def evaluate(
    refresh: IntArray,
    local: IntArray,
    x0: FloatArray,
    sva: FloatArray,
    aux: FloatArray,
    rows: IntArray,
    profile_index: IntArray,
    gap_index: IntArray,
    lat_cost: FloatArray,
    s_target: FloatArray,
    lead_upper: FloatArray,
    follow_lower: FloatArray,
    ttc_upper: FloatArray,
    ttc_lower: FloatArray,
    open_below: bool,
    par: FloatArray,
    role_pred: FloatArray,
    role_speed: FloatArray,
    role_length: FloatArray,
    role_index: IntArray,
    role_mask: BoolArray,
    obs_pred: FloatArray,
    obs_d: FloatArray,
    obs_length: FloatArray,
    obs_width: FloatArray,
    prof_d: FloatArray,
    ego_length: float,
    ego_width: float,
    verdict: IntArray,
    best: IntArray,
    best_cost: FloatArray,
    update_best: bool,
) -> None:
    """Refresh rows ``refresh`` (new jerks in ``sva``: states, violation, cost terms), then
    decide rows ``local``: min ttc/thw against the candidate's roles (:class:`~gapplanner.checks.Roles`,
    ``role_mask`` bool (R, C, N)), cost, verdict code (constraint, ttc, thw, then the collision
    check against the obstacles (m, N) with the profile's offsets ``prof_d`` (P, N)) into
    ``verdict``; with ``update_best`` a passing row below its gap's ``best_cost`` becomes its
    ``best`` (rows in the order given)."""
    n = lead_upper.shape[1]
    for j in refresh:
        refresh_row(
            j,
            rows[j],
            x0,
            sva,
            aux,
            s_target,
            lead_upper,
            follow_lower,
            ttc_upper,
            ttc_lower,
            open_below,
            par,
        )
    n_roles = role_index.shape[0]
    n_obs = obs_pred.shape[0]
    tol, min_ttc, min_thw = par[P_TOL], par[P_MIN_TTC], par[P_MIN_THW]
    for j in local:
        c = rows[j]
        ttc_min = np.inf
        thw_min = np.inf
        for r in range(n_roles):
            ref = role_index[r, c]
            half = 0.5 * (ego_length + role_length[ref])
            v_ref = role_speed[ref]
            for k in range(n):
                if not role_mask[r, c, k]:
                    continue
                s, v = sva[j, n + k], sva[j, 2 * n + k]
                delta = role_pred[ref, k] - s
                gap = abs(delta) - half
                if gap > 0.0:
                    if delta > 0.0:
                        v_f, v_l = v, v_ref
                    else:
                        v_f, v_l = v_ref, v
                    closing = v_f - v_l
                    if closing > 0.0:
                        ttc_min = min(ttc_min, gap / closing)
                    if v_f > 0.0:
                        thw_min = min(thw_min, gap / v_f)
                else:
                    ttc_min = min(ttc_min, 0.0)
                    thw_min = min(thw_min, 0.0)
        aux[AUX_TTC, j] = ttc_min
        aux[AUX_THW, j] = thw_min
        prof = profile_index[c]
        cost = lat_cost[prof] + (aux[AUX_JERK, j] + aux[AUX_SPEED, j] + aux[AUX_FIT, j])
        aux[AUX_COST, j] = cost
        if aux[AUX_VIOL, j] > tol:
            code = CONSTRAINT
        elif ttc_min < min_ttc:
            code = TTC
        elif thw_min < min_thw:
            code = THW
        else:
            code = OK
        if code == OK and n_obs:
            for o in range(n_obs):
                reach_lon = 0.5 * (obs_length[o] + ego_length) + par[P_CLEAR_LON]
                reach_lat = 0.5 * (obs_width[o] + ego_width) + par[P_CLEAR_LAT]
                for k in range(n):
                    if (
                        abs(obs_pred[o, k] - sva[j, n + k]) < reach_lon
                        and abs(obs_d[o, k] - prof_d[prof, k]) < reach_lat
                    ):
                        code = COLLISION
                        break
                if code != OK:
                    break
        verdict[c] = code
        if update_best and code == OK:
            g = gap_index[c]
            if cost < best_cost[g]:
                best_cost[g] = cost
                best[g] = j


@_jit
def gap_summary(verdict: IntArray, gap_index: IntArray, n_gaps: int) -> IntArray:
    """(2, G): the largest verdict code of each gap's candidates (0 where none) and whether
    it has a candidate (0/1)."""
    out = np.zeros((2, n_gaps), dtype=np.int64)
    for c in range(verdict.shape[0]):
        g = gap_index[c]
        out[0, g] = max(out[0, g], verdict[c])
        out[1, g] = 1
    return out


@_jit
def trajectory_rows(x0: FloatArray, sva: FloatArray, j: int) -> FloatArray:
    """(4, N+1): positions, speeds, accelerations on knots 0..N (``x0`` then row ``j``) and
    the jerks (N,) of row ``j`` (last entry 0)."""
    n = sva.shape[1] // 4
    out = np.empty((4, n + 1))
    for q in range(3):
        out[q, 0] = x0[q]
        for k in range(n):
            out[q, k + 1] = sva[j, (q + 1) * n + k]
    for k in range(n):
        out[3, k] = sva[j, k]
    out[3, n] = 0.0
    return out
