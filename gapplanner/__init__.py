"""gapplanner: AQL-MAP's standalone gap planner (no torch, no SUMO).

For the ego vehicle it finds every gap on its lane and the neighbour lanes, plans a
jerk-minimising, safety-checked trajectory to each, and reports which gaps are reachable
(paper, sections "AQL-MAP Framework" and "Trajectory Planning")::

    from gapplanner import EgoState, ObjectState, Planner, PlannerConfig, StraightRoad

    planner = Planner(PlannerConfig(), StraightRoad(n_lanes=3, lane_width=3.2))
    result = planner.plan(ego, objects)
    trajectory = result.trajectory_to(result.reachable[0].gap.id)
"""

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

__all__ = [
    "GAP_FEATURE_NAMES",
    "CostTerms",
    "CostWeights",
    "EgoState",
    "Gap",
    "GapFeatures",
    "GapId",
    "GapPlan",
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
