"""gapplanner: AQL-MAP's standalone gap planner (no torch, no SUMO).

For the ego vehicle it finds every gap on its lane and the neighbour lanes, plans a
jerk-minimising, safety-checked trajectory to each, and reports which gaps are reachable
(paper, sections "AQL-MAP Framework" and "Trajectory Planning")::

    from gapplanner import EgoState, ObjectState, Planner, PlannerConfig, StraightRoad

    planner = Planner(PlannerConfig(), StraightRoad(n_lanes=3, lane_width=3.2))
    result = planner.plan(ego, objects)
    trajectory = result.trajectory_to(result.reachable[0].gap.id)

The Kalman tracker (``Detection``, ``TrackerConfig``, ``KalmanTracker``, ``Track``) is exported
too, imported on first use: filterpy and scipy.stats take about as long to import as the
planner itself.
"""

from typing import TYPE_CHECKING

from gapplanner.config import CostWeights, PlannerConfig
from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.fallback import braking_trajectory
from gapplanner.gaps import candidate_lanes, current_gap_id, enumerate_gaps
from gapplanner.planner import LateralProfile, LongitudinalProblems, Planner
from gapplanner.prediction import planning_grid, predict_constant_velocity
from gapplanner.records import (
    GAP_FEATURE_NAMES,
    CostTerms,
    EgoState,
    Gap,
    GapFeatures,
    GapId,
    GapPlan,
    ObjectState,
    PlanResult,
    Trajectory,
)
from gapplanner.road import Road, StraightRoad
from gapplanner.safety import ttc_thw
from gapplanner.solvers import QPSolution, QPSolver, available_solvers, make_solver
from gapplanner.validation import Scene, objects_from_arrays, validate_inputs

if TYPE_CHECKING:
    from gapplanner.tracking import Detection, KalmanTracker, Track, TrackerConfig

_TRACKING_NAMES = ("Detection", "KalmanTracker", "Track", "TrackerConfig")


def __getattr__(name: str) -> object:
    """The tracker's public names, imported from :mod:`gapplanner.tracking` on first use."""
    if name in _TRACKING_NAMES:
        from gapplanner import tracking

        return getattr(tracking, name)
    raise AttributeError(f"module 'gapplanner' has no attribute {name!r}")


__all__ = [
    "GAP_FEATURE_NAMES",
    "CostTerms",
    "CostWeights",
    "Detection",
    "EgoState",
    "Gap",
    "GapFeatures",
    "GapId",
    "GapPlan",
    "KalmanTracker",
    "LateralProfile",
    "LongitudinalProblems",
    "ObjectState",
    "PlanResult",
    "Planner",
    "PlannerConfig",
    "PlannerConfigError",
    "PlannerInputError",
    "QPSolution",
    "QPSolver",
    "Road",
    "Scene",
    "StraightRoad",
    "Track",
    "TrackerConfig",
    "Trajectory",
    "available_solvers",
    "braking_trajectory",
    "candidate_lanes",
    "current_gap_id",
    "enumerate_gaps",
    "make_solver",
    "objects_from_arrays",
    "planning_grid",
    "predict_constant_velocity",
    "ttc_thw",
    "validate_inputs",
]
