"""The :class:`Planner` facade: every gap, its best safe trajectory, or a flagged fallback.

One planning cycle (paper, sections "AQL-MAP Framework" and "Trajectory Planning"), one module
per stage:

1. validate the input (:mod:`gapplanner.validation`) and enumerate the gaps
   (:mod:`gapplanner.gaps`);
2. plan the lateral manoeuvres once (:mod:`gapplanner.lateral`): keep lane, and a lane change
   of every configured (delay, duration) to each neighbour lane; from each profile follows,
   knot by knot, which lanes the ego's body occupies;
3. build one longitudinal candidate per (gap, manoeuvre) with the safe-distance bounds of its
   relevant vehicles (:mod:`gapplanner.candidates`);
4. decide every candidate exactly and as cheaply as possible (:mod:`gapplanner.decision`):
   infeasibility pre-checks, the unconstrained minimiser, the QP solver for the rest, branch
   and bound over the candidates of a gap, and the solver-independent checks of every bound,
   safe distance, ttc/thw and the collision check (:mod:`gapplanner.checks`), on a curved road
   also the lateral-acceleration and steering limits in the plane (:mod:`gapplanner.curvature`);
5. a gap is reachable iff one of its candidates passes; its cheapest passing candidate is its
   best trajectory (the records: :mod:`gapplanner.assembly`).

All constant data (CasADi-exported matrices, bound vectors, the solver set-up) is made in
``Planner.__init__``; a cycle runs the compiled kernels of the stages (``gapplanner._kernels*``,
numba, cached on disk) and the solver calls it needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

from gapplanner._checks import is_real
from gapplanner.candidates import CandidateBuilder, LongitudinalProblems, own_gap
from gapplanner.checks import CandidateChecks, collision_obstacles
from gapplanner.config import PlannerConfig
from gapplanner.decision import CandidateDecider
from gapplanner.errors import PlannerInputError
from gapplanner.fallback import unchecked_braking_trajectory
from gapplanner.gaps import enumerate_gaps, own_and_chosen_gap
from gapplanner.lateral import LateralPlanner, LateralProfile
from gapplanner.qp import LongitudinalQP, build_longitudinal_qp
from gapplanner.records import (
    EgoState,
    Gap,
    GapId,
    GapPlan,
    ObjectState,
    PlanResult,
    Trajectory,
    check_gap_id,
    check_trajectory,
)
from gapplanner.road import Road, StraightRoad
from gapplanner.solvers import SolverFactory, solver_factory
from gapplanner.validation import validate_inputs

__all__ = ["LateralProfile", "LongitudinalProblems", "Planner"]

_T = TypeVar("_T")


class Planner:
    """Gap planner: ``plan()`` every gap, ``plan_gap()`` one chosen gap.

    Args:
        config: all planner parameters.
        road: road geometry (lane numbering and widths).
        solver_factory: builds a :class:`~gapplanner.solvers.QPSolver` from the constant
            ``(H, A)``; default: the back-end named by ``config.solver``.
    """

    def __init__(
        self,
        config: PlannerConfig | None = None,
        road: Road | None = None,
        *,
        solver_factory: SolverFactory | None = None,
    ) -> None:
        self.config = config if config is not None else PlannerConfig()
        self.road = road if road is not None else StraightRoad()
        if not isinstance(self.config, PlannerConfig):
            raise PlannerInputError("config", "must be a PlannerConfig")
        if not isinstance(self.road, Road):
            raise PlannerInputError("road", "must implement the Road protocol")
        cfg = self.config
        factory = solver_factory if solver_factory is not None else _default_factory(cfg.solver)
        self._lon: LongitudinalQP = build_longitudinal_qp(cfg)
        lon_solver = factory(self._lon.H, self._lon.A)
        self._lateral = LateralPlanner(cfg, self.road, factory)
        self._checks = CandidateChecks(cfg, self._lon.maps)
        self._builder = CandidateBuilder(cfg, self.road, self._lon, self._lateral)
        self._decider = CandidateDecider(cfg, self._lon, lon_solver, self.road)

    # ------------------------------------------------------------------ public API

    def plan(
        self,
        ego: EgoState,
        objects: Sequence[ObjectState],
        previous_gap: GapId | None = None,
    ) -> PlanResult:
        """Plan every gap around the ego.

        Args:
            ego: ego state in the road frame.
            objects: surrounding vehicles (ground truth or confirmed tracks).
            previous_gap: the gap chosen at the previous decision (sets the association flag).

        Returns:
            A :class:`PlanResult` with every gap (reachable or not), ordered by (lane, rear_s).

        Raises:
            PlannerInputError: bad input, naming the field.
        """
        if previous_gap is not None:
            check_gap_id("previous_gap", previous_gap)
        return _without_traceback(self._plan, ego, objects, previous_gap)

    def plan_gap(self, ego: EgoState, objects: Sequence[ObjectState], gap_id: GapId) -> GapPlan | None:
        """Replan only the gap ``gap_id`` (to follow a chosen option cheaply).

        Does only that gap's work (see :meth:`_plan_one`); with a stateless solver (DAQP, the
        default) the result equals ``plan(ego, objects, gap_id).plan_for(gap_id)`` bit for bit.

        Returns:
            Its :class:`GapPlan`, or ``None`` when that gap no longer exists (or is not on the
            ego lane or a lane directly beside it).

        Raises:
            PlannerInputError: bad input, naming the field (``"gap_id"``, ``"gap_id.lane"``, ...
                for a ``gap_id`` that is not a well-formed :class:`GapId`).
        """
        check_gap_id("gap_id", gap_id)
        return _without_traceback(self._plan_one, ego, objects, gap_id)

    def conflicts(
        self, ego: EgoState, objects: Sequence[ObjectState], trajectory: Trajectory, elapsed: float = 0.0
    ) -> tuple[str, ...]:
        """Ids of the objects whose clearance box ``trajectory`` (planned ``elapsed`` [s] ago)
        enters under constant-velocity prediction, in input order: the planner's collision check
        (:func:`~gapplanner.checks.collision_obstacles`, :func:`gapplanner.safety.body_conflicts`)
        applied to a given path.

        For a trajectory still being followed after its gap could not be replanned (e.g. a
        vehicle cut in and split the gap): an empty result means it stays clear of the current
        objects. Only its knots from ``elapsed`` on are checked.

        Raises:
            PlannerInputError: bad input, naming the field: the ego and objects as in
                :meth:`plan`, ``"trajectory.<array>"`` for a trajectory that is not finite or
                whose arrays disagree in length (:func:`~gapplanner.records.check_trajectory`),
                ``"elapsed"`` unless it is a number in ``[0, t[-1] - t[0]]``.
        """
        check_trajectory("trajectory", trajectory)
        span = float(trajectory.t[-1] - trajectory.t[0])
        if not (is_real(elapsed) and math.isfinite(elapsed) and 0.0 <= elapsed <= span):
            raise PlannerInputError("elapsed", f"must be a number in [0, {span}] [s], got {elapsed!r}")
        return _without_traceback(self._conflicts, ego, objects, trajectory, float(elapsed))

    def _conflicts(
        self, ego: EgoState, objects: Sequence[ObjectState], trajectory: Trajectory, elapsed: float
    ) -> tuple[str, ...]:
        """:meth:`conflicts` of a checked trajectory and ``elapsed``."""
        scene = validate_inputs(ego, objects, self.road, self.config.lane_occupancy_margin)
        keep = trajectory.t >= trajectory.t[0] + elapsed - 1e-9
        t = trajectory.t[keep] - trajectory.t[keep][0]
        obs = collision_obstacles(scene, t, self.config, self.road)
        path_s, path_d = trajectory.s[keep][None], trajectory.d[keep][None]
        hit = self._checks.collides(scene, obs, path_s, path_d, per_object=True)[0]
        return tuple(scene.ids[int(i)] for i in obs.index[hit])

    def longitudinal_problems(
        self, ego: EgoState, objects: Sequence[ObjectState]
    ) -> tuple[LongitudinalProblems, tuple[LateralProfile, ...], tuple[Gap, ...]]:
        """The candidate problems one ``plan()`` cycle would decide (for benchmarks/checks)."""
        scene = validate_inputs(ego, objects, self.road, self.config.lane_occupancy_margin)
        gaps = enumerate_gaps(scene, self.road, self.config, None)
        cycle = self._builder.build(scene, gaps, own_gap(scene, gaps))
        return cycle.problems, cycle.profiles.records(), gaps

    # ------------------------------------------------------------------ the cycle

    def _plan(
        self,
        ego: EgoState,
        objects: Sequence[ObjectState],
        previous_gap: GapId | None,
    ) -> PlanResult:
        cfg = self.config
        scene = validate_inputs(ego, objects, self.road, cfg.lane_occupancy_margin)
        gaps = enumerate_gaps(scene, self.road, cfg, previous_gap)
        own = own_gap(scene, gaps)
        fallback = unchecked_braking_trajectory(scene.ego, cfg, road=self.road)
        if not gaps:
            return PlanResult(ego_lane=scene.ego_lane, gaps=(), fallback=fallback, road=self.road)
        cycle = self._builder.build(scene, gaps, own)
        plans, n_solves, stats = self._decider.decide(cycle)
        return PlanResult(
            ego_lane=scene.ego_lane,
            gaps=plans,
            fallback=fallback,
            n_qp_solves=n_solves,
            n_candidates=int(cycle.problems.s_target.shape[0]),
            stats=stats,
            road=self.road,
        )

    def _plan_one(self, ego: EgoState, objects: Sequence[ObjectState], gap_id: GapId) -> GapPlan | None:
        """:meth:`plan_gap`: the work of one gap only, with the numbers of a full cycle.

        Validation is the same; of the gaps only two records are built, the ego's own gap (whose
        leader constrains every lane change while the ego is still in its lane) and the chosen
        one (:func:`~gapplanner.gaps.own_and_chosen_gap`); lateral profiles are planned for that
        gap's lane only (the own gap: keep lane alone,
        :meth:`~gapplanner.candidates.CandidateBuilder.build_keep`) and candidates built for that
        gap only; no fallback, no statistics. Every per-candidate and per-profile number is
        computed from its own row alone (the stages' compiled kernels), and the branch and bound
        runs per gap, so the result equals
        ``plan(ego, objects, gap_id).plan_for(gap_id)``.
        """
        cfg = self.config
        scene = validate_inputs(ego, objects, self.road, cfg.lane_occupancy_margin)
        own, chosen = own_and_chosen_gap(scene, self.road, cfg, gap_id)
        if chosen is None:
            return None
        gaps = (chosen,)
        keep = own is not None and chosen.id == own.id  # the ego's own gap: keep lane alone
        cycle = self._builder.build_keep(scene, chosen) if keep else self._builder.build(scene, gaps, own)
        one = self._decider.decide_one(cycle) if keep else None
        if one is not None:
            return one
        plans, _, _ = self._decider.decide(cycle, with_stats=False)
        return plans[0]


def _default_factory(name: str) -> SolverFactory:
    return solver_factory(name)


def _without_traceback(fn: Callable[..., _T], *args: object) -> _T:
    """Call ``fn``; anything but a :class:`PlannerInputError` becomes one, so that no numpy or
    solver traceback escapes the public API."""
    try:
        return fn(*args)
    except PlannerInputError:
        raise
    except Exception as exc:
        raise PlannerInputError(
            "input", f"planning failed on this input ({type(exc).__name__}: {exc})"
        ) from exc
