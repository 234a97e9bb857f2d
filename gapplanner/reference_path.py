"""A smooth planar reference curve parametrised by arc length: the line a curved road's ``s`` runs along.

:meth:`ReferencePath.from_polyline` turns a polyline (a map's centre or edge line) into a curve
``r(s)`` with arc length ``s`` [m]:

1. consecutive duplicate points are dropped; a polyline whose points lie on one line in order
   becomes an exact straight line;
2. a cubic spline through the points (chord-length parameter ``u``), or a cubic smoothing
   spline when ``smoothing`` > 0;
3. its arc length ``S(u)`` by Gauss-Legendre quadrature, inverted by Newton's method, gives
   points every ``resample_step`` metres of arc length or less;
4. a quintic interpolating spline through those points, parametrised by their arc length, is
   the path: C4, so the curvature ``kappa(s)`` is C2 and its rate ``dkappa/ds`` continuous.

Heading, curvature and curvature rate are the exact geometric quantities of that spline (no
unit-speed assumption). Beyond ``[0, length]`` the path continues along the tangent of its end
(curvature 0 there), so every ``s`` has a position and every point a projection.

Frame conventions (Frenet-Serret): tangent ``t = (cos heading, sin heading)``, normal
``n = (-sin heading, cos heading)`` (to the left); ``kappa > 0`` turns left; a point is
``r(s) + d n(s)`` with ``d`` positive to the left. The projection of a point is unique while
``|d| < 1 / |kappa|`` on the side the path bends to (``1 - kappa d > 0``) and the path does not
come back within ``2 |d|`` of itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline, CubicSpline, PPoly, make_interp_spline, make_smoothing_spline
from scipy.spatial import cKDTree

from gapplanner._checks import is_real
from gapplanner.errors import PlannerInputError

FloatArray = NDArray[np.float64]

SPLINE_DEGREE = 5
"""Degree of the path's interpolating spline (quintic: continuous curvature rate)."""
DUPLICATE_TOLERANCE = 1e-9
"""Consecutive polyline points closer than this times the coordinate scale (at least 1 m) are
one point [-]."""
COLLINEAR_TOLERANCE = 1e-9
"""A polyline whose points deviate from its end-to-end chord by at most this times its length,
in order along it, is an exact straight line [-]."""
ARC_LENGTH_TOLERANCE = 0.25
"""A polyline whose resampled spline has ``||dr/ds| - 1|`` above this somewhere is refused: it
folds back on itself or turns too sharply for the resampling step (a fold gives ~1, a 1 m
zigzag 0.6, smooth curves < 1e-8, 5 cm of noise on 1 m spacing 0.12) [-]."""
MAX_COORDINATE = 1.0e9
"""Largest accepted ``|x|``, ``|y|`` of a polyline point [m] (the planner's range of ``s``)."""
_NEWTON_ITERATIONS = 30
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(8)


