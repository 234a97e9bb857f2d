"""A fast projection onto a route's reference path, for the perception of every planning cycle.

``ReferencePath.project`` (a global k-d tree search, then Newton's method on the spline) has a
fixed cost of about half a millisecond per call, a third of a planning cycle. The route's
path is smooth and gently curved (curvature below 1e-3 1/m on the exiD routes), so a table of
its points, unit tangents and curvatures every :data:`TABLE_STEP` metres answers the same
question to well under a millimetre: the nearest knot ``k``, then the local circle through it.
The nearest knot is found in one compiled call for all points (:func:`_project_points`): the
nearest of every :data:`COARSE_STEP`-th knot by brute force, then a descent along the knots
to the nearest one (a k-d tree query alone costs some 20-40 microseconds per call). With
``u = p - r_k`` split along the knot's tangent ``t_k`` and normal ``n_k`` (``a = u . t_k``,
``b = u . n_k``),

    s = s_k + atan2(kappa_k a, 1 - kappa_k b) / kappa_k             (s_k + a when kappa_k = 0)
    d = (1 - sqrt((1 - kappa_k b)^2 + (kappa_k a)^2)) / kappa_k     (b when kappa_k = 0)

the arc length and offset of ``p`` on the osculating circle at ``s_k``; with ``|s - s_k| <=``
``TABLE_STEP / 2`` the error is of order ``kappa' (s - s_k)^2 |d|``. Beyond the path's ends the
path continues along its end tangent (as ``ReferencePath``): there ``kappa`` is taken as 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from gapplanner.reference_path import ReferencePath

FloatArray = NDArray[np.float64]

TABLE_STEP = 0.5
"""Spacing of the table's knots along the path [m]."""
COARSE_STEP = 8.0
"""Spacing of the knots searched by brute force before the descent to the nearest knot [m]."""


@numba.njit(cache=True)
def _nearest_knot(px: float, py: float, point: FloatArray, stride: int) -> int:
    """Index of the knot of ``point`` (K, 2) nearest to ``(px, py)``: the nearest of every
    ``stride``-th knot (and the last), then a descent along the knots while the distance falls."""
    k_count = point.shape[0]
    best, best_d2 = 0, math.inf
    for k in range(0, k_count, stride):
        d2 = (px - point[k, 0]) ** 2 + (py - point[k, 1]) ** 2
        if d2 < best_d2:
            best, best_d2 = k, d2
    last = k_count - 1
    d2 = (px - point[last, 0]) ** 2 + (py - point[last, 1]) ** 2
    if d2 < best_d2:
        best, best_d2 = last, d2
    for step in (1, -1):
        moved = False
        while 0 <= best + step <= last:
            d2 = (px - point[best + step, 0]) ** 2 + (py - point[best + step, 1]) ** 2
            if not d2 < best_d2:
                break
            best, best_d2, moved = best + step, d2, True
        if moved:
            break
    return best


