"""A multi-lane road along a curved reference path, with lanes that may start or end along it.

Frames (the same as :class:`~gapplanner.road.StraightRoad`): ``s`` is the arc length of the
reference path, which is the right edge of lane 0; ``d`` is the offset from it, positive to the
left; lane ``i`` (0 = rightmost) spans ``d`` in ``[i w, (i + 1) w]`` wherever it exists, and
exists on the ``s`` interval ``lane_extents[i]``. The lateral lane questions of the
:class:`~gapplanner.road.Road` protocol (``lane_of``, ``lanes_overlapped``, ...) do not depend on
``s``; where a lane is missing (before an on-ramp lane starts, after a merging lane ends),
:meth:`CurvedRoad.lane_boundary_obstacles` gives static virtual obstacles that close it, so the
unchanged planner never plans into it: it treats them as stopped vehicles (a leader at the end
of a lane, a follower at its start).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from gapplanner._checks import is_int, is_real, plain
from gapplanner.config import MAX_OBJECT_LENGTH
from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.records import EgoState, ObjectState
from gapplanner.reference_path import ReferencePath
from gapplanner.road import (
    MAX_LANE_WIDTH,
    BoolArray,
    FloatArray,
    IntArray,
    PlaneTrajectoryMixin,
    StraightRoad,
)

MIN_RADIUS_MARGIN = 0.9
"""The road's whole width must stay within this fraction of the smallest left-turn radius (so
``1 - kappa d >= 0.1`` on the road and every point of it projects uniquely)."""
OBSTACLE_GAP = 0.01
"""A boundary obstacle trimmed back from a body of ``around`` ends this far from it [m]."""
MIN_OBSTACLE_LENGTH = 0.1
"""Closed stretches shorter than this (after trimming) get no obstacle [m]."""
_OPEN = (-math.inf, math.inf)


@dataclass(frozen=True, eq=False)
class CurvedRoad(PlaneTrajectoryMixin):
    """A road of ``len(lane_extents)`` lanes of equal width along ``reference`` (its right edge)."""

    reference: ReferencePath
    """The right edge of lane 0; ``s`` is its arc length [m]."""
    lane_width: float = 3.2
    """Lane width [m]."""
    lane_extents: tuple[tuple[float, float], ...] = (_OPEN, _OPEN, _OPEN)
    """Per lane ``i`` (0 = rightmost), the interval ``[start, end]`` of ``s`` [m] where it exists
    (``-inf``/``inf`` for no start/end)."""
    _lanes: StraightRoad = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.reference, ReferencePath):
            raise PlannerConfigError(
                "road.reference", f"must be a ReferencePath, got {type(self.reference).__name__}"
            )
        w = self.lane_width
        if not (is_real(w) and 0.0 < w <= MAX_LANE_WIDTH):
            raise PlannerConfigError(
                "road.lane_width", f"must be a number in (0, {MAX_LANE_WIDTH:g}] m, got {w!r}"
            )
        extents = self.lane_extents
        if not isinstance(extents, tuple | list) or not extents:
            raise PlannerConfigError(
                "road.lane_extents", f"must be a non-empty tuple of (start, end), got {extents!r}"
            )
        checked = []
        for i, pair in enumerate(extents):
            where = f"road.lane_extents[{i}]"
            if not isinstance(pair, tuple | list) or len(pair) != 2 or not all(is_real(v) for v in pair):
                raise PlannerConfigError(where, f"must be a pair (start, end) of numbers [m], got {pair!r}")
            start, end = float(pair[0]), float(pair[1])
            if not start < end:  # also refuses NaN
                raise PlannerConfigError(where, f"start must be < end, got {pair!r}")
            checked.append((start, end))
        object.__setattr__(self, "lane_width", float(plain(w)))  # type: ignore[arg-type]
        object.__setattr__(self, "lane_extents", tuple(checked))
        object.__setattr__(self, "_lanes", StraightRoad(len(checked), self.lane_width))
        left_turn = self.reference.curvature_range[1]
        if left_turn * self.width > MIN_RADIUS_MARGIN:
            raise PlannerConfigError(
                "road.reference",
                f"turns left with radius {1.0 / left_turn:.3g} m: a road {self.width:g} m wide needs at "
                f"least {self.width / MIN_RADIUS_MARGIN:.3g} m",
            )

    @classmethod
    def from_polyline(
        cls,
        xy: ArrayLike,
        lane_width: float = 3.2,
        n_lanes: int = 3,
        lane_extents: tuple[tuple[float, float], ...] | None = None,
        *,
        resample_step: float = 1.0,
        smoothing: float = 0.0,
    ) -> CurvedRoad:
        """The road whose right edge follows the polyline ``xy`` (n, 2) [m] (see
        :meth:`ReferencePath.from_polyline`), with ``n_lanes`` lanes along its whole length
        unless ``lane_extents`` says otherwise."""
        reference = ReferencePath.from_polyline(xy, resample_step=resample_step, smoothing=smoothing)
        if lane_extents is None:
            if not (is_int(n_lanes) and n_lanes >= 1):
                raise PlannerConfigError("road.n_lanes", f"must be a positive int, got {n_lanes!r}")
            lane_extents = (_OPEN,) * int(n_lanes)
        return cls(reference, lane_width, lane_extents)

    # ------------------------------------------------------------------ Road protocol

    @property
    def n_lanes(self) -> int:
        """Number of lanes (some may exist only on part of the road)."""
        return len(self.lane_extents)

    @property
    def width(self) -> float:
        """Width of all lanes together [m]."""
        return self.n_lanes * self.lane_width

    def is_lane(self, lane: int) -> bool:
        """Whether ``lane`` is a lane index of this road."""
        return 0 <= lane < self.n_lanes

    def lane_center(self, lane: int) -> float:
        """Lateral offset of the centre of ``lane`` [m]."""
        return self._lanes.lane_center(lane)

    def lane_of(self, d: float) -> int:
        """Index of the lane containing ``d`` [m]; -1 off the road (whatever the lane's extent)."""
        return self._lanes.lane_of(d)

    def lanes_overlapped(self, d: float, width: float, margin: float = 0.0) -> tuple[int, ...]:
        """Lanes a body of ``width`` [m] centred at ``d`` [m] overlaps by more than ``margin`` [m]."""
        return self._lanes.lanes_overlapped(d, width, margin)

    def lane_of_many(self, d: FloatArray) -> IntArray:
        """:meth:`lane_of` of every offset of ``d`` (n,) [m]: lane indices (n,), -1 off the road."""
        return self._lanes.lane_of_many(d)

    def overlap_matrix(self, d: FloatArray, width: FloatArray, margin: float = 0.0) -> BoolArray:
        """(n, n_lanes): bodies of ``width`` (n,) [m] at ``d`` (n,) [m] overlap each lane by more
        than ``margin`` [m]."""
        return self._lanes.overlap_matrix(d, width, margin)

    # ------------------------------------------------------------------ geometry

    @property
    def is_straight(self) -> bool:
        """Whether the reference is an exact straight line (curvature 0 everywhere)."""
        return self.reference.is_straight

    def curvature(self, s: ArrayLike) -> FloatArray:
        """Curvature of the reference at ``s`` (any shape) [m]: same shape [1/m]."""
        return self.reference.curvature(s)

    def lane_exists(self, lane: int, s: float) -> bool:
        """Whether ``lane`` exists at ``s`` [m] (``start <= s <= end`` of its extent)."""
        if not self.is_lane(lane):
            return False
        start, end = self.lane_extents[lane]
        return start <= s <= end

    def lane_boundary_obstacles(
        self, s_min: float, s_max: float, around: Sequence[EgoState | ObjectState] = ()
    ) -> list[ObjectState]:
        """Static virtual obstacles that close every lane where it does not exist in ``[s_min, s_max]``.

        One obstacle per closed stretch, at most two per lane: ``"road:lane<i>:before"`` covers
        ``[s_min, start)`` and ``"road:lane<i>:after"`` covers ``(end, s_max]`` (stable ids, so gap
        identities persist between cycles). Each is a stopped body as wide as the lane, centred
        on it, at most ``MAX_OBJECT_LENGTH`` long (the part next to where the lane exists). Pass
        the sensor window (``ego.s -+ sensor_range``: the planner only sees objects whose centre
        lies in it) and, in ``around``, the ego and the objects: an obstacle is
        trimmed back to end :data:`OBSTACLE_GAP` before any of their bodies that overlaps the
        lane, so the planner's overlap check never refuses the scene.

        Raises:
            PlannerInputError: naming ``s_min``/``s_max`` (not finite, ``s_min >= s_max``) or the
                entry of ``around`` whose ``s``, ``d``, ``length`` or ``width`` is not finite.
        """
        for name, value in (("s_min", s_min), ("s_max", s_max)):
            if not (is_real(value) and math.isfinite(value)):
                raise PlannerInputError(name, f"must be a finite number [m], got {value!r}")
        lo_window, hi_window = float(s_min), float(s_max)
        if not lo_window < hi_window:
            raise PlannerInputError("s_max", f"must be > s_min = {s_min!r}, got {s_max!r}")
        bodies = self._bodies(around)
        w = self.lane_width
        out: list[ObjectState] = []
        for lane, (start, end) in enumerate(self.lane_extents):
            in_lane = (bodies[:, 1] + 0.5 * bodies[:, 3] > lane * w) & (
                bodies[:, 1] - 0.5 * bodies[:, 3] < (lane + 1) * w
            )
            rear, front = (
                bodies[in_lane, 0] - 0.5 * bodies[in_lane, 2],
                bodies[in_lane, 0] + 0.5 * bodies[in_lane, 2],
            )
            if start > lo_window:  # closed before the lane starts: [lo_window, hi]
                hi = min(start, hi_window)
                blocking = (rear < hi) & (front > lo_window)
                if blocking.any():
                    hi = min(hi, float(rear[blocking].min()) - OBSTACLE_GAP)
                out.extend(self._obstacle(lane, "before", max(lo_window, hi - MAX_OBJECT_LENGTH), hi))
            if end < hi_window:  # closed after the lane ends: [lo, hi_window]
                lo = max(end, lo_window)
                blocking = (front > lo) & (rear < hi_window)
                if blocking.any():
                    lo = max(lo, float(front[blocking].max()) + OBSTACLE_GAP)
                out.extend(self._obstacle(lane, "after", lo, min(hi_window, lo + MAX_OBJECT_LENGTH)))
        return out

    def _obstacle(self, lane: int, where: str, lo: float, hi: float) -> list[ObjectState]:
        if hi - lo < MIN_OBSTACLE_LENGTH:
            return []
        return [
            ObjectState(
                id=f"road:lane{lane}:{where}",
                s=0.5 * (lo + hi),
                speed=0.0,
                length=hi - lo,
                width=self.lane_width,
                d=self.lane_center(lane),
                lane=lane,
            )
        ]

    def _bodies(self, around: Sequence[EgoState | ObjectState]) -> FloatArray:
        """(n, 4) array of (s, d, length, width) of the bodies of ``around``."""
        if isinstance(around, EgoState | ObjectState) or not isinstance(around, Sequence):
            raise PlannerInputError("around", "must be a sequence of EgoState or ObjectState")
        rows = []
        for k, body in enumerate(around):
            if not isinstance(body, EgoState | ObjectState):
                raise PlannerInputError(f"around[{k}]", f"must be an EgoState or ObjectState, got {body!r}")
            d = body.d
            if d is None and isinstance(body, ObjectState) and body.lane is not None:
                d = (
                    self.lane_center(int(body.lane))
                    if is_int(body.lane) and self.is_lane(int(body.lane))
                    else None
                )
            values = (body.s, d, body.length, body.width)
            for name, value in zip(("s", "d", "length", "width"), values, strict=True):
                if not (is_real(value) and math.isfinite(value)):
                    raise PlannerInputError(f"around[{k}].{name}", f"must be a finite number, got {value!r}")
            rows.append([float(v) for v in values])  # type: ignore[arg-type]
        return np.array(rows, dtype=np.float64).reshape(-1, 4)
