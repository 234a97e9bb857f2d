"""Compiled kernels of stage 4 (:mod:`gapplanner.decision`): the pre-checks and unconstrained
minimisers (:func:`prepare`), the per-row helpers and the constants the stage's kernels share
(the rest is in :mod:`gapplanner._kernels_decide`).

Plain float64/int64/bool arrays in, arrays out, no Python objects (numba ``njit``, cached on
disk, ``fastmath`` off: every element-wise operation rounds as numpy's does; the dot products
and sums are left to right, which may differ from numpy's BLAS and einsum in the last bits).
Every candidate's numbers are computed row by row, from its own inputs only, so a candidate's
result does not depend on which other candidates share its cycle.

Notation: ``C`` candidates, ``L`` live candidates (rows ``rows``), ``N`` knots 1..N, ``G`` gaps.
The per-row buffers are ``sva`` (L, 4N) = [jerks U | positions s | speeds v | accelerations a]
and ``aux`` (AUX_ROWS, L) with the rows named by the ``AUX_*`` constants.
"""

from __future__ import annotations

import numba
import numpy as np

from gapplanner._numerics import BoolArray, IntArray
from gapplanner.records import FloatArray

# Verdict codes (the same as gapplanner.checks).
OK, LATERAL, INFEASIBLE, SOLVER, CONSTRAINT, THW, TTC, COLLISION, CURVATURE = range(9)

# Entries of the parameter vector ``par`` (:func:`lon_parameters`).
P_MAX_ACCEL, P_MAX_DECEL, P_MAX_SPEED, P_HEADWAY, P_MIN_TTC, P_MIN_THW = range(6)
P_V_DES, P_W_JERK, P_W_SPEED, P_W_FIT, P_TOL, P_MARGIN, P_SHORTCUT = range(6, 13)
P_CLEAR_LON, P_CLEAR_LAT, P_DT = 13, 14, 15
N_PAR = 16

# Rows of ``aux``.
AUX_JERK, AUX_SPEED, AUX_FIT, AUX_VIOL, AUX_BOUND, AUX_COST, AUX_TTC, AUX_THW = range(8)
AUX_ROWS = 8

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _rollout_row(x0: FloatArray, u: FloatArray, dt: float, out: FloatArray) -> None:
    """``out`` (3N,) = [s | v | a] at knots 1..N of jerks ``u`` (N,) from ``x0`` = (s, v, a): the
    exact discretisation of the triple integrator (:func:`gapplanner.qp._rollout`, whose
    Jacobians are the QP's maps), knot by knot."""
    n = u.shape[0]
    c2 = dt**2 / 2.0
    c3 = dt**3 / 6.0
    p, v, a = x0[0], x0[1], x0[2]
    for k in range(n):
        uk = u[k]
        p = p + dt * v + c2 * a + c3 * uk
        v = v + dt * a + c2 * uk
        a = a + dt * uk
        out[k] = p
        out[n + k] = v
        out[2 * n + k] = a


@_jit
def _violation_row(
    sva: FloatArray,
    j: int,
    c: int,
    lead_upper: FloatArray,
    follow_lower: FloatArray,
    ttc_upper: FloatArray,
    ttc_lower: FloatArray,
    open_below: bool,
    par: FloatArray,
) -> float:
    """Largest violation of any row of candidate ``c`` by the states of row ``j``."""
    n = lead_upper.shape[1]
    amax, dmax, vmax = par[P_MAX_ACCEL], par[P_MAX_DECEL], par[P_MAX_SPEED]
    h, T = par[P_HEADWAY], par[P_MIN_TTC]
    worst = -np.inf
    for k in range(n):
        s, v, a = sva[j, n + k], sva[j, 2 * n + k], sva[j, 3 * n + k]
        w = max(a - amax, -dmax - a)
        w = max(w, max(v - vmax, -v))
        w = max(w, s + h * v - lead_upper[c, k])
        st = s + T * v
        if open_below:
            w = max(w, st - ttc_upper[c, k])
        else:
            w = max(w, follow_lower[c, k] - s)
            w = max(w, max(st - ttc_upper[c, k], ttc_lower[c, k] - st))
        worst = max(worst, w)
    return worst


@_jit
def _lon_terms_row(sva: FloatArray, j: int, s_target: float, par: FloatArray, aux: FloatArray) -> None:
    """Weighted (jerk, speed, gap fit) terms of row ``j`` into ``aux``."""
    n = sva.shape[1] // 4
    uu = 0.0
    dd = 0.0
    for k in range(n):
        u = sva[j, k]
        uu += u * u
        dv = sva[j, 2 * n + k] - par[P_V_DES]
        dd += dv * dv
    ds = sva[j, 2 * n - 1] - s_target
    aux[AUX_JERK, j] = par[P_W_JERK] * uu
    aux[AUX_SPEED, j] = par[P_W_SPEED] * dd
    aux[AUX_FIT, j] = par[P_W_FIT] * (ds * ds)


