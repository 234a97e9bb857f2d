"""Road geometry in the Frenet frame.

``s`` runs along the road [m], ``d`` is the lateral offset from the right road edge [m],
positive to the left. Lanes are numbered from the right: 0 is the rightmost lane
(the paper's "right, middle, left" = 0, 1, 2).

The planner only talks to the :class:`Road` protocol, so a curved reference line can be
added later without touching the planning code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from gapplanner.errors import PlannerConfigError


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


@dataclass(frozen=True, slots=True)
class StraightRoad:
    """A straight multi-lane road with lanes of equal width."""

    n_lanes: int = 3
    """Number of lanes."""
    lane_width: float = 3.2
    """Lane width [m]."""

    def __post_init__(self) -> None:
        if not isinstance(self.n_lanes, int) or self.n_lanes < 1:
            raise PlannerConfigError("road.n_lanes", f"must be a positive int, got {self.n_lanes!r}")
        if not (math.isfinite(self.lane_width) and self.lane_width > 0.0):
            raise PlannerConfigError("road.lane_width", f"must be > 0, got {self.lane_width!r}")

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

    @property
    def width(self) -> float:
        """Total road width [m]."""
        return self.n_lanes * self.lane_width
