"""Road geometry in the Frenet frame.

``s`` runs along the road [m], ``d`` is the lateral offset from the right road edge [m],
positive to the left. Lanes are numbered from the right: 0 is the rightmost lane
(the paper's "right, middle, left" = 0, 1, 2).

The planner only talks to the :class:`Road` protocol. :class:`StraightRoad` is the ``kappa = 0``
case of the geometric interface that :class:`gapplanner.curved_road.CurvedRoad` implements for
curved roads (``reference``, ``is_straight``, ``curvature``, ``lane_exists``,
``lane_boundary_obstacles``); docs/geometry.md describes the frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from gapplanner._checks import is_int, is_real, plain
from gapplanner.errors import PlannerConfigError

if TYPE_CHECKING:
    from gapplanner.frenet import CartesianTrajectory
    from gapplanner.records import EgoState, ObjectState, Trajectory
    from gapplanner.reference_path import ReferencePath

MAX_LANE_WIDTH = 20.0
"""Plausibility limit of a lane width [m]."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@runtime_checkable
class Road(Protocol):
    """The few questions the planner asks about the road."""

    @property
    def n_lanes(self) -> int:
        """Number of lanes."""
        ...

    @property
    def lane_width(self) -> float:
        """Lane width [m]."""
        ...

    def lane_center(self, lane: int) -> float:
        """Lateral offset d of the centre of ``lane`` [m]."""
        ...

    def lane_of(self, d: float) -> int:
        """Index of the lane whose centre is nearest to ``d``; -1 when off the road."""
        ...

    def lanes_overlapped(self, d: float, width: float, margin: float = 0.0) -> tuple[int, ...]:
        """Lanes that a body of ``width`` [m] centred at ``d`` overlaps by more than ``margin``."""
        ...


@runtime_checkable
class RoadGeometry(Protocol):
    """The geometric questions of a road beyond :class:`Road` (docs/geometry.md):
    :class:`StraightRoad` and :class:`gapplanner.curved_road.CurvedRoad` answer them."""

    @property
    def reference(self) -> ReferencePath:
        """The right edge of lane 0 as a path; ``s`` is its arc length [m]."""
        ...

    @property
    def is_straight(self) -> bool:
        """Whether the reference is a straight line (curvature 0 everywhere)."""
        ...

    def curvature(self, s: FloatArray) -> FloatArray:
        """Curvature of the reference at ``s`` (any shape) [m]: same shape [1/m]."""
        ...

    def lane_exists(self, lane: int, s: float) -> bool:
        """Whether ``lane`` exists at ``s`` [m]."""
        ...

    def lane_boundary_obstacles(
        self, s_min: float, s_max: float, around: Sequence[EgoState | ObjectState] = ()
    ) -> list[ObjectState]:
        """Static virtual obstacles closing the lanes where they do not exist in [s_min, s_max] [m]."""
        ...


class PlaneTrajectoryMixin:
    """:meth:`cartesian` of a road with a ``reference`` path (:class:`StraightRoad`,
    :class:`~gapplanner.curved_road.CurvedRoad`)."""

    __slots__ = ()

    def cartesian(self, trajectory: Trajectory) -> CartesianTrajectory:
        """A planned road-frame ``trajectory`` in the plane: t, x, y, heading, curvature, speed,
        accel, each (N+1,) (:func:`gapplanner.frenet.trajectory_to_cartesian`)."""
        from gapplanner.frenet import trajectory_to_cartesian  # scipy.interpolate only when needed

        return trajectory_to_cartesian(self, trajectory)


