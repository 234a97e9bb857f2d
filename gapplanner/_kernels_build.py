"""Compiled kernels of stage 3 (:mod:`gapplanner.candidates`): the candidates' bounds and roles,
and the vehicles of the collision check (:func:`gapplanner.checks.collision_obstacles`).

Element-wise operations in numpy's order (``fastmath`` off), so every number equals the numpy
formulation's bit for bit; no Python objects. ``m`` relevant vehicles (row ``m`` the 'no
vehicle' sentinel), ``C`` candidates, ``N`` knots 1..N, ``G`` gaps.
"""

from __future__ import annotations

import numba
import numpy as np

from gapplanner._numerics import BoolArray, IntArray
from gapplanner.records import FloatArray

# Entries of the parameter vector of candidate_bounds.
B_HEADWAY, B_MIN_DISTANCE, B_MIN_TTC, B_ROW_MARGIN, B_FREE_END, B_EGO_LENGTH = range(6)
# Entries of the parameter vector of obstacles.
O_CLEAR_LON, O_CLEAR_LAT, O_MAX_DECEL, O_MAX_ACCEL, O_MAX_SPEED, O_LAT_HORIZON, O_ROAD_WIDTH = range(7)

_jit = numba.njit(cache=True, nogil=True)


@_jit
def candidate_bounds(
    s: FloatArray,
    speed: FloatArray,
    length: FloatArray,
    used: IntArray,
    t1: FloatArray,
    gap_rows: IntArray,
    cur_leader: int,
    prof_ok: BoolArray,
    prof_lane: IntArray,
    ego_lane: int,
    occupies: BoolArray,
    par: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray, BoolArray, bool, IntArray, BoolArray]:
    """The candidates of a cycle and their rows from constant-velocity predictions of the
    relevant vehicles.

    Candidates, in order: per gap, keep lane (profile 0) for the own gap, nothing for another
    gap of the ego lane (blocked), every valid lane-change profile to its lane for a gap on a
    neighbour lane.

    Args:
        s, speed, length: (n,) the scene's objects [m, m/s, m].
        used: (m,) scene rows of the relevant vehicles; t1: (N,) knot times [s].
        gap_rows: (G, 4) per gap: lane, 1 for the own gap (else 0), the leader's and the relevant
            follower's row (-1: none).
        cur_leader: the current-lane leader's row (-1: none).
        prof_ok, prof_lane: (P,) each lateral profile's validity and target lane.
        ego_lane: the ego's lane; occupies: (P, n_lanes, N+1) lane occupancy of each profile.
        par: time headway [s], min distance [m], min ttc [s], ttc row margin [m], free-driving
            end position [m], ego length [m] (``B_*``).

    Returns:
        ``pred`` (m+1, N): predicted centres [m]; ``speed_length`` (2, m+1) [m/s, m] (the
        sentinel row all 0); ``rows`` (4, C, N): [lead_upper | follow_lower | ttc_upper |
        ttc_lower]; ``s_target`` (C,): each candidate's gap target point [m]; ``roles`` (R, C)
        and ``mask`` (R, C, N): the roles (current-lane leader, target leader, target follower)
        that apply to some candidate at some knot, the row of each and where it applies;
        ``open_below``: no follower applies (every ``follow_lower``, ``ttc_lower`` is ``-inf``);
        ``cands`` (2, C): each candidate's gap and lateral profile; ``blocked`` (G,).
    """
    m = used.shape[0]
    n_g = gap_rows.shape[0]
    n_p = prof_ok.shape[0]
    g_lead = np.empty(n_g, dtype=np.int64)
    g_fol = np.empty(n_g, dtype=np.int64)
    blocked = np.zeros(n_g, dtype=np.bool_)
    n_c = 0
    for g in range(n_g):
        g_lead[g] = m if gap_rows[g, 2] < 0 else gap_rows[g, 2]
        g_fol[g] = m if gap_rows[g, 3] < 0 else gap_rows[g, 3]
        if gap_rows[g, 0] == ego_lane:
            if gap_rows[g, 1]:
                n_c += 1
            else:
                blocked[g] = True
        else:
            for p_i in range(1, n_p):
                if prof_ok[p_i] and prof_lane[p_i] == gap_rows[g, 0]:
                    n_c += 1
    cands = np.empty((2, n_c), dtype=np.int64)
    q = 0
    for g in range(n_g):
        if gap_rows[g, 0] == ego_lane:
            if gap_rows[g, 1]:
                cands[0, q] = g
                cands[1, q] = 0
                q += 1
        else:
            for p_i in range(1, n_p):
                if prof_ok[p_i] and prof_lane[p_i] == gap_rows[g, 0]:
                    cands[0, q] = g
                    cands[1, q] = p_i
                    q += 1
    c_gap = cands[0]
    c_prof = cands[1]
    if cur_leader < 0:
        cur_leader = m
    m = used.shape[0]
    n = t1.shape[0]
    h, d0, T = par[B_HEADWAY], par[B_MIN_DISTANCE], par[B_MIN_TTC]
    margin, free_T, L = par[B_ROW_MARGIN], par[B_FREE_END], par[B_EGO_LENGTH]
    pred = np.zeros((m + 1, n))
    vl = np.zeros((2, m + 1))
    bounds = np.empty((4, m + 1, n))
    for i in range(m + 1):
        if i < m:
            v = speed[used[i]]
            vl[0, i] = v
            vl[1, i] = length[used[i]]
            s0 = s[used[i]]
            for k in range(n):
                pred[i, k] = s0 + v * t1[k]
        v = vl[0, i]
        half = 0.5 * (vl[1, i] + L)
        for k in range(n):
            p = pred[i, k]
            if i < m:
                bounds[0, i, k] = p - half - d0
                bounds[1, i, k] = p + half + d0 + h * v
                bounds[2, i, k] = p - half + (T * v - margin)
                bounds[3, i, k] = p + half + (T * v + margin)
            else:
                bounds[0, i, k] = np.inf
                bounds[1, i, k] = -np.inf
                bounds[2, i, k] = np.inf
                bounds[3, i, k] = -np.inf
    # Gap target point at T: the free-driving end clipped into [follower bound, leader bound - h v].
    target = np.empty(n_g)
    for g in range(n_g):
        lo_T = bounds[1, g_fol[g], n - 1]
        hi_T = bounds[0, g_lead[g], n - 1] - h * vl[0, g_lead[g]]
        x = free_T if free_T >= lo_T else lo_T
        x = x if x <= hi_T else hi_T
        target[g] = 0.5 * (lo_T + hi_T) if lo_T > hi_T else x
    C = c_gap.shape[0]
    rows = np.empty((4, C, n))
    s_target = np.empty(C)
    applies = np.zeros(3, dtype=np.bool_)
    for c in range(C):
        p_i = c_prof[c]
        keep = p_i == 0
        lead = g_lead[c_gap[c]]
        fol = g_fol[c_gap[c]]
        s_target[c] = target[c_gap[c]]
        for k in range(n):
            m_tgt = keep or occupies[p_i, gap_rows[c_gap[c], 0], k + 1]
            m_fol = (not keep) and m_tgt
            m_cur = (not keep) and occupies[p_i, ego_lane, k + 1]
            up = bounds[0, cur_leader, k] if m_cur else np.inf
            up2 = bounds[0, lead, k] if m_tgt else np.inf
            rows[0, c, k] = up if up <= up2 else up2
            tu = bounds[2, cur_leader, k] if m_cur else np.inf
            tu2 = bounds[2, lead, k] if m_tgt else np.inf
            rows[2, c, k] = tu if tu <= tu2 else tu2
            rows[1, c, k] = bounds[1, fol, k] if m_fol else -np.inf
            rows[3, c, k] = bounds[3, fol, k] if m_fol else -np.inf
            applies[0] = applies[0] or (m_cur and cur_leader != m)
            applies[1] = applies[1] or (m_tgt and lead != m)
            applies[2] = applies[2] or (m_fol and fol != m)
    # The roles that apply somewhere, in the order (current-lane leader, target leader, target
    # follower), and where each applies (the masks again, now into their stacked rows).
    n_roles = 0
    for r in range(3):
        n_roles += 1 if applies[r] else 0
    roles = np.empty((n_roles, C), dtype=np.int64)
    mask = np.zeros((n_roles, C, n), dtype=np.bool_)
    for c in range(C):
        p_i = c_prof[c]
        keep = p_i == 0
        who = (cur_leader, g_lead[c_gap[c]], g_fol[c_gap[c]])
        q = 0
        for r in range(3):
            if not applies[r]:
                continue
            roles[q, c] = who[r]
            for k in range(n):
                m_tgt = keep or occupies[p_i, gap_rows[c_gap[c], 0], k + 1]
                if r == 0:
                    on = (not keep) and occupies[p_i, ego_lane, k + 1]
                elif r == 1:
                    on = m_tgt
                else:
                    on = (not keep) and m_tgt
                mask[q, c, k] = on and who[r] != m
            q += 1
    return pred, vl, rows, s_target, roles, mask, not applies[2], cands, blocked


