"""Compiled kernels of stage 2 (:mod:`gapplanner.lateral`): the closed-form lateral minimisers and
the profiles' states, feasibility, cost terms and lane occupancy.

Plain arrays in and out (numba ``njit``, cached on disk, ``fastmath`` off); every profile's
numbers come from its own row only. Dot products are summed left to right (numpy's BLAS and
einsum may round the last bits differently). ``P`` profiles, ``N`` intervals, ``K = N + 1``
knots.
"""

from __future__ import annotations

import numba
import numpy as np

from gapplanner._numerics import BoolArray, IntArray
from gapplanner.records import FloatArray

# Entries of the parameter vector of profile_rows.
L_MAX_LAT_ACCEL, L_TOL, L_W_JERK, L_W_LANE, L_WIDTH, L_MARGIN, L_DT = range(7)

_jit = numba.njit(cache=True, nogil=True)


@_jit
def closed_form(
    X: FloatArray,
    x0: FloatArray,
    targets: FloatArray,
    Fa: FloatArray,
    Ma: FloatArray,
    valid: BoolArray,
    limit: float,
) -> tuple[FloatArray, FloatArray, BoolArray, IntArray]:
    """Closed-form minimisers of ``P`` lateral manoeuvres and their accelerations.

    Args:
        X: (P, N, 4) minimiser per parameter (d0, d0', d0'', d_target) of each manoeuvre.
        x0: (1, 3) one lateral state for every row, or (P, 3) one per row [m, m/s, m/s^2].
        targets: (P,) target offsets [m].
        Fa, Ma: (K, 3), (K, N) the acceleration maps of the lateral integrator.
        valid: (P,) the manoeuvre exists.
        limit: acceleration bound of the closed form [m/s^2].

    Returns:
        Jerks ``U`` (P, N) [m/s^3], accelerations (P, K) [m/s^2], a copy of ``valid``, and the
        valid rows whose acceleration exceeds ``limit`` at some knot 1..N.
    """
    n_p, n, _ = X.shape
    K = Ma.shape[0]
    U = np.empty((n_p, n))
    A = np.empty((n_p, K))
    over = np.empty(n_p, dtype=np.int64)
    n_over = 0
    for p in range(n_p):
        xr = x0[p] if x0.shape[0] > 1 else x0[0]
        par = (xr[0], xr[1], xr[2], targets[p])
        for i in range(n):
            acc = 0.0
            for q in range(4):
                acc += X[p, i, q] * par[q]
            U[p, i] = acc
        worst = 0.0
        for k in range(K):
            f = Fa[k, 0] * xr[0] + Fa[k, 1] * xr[1] + Fa[k, 2] * xr[2]
            m = 0.0
            for i in range(n):
                m += Ma[k, i] * U[p, i]
            A[p, k] = f + m
            if k:
                worst = max(worst, abs(A[p, k]))
        if valid[p] and worst > limit:
            over[n_over] = p
            n_over += 1
    return U, A, valid.copy(), over[:n_over].copy()


@_jit
def outside_reach(
    reach_offset: FloatArray,
    reach_dirs: FloatArray,
    reach_support: FloatArray,
    x0: FloatArray,
    d_target: float,
    margin: float,
) -> bool:
    """The end point (speed 0, offset ``d_target``) lies outside the zonogon of reachable end
    (speed, offset) from ``x0`` (3,) by more than ``margin`` in one of its directions
    (:func:`gapplanner.qp.lateral_infeasible`; ``reach_offset`` (2, 3), ``reach_dirs`` (R, 2),
    ``reach_support`` (R,))."""
    p0 = 0.0 - (reach_offset[0, 0] * x0[0] + reach_offset[0, 1] * x0[1] + reach_offset[0, 2] * x0[2])
    p1 = d_target - (reach_offset[1, 0] * x0[0] + reach_offset[1, 1] * x0[1] + reach_offset[1, 2] * x0[2])
    for r in range(reach_dirs.shape[0]):
        if abs(reach_dirs[r, 0] * p0 + reach_dirs[r, 1] * p1) > reach_support[r] + margin:
            return True
    return False


_PAIRWISE_SIGNATURE = "float64(float64[::1], int64, int64)"
"""One signature of the pairwise sums (typed eagerly: one compilation, recursion typed at once)."""


@numba.njit(_PAIRWISE_SIGNATURE, cache=True, nogil=True)
def _pairwise_block(a: FloatArray, lo: int, hi: int) -> float:
    """numpy's pairwise sum of ``a[lo:hi]``, ``hi - lo <= 128``."""
    n = hi - lo
    if n < 8:
        res = 0.0
        for i in range(lo, hi):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = lo + 8
    end = hi - n % 8
    while i < end:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < hi:
        res += a[i]
        i += 1
    return res