@numba.njit(cache=True)
def _project_points(
    p: FloatArray,
    s: FloatArray,
    point: FloatArray,
    tangent: FloatArray,
    heading: FloatArray,
    kappa: FloatArray,
    stride: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(s, d, heading)`` of the points ``p`` (n, 2) on the table (module docstring), each (n,)."""
    n, last = p.shape[0], s.shape[0] - 1
    out_s, out_d, out_h = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        k = _nearest_knot(p[i, 0], p[i, 1], point, stride)
        ux, uy = p[i, 0] - point[k, 0], p[i, 1] - point[k, 1]
        a = ux * tangent[k, 0] + uy * tangent[k, 1]
        b = uy * tangent[k, 0] - ux * tangent[k, 1]
        c = kappa[k]
        if (k == 0 and a < 0.0) or (k == last and a > 0.0):
            c = 0.0
        if abs(c) > 1e-12:
            one = 1.0 - c * b
            ds = math.atan2(c * a, one) / c
            out_d[i] = (1.0 - math.hypot(one, c * a)) / c
        else:
            ds = a
            out_d[i] = b
        out_s[i] = s[k] + ds
        out_h[i] = heading[k] + c * ds
    return out_s, out_d, out_h


@dataclass(frozen=True, slots=True, eq=False)
class RouteProjection:
    """Tabulated ``reference`` (knots every :data:`TABLE_STEP` m) and its fast projection."""

    reference: ReferencePath
    s: FloatArray
    """Knot arc lengths, shape (K,) [m]."""
    point: FloatArray
    """Knot positions, shape (K, 2) [m]."""
    tangent: FloatArray
    """Unit tangents, shape (K, 2)."""
    heading: FloatArray
    """Tangent angles, shape (K,) [rad]."""
    kappa: FloatArray
    """Curvature, shape (K,) [1/m] (0 at the two end knots: the path goes on straight)."""

    @classmethod
    def of(cls, reference: ReferencePath) -> RouteProjection:
        """The table of ``reference`` (a path of finite length); a straight one has ``kappa`` = 0,
        where the formulas are exact."""
        n = max(2, int(np.ceil(reference.length / TABLE_STEP)) + 1)
        s = np.linspace(0.0, reference.length, n)
        points = reference.points(s)
        kappa = np.zeros(n) if reference.is_straight else np.array(points.curvature, dtype=np.float64)
        kappa[[0, -1]] = 0.0
        return cls(
            reference=reference,
            s=s,
            point=np.ascontiguousarray(points.position, dtype=np.float64),
            tangent=np.ascontiguousarray(points.tangent, dtype=np.float64),
            heading=np.ascontiguousarray(points.heading, dtype=np.float64),
            kappa=kappa,
        )

    def project(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(s, d, heading)`` of the points ``xy`` (n, 2) [m]: arc length [m], offset to the left
        [m] and the path's heading there [rad], each (n,)."""
        p = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
        return _project_points(p, self.s, self.point, self.tangent, self.heading, self.kappa, self.stride)

    def to_cartesian(self, s: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Cartesian points (n, 2) [m] of the road-frame points ``(s, d)`` (n,) [m], with the
        path's heading [rad] and curvature [1/m] at ``s``, each (n,) (:func:`_to_cartesian`;
        within 1e-5 m of ``ReferencePath.to_cartesian`` on the exiD routes, 15 m off the path)."""
        return _to_cartesian(
            np.ascontiguousarray(s, dtype=np.float64),
            np.ascontiguousarray(d, dtype=np.float64),
            self.s,
            self.point,
            self.tangent,
            self.heading,
            self.kappa,
        )

    @property
    def stride(self) -> int:
        """Knots between two of the brute-force search (:data:`COARSE_STEP`)."""
        return max(1, round(COARSE_STEP / TABLE_STEP))

    def perceive_row(
        self,
        now: FloatArray,
        previous: FloatArray,
        recorded: tuple[FloatArray, FloatArray],
        centre: FloatArray,
        ego_s: float,
        sensor_range: float,
        dt: float,
        lanes: tuple[float, int],
    ) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
        """One time step's perception (:func:`_perceive_row`): ``now``/``previous`` (m, 2) [m],
        ``recorded`` = (velocity [m/s], orientation [rad]) (m,), the ego ``centre`` (2,) [m] and
        ``ego_s`` [m] (NaN: its projection), ``sensor_range`` [m], ``dt`` [s], ``lanes`` = (lane
        width [m], number of lanes). Returns the ego's ``(s, d, heading)`` (3,), the kept
        columns (k,) and their ``(s, d, speed, lateral speed)`` (k, 4)."""
        road = np.array([lanes[0], float(lanes[1]), float(self.s[-1])])
        return _perceive_row(
            now,
            previous,
            recorded[0],
            recorded[1],
            np.ascontiguousarray(centre, dtype=np.float64),
            float(ego_s),
            float(sensor_range),
            float(dt),
            road,
            self.s,
            self.point,
            self.tangent,
            self.heading,
            self.kappa,
            self.stride,
        )


@numba.njit(cache=True)
def _perceive_row(
    now: FloatArray,
    previous: FloatArray,
    velocity: FloatArray,
    orientation: FloatArray,
    centre: FloatArray,
    ego_s: float,
    sensor_range: float,
    dt: float,
    road: FloatArray,
    s: FloatArray,
    point: FloatArray,
    tangent: FloatArray,
    heading: FloatArray,
    kappa: FloatArray,
    stride: int,
) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
    """One time step's perception in one call (``commonroad_road.observe``'s rules).

    ``now``, ``previous``: the obstacles' centres at this step and the one before, (m, 2) [m]
    (NaN: not recorded); ``velocity`` [m/s], ``orientation`` [rad]: recorded, (m,); ``centre``:
    the ego's centre (2,) [m]; ``ego_s``: its ``s`` [m], NaN to take its projection; ``road``:
    (lane width [m], lanes, path length [m]). An obstacle is projected when it is recorded and
    within ``sensor_range`` + 20 m of the ego; its speed and heading come from the displacement
    since ``previous`` (over ``dt`` [s]) when it moved more than 0.1 m/s, else from the
    recording; it is kept when within ``sensor_range`` of the ego along the road, on the road
    (``-w/2 <= d <= (n + 1/2) w``, ``0 <= s <= length``) and not oncoming (heading against the
    road's below 90 degrees, or slower than 0.5 m/s). Returns the ego's ``(s, d, heading)``
    (3,), the kept obstacles' columns (k,) and their ``(s, d, speed along the road, lateral
    speed)`` (k, 4), ``d`` clipped 1 cm inside the road edges.
    """
    ego = _project_points(centre.reshape(1, 2), s, point, tangent, heading, kappa, stride)
    ego_out = np.array([ego[0][0], ego[1][0], ego[2][0]])
    if math.isnan(ego_s):
        ego_s = ego_out[0]
    m = now.shape[0]
    near = np.zeros(m, dtype=np.bool_)
    for j in range(m):
        if math.isfinite(now[j, 0]):
            near[j] = math.hypot(now[j, 0] - centre[0], now[j, 1] - centre[1]) <= sensor_range + 20.0
    idx = np.flatnonzero(near)
    ps, pd, ph = _project_points(now[idx], s, point, tangent, heading, kappa, stride)
    width, lanes, length = road[0], road[1], road[2]
    keep = np.zeros(idx.size, dtype=np.int64)
    out = np.empty((idx.size, 4))
    count = 0
    for i in range(idx.size):
        j = idx[i]
        dx, dy = now[j, 0] - previous[j, 0], now[j, 1] - previous[j, 1]
        moved = math.hypot(dx, dy) / dt
        if math.isfinite(moved) and moved > 0.1:
            speed, yaw = moved, math.atan2(dy, dx)
        else:
            speed, yaw = velocity[j], orientation[j]
        rel = yaw - ph[i]
        c = math.cos(rel)
        if not (abs(ps[i] - ego_s) <= sensor_range and -0.5 * width <= pd[i] <= (lanes + 0.5) * width):
            continue
        if not (0.0 <= ps[i] <= length) or (c <= 0.0 and speed > 0.5):
            continue
        keep[count] = j
        out[count, 0] = ps[i]
        out[count, 1] = min(max(pd[i], 0.01), lanes * width - 0.01)
        out[count, 2] = max(0.0, speed * c)
        out[count, 3] = speed * math.sin(rel)
        count += 1
    return ego_out, keep[:count], out[:count]


@numba.njit(cache=True)
def _to_cartesian(
    s_query: FloatArray,
    d_query: FloatArray,
    s: FloatArray,
    point: FloatArray,
    tangent: FloatArray,
    heading: FloatArray,
    kappa: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Cartesian points (n, 2), path heading (n,) and curvature (n,) at ``(s_query, d_query)``
    (n,) on the table: from the knot ``k`` nearest in ``s`` along the osculating circle,
    ``r = r_k + t_k sin(kappa ds) / kappa + n_k (1 - cos(kappa ds)) / kappa`` with
    ``ds = s - s_k``, the heading ``h_k + kappa ds``, then ``d`` along the normal there; the
    curvature interpolated linearly between knots. Past the ends the path goes on straight."""
    n, last = s_query.shape[0], s.shape[0] - 1
    step = (s[last] - s[0]) / last
    xy, out_h, out_k = np.empty((n, 2)), np.empty(n), np.empty(n)
    for i in range(n):
        q = s_query[i]
        k = min(max(int(np.rint((q - s[0]) / step)), 0), last)
        ds = q - s[k]
        c = kappa[k]
        tx, ty = tangent[k, 0], tangent[k, 1]
        if abs(c) > 1e-12:
            along, across = math.sin(c * ds) / c, (1.0 - math.cos(c * ds)) / c
        else:
            along, across = ds, 0.0
        h = heading[k] + c * ds
        xy[i, 0] = point[k, 0] + tx * along - ty * across - math.sin(h) * d_query[i]
        xy[i, 1] = point[k, 1] + ty * along + tx * across + math.cos(h) * d_query[i]
        out_h[i] = h
        j = min(max(int(np.floor((q - s[0]) / step)), 0), last - 1)
        u = min(max((q - s[j]) / step, 0.0), 1.0)
        out_k[i] = (1.0 - u) * kappa[j] + u * kappa[j + 1]
    return xy, out_h, out_k
