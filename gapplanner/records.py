"""Frozen, typed records exchanged with the planner.

Conventions: ``s`` is the longitudinal position of a vehicle's *centre* along the road [m],
``d`` its lateral offset from the right road edge [m] (see :mod:`gapplanner.road`).
Arrays are float64 numpy arrays; shapes are given in the field docs, with
``N = round(horizon / dt)`` planning intervals and ``N + 1`` knots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gapplanner._checks import is_int, is_real
from gapplanner.errors import PlannerInputError

if TYPE_CHECKING:
    from gapplanner.frenet import CartesianTrajectory
    from gapplanner.road import Road

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class EgoState:
    """State of the ego vehicle in the road frame."""

    s: float
    """Longitudinal position of the centre [m]."""
    d: float
    """Lateral offset of the centre from the right road edge [m]."""
    speed: float
    """Longitudinal speed [m/s], >= 0."""
    accel: float = 0.0
    """Longitudinal acceleration [m/s^2]."""
    lat_speed: float = 0.0
    """Lateral speed [m/s], positive to the left."""
    lat_accel: float = 0.0
    """Lateral acceleration [m/s^2]."""
    length: float = 5.0
    """Vehicle length [m]."""
    width: float = 1.8
    """Vehicle width [m]."""


@dataclass(frozen=True, slots=True)
class ObjectState:
    """A surrounding vehicle (ground truth or a confirmed track).

    Give its lateral position ``d`` or, if only that is known, its ``lane``.
    """

    id: str
    """Stable identifier (sensor id or track id)."""
    s: float
    """Longitudinal position of the centre [m]."""
    speed: float
    """Longitudinal speed [m/s], >= 0."""
    length: float = 5.0
    """Vehicle length [m]."""
    width: float = 1.8
    """Vehicle width [m]."""
    d: float | None = None
    """Lateral offset of the centre [m]; ``None`` if only ``lane`` is known."""
    lane: int | None = None
    """Lane index; derived from ``d`` when ``None``."""
    lat_speed: float = 0.0
    """Lateral speed [m/s], positive to the left; the collision check extrapolates ``d`` with
    it for ``PlannerConfig.lateral_prediction_horizon`` (a car cutting in)."""


@dataclass(frozen=True, slots=True)
class GapId:
    """Stable identity of a gap across planning cycles: its lane and the two vehicles bounding it.

    ``leader``/``follower`` are object ids, ``None`` for an open end.
    """

    lane: int
    leader: str | None
    follower: str | None


def check_gap_id(field: str, gap_id: object) -> GapId:
    """``gap_id`` if it is a well-formed :class:`GapId` (int lane, str or ``None`` ends);
    else :class:`PlannerInputError` naming ``field`` (e.g. ``"gap_id.lane"``)."""
    if not isinstance(gap_id, GapId):
        raise PlannerInputError(field, f"must be a GapId, got {type(gap_id).__name__}")
    if not is_int(gap_id.lane):
        raise PlannerInputError(f"{field}.lane", f"must be an int lane index, got {gap_id.lane!r}")
    for end in ("leader", "follower"):
        value = getattr(gap_id, end)
        if value is not None and not isinstance(value, str):
            raise PlannerInputError(f"{field}.{end}", f"must be an object id (str) or None, got {value!r}")
    return gap_id


@dataclass(frozen=True, slots=True)
class GapFeatures:
    """The paper's gap features (section "Action space")."""

    rel_distance: float
    """(gap centre s - ego s) / sensor range [-]."""
    rel_velocity: float
    """(gap speed - ego speed) / desired speed [-]."""
    rel_lane: int
    """Gap lane - ego lane: -1 right, 0 same, +1 left."""
    length: float
    """Free length between the follower's front and the leader's rear / sensor range [-]."""
    association: int
    """0 if this is the gap chosen at the previous decision, 1 otherwise."""

    def as_array(self) -> FloatArray:
        """The features as a (5,) array in the order above."""
        return np.array(
            [
                self.rel_distance,
                self.rel_velocity,
                float(self.rel_lane),
                self.length,
                float(self.association),
            ],
            dtype=np.float64,
        )


GAP_FEATURE_NAMES: tuple[str, ...] = (
    "rel_distance",
    "rel_velocity",
    "rel_lane",
    "length",
    "association",
)
"""Column order of :meth:`GapFeatures.as_array`."""