@numba.njit(_PAIRWISE_SIGNATURE, cache=True, nogil=True)
def _pairwise(a: FloatArray, lo: int, hi: int) -> float:
    """numpy's pairwise sum of ``a[lo:hi]``: blocks of at most 128, else the two halves (split at
    half the length rounded down to a multiple of 8)."""
    if hi - lo <= 128:
        return _pairwise_block(a, lo, hi)
    half = (hi - lo) // 2
    half -= half % 8
    return _pairwise(a, lo, lo + half) + _pairwise(a, lo + half, hi)


@_jit
def pairwise_sum(a: FloatArray) -> float:
    """``np.add.reduce(a)`` of a contiguous (n,) array in numpy's order (pairwise summation)."""
    return _pairwise(a, 0, a.shape[0])


@_jit
def profile_rows(
    U_direct: FloatArray,
    valid_direct: BoolArray,
    solves_direct: IntArray,
    src: IntArray,
    take: BoolArray,
    template: FloatArray,
    rest_ok: BoolArray,
    count: BoolArray,
    tgt: FloatArray,
    after_end: BoolArray,
    check_end: bool,
    x0: FloatArray,
    par: FloatArray,
    lane_left: FloatArray,
    lane_right: FloatArray,
) -> tuple[FloatArray, FloatArray, BoolArray, IntArray, FloatArray, BoolArray]:
    """The ``P`` profiles of a layout (:class:`~gapplanner.lateral._LatLayout`) from the rows solved
    from the measured state ``x0`` (3,).

    Args:
        U_direct, valid_direct, solves_direct: jerks (D, N), existence and solver calls (D,) of
            the solved rows.
        src, take, template, rest_ok, count, tgt, after_end: the layout's arrays.
        check_end: check the offset after the end knot (``after_end``) against ``tgt``.
        par: max lateral acceleration, feasibility tolerance, lateral jerk and lane-centre
            weights, ego width [m], occupancy margin [m], time step [s] (``L_*``).
        lane_left, lane_right: (n_lanes,) lane borders [m].

    Returns:
        Jerks ``U`` (P, N); ``states`` (P, 3K) [offsets | lateral speeds | accelerations];
        ``ok`` (P,); solver calls (P,); costs (3, P) [jerk | lane centre | sum]; occupancy
        (P, n_lanes, K) (all False where not ok).
    """
    n_p, n = template.shape
    K = n + 1
    n_lanes = lane_left.shape[0]
    amax, tol = par[L_MAX_LAT_ACCEL], par[L_TOL]
    half_w = 0.5 * par[L_WIDTH]
    U = np.empty((n_p, n))
    states = np.empty((n_p, 3 * K))
    ok = np.empty(n_p, dtype=np.bool_)
    solves = np.empty(n_p, dtype=np.int64)
    cost = np.empty((3, n_p))
    occ = np.zeros((n_p, n_lanes, K), dtype=np.bool_)
    sq = np.empty(n)
    dt = par[L_DT]
    c2 = dt**2 / 2.0
    c3 = dt**3 / 6.0
    for p in range(n_p):
        s = src[p]
        for i in range(n):
            U[p, i] = U_direct[s, i] if take[p, i] else template[p, i]
        solves[p] = solves_direct[s] if count[p] else 0
        good = valid_direct[s] and rest_ok[p]
        # The exact discretisation of the lateral triple integrator, knot by knot
        # (gapplanner.qp._rollout, whose Jacobians are the lateral QP's maps).
        d, dv, da = x0[0], x0[1], x0[2]
        states[p, 0] = d
        states[p, K] = dv
        states[p, 2 * K] = da
        for k in range(n):
            u = U[p, k]
            d = d + dt * dv + c2 * da + c3 * u
            dv = dv + dt * da + c2 * u
            da = da + dt * u
            states[p, k + 1] = d
            states[p, K + k + 1] = dv
            states[p, 2 * K + k + 1] = da
        worst = 0.0
        for k in range(1, K):
            worst = max(worst, abs(states[p, 2 * K + k]))
        good = good and worst <= amax + tol
        if check_end:
            err = 0.0
            for k in range(K):
                if after_end[p, k]:
                    err = max(err, abs(states[p, k] - tgt[p]))
            good = good and err <= tol
        ok[p] = good
        uu = 0.0
        for i in range(n):
            uu += U[p, i] * U[p, i]
        for k in range(n):
            e = states[p, k + 1] - tgt[p]
            sq[k] = e * e
        cost[0, p] = par[L_W_JERK] * uu
        cost[1, p] = par[L_W_LANE] * _pairwise(sq, 0, n)
        cost[2, p] = cost[0, p] + cost[1, p]
        if good:
            for j in range(n_lanes):
                for k in range(K):
                    d = states[p, k]
                    overlap = min(d + half_w, lane_right[j]) - max(d - half_w, lane_left[j])
                    occ[p, j, k] = overlap > par[L_MARGIN]
    return U, states, ok, solves, cost, occ