@_jit
def refresh_row(
    j: int,
    c: int,
    x0: FloatArray,
    sva: FloatArray,
    aux: FloatArray,
    s_target: FloatArray,
    lead_upper: FloatArray,
    follow_lower: FloatArray,
    ttc_upper: FloatArray,
    ttc_lower: FloatArray,
    open_below: bool,
    par: FloatArray,
) -> None:
    """States, violation and cost terms of row ``j`` (candidate ``c``) from its jerks."""
    n = lead_upper.shape[1]
    _rollout_row(x0, sva[j, :n], par[P_DT], sva[j, n:])
    aux[AUX_VIOL, j] = _violation_row(
        sva, j, c, lead_upper, follow_lower, ttc_upper, ttc_lower, open_below, par
    )
    _lon_terms_row(sva, j, s_target[c], par, aux)


@_jit
def prepare(
    x0: FloatArray,
    s_target: FloatArray,
    lead_upper: FloatArray,
    follow_lower: FloatArray,
    ttc_upper: FloatArray,
    ttc_lower: FloatArray,
    profile_index: IntArray,
    gap_index: IntArray,
    n_gaps: int,
    prof_ok: BoolArray,
    lat_cost: FloatArray,
    open_below: bool,
    t1: FloatArray,
    x_unc: FloatArray,
    par: FloatArray,
) -> tuple[IntArray, FloatArray, FloatArray, IntArray, FloatArray]:
    """The pre-checks and the unconstrained minimisers of every candidate (the first half of
    :meth:`gapplanner.decision.CandidateDecider.decide`).

    Args:
        x0: ego (s, v, a), (3,).
        s_target, lead_upper, ...: the candidates' rows (:class:`~gapplanner.candidates.LongitudinalProblems`
            fields).
        n_gaps: G.
        prof_ok, lat_cost: (P,) validity (bool) and lateral cost of each lateral profile.
        open_below: every lower bound is ``-inf`` (only the leader side is pre-checked).
        t1: knot times 1..N [s]; x_unc: (N, 5) unconstrained minimiser per parameter;
        par: :func:`lon_parameters`.

    Returns:
        ``ints`` (3C + 3,): [verdict (C,) | pre-checked infeasible (C,) (0/1) | rows (L,), unused
        to 3C | L | S | how many of the pre-checked have a valid lateral profile]; ``sva``
        (L, 4N); ``aux`` (AUX_ROWS, L) (ttc, thw and cost ``inf``);
        ``order`` (L,): the ``S`` rows the unconstrained minimiser decides (its violation at most
        the shortcut tolerance), ascending, then the others by lower bound (stable);
        ``provisional`` (G,): each gap's smallest lower bound of a shortcut row (``inf`` where
        none).
    """
    C, n = lead_upper.shape
    s0, v0, a0 = x0[0], x0[1], x0[2]
    amax, dmax, vmax = par[P_MAX_ACCEL], par[P_MAX_DECEL], par[P_MAX_SPEED]
    h, T, margin = par[P_HEADWAY], par[P_MIN_TTC], par[P_MARGIN]
    a_hi = a0 if a0 >= amax else amax
    a_lo = a0 if a0 <= -dmax else -dmax
    # Reachable positions per knot (a(t) between a_lo and a_hi), as in the numpy formulation:
    # the cheap bounds with 0.5 t^2, the certificate's with 0.5 t t.
    s_min = np.empty(n)
    s_max = np.empty(n)
    c_smin = np.empty(n)
    c_smax = np.empty(n)
    c_vmin = np.empty(n)
    c_vmax = np.empty(n)
    for k in range(n):
        t = t1[k]
        s_min[k] = s0 + v0 * t + a_lo * (0.5 * t**2)
        s_max[k] = s0 + v0 * t + a_hi * (0.5 * t**2)
        half = 0.5 * t * t
        c_smin[k] = s0 + v0 * t + a_lo * half
        c_smax[k] = s0 + v0 * t + a_hi * half
        c_vmin[k] = max(v0 + a_lo * t, 0.0)
        c_vmax[k] = min(v0 + a_hi * t, vmax)
    ints = np.empty(3 * C + 3, dtype=np.int64)
    n_prechecked = 0
    live = 0
    for c in range(C):
        code = OK if prof_ok[profile_index[c]] else LATERAL
        impossible = False
        for k in range(n):
            up = lead_upper[c, k]
            if up < s_min[k]:
                impossible = True
            elif not open_below:
                lo = follow_lower[c, k]
                if lo > up or ttc_lower[c, k] > ttc_upper[c, k] or lo > s_max[k]:
                    impossible = True
            if impossible:
                break
        if code == OK and impossible:
            code = INFEASIBLE
        if code == OK:  # the stronger relaxations (CandidateChecks.certified_infeasible)
            for k in range(n):
                if (
                    c_smin[k] + h * c_vmin[k] > lead_upper[c, k] + margin
                    or c_smin[k] + T * c_vmin[k] > ttc_upper[c, k] + margin
                    or c_smax[k] + T * c_vmax[k] < ttc_lower[c, k] - margin
                ):
                    code = INFEASIBLE
                    impossible = True
                    break
        ints[c] = code
        ints[C + c] = 1 if impossible else 0
        if impossible and code != LATERAL:  # (LATERAL is final: no later step sets or clears it)
            n_prechecked += 1
        if code == OK:
            ints[2 * C + live] = c
            live += 1
    ints[3 * C] = live
    ints[3 * C + 2] = n_prechecked
    rows = ints[2 * C : 2 * C + live]
    # Unconstrained minimisers u* = x_unc @ p (rank 1 in s_target) and their numbers.
    p = (s0, v0, a0, par[P_V_DES], 0.0)
    u_base = np.empty(n)
    for i in range(n):
        acc = 0.0
        for q in range(5):
            acc += x_unc[i, q] * p[q]
        u_base[i] = acc
    sva = np.empty((live, 4 * n))
    aux = np.empty((AUX_ROWS, live))
    shortcut = np.zeros(live, dtype=np.bool_)
    for j in range(live):
        c = rows[j]
        st = s_target[c]
        for i in range(n):
            sva[j, i] = u_base[i] + st * x_unc[i, 4]
        refresh_row(
            j,
            c,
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
        aux[AUX_BOUND, j] = lat_cost[profile_index[c]] + (
            aux[AUX_JERK, j] + aux[AUX_SPEED, j] + aux[AUX_FIT, j]
        )
        aux[AUX_COST, j] = np.inf
        aux[AUX_TTC, j] = np.inf
        aux[AUX_THW, j] = np.inf
        shortcut[j] = aux[AUX_VIOL, j] <= par[P_SHORTCUT]
    # Order: the shortcut rows ascending, then the others by lower bound (a stable insertion
    # sort: a cycle has a few dozen candidates).
    order = np.empty(live, dtype=np.int64)
    n_short = 0
    for j in range(live):
        if shortcut[j]:
            order[n_short] = j
            n_short += 1
    q = n_short
    for j in range(live):
        if not shortcut[j]:
            b = aux[AUX_BOUND, j]
            pos = q
            while pos > n_short and aux[AUX_BOUND, order[pos - 1]] > b:
                order[pos] = order[pos - 1]
                pos -= 1
            order[pos] = j
            q += 1
    ints[3 * C + 1] = n_short
    provisional = np.empty(n_gaps)
    for g in range(n_gaps):
        provisional[g] = np.inf
    for j in range(live):
        if shortcut[j]:
            g = gap_index[rows[j]]
            provisional[g] = min(provisional[g], aux[AUX_BOUND, j])
    return ints, sva, aux, order, provisional


def lon_parameters(
    max_accel: float,
    max_decel: float,
    max_speed: float,
    time_headway: float,
    min_ttc: float,
    min_thw: float,
    desired_speed: float,
    weights: tuple[float, float, float],
    tolerance: float,
    margin: float,
    shortcut: float,
    clearance: tuple[float, float],
    dt: float,
) -> FloatArray:
    """The parameter vector ``par`` (N_PAR,) of the kernels: limits [m/s^2, m/s], headway and
    ttc/thw limits [s], desired speed [m/s], (jerk, speed, gap fit) weights, feasibility
    tolerance, pre-check margin [m], shortcut tolerance, (lon, lat) clearances [m], time step [s]."""
    par = np.empty(N_PAR)
    par[P_MAX_ACCEL], par[P_MAX_DECEL], par[P_MAX_SPEED] = max_accel, max_decel, max_speed
    par[P_HEADWAY], par[P_MIN_TTC], par[P_MIN_THW] = time_headway, min_ttc, min_thw
    par[P_V_DES] = desired_speed
    par[P_W_JERK], par[P_W_SPEED], par[P_W_FIT] = weights
    par[P_TOL], par[P_MARGIN], par[P_SHORTCUT] = tolerance, margin, shortcut
    par[P_CLEAR_LON], par[P_CLEAR_LAT] = clearance
    par[P_DT] = dt
    return par