@dataclass(frozen=True, slots=True)
class Gap:
    """A gap between two consecutive vehicles of one lane (or an open/empty lane stretch)."""

    id: GapId
    lane: int
    """Lane index of the gap."""
    rear_s: float
    """Rear bound: the follower's front bumper, or ego s - sensor range when open [m]."""
    front_s: float
    """Front bound: the leader's rear bumper, or ego s + sensor range when open [m]."""
    speed: float
    """Speed the gap moves with: the leader's speed, the desired speed without a leader [m/s]."""
    leader: ObjectState | None
    follower: ObjectState | None
    features: GapFeatures

    @property
    def length(self) -> float:
        """Free length of the gap [m]."""
        return self.front_s - self.rear_s

    @property
    def center(self) -> float:
        """Longitudinal centre of the gap [m]."""
        return 0.5 * (self.front_s + self.rear_s)


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """A planned trajectory on the planning time grid (``N + 1`` knots, ``N`` intervals)."""

    t: FloatArray
    """Time since the start of the plan, shape (N+1,) [s]."""
    s: FloatArray
    """Longitudinal position of the centre, shape (N+1,) [m]."""
    d: FloatArray
    """Lateral offset of the centre, shape (N+1,) [m]."""
    speed: FloatArray
    """Longitudinal speed, shape (N+1,) [m/s]."""
    accel: FloatArray
    """Longitudinal acceleration, shape (N+1,) [m/s^2]."""
    jerk: FloatArray
    """Longitudinal jerk, piecewise constant on each interval, shape (N,) [m/s^3]."""
    lat_speed: FloatArray
    """Lateral speed, shape (N+1,) [m/s]."""
    lat_accel: FloatArray
    """Lateral acceleration, shape (N+1,) [m/s^2]."""
    lat_jerk: FloatArray
    """Lateral jerk, piecewise constant on each interval, shape (N,) [m/s^3]."""
    is_fallback: bool = False
    """True for the closed-form stay-in-lane braking trajectory used when nothing is reachable."""

    def state_at(self, time: float) -> tuple[float, float, float, float]:
        """(s [m], d [m], speed [m/s], accel [m/s^2]) linearly interpolated at ``time`` [s].

        A ``time`` outside ``[t[0], t[-1]]`` is clamped: it gives the first or last knot's state
        (a controller may ask for a set-point just past the end of a plan it is still following).

        Raises:
            PlannerInputError: ``field="time"`` when ``time`` is not a finite number.
        """
        if not (is_real(time) and math.isfinite(time)):
            raise PlannerInputError("time", f"must be a finite number [s], got {time!r}")
        return (
            float(np.interp(time, self.t, self.s)),
            float(np.interp(time, self.t, self.d)),
            float(np.interp(time, self.t, self.speed)),
            float(np.interp(time, self.t, self.accel)),
        )


@dataclass(frozen=True, slots=True)
class CostTerms:
    """Weighted cost terms of one trajectory (already multiplied by their weights)."""

    lon_jerk: float
    lat_jerk: float
    speed: float
    """Speed tracking toward the desired speed."""
    lane_center: float
    """Distance to the target lane centre."""
    gap_fit: float
    """How far the end point lies from the gap's target point."""

    @property
    def total(self) -> float:
        """Sum of all terms."""
        return self.lon_jerk + self.lat_jerk + self.speed + self.lane_center + self.gap_fit


@dataclass(frozen=True, slots=True)
class GapPlan:
    """The planner's verdict on one gap."""

    gap: Gap
    reachable: bool
    """True iff at least one candidate satisfied every constraint and both safety checks."""
    trajectory: Trajectory | None
    """Cheapest feasible candidate, ``None`` when unreachable."""
    cost: CostTerms | None
    min_ttc: float
    """Minimum time-to-collision of the best trajectory against its relevant vehicles [s] (inf if none)."""
    min_thw: float
    """Minimum time headway of the best trajectory against its relevant vehicles [s] (inf if none)."""
    lane_change_duration: float | None
    """Duration of the lateral manoeuvre of the best trajectory [s]; ``None`` when keeping the lane."""
    reason: str = ""
    """Why the gap is unreachable ("" when reachable), e.g. "infeasible", "ttc", "blocked"."""
    lane_change_delay: float | None = None
    """Start delay of that lane change [s] (the ego holds its lane centre until then; 0.0 =
    immediate); ``None`` when keeping the lane."""