class PathPoints(NamedTuple):
    """Geometry of a path at arc lengths ``s`` of shape ``S``."""

    position: FloatArray
    """Points, shape ``S + (2,)`` [m]."""
    tangent: FloatArray
    """Unit tangents, shape ``S + (2,)``."""
    curvature: FloatArray
    """Signed curvature, shape ``S`` [1/m], positive turning left."""
    curvature_rate: FloatArray
    """d kappa / ds, shape ``S`` [1/m^2]."""

    @property
    def normal(self) -> FloatArray:
        """Unit normals to the left, shape ``S + (2,)``."""
        return np.stack((-self.tangent[..., 1], self.tangent[..., 0]), axis=-1)

    @property
    def heading(self) -> FloatArray:
        """Tangent angles, shape ``S`` [rad] in (-pi, pi]."""
        return np.arctan2(self.tangent[..., 1], self.tangent[..., 0])


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A smooth planar curve parametrised by arc length ``s`` [m] (a quintic spline through
    points resampled along a smoothed polyline, or an exact straight line).

    Build it with :meth:`from_polyline` or :meth:`straight`; the constructor interpolates points
    ``knots_xy`` that already lie at arc lengths ``knots_s``.
    """

    knots_s: FloatArray
    """Arc lengths of the knots, shape (k,), strictly increasing from 0 [m]."""
    knots_xy: FloatArray
    """Knot points, shape (k, 2) [m]."""
    unbounded: bool = False
    """Only for a straight line of two knots: it extends to infinite length both ways."""
    _pieces: tuple[PPoly, ...] = field(init=False, repr=False)
    """The spline and its first three derivatives in piecewise polynomial form (empty for a line)."""
    _line: tuple[float, float, float, float] | None = field(init=False, repr=False)
    _ends: tuple[FloatArray, FloatArray, FloatArray, FloatArray] = field(init=False, repr=False)
    _samples_s: FloatArray = field(init=False, repr=False)
    _samples_xy: FloatArray = field(init=False, repr=False)
    _tree: cKDTree | None = field(init=False, repr=False)
    _curvature_range: tuple[float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("knots_s", "knots_xy"):
            if not _numeric(getattr(self, name)):
                raise PlannerInputError(name, "must be an array of numbers")
        if not isinstance(self.unbounded, bool):
            raise PlannerInputError("unbounded", f"must be a bool, got {self.unbounded!r}")
        s = np.array(self.knots_s, dtype=np.float64)
        xy = np.array(self.knots_xy, dtype=np.float64)
        if s.ndim != 1 or s.shape[0] < 2:
            raise PlannerInputError("knots_s", f"must have shape (k,) with k >= 2, got {s.shape}")
        if xy.shape != (s.shape[0], 2):
            raise PlannerInputError("knots_xy", f"must have shape ({s.shape[0]}, 2), got {xy.shape}")
        if not (np.isfinite(s).all() and np.isfinite(xy).all()):
            raise PlannerInputError("knots_s" if not np.isfinite(s).all() else "knots_xy", "must be finite")
        if s[0] != 0.0 or not (np.diff(s) > 0.0).all():
            raise PlannerInputError("knots_s", "must start at 0 and increase strictly")
        if self.unbounded and s.shape[0] != 2:
            raise PlannerInputError("unbounded", "only a straight line of two knots can be unbounded")
        s.setflags(write=False)
        xy.setflags(write=False)
        object.__setattr__(self, "knots_s", s)
        object.__setattr__(self, "knots_xy", xy)
        if s.shape[0] == 2:
            chord = xy[1] - xy[0]
            norm = math.hypot(float(chord[0]), float(chord[1]))
            if norm == 0.0:
                raise PlannerInputError("knots_xy", "the two knots of a straight line coincide")
            line = (float(xy[0, 0]), float(xy[0, 1]), float(chord[0]) / norm, float(chord[1]) / norm)
            object.__setattr__(self, "_line", line)
            object.__setattr__(self, "_pieces", ())
            object.__setattr__(self, "_tree", None)
            object.__setattr__(self, "_samples_s", s)
            object.__setattr__(self, "_samples_xy", xy)
            object.__setattr__(self, "_curvature_range", (0.0, 0.0))
            tangent = np.array([line[2], line[3]])
            object.__setattr__(self, "_ends", (xy[0], tangent, xy[1], tangent))
            return
        degree = min(SPLINE_DEGREE, s.shape[0] - 1)
        spline = make_interp_spline(s, xy, k=degree)
        # Piecewise polynomial form (evaluates ~3x faster than the B-spline), per coordinate.
        xy_pieces = [PPoly.from_spline(BSpline(spline.t, spline.c[:, j], spline.k)) for j in range(2)]
        curve = PPoly(np.stack([piece.c for piece in xy_pieces], axis=-1), xy_pieces[0].x)
        object.__setattr__(self, "_line", None)
        object.__setattr__(self, "_pieces", (curve, *(curve.derivative(nu) for nu in (1, 2, 3))))
        first, last = self._derivatives(s[[0, -1]])[1]
        object.__setattr__(
            self,
            "_ends",
            (xy[0], first / np.linalg.norm(first), xy[-1], last / np.linalg.norm(last)),
        )
        # Projection seeds: knots and midpoints; curvature bounds and the parametrisation's
        # check from 8 points per interval.
        dense = np.linspace(0.0, float(s[-1]), 8 * s.shape[0])
        stretch = float(np.abs(np.hypot(*self._derivatives(dense)[1].T) - 1.0).max())
        kappa = self.points(dense).curvature
        if not (stretch <= ARC_LENGTH_TOLERANCE and np.isfinite(kappa).all()):
            raise PlannerInputError(
                "knots_xy",
                f"|dr/ds| is off by {stretch:.2g}: the points fold back, turn too sharply for their "
                "spacing or do not lie at arc lengths knots_s",
            )
        object.__setattr__(self, "_curvature_range", (float(kappa.min()), float(kappa.max())))
        samples = np.concatenate([s, 0.5 * (s[1:] + s[:-1])])
        samples.sort()
        object.__setattr__(self, "_samples_s", samples)
        samples_xy = self._derivatives(samples)[0]
        object.__setattr__(self, "_samples_xy", samples_xy)
        object.__setattr__(self, "_tree", cKDTree(samples_xy))

    # ------------------------------------------------------------------ construction

    @classmethod
    def straight(
        cls, length: float = math.inf, origin: tuple[float, float] = (0.0, 0.0), heading: float = 0.0
    ) -> ReferencePath:
        """A straight line from ``origin`` [m] in direction ``heading`` [rad], ``length`` [m] long
        (``inf``: unbounded both ways). Evaluated in closed form: ``x = x0 + s cos(heading) - d
        sin(heading)``, ``y = y0 + s sin(heading) + d cos(heading)``, exact for ``heading = 0``.

        Raises:
            PlannerInputError: naming ``length`` (not > 0), ``origin`` or ``heading`` (not finite).
        """
        if not (is_real(length) and float(length) > 0.0):
            raise PlannerInputError("length", f"must be a number > 0 [m], got {length!r}")
        if not (is_real(heading) and math.isfinite(heading)):
            raise PlannerInputError("heading", f"must be a finite number [rad], got {heading!r}")
        o = np.asarray(origin, dtype=np.float64) if _numeric(origin) else None
        if o is None or o.shape != (2,) or not np.isfinite(o).all():
            raise PlannerInputError("origin", f"must be a finite point (x, y) [m], got {origin!r}")
        unbounded = math.isinf(float(length))
        run = 1.0 if unbounded else float(length)
        direction = np.array([math.cos(heading), math.sin(heading)])
        return cls(np.array([0.0, run]), np.stack([o, o + run * direction]), unbounded=unbounded)

    @classmethod
    def from_polyline(
        cls, xy: ArrayLike, *, resample_step: float = 1.0, smoothing: float = 0.0
    ) -> ReferencePath:
        """The smooth arc-length path through (or, smoothed, near) the polyline ``xy`` (n, 2) [m].

        Args:
            xy: polyline points in driving order, shape (n, 2) [m]; consecutive duplicates are
                dropped, at least two distinct points are needed.
            resample_step: largest arc-length spacing of the path's knots [m].
            smoothing: 0 interpolates the points; > 0 is the wavelength [m] below which a cubic
                smoothing spline damps wiggles of the polyline (its penalty
                ``lam = (smoothing / 2 pi)^4 / mean spacing``: the transfer function of a
                wavelength ``smoothing`` is 1/2). Needs at least five distinct points.

        Raises:
            PlannerInputError: naming ``xy`` (shape, non-finite or out-of-range values, fewer
                than two distinct points, a polyline that folds back on itself or turns too
                sharply for ``resample_step``), ``resample_step`` or ``smoothing``.
        """
        points = _checked_polyline(xy)
        if not (is_real(resample_step) and math.isfinite(resample_step) and resample_step > 0.0):
            raise PlannerInputError(
                "resample_step", f"must be a finite number > 0 [m], got {resample_step!r}"
            )
        if not (is_real(smoothing) and math.isfinite(smoothing) and smoothing >= 0.0):
            raise PlannerInputError("smoothing", f"must be a finite number >= 0 [m], got {smoothing!r}")
        if smoothing > 0.0 and points.shape[0] < 5:
            raise PlannerInputError("smoothing", "needs at least five distinct polyline points")
        chord = points[-1] - points[0]
        chord_length = float(np.hypot(*chord))
        if _is_straight(points, chord, chord_length):
            heading = math.atan2(float(chord[1]), float(chord[0]))
            return cls.straight(chord_length, (float(points[0, 0]), float(points[0, 1])), heading)
        u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
        curve: BSpline | CubicSpline
        if smoothing > 0.0:
            mean_spacing = float(u[-1]) / (u.shape[0] - 1)
            curve = make_smoothing_spline(u, points, lam=(smoothing / (2.0 * math.pi)) ** 4 / mean_spacing)
        else:
            curve = make_interp_spline(u, points, k=5) if points.shape[0] > 5 else CubicSpline(u, points)
        grid, cumulative = _arc_length_table(curve, u, 0.5 * float(resample_step))
        total = float(cumulative[-1])
        n_knots = max(math.ceil(total / float(resample_step)), SPLINE_DEGREE) + 1
        targets = np.linspace(0.0, total, n_knots)
        u_at = _invert_arc_length(curve, grid, cumulative, targets)
        try:
            return cls(targets, np.asarray(curve(u_at), dtype=np.float64))
        except PlannerInputError as err:
            raise PlannerInputError(
                "xy",
                f"folds back on itself or turns too sharply for resample_step = {resample_step!r} m "
                f"(the resampled knots: {err.message}); use a smaller resample_step or smoothing",
            ) from None

    # ------------------------------------------------------------------ evaluation

    @property
    def length(self) -> float:
        """Arc length of the path [m] (``inf`` for an unbounded straight line)."""
        return math.inf if self.unbounded else float(self.knots_s[-1])

    @property
    def is_straight(self) -> bool:
        """Whether the path is an exact straight line (curvature 0 everywhere)."""
        return self._line is not None

    @property
    def curvature_range(self) -> tuple[float, float]:
        """Smallest and largest curvature of the path, sampled 8 times per knot interval [1/m]
        (both 0 for a straight line)."""
        return self._curvature_range

    @property
    def max_abs_curvature(self) -> float:
        """Largest ``|kappa|`` of the path, sampled 8 times per knot interval [1/m]."""
        return max(-self._curvature_range[0], self._curvature_range[1])

    def points(self, s: ArrayLike) -> PathPoints:
        """Position, unit tangent, curvature and curvature rate at arc lengths ``s`` (any shape)
        [m]; beyond ``[0, length]`` along the tangent of the nearer end (curvature 0)."""
        s_arr = np.asarray(s, dtype=np.float64)
        if self._line is not None:
            x0, y0, c, sn = self._line
            position = np.stack((x0 + s_arr * c, y0 + s_arr * sn), axis=-1)
            tangent = np.broadcast_to(np.array([c, sn]), (*s_arr.shape, 2))
            zeros = np.zeros(s_arr.shape)
            return PathPoints(position, tangent, zeros, zeros.copy())
        length = float(self.knots_s[-1])
        inside = np.clip(s_arr, 0.0, length)
        position, d1, d2, d3 = self._derivatives(inside)
        speed = np.hypot(d1[..., 0], d1[..., 1])
        cross12 = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        cross13 = d1[..., 0] * d3[..., 1] - d1[..., 1] * d3[..., 0]
        dot12 = d1[..., 0] * d2[..., 0] + d1[..., 1] * d2[..., 1]
        curvature = cross12 / speed**3
        # d kappa / ds = (d kappa / du) / |r'|, kappa = cross(r', r'') / |r'|^3.
        curvature_rate = (cross13 * speed**2 - 3.0 * cross12 * dot12) / speed**6
        tangent = d1 / speed[..., None]
        before, after = s_arr < 0.0, s_arr > length
        if before.any() or after.any():
            start, t_start, end, t_end = self._ends
            position = np.where(before[..., None], start + s_arr[..., None] * t_start, position)
            position = np.where(after[..., None], end + (s_arr - length)[..., None] * t_end, position)
            tangent = np.where(before[..., None], t_start, np.where(after[..., None], t_end, tangent))
            outside = before | after
            curvature = np.where(outside, 0.0, curvature)
            curvature_rate = np.where(outside, 0.0, curvature_rate)
        return PathPoints(position, tangent, curvature, curvature_rate)

    def position(self, s: ArrayLike) -> FloatArray:
        """Points at arc lengths ``s`` (m,) [m]: shape (m, 2) [m] (any shape ``S`` -> ``S + (2,)``)."""
        return self.points(s).position

    def heading(self, s: ArrayLike) -> FloatArray:
        """Tangent angle at ``s`` (m,) [m]: shape (m,) [rad] in (-pi, pi]."""
        return self.points(s).heading

    def curvature(self, s: ArrayLike) -> FloatArray:
        """Signed curvature at ``s`` (m,) [m]: shape (m,) [1/m], positive turning left."""
        return self.points(s).curvature

    def curvature_rate(self, s: ArrayLike) -> FloatArray:
        """d kappa / ds at ``s`` (m,) [m]: shape (m,) [1/m^2]."""
        return self.points(s).curvature_rate

    def to_cartesian(self, s: ArrayLike, d: ArrayLike) -> FloatArray:
        """Points ``r(s) + d n(s)`` of arc lengths ``s`` (m,) [m] and offsets ``d`` (m,) [m]
        (positive left): shape (m, 2) [m]; any broadcastable shapes ``S`` -> ``S + (2,)``."""
        s_arr, d_arr = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64))
        if self._line is not None:  # closed form: x = s, y = d exactly for the default line
            x0, y0, c, sn = self._line
            return np.stack((x0 + s_arr * c - d_arr * sn, y0 + s_arr * sn + d_arr * c), axis=-1)
        pts = self.points(s_arr)
        return pts.position + d_arr[..., None] * pts.normal

    def project(self, xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Frenet coordinates of points ``xy`` (m, 2) [m]: ``s`` (m,) [m] and signed offset ``d``
        (m,) [m], positive left (any shape ``S + (2,)`` -> ``S``, ``S``).

        Global search (the nearest of the knots and interval midpoints, then the nearer of its two
        chords), then Newton's method on ``(r(s) - p) . r'(s) = 0``. A point beyond an end gets
        the coordinates of the end's tangent line (``s < 0`` or ``s > length``). Unique while
        ``1 - kappa d > 0`` and the path does not come back within ``2 |d|``.

        Raises:
            PlannerInputError: ``xy`` is not of shape ``S + (2,)`` or not finite.
        """
        p = np.asarray(xy, dtype=np.float64) if _numeric(xy) else None
        if p is None or p.ndim < 1 or p.shape[-1] != 2:
            raise PlannerInputError("xy", "must be points of shape (..., 2) [m]")
        if not np.isfinite(p).all():
            raise PlannerInputError("xy", "must be finite")
        shape = p.shape[:-1]
        flat = p.reshape(-1, 2)
        if self._line is not None:
            x0, y0, c, sn = self._line
            rx, ry = flat[:, 0] - x0, flat[:, 1] - y0
            return (rx * c + ry * sn).reshape(shape), (ry * c - rx * sn).reshape(shape)
        s = self._newton_projection(flat, self._seed(flat))
        s, d = self._extend_beyond_ends(flat, s)
        return s.reshape(shape), d.reshape(shape)

    # ------------------------------------------------------------------ internals

    def _derivatives(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The spline and its first three derivatives at ``s`` (shape ``S``, inside [0, length]),
        each ``S + (2,)``."""
        r, r1, r2, r3 = (np.asarray(piece(s), dtype=np.float64) for piece in self._pieces)
        return r, r1, r2, r3

    def _seed(self, p: FloatArray) -> FloatArray:
        """Arc length of the nearest point of the chords next to the nearest sample, (m,)."""
        assert self._tree is not None
        samples, samples_xy = self._samples_s, self._samples_xy
        _, nearest = self._tree.query(p)
        nearest = np.asarray(nearest, dtype=np.int64)
        best_s = np.zeros(p.shape[0])
        best_dist = np.full(p.shape[0], np.inf)
        for lo_offset in (-1, 0):
            lo = np.clip(nearest + lo_offset, 0, samples.shape[0] - 2)
            a, b = samples_xy[lo], samples_xy[lo + 1]
            ab = b - a
            w = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            foot = a + w[:, None] * ab
            dist = np.hypot(*(p - foot).T)
            better = dist < best_dist
            best_dist = np.where(better, dist, best_dist)
            best_s = np.where(better, samples[lo] + w * (samples[lo + 1] - samples[lo]), best_s)
        return best_s

    def _newton_projection(self, p: FloatArray, s: FloatArray) -> FloatArray:
        """Newton's method on g(s) = (r(s) - p) . r'(s) from ``s`` (m,), kept in [0, length]."""
        length = float(self.knots_s[-1])
        max_step = float(np.diff(self._samples_s).max())
        for _ in range(_NEWTON_ITERATIONS):
            r, r1, r2, _ = self._derivatives(s)
            e = r - p
            g = np.einsum("ij,ij->i", e, r1)
            speed2 = np.einsum("ij,ij->i", r1, r1)
            g1 = speed2 + np.einsum("ij,ij->i", e, r2)
            # Newton where the distance is locally convex (g1 = |r'|^2 (1 - kappa d) > 0), else a
            # gradient step downhill; both at most one sample spacing long.
            step = np.clip(g / np.where(g1 > 1e-9 * speed2, g1, speed2), -max_step, max_step)
            s_next = np.clip(s - step, 0.0, length)
            done = float(np.abs(s_next - s).max()) <= 1e-12 * max(1.0, length)
            s = s_next
            if done:
                break
        return s

    def _extend_beyond_ends(self, p: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(s, d) of points (m, 2) with foot parameters ``s`` (m,); ends' tangent lines outside."""
        length = float(self.knots_s[-1])
        start, t_start, end, t_end = self._ends
        along_start = (p - start) @ t_start
        along_end = (p - end) @ t_end
        before = (s <= 0.0) & (along_start < 0.0)
        after = (s >= length) & (along_end > 0.0)
        pts = self.points(s)
        d = np.einsum("ij,ij->i", p - pts.position, pts.normal)
        n_start = np.array([-t_start[1], t_start[0]])
        n_end = np.array([-t_end[1], t_end[0]])
        s = np.where(before, along_start, np.where(after, length + along_end, s))
        d = np.where(before, (p - start) @ n_start, np.where(after, (p - end) @ n_end, d))
        return s, d


def _numeric(value: object) -> bool:
    """Whether ``value`` converts to a numeric (not bool/str/object) array."""
    try:
        return np.asarray(value).dtype.kind in "iuf"
    except (TypeError, ValueError):
        return False


def _checked_polyline(xy: ArrayLike) -> FloatArray:
    """``xy`` as an (n, 2) float array without consecutive duplicates (n >= 2)."""
    if not _numeric(xy):
        raise PlannerInputError("xy", "must be an array of numbers of shape (n, 2) [m]")
    points = np.asarray(xy, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise PlannerInputError("xy", f"must have shape (n, 2), got {points.shape}")
    if not np.isfinite(points).all():
        raise PlannerInputError("xy", "must be finite")
    if points.shape[0] and np.abs(points).max() > MAX_COORDINATE:
        raise PlannerInputError("xy", f"coordinates must lie within +-{MAX_COORDINATE:g} m")
    if points.shape[0] < 2:
        raise PlannerInputError("xy", f"needs at least two distinct points, got {points.shape[0]}")
    scale = max(1.0, float(np.abs(points).max()))
    step = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], step > DUPLICATE_TOLERANCE * scale])
    points = points[keep]
    if points.shape[0] < 2:
        raise PlannerInputError("xy", "needs at least two distinct points, all coincide")
    return points


