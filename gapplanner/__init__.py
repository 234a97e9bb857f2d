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
planner itself. So are the curved-road geometry (``ReferencePath``, ``CurvedRoad``,
``CartesianState``, ``CartesianTrajectory``, ``FrenetState``, ``cartesian_to_frenet``,
``frenet_to_cartesian``, ``trajectory_to_cartesian``, ``curvature_feasible``; scipy.interpolate),
see docs/geometry.md.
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
    from gapplanner.curvature import curvature_feasible
    from gapplanner.curved_road import CurvedRoad
    from gapplanner.frenet import (
        CartesianState,
        CartesianTrajectory,
        FrenetState,
        cartesian_to_frenet,
        frenet_to_cartesian,
        trajectory_to_cartesian,
    )
    from gapplanner.reference_path import ReferencePath
    from gapplanner.tracking import Detection, KalmanTracker, Track, TrackerConfig

_TRACKING_NAMES = ("Detection", "KalmanTracker", "Track", "TrackerConfig")
_GEOMETRY_MODULES = {
    "CartesianState": "frenet",
    "CartesianTrajectory": "frenet",
    "FrenetState": "frenet",
    "cartesian_to_frenet": "frenet",
    "frenet_to_cartesian": "frenet",
    "trajectory_to_cartesian": "frenet",
    "curvature_feasible": "curvature",
    "CurvedRoad": "curved_road",
    "ReferencePath": "reference_path",
}
"""Public geometry names and the submodule each is imported from on first use."""


def __getattr__(name: str) -> object:
    """The tracker's and the geometry's public names, imported from their modules on first use."""
    if name in _TRACKING_NAMES:
        from gapplanner import tracking

        return getattr(tracking, name)
    if name in _GEOMETRY_MODULES:
        import importlib

        return getattr(importlib.import_module(f"gapplanner.{_GEOMETRY_MODULES[name]}"), name)
    raise AttributeError(f"module 'gapplanner' has no attribute {name!r}")


__all__ = [
    "GAP_FEATURE_NAMES",
    "CartesianState",
    "CartesianTrajectory",
    "CostTerms",
    "CostWeights",
    "CurvedRoad",
    "Detection",
    "EgoState",
    "FrenetState",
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
    "ReferencePath",
    "Road",
    "Scene",
    "StraightRoad",
    "Track",
    "TrackerConfig",
    "Trajectory",
    "available_solvers",
    "braking_trajectory",
    "candidate_lanes",
    "cartesian_to_frenet",
    "current_gap_id",
    "curvature_feasible",
    "enumerate_gaps",
    "frenet_to_cartesian",
    "make_solver",
    "objects_from_arrays",
    "planning_grid",
    "predict_constant_velocity",
    "trajectory_to_cartesian",
    "ttc_thw",
    "validate_inputs",
]