@_jit
def obstacles(
    s: FloatArray,
    d: FloatArray,
    speed: FloatArray,
    length: FloatArray,
    width: FloatArray,
    lat_speed: FloatArray,
    ego: FloatArray,
    t: FloatArray,
    par: FloatArray,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """The vehicles of the collision check (:func:`gapplanner.checks.collision_obstacles`).

    Args:
        s, d, speed, length, width, lat_speed: (n,) the scene's objects.
        ego: (s, d, speed, length, width) of the ego; t: (K,) check times [s].
        par: clearances (lon, lat) [m], max decel, max accel [m/s^2], max speed [m/s], lateral
            prediction horizon [s], road width [m] (``O_*``).

    Returns:
        Their scene rows (m,), ``pred`` (2, m, K): predicted centres and lateral offsets [m],
        and ``size`` (2, m): their lengths and widths [m].
    """
    n = s.shape[0]
    K = t.shape[0]
    e_s, e_d, e_v, e_len, e_w = ego[0], ego[1], ego[2], ego[3], ego[4]
    dmax, amax, vmax = par[O_MAX_DECEL], par[O_MAX_ACCEL], par[O_MAX_SPEED]
    s_lo = np.empty(K)
    s_hi = np.empty(K)
    lo_min = np.inf
    hi_max = -np.inf
    for k in range(K):
        tk = t[k]
        s_lo[k] = e_s + max(e_v * tk - 0.5 * dmax * tk * tk, 0.0)
        s_hi[k] = e_s + min(e_v * tk + 0.5 * amax * tk * tk, vmax * tk)
        lo_min = min(lo_min, s_lo[k])
        hi_max = max(hi_max, s_hi[k])
    keep = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        half_l = 0.5 * (length[i] + e_len) + par[O_CLEAR_LON]
        half_w = 0.5 * (width[i] + e_w) + par[O_CLEAR_LAT]
        lat_now = abs(d[i] - e_d)
        lon_now = abs(s[i] - e_s)
        follower = s[i] < e_s and lat_now < 0.5 * (width[i] + e_w)
        inside = lon_now < half_l and lat_now < half_w
        reach_all = half_l + 1.0
        if (
            follower
            or inside
            or not s[i] + speed[i] * t[K - 1] > lo_min - reach_all
            or not s[i] + speed[i] * t[0] < hi_max + reach_all
        ):
            continue
        for k in range(K):
            p = s[i] + speed[i] * t[k]
            if p > s_lo[k] - half_l and p < s_hi[k] + half_l:
                keep[m] = i
                m += 1
                break
    idx = keep[:m].copy()
    pred = np.empty((2, m, K))
    size = np.empty((2, m))
    for q in range(m):
        i = idx[q]
        for k in range(K):
            pred[0, q, k] = s[i] + speed[i] * t[k]
            t_lat = min(t[k], par[O_LAT_HORIZON])
            d_free = d[i] + lat_speed[i] * t_lat
            pred[1, q, k] = min(max(d_free, 0.0), par[O_ROAD_WIDTH])
        size[0, q] = length[i]
        size[1, q] = width[i]
    return idx, pred, size