@dataclass(frozen=True, slots=True)
class PlanResult:
    """Everything one planning cycle found."""

    ego_lane: int
    """Lane of the ego at planning time."""
    gaps: tuple[GapPlan, ...]
    """Every gap considered, reachable or not, ordered by (lane, rear_s)."""
    fallback: Trajectory
    """Stay-in-lane braking trajectory, always available."""
    n_qp_solves: int = 0
    """QPs handed to the solver in this cycle (unconstrained shortcuts not counted)."""
    n_candidates: int = 0
    """Manoeuvre candidates evaluated in this cycle."""
    stats: dict[str, float] = field(default_factory=dict)
    """Free-form timing/diagnostic figures."""
    road: Road | None = None
    """The road the plan was made on (for :meth:`cartesian`); ``None`` if not recorded."""

    @property
    def reachable(self) -> tuple[GapPlan, ...]:
        """The reachable gaps: the action proposals."""
        return tuple(g for g in self.gaps if g.reachable)

    @property
    def is_fallback(self) -> bool:
        """True when no gap is reachable."""
        return not any(g.reachable for g in self.gaps)

    def plan_for(self, gap_id: GapId) -> GapPlan | None:
        """The plan of the gap with identity ``gap_id``, ``None`` if it is not in this cycle.

        Raises:
            PlannerInputError: ``gap_id`` is not a well-formed :class:`GapId`.
        """
        check_gap_id("gap_id", gap_id)
        for g in self.gaps:
            if g.gap.id == gap_id:
                return g
        return None

    def trajectory_to(self, gap_id: GapId) -> Trajectory:
        """Best trajectory to ``gap_id``; the fallback when that gap is absent or unreachable.

        Raises:
            PlannerInputError: ``gap_id`` is not a well-formed :class:`GapId`.
        """
        plan = self.plan_for(gap_id)
        if plan is None or plan.trajectory is None:
            return self.fallback
        return plan.trajectory

    def cartesian(self, trajectory: Trajectory) -> CartesianTrajectory:
        """``trajectory`` (one of this result's) in the plane of :attr:`road`: t, x, y, heading,
        curvature, speed, accel, each (N+1,) (see :mod:`gapplanner.frenet`).

        Raises:
            PlannerInputError: ``field="road"`` when no road was recorded or it has no reference
                path, or naming the array of ``trajectory`` that is inconsistent.
        """
        convert = getattr(self.road, "cartesian", None)
        if convert is None:
            raise PlannerInputError("road", "this PlanResult records no road that converts to Cartesian")
        cartesian: CartesianTrajectory = convert(trajectory)
        return cartesian

    def cartesian_to(self, gap_id: GapId) -> CartesianTrajectory:
        """:meth:`cartesian` of :meth:`trajectory_to` ``gap_id`` (the fallback when that gap is
        absent or unreachable).

        Raises:
            PlannerInputError: ``gap_id`` is not a well-formed :class:`GapId`, or as :meth:`cartesian`.
        """
        return self.cartesian(self.trajectory_to(gap_id))


_TRAJECTORY_KNOT_FIELDS = ("t", "s", "d", "speed", "accel", "lat_speed", "lat_accel")
_TRAJECTORY_INTERVAL_FIELDS = ("jerk", "lat_jerk")


def check_trajectory(field: str, trajectory: object) -> Trajectory:
    """``trajectory`` if it is a consistent :class:`Trajectory`: every array 1-D, finite and
    numeric, ``K >= 2`` knots in every knot array, ``K - 1`` entries in ``jerk``/``lat_jerk``,
    ``t`` strictly increasing.

    Raises:
        PlannerInputError: naming the array, e.g. ``"trajectory.s"``.
    """
    if not isinstance(trajectory, Trajectory):
        raise PlannerInputError(field, f"must be a Trajectory, got {type(trajectory).__name__}")
    k = None
    for name in (*_TRAJECTORY_KNOT_FIELDS, *_TRAJECTORY_INTERVAL_FIELDS):
        arr = np.asarray(getattr(trajectory, name))
        where = f"{field}.{name}"
        if arr.dtype.kind not in "iuf":
            raise PlannerInputError(where, f"must be an array of numbers, got dtype {arr.dtype}")
        if k is None:  # t
            if arr.ndim != 1 or arr.shape[0] < 2:
                raise PlannerInputError(where, f"must have shape (K,) with K >= 2 knots, got {arr.shape}")
            k = arr.shape[0]
        want = (k,) if name in _TRAJECTORY_KNOT_FIELDS else (k - 1,)
        if arr.shape != want:
            raise PlannerInputError(where, f"must have shape {want} like t, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise PlannerInputError(where, "must be finite")
    if not (np.diff(trajectory.t) > 0.0).all():
        raise PlannerInputError(f"{field}.t", "must be strictly increasing")
    return trajectory