@dataclass(frozen=True, slots=True)
class StraightRoad(PlaneTrajectoryMixin):
    """A straight multi-lane road with lanes of equal width."""

    n_lanes: int = 3
    """Number of lanes."""
    lane_width: float = 3.2
    """Lane width [m]."""

    def __post_init__(self) -> None:
        if not is_int(self.n_lanes) or self.n_lanes < 1:
            raise PlannerConfigError("road.n_lanes", f"must be a positive int, got {self.n_lanes!r}")
        if not (is_real(self.lane_width) and 0.0 < self.lane_width <= MAX_LANE_WIDTH):
            raise PlannerConfigError(
                "road.lane_width", f"must be a number in (0, {MAX_LANE_WIDTH:g}] m, got {self.lane_width!r}"
            )
        object.__setattr__(self, "n_lanes", int(self.n_lanes))
        object.__setattr__(self, "lane_width", plain(self.lane_width))  # numpy scalar -> float

    def is_lane(self, lane: int) -> bool:
        """Whether ``lane`` is a lane index of this road."""
        return 0 <= lane < self.n_lanes

    def lane_center(self, lane: int) -> float:
        """Lateral offset of the centre of ``lane`` [m]."""
        return (lane + 0.5) * self.lane_width

    def lane_of(self, d: float) -> int:
        """Index of the lane containing ``d``; -1 when ``d`` lies off the road."""
        if not (0.0 <= d <= self.n_lanes * self.lane_width):
            return -1
        return min(int(d // self.lane_width), self.n_lanes - 1)

    def lanes_overlapped(self, d: float, width: float, margin: float = 0.0) -> tuple[int, ...]:
        """Lanes a body of ``width`` [m] centred at ``d`` overlaps by more than ``margin`` [m]."""
        lo, hi = d - 0.5 * width, d + 0.5 * width
        out = []
        for lane in range(self.n_lanes):
            left_edge, right_edge = lane * self.lane_width, (lane + 1) * self.lane_width
            if min(hi, right_edge) - max(lo, left_edge) > margin:
                out.append(lane)
        return tuple(out)

    def lane_of_many(self, d: FloatArray) -> IntArray:
        """:meth:`lane_of` of every offset of ``d`` (n,) [m]: lane indices (n,), -1 off the road."""
        on_road = (d >= 0.0) & (d <= self.n_lanes * self.lane_width)
        lane = np.minimum(np.floor_divide(np.where(on_road, d, 0.0), self.lane_width), self.n_lanes - 1)
        return np.where(on_road, lane, -1).astype(np.int64)

    def overlap_matrix(self, d: FloatArray, width: FloatArray, margin: float = 0.0) -> BoolArray:
        """:meth:`lanes_overlapped` as a matrix: (n, n_lanes), True where the body of ``width``
        (n,) [m] centred at ``d`` (n,) [m] overlaps the lane by more than ``margin`` [m]."""
        lanes = np.arange(self.n_lanes)
        left_edge, right_edge = lanes * self.lane_width, (lanes + 1) * self.lane_width
        lo, hi = (d - 0.5 * width)[:, None], (d + 0.5 * width)[:, None]
        return np.asarray(np.minimum(hi, right_edge) - np.maximum(lo, left_edge) > margin)

    @property
    def width(self) -> float:
        """Total road width [m]."""
        return self.n_lanes * self.lane_width

    @property
    def is_straight(self) -> bool:
        """Always True: the reference line is straight."""
        return True

    @property
    def reference(self) -> ReferencePath:
        """The right road edge as a path: the unbounded straight line along +x from (0, 0), so
        ``x = s`` and ``y = d``."""
        from gapplanner.reference_path import ReferencePath  # scipy.interpolate only when needed

        return ReferencePath.straight()

    def curvature(self, s: FloatArray) -> FloatArray:
        """Curvature of the reference at ``s`` (any shape) [m]: zeros of that shape [1/m]."""
        return np.zeros(np.shape(s))

    def lane_exists(self, lane: int, s: float) -> bool:
        """Whether ``lane`` exists at ``s`` [m]: every lane runs the whole road."""
        return self.is_lane(lane)

    def lane_boundary_obstacles(
        self, s_min: float, s_max: float, around: Sequence[EgoState | ObjectState] = ()
    ) -> list[ObjectState]:
        """No lane starts or ends on a straight road: always ``[]``."""
        return []


def lane_of_many(road: Road, d: FloatArray) -> IntArray:
    """Lane index of every offset of ``d`` (n,) [m] on ``road``, -1 off the road: shape (n,).

    Vectorised for roads with a ``lane_of_many`` method (:class:`StraightRoad`), else one
    :meth:`Road.lane_of` call per entry.
    """
    vectorised = getattr(road, "lane_of_many", None)
    if vectorised is not None:
        return np.asarray(vectorised(d), dtype=np.int64)
    return np.array([road.lane_of(float(x)) for x in d], dtype=np.int64)


def overlap_matrix(road: Road, d: FloatArray, width: FloatArray, margin: float = 0.0) -> BoolArray:
    """(n, n_lanes): bodies of ``width`` (n,) [m] centred at ``d`` (n,) [m] overlap each lane by
    more than ``margin`` [m]. Vectorised for roads with an ``overlap_matrix`` method, else one
    :meth:`Road.lanes_overlapped` call per body."""
    vectorised = getattr(road, "overlap_matrix", None)
    if vectorised is not None:
        return np.asarray(vectorised(d, width, margin), dtype=np.bool_)
    out = np.zeros((d.shape[0], road.n_lanes), dtype=np.bool_)
    for i in range(d.shape[0]):
        out[i, list(road.lanes_overlapped(float(d[i]), float(width[i]), margin))] = True
    return out