def _is_straight(points: FloatArray, chord: FloatArray, chord_length: float) -> bool:
    """Whether the points lie on their end-to-end chord, in order along it."""
    if chord_length <= 0.0:
        return False
    direction = chord / chord_length
    rel = points - points[0]
    along = rel @ direction
    across = rel[:, 0] * direction[1] - rel[:, 1] * direction[0]
    tolerance = COLLINEAR_TOLERANCE * chord_length
    return bool(np.abs(across).max() <= tolerance and (np.diff(along) > 0.0).all())


def _speed(curve: BSpline | CubicSpline, u: FloatArray) -> FloatArray:
    """|dr/du| of ``curve`` at ``u`` (any shape)."""
    d1 = np.asarray(curve(u, 1))
    return np.asarray(np.hypot(d1[..., 0], d1[..., 1]))


def _arc_length_table(
    curve: BSpline | CubicSpline, u: FloatArray, max_piece: float
) -> tuple[FloatArray, FloatArray]:
    """A grid of the parameter (every knot interval split into pieces <= ``max_piece``) and the
    arc length from ``u[0]`` to each grid point (Gauss-Legendre, 8 nodes per piece)."""
    pieces = np.maximum(np.ceil(np.diff(u) / max_piece).astype(np.int64), 1)
    grid = np.concatenate(
        [np.linspace(u[i], u[i + 1], int(pieces[i]) + 1)[:-1] for i in range(u.shape[0] - 1)] + [u[-1:]]
    )
    a, b = grid[:-1], grid[1:]
    half = 0.5 * (b - a)
    nodes = (a + half)[:, None] + half[:, None] * _GAUSS_X[None, :]
    lengths = half * (_speed(curve, nodes) @ _GAUSS_W)
    return grid, np.concatenate([[0.0], np.cumsum(lengths)])


def _invert_arc_length(
    curve: BSpline | CubicSpline, grid: FloatArray, cumulative: FloatArray, targets: FloatArray
) -> FloatArray:
    """Parameters ``u`` with arc length ``S(u) = targets``: linear guess on the table, then Newton."""
    u = np.interp(targets, cumulative, grid)
    piece = np.clip(np.searchsorted(grid, u, side="right") - 1, 0, grid.shape[0] - 2)
    for _ in range(4):
        a = grid[piece]
        half = 0.5 * (u - a)
        nodes = (a + half)[:, None] + half[:, None] * _GAUSS_X[None, :]
        arc = cumulative[piece] + half * (_speed(curve, nodes) @ _GAUSS_W)
        u = np.clip(u - (arc - targets) / _speed(curve, u), grid[piece], grid[piece + 1])
    u[0], u[-1] = grid[0], grid[-1]
    return u
