"""Compiled kernels of the front of the planning cycle: the input checks of well-formed objects
(:mod:`gapplanner.validation`) and the closed-form braking fallback (:mod:`gapplanner.fallback`).

Each kernel does in one call what took a few dozen numpy calls of a few microseconds each: the
same floating-point operations in the same order (``fastmath`` off), so the results equal the
numpy formulation they replace (the tests compare them). Kernels are compiled once and cached
on disk (``cache=True``); every limit is an argument, so a cached kernel never holds a stale
constant.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from gapplanner.records import FloatArray

SMALLEST_SUBNORMAL = 5e-324
"""``x > 0`` of a float is ``x >= 5e-324`` [-]."""


@numba.njit(cache=True)
def _any_overlap(
    order: np.ndarray,
    s: FloatArray,
    d: FloatArray,
    length: FloatArray,
    width: FloatArray,
    ego: tuple[float, float, float, float],
) -> bool:
    """Whether two bodies overlap (``|s_i - s_j| < (L_i + L_j) / 2`` and ``|d_i - d_j| <
    (W_i + W_j) / 2``): the objects (n,) each, ``order`` (n,) their stable sort by ``s``, and
    the ego body ``(s, d, L, W)``.

    Every pair ``validation._first_overlap`` checks is checked: pairs of objects closer along
    ``s`` than the longest body (the ego's included), on the sorted positions, and the ego with
    every object (a superset of its window).
    """
    n = s.shape[0]
    ego_s, ego_d, ego_length, ego_width = ego
    longest = ego_length
    for i in range(n):
        longest = max(longest, length[i])
        if abs(s[i] - ego_s) < 0.5 * (length[i] + ego_length) and abs(d[i] - ego_d) < 0.5 * (
            width[i] + ego_width
        ):
            return True
    for a in range(n):
        i = order[a]
        reach = s[i] + longest
        for b in range(a + 1, n):
            j = order[b]
            if not s[j] < reach:
                break
            if abs(s[i] - s[j]) < 0.5 * (length[i] + length[j]) and abs(d[i] - d[j]) < 0.5 * (
                width[i] + width[j]
            ):
                return True
    return False


@numba.njit(cache=True)
def check_objects(
    cols: FloatArray,
    order: np.ndarray,
    ego_s: float,
    ego_d: float,
    ego_length: float,
    ego_width: float,
    n_lanes: int,
    lane_width: float,
    margin: float,
    limits: FloatArray,
) -> tuple[bool, np.ndarray, np.ndarray]:
    """Check the objects of a straight road in one pass; their lanes and lane occupancy.

    Args:
        cols: (6, n) rows s [m], speed [m/s], length [m], width [m], d [m], lat_speed [m/s].
        order: (n,) the stable sort of the objects by ``s`` (``argsort(kind="stable")``).
        ego_s, ego_d, ego_length, ego_width: the (checked) ego body [m].
        n_lanes, lane_width: the road's lanes (:class:`~gapplanner.road.StraightRoad`) [-, m].
        margin: the lane occupancy margin [m].
        limits: (4,) the largest accepted ``|s|`` [m], ``|speed|`` and ``|lat_speed|`` [m/s],
            length [m] and width [m].

    Returns:
        ``(ok, lane, in_lane)``: ``ok`` is false when any object fails a check of
        ``validation.validate_inputs`` (not a finite number in its range, ``speed < 0``, a
        size <= 0, ``d`` off the road, two bodies overlapping, the ego's included), then the
        arrays are meaningless; else ``lane`` (n,) is each object's lane (``StraightRoad.lane_of``
        of its ``d``) and ``in_lane`` (n, n_lanes) its occupancy (``StraightRoad.overlap_matrix``
        with the primary lane set).
    """
    n = cols.shape[1]
    lane = np.empty(n, dtype=np.int64)
    in_lane = np.zeros((n, n_lanes), dtype=np.bool_)
    max_s, max_speed, max_length, max_width = limits[0], limits[1], limits[2], limits[3]
    road_width = n_lanes * lane_width
    for i in range(n):
        s, speed, length, width, d, lat_speed = (
            cols[0, i],
            cols[1, i],
            cols[2, i],
            cols[3, i],
            cols[4, i],
            cols[5, i],
        )
        if not (
            abs(s) <= max_s
            and 0.0 <= speed <= max_speed
            and SMALLEST_SUBNORMAL <= length <= max_length
            and SMALLEST_SUBNORMAL <= width <= max_width
            and abs(lat_speed) <= max_speed
            and 0.0 <= d <= road_width
        ):
            return False, lane, in_lane
        lane[i] = min(int(d // lane_width), n_lanes - 1)
        lo, hi = d - 0.5 * width, d + 0.5 * width
        for j in range(n_lanes):
            left, right = j * lane_width, (j + 1) * lane_width
            in_lane[i, j] = min(hi, right) - max(lo, left) > margin
        in_lane[i, lane[i]] = True
    ego = (ego_s, ego_d, ego_length, ego_width)
    if _any_overlap(order, cols[0], cols[4], cols[2], cols[3], ego):
        return False, lane, in_lane
    return True, lane, in_lane


@numba.njit(cache=True)
def _brake_1d(
    out: FloatArray, t: FloatArray, x0: float, v0: float, a0: float, a_brake: float, jerk: float
) -> None:
    """Rows ``out`` (3, K) = position, speed, acceleration at ``t`` (K,) of a speed ``v0 >= 0``
    braked to standstill: the ramp of :mod:`gapplanner.fallback`, knot by knot."""
    a0 = max(a0, -a_brake)
    t1 = (a0 + a_brake) / jerk  # end of the ramp [s]
    v1 = v0 + a0 * t1 - 0.5 * jerk * t1**2
    if v0 <= 0.0:
        t_stop = 0.0
    elif v1 > 0.0:
        t_stop = t1 + v1 / a_brake
    else:  # the speed hits 0 during the ramp
        t_stop = (a0 + math.sqrt(a0**2 + 2.0 * jerk * v0)) / jerk
    for k in range(t.shape[0]):
        tc = min(t[k], t_stop)
        tr = min(tc, t1)
        th = tc - tr
        a_ramp = a0 - jerk * tr
        v_ramp = v0 + a0 * tr - 0.5 * jerk * tr**2
        x_ramp = x0 + v0 * tr + 0.5 * a0 * tr**2 - jerk * tr**3.0 / 6.0
        out[0, k] = x_ramp + v_ramp * th - 0.5 * a_brake * th**2
        if t[k] >= t_stop:  # stopped
            out[1, k] = 0.0
            out[2, k] = 0.0
        else:
            out[1, k] = max(v_ramp - a_brake * th, 0.0)
            out[2, k] = -a_brake if th > 0.0 else a_ramp


@numba.njit(cache=True)
def braking_knots(
    n_steps: int,
    dt: float,
    ego: FloatArray,
    max_decel: float,
    max_lat_accel: float,
    jerk: float,
) -> tuple[FloatArray, int]:
    """The knots of the braking fallback before its return to a lane centre.

    Args:
        n_steps, dt: the grid: ``N`` intervals of ``dt`` [s].
        ego: (6,) s [m], speed [m/s], accel [m/s^2], d [m], lat_speed [m/s], lat_accel [m/s^2].
        max_decel, max_lat_accel: the braking decelerations [m/s^2].
        jerk: the ramp's jerk [m/s^3].

    Returns:
        ``(out, k)``: ``out`` (9, N+1) rows t, s, speed, accel, d, lat_speed, lat_accel [SI]
        and two rows for the jerks (filled by :func:`finish_braking`); ``k`` the first knot at
        which the lateral drift has stopped (zero lateral speed and acceleration), -1 if none.
    """
    out = np.zeros((9, n_steps + 1))
    t = out[0]
    for k in range(n_steps + 1):
        t[k] = k * dt
    _brake_1d(out[1:4], t, ego[0], ego[1], ego[2], max_decel, jerk)
    lat_speed, lat_accel = ego[4], ego[5]
    sign = 1.0 if lat_speed >= 0.0 else -1.0
    lat = out[4:7]
    if not (lat_speed == 0.0 and lat_accel == 0.0):
        _brake_1d(lat, t, 0.0, abs(lat_speed), sign * lat_accel, max_lat_accel, jerk)
    rest = -1
    for k in range(n_steps + 1):
        if rest < 0 and lat[1, k] == 0.0 and lat[2, k] == 0.0:
            rest = k
        lat[0, k] = ego[3] + sign * lat[0, k]
        lat[1, k] = sign * lat[1, k]
        lat[2, k] = sign * lat[2, k]
    return out, rest


@numba.njit(cache=True)
def finish_braking(
    out: FloatArray, k: int, delta: float, max_lat_accel: float, peak: float, dt: float
) -> None:
    """Add to ``out`` (:func:`braking_knots`) the rest-to-rest quintic by ``delta`` [m] from knot
    ``k`` (Werling et al. (2010), nothing when ``delta`` is 0; its shortest duration
    keeps the peak ``peak |delta| / T^2`` within ``max_lat_accel`` [m/s^2]), then fill the rows
    jerk and lat_jerk [m/s^3] with the finite differences of the accelerations over ``dt`` [s]
    (their last entry stays 0)."""
    t = out[0]
    n = t.shape[0]
    if delta != 0.0:
        T = math.sqrt(peak * abs(delta) / max_lat_accel)
        t0 = t[k]
        for i in range(n):
            sig = min(max((t[i] - t0) / T, 0.0), 1.0)
            out[4, i] = out[4, i] + delta * (10.0 * sig**3.0 - 15.0 * sig**4.0 + 6.0 * sig**5.0)
            out[5, i] = out[5, i] + delta / T * (30.0 * sig**2 - 60.0 * sig**3.0 + 30.0 * sig**4.0)
            out[6, i] = out[6, i] + delta / T**2 * (60.0 * sig - 180.0 * sig**2 + 120.0 * sig**3.0)
    for i in range(n - 1):
        out[7, i] = (out[3, i + 1] - out[3, i]) / dt
        out[8, i] = (out[6, i + 1] - out[6, i]) / dt


@numba.njit(cache=True)
def body_conflicts(
    ego_s: FloatArray,
    ego_d: FloatArray,
    reach_s: FloatArray,
    reach_d: FloatArray,
    obj_s: FloatArray,
    obj_d: FloatArray,
) -> np.ndarray:
    """Which path (C, K) comes within the box of which object (m, K): (C, m) bool.

    ``reach_s`` and ``reach_d`` (m,) are how close each object's centre may come to the ego's
    along ``s`` and ``d`` [m] (half the two bodies plus the clearance): path c conflicts with
    object j when at some knot k both ``|s_jk - s_ck| < reach_s_j`` and ``|d_jk - d_ck| <
    reach_d_j`` (:func:`gapplanner.safety.body_conflicts`)."""
    n_paths, n_knots = ego_s.shape
    m = obj_s.shape[0]
    out = np.zeros((n_paths, m), dtype=np.bool_)
    for c in range(n_paths):
        for j in range(m):
            for k in range(n_knots):
                if (
                    abs(obj_s[j, k] - ego_s[c, k]) < reach_s[j]
                    and abs(obj_d[j, k] - ego_d[c, k]) < reach_d[j]
                ):
                    out[c, j] = True
                    break
    return out
