"""The :class:`Planner` facade: every gap, its best safe trajectory, or a flagged fallback.

One planning cycle (paper, sections "AQL-MAP Framework" and "Trajectory Planning"):

1. validate the input (:mod:`gapplanner.validation`) and enumerate the gaps
   (:mod:`gapplanner.gaps`);
2. plan the lateral manoeuvres once: keep lane, and a lane change of every configured
   (delay, duration) to each neighbour lane (a delayed one holds the current lane centre
   first); from each profile follows, knot by knot, which lanes the ego's body occupies;
3. build one longitudinal candidate per (gap, manoeuvre): keep lane for the ego's own gap,
   every valid lane change for a neighbour-lane gap (other ego-lane gaps are "blocked"),
   with the safe-distance bounds of its relevant vehicles (the paper's footnote; keep lane
   ignores the own lane's follower, a lane change respects the target lane's follower);
4. decide every candidate exactly and as cheaply as possible: infeasibility pre-checks, the
   unconstrained minimiser (optimal whenever it satisfies every constraint), the QP solver for
   the rest, branch-and-bound over the candidates of a gap (a candidate whose unconstrained
   cost already exceeds the gap's best is skipped), an independent check of every bound and
   safe distance, and the ttc/thw checks;
5. a gap is reachable iff one of its candidates passes; its cheapest passing candidate is
   its best trajectory.

All constant data (CasADi-exported matrices, bound vectors, the solver set-up) is made in
``Planner.__init__``; a cycle only does numpy arithmetic and the solver calls it needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from gapplanner._checks import is_real
from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.fallback import unchecked_braking_trajectory
from gapplanner.gaps import current_gap_id, enumerate_gaps, own_and_chosen_gap
from gapplanner.prediction import planning_grid, predict_constant_velocity
from gapplanner.qp import (
    LateralQP,
    LongitudinalQP,
    build_lateral_qp,
    build_longitudinal_qp,
    lane_change_end_knot,
    lateral_infeasible,
)
from gapplanner.records import (
    CostTerms,
    EgoState,
    FloatArray,
    Gap,
    GapId,
    GapPlan,
    ObjectState,
    PlanResult,
    Trajectory,
    check_gap_id,
)
from gapplanner.road import Road, StraightRoad
from gapplanner.safety import body_conflicts, unchecked_ttc_thw
from gapplanner.solvers import QPSolution, QPSolver, SolverFactory, solver_factory
from gapplanner.validation import Scene, check_trajectory, validate_inputs

IntArray = NDArray[np.int64]
_T = TypeVar("_T")
BoolArray = NDArray[np.bool_]

_ROW_MARGIN = 1e-6
"""The ttc rows are tightened by this [m] so rounding never tips a solution below min_ttc."""

SHORTCUT_TOLERANCE = 1e-9
"""An unconstrained minimiser counts as the constrained optimum if no row is violated by more."""

# Verdict codes of a candidate; a gap reports the largest code among its candidates.
_OK, _LATERAL, _INFEASIBLE, _SOLVER, _CONSTRAINT, _THW, _TTC, _COLLISION = range(8)
_REASONS = ("", "lateral", "infeasible", "solver", "constraint", "thw", "ttc", "collision")
_INFEASIBLE_STATUS = frozenset({"infeasible", "primal infeasible"})


def _rowwise(X: FloatArray, M: FloatArray) -> FloatArray:
    """``X @ M`` for ``X`` (P, K) and ``M`` (K, Q): (P, Q), one BLAS call per row.

    A batched BLAS product rounds a row differently depending on the other rows of the batch;
    row by row, a candidate's numbers do not depend on which other candidates share its cycle,
    so :meth:`Planner.plan_gap` (one gap) reproduces :meth:`Planner.plan` bit for bit.
    """
    X = np.ascontiguousarray(X)
    return np.matmul(X[:, None, :], M)[:, 0]


@dataclass(frozen=True, slots=True, eq=False)
class LateralProfile:
    """One lateral manoeuvre of a cycle (keep lane or a lane change of one duration)."""

    target_lane: int
    duration: float | None
    """Lane-change duration [s]; ``None`` for keep lane."""
    delay: float | None
    """Start delay of the lane change [s] (the ego holds its lane centre until then);
    ``None`` for keep lane."""
    ok: bool
    """The profile exists and satisfies the lateral limits."""
    d: FloatArray
    """Lateral offset, (N+1,) [m]."""
    lat_speed: FloatArray
    """(N+1,) [m/s]."""
    lat_accel: FloatArray
    """(N+1,) [m/s^2]."""
    lat_jerk: FloatArray
    """(N,) [m/s^3]."""
    cost_jerk: float
    """Weighted lateral jerk term."""
    cost_lane: float
    """Weighted lane-centre term."""
    occupies: BoolArray
    """(n_lanes, N+1): the ego body overlaps lane j at knot k by more than the margin."""
    n_solves: int
    """QPs this profile handed to the solver this cycle (0 when the closed form was optimal; a
    hold shared by several delayed profiles is counted on the first)."""


@dataclass(frozen=True, slots=True)
class _Pair:
    """One lane-change timing: start after ``delay`` [s] (knot ``k_delay``), take ``duration``."""

    k_delay: int
    delay: float
    k_duration: int
    duration: float


@dataclass(frozen=True, slots=True, eq=False)
class _LatLayout:
    """The constant structure of one set of lateral profiles (``P`` profiles, ``N`` knots);
    see :meth:`Planner._lat_layout`. Arrays are read-only."""

    keys: tuple[int | None, ...]
    """Manoeuvre of each row solved from the measured state."""
    targets: FloatArray
    """Target offset of each of those rows [m]."""
    src: IntArray
    """(P,) the solved row each profile starts from."""
    take: BoolArray
    """(P, N) the jerk of knot k comes from that row (else from ``template``)."""
    template: FloatArray
    """(P, N) the lane changes from rest after the delay knot [m/s^3], zeros elsewhere."""
    rest_ok: BoolArray
    """(P,) the lane change from rest exists (True where there is none)."""
    count: BoolArray
    """(P,) the profile counts its row's solver calls (a shared hold counts once)."""
    tgt: FloatArray
    """(P,) target lane centre [m]."""
    end_knot: IntArray
    """(P,) knot at which the manoeuvre ends (N+1 for keep lane)."""
    after_end: BoolArray
    """(P, N+1) knot k is at or after the end knot."""
    lanes_of: tuple[int, ...]
    durations: tuple[float | None, ...]
    delays: tuple[float | None, ...]


@dataclass(frozen=True, slots=True, eq=False)
class _KeepLane:
    """The keep-lane profile of one lateral state, as :meth:`Planner._lateral_profiles` returns it
    (one profile: occupancy (1, n_lanes, N+1), validity (1,), lateral cost (1,))."""

    profile: LateralProfile
    occ: BoolArray
    ok: BoolArray
    cost: FloatArray


def _filled(n: int, value: float) -> FloatArray:
    """``np.full(n, value)`` (n,) at less call overhead."""
    out = np.empty(n)
    out.fill(value)
    return out


def _filled_int(n: int, value: int) -> IntArray:
    """``np.full(n, value, dtype=np.int64)`` (n,) at less call overhead."""
    out = np.empty(n, dtype=np.int64)
    out.fill(value)
    return out


def _is_zero(x: float) -> bool:
    """``x`` is +0.0 (not -0.0, whose products could carry a different sign of zero)."""
    return x == 0.0 and math.copysign(1.0, x) > 0.0


@dataclass(frozen=True, slots=True, eq=False)
class LongitudinalProblems:
    """The longitudinal candidates of one cycle as arrays (``C`` candidates, knots 1..N).

    Exposed for benchmarks and cross-checks (:meth:`Planner.longitudinal_problems`).
    """

    x0: FloatArray
    """Ego (s, v, a), (3,)."""
    v_des: float
    s_target: FloatArray
    """(C,) [m]."""
    lead_upper: FloatArray
    """Upper bound of s_k + h v_k, (C, N) [m] (+inf where no leader is relevant)."""
    follow_lower: FloatArray
    """Lower bound of s_k, (C, N) [m] (-inf where no follower is relevant)."""
    ttc_upper: FloatArray
    """Upper bound of s_k + T v_k from the relevant leaders' ttc, (C, N) [m]."""
    ttc_lower: FloatArray
    """Lower bound of s_k + T v_k from the relevant followers' ttc, (C, N) [m]."""
    gap_index: IntArray
    """(C,) index into the cycle's gaps."""
    profile_index: IntArray
    """(C,) index into the cycle's lateral profiles."""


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
        self._lat: LateralQP = build_lateral_qp(cfg)
        self._lon_solver: QPSolver = factory(self._lon.H, self._lon.A)
        self._lat_solvers: dict[int | None, QPSolver] = {
            k: factory(red.H, red.A) for k, red in self._lat.reduced.items() if red.H.size
        }
        n = cfg.n_steps
        self._n = n
        self._t = planning_grid(cfg.horizon, cfg.dt)
        self._t1 = self._t[1:]
        m = self._lon.maps
        # Rows of the knots 1..N, transposed for (C, N) = (C, N_u) @ (N_u, N) products.
        # Stacked [s | v | a] maps: (N_u, 3N) and (3, 3N), one product per batch of candidates.
        self._M_T = np.ascontiguousarray(np.concatenate([m.Mp[1:], m.Mv[1:], m.Ma[1:]]).T)
        self._F_T = np.ascontiguousarray(np.concatenate([m.Fp[1:], m.Fv[1:], m.Fa[1:]]).T)
        self._lon_lower = np.concatenate([np.full(n, -cfg.max_decel), np.zeros(n), np.full(3 * n, -np.inf)])
        self._lon_upper = np.concatenate(
            [np.full(n, cfg.max_accel), np.full(n, cfg.max_speed), np.full(3 * n, np.inf)]
        )
        # Lane changes: unique (delay knot, duration knot) pairs that fit into the horizon
        # (several values may round to the same knot; the first configured one is reported).
        durations: dict[int, float] = {}
        for T in cfg.lane_change_durations:
            durations.setdefault(lane_change_end_knot(T, cfg.dt), T)
        delays: dict[int, float] = {}
        for D in cfg.lane_change_delays:
            delays.setdefault(lane_change_end_knot(D, cfg.dt), D)
        self._pairs: tuple[_Pair, ...] = tuple(
            _Pair(k_d, D, k_t, T)
            for k_d, D in sorted(delays.items())
            for k_t, T in sorted(durations.items())
            if k_d + k_t <= n
        )
        self._holds: tuple[int, ...] = tuple(sorted({p.k_delay for p in self._pairs if p.k_delay > 0}))
        # Reachable-set relaxation for the exact pre-check: a(t) between the knot bounds.
        self._half_t2 = 0.5 * self._t1**2
        lm = self._lat.maps
        self._lat_Ma_T = np.ascontiguousarray(lm.Ma.T)
        self._lat_M_T = np.ascontiguousarray(np.concatenate([lm.Mp, lm.Mv, lm.Ma]).T)  # (N, 3(N+1))
        self._lat_F_T = np.ascontiguousarray(np.concatenate([lm.Fp, lm.Fv, lm.Fa]).T)  # (3, 3(N+1))
        # Closed-form minimisers of every manoeuvre key (None = keep lane, k = ends at knot k),
        # stacked (K, N, 4); keys without a closed form (fewer than 3 intervals) get zeros and
        # are invalid.
        keys: list[int | None] = [None, *sorted({p.k_duration for p in self._pairs} | set(self._holds))]
        self._key_row: dict[int | None, int] = {k: r for r, k in enumerate(keys)}
        self._lat_X = np.stack(
            [self._lat.x_keep if k is None else self._lat.x_change.get(k, np.zeros((n, 4))) for k in keys]
        )
        self._lat_X_keep = np.ascontiguousarray(self._lat_X[[self._key_row[None]]])  # (1, N, 4)
        # The key batches of _lateral_profiles for 0, 1 and 2 neighbour lanes (read-only).
        self._lat_batches: dict[tuple[int | None, ...], tuple[FloatArray, BoolArray]] = {}
        for n_side in (0, 1, 2):
            direct = [p.k_duration for p in self._pairs if p.k_delay == 0] * n_side
            batch_keys = (None, *direct, *(self._holds if n_side else ()))
            X_b, valid_b = self._gather_lat_batch(batch_keys)
            X_b.setflags(write=False)
            valid_b.setflags(write=False)
            self._lat_batches[batch_keys] = (X_b, valid_b)
        centres = np.array([self.road.lane_center(j) for j in range(self.road.n_lanes)])
        self._lane_left = centres - 0.5 * self.road.lane_width
        self._lane_right = centres + 0.5 * self.road.lane_width
        self._lane_left_b = self._lane_left[None, :, None]  # (1, n_lanes, 1)
        self._lane_right_b = self._lane_right[None, :, None]
        # The lane-change part of a delayed manoeuvre starts at rest on the current lane centre,
        # so it depends only on (current lane, target lane, duration): solved once here.
        self._from_rest: dict[tuple[int, int, int], tuple[FloatArray, bool]] = {}
        if self._holds:
            rest_keys = [
                (j, j + side, p.k_duration)
                for j in range(self.road.n_lanes)
                for side in (-1, 1)
                if 0 <= j + side < self.road.n_lanes
                for p in self._pairs
                if p.k_delay > 0
            ]
            rest_keys = list(dict.fromkeys(rest_keys))
            x_rest = np.zeros((len(rest_keys), 3))
            x_rest[:, 0] = [centres[j] for j, _, _ in rest_keys]
            u_rest, _, ok_rest = self._lateral_jerks(
                x_rest, centres[[lane for _, lane, _ in rest_keys]], [k for _, _, k in rest_keys]
            )
            for i, key in enumerate(rest_keys):
                self._from_rest[key] = (u_rest[i], bool(ok_rest[i]))
        # The profile layouts of every ego lane with each set of neighbour lanes.
        self._lat_layouts: dict[tuple[int, tuple[int, ...]], _LatLayout] = {}
        for j in range(self.road.n_lanes):
            side = [lane for lane in (j - 1, j + 1) if 0 <= lane < self.road.n_lanes]
            for subset in ((), *((lane,) for lane in side), tuple(side)):
                self._lat_layouts.setdefault((j, subset), self._lat_layout(j, subset))
        # Keep lane at rest on a lane centre (lateral state zero, the common case while
        # following the own gap): the profile depends only on (lane, ego width), so it is
        # planned once here for the default ego width, by the same code as any other cycle.
        self._rest_width: float = EgoState(s=0.0, d=0.0, speed=0.0).width
        self._keep_at_rest: tuple[_KeepLane, ...] = tuple(
            self._keep_lane_profile(np.array([centres[j], 0.0, 0.0]), j, float(self._rest_width))
            for j in range(self.road.n_lanes)
        )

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
        (:meth:`_obstacles`, :func:`gapplanner.safety.body_conflicts`) applied to a given path.

        For a trajectory still being followed after its gap could not be replanned (e.g. a
        vehicle cut in and split the gap): an empty result means it stays clear of the current
        objects. Only its knots from ``elapsed`` on are checked.

        Raises:
            PlannerInputError: bad input, naming the field: the ego and objects as in
                :meth:`plan`, ``"trajectory.<array>"`` for a trajectory that is not finite or
                whose arrays disagree in length (:func:`~gapplanner.validation.check_trajectory`),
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
        obs = self._obstacles(scene, t)
        path_s, path_d = trajectory.s[keep][None], trajectory.d[keep][None]
        hit = self._collides(scene, obs, path_s, path_d, per_object=True)[0]
        return tuple(scene.ids[int(i)] for i in obs.index[hit])

    def longitudinal_problems(
        self, ego: EgoState, objects: Sequence[ObjectState]
    ) -> tuple[LongitudinalProblems, tuple[LateralProfile, ...], tuple[Gap, ...]]:
        """The candidate problems one ``plan()`` cycle would decide (for benchmarks/checks)."""
        scene = validate_inputs(ego, objects, self.road, self.config.lane_occupancy_margin)
        gaps = enumerate_gaps(scene, self.road, self.config, None)
        cycle = self._build(scene, gaps, self._own_gap(scene, gaps))
        return cycle.problems, cycle.profiles, gaps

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
        own = self._own_gap(scene, gaps)
        fallback = unchecked_braking_trajectory(scene.ego, cfg, road=self.road)
        if not gaps:
            return PlanResult(ego_lane=scene.ego_lane, gaps=(), fallback=fallback)
        cycle = self._build(scene, gaps, own)
        plans, n_solves, stats = self._decide(cycle)
        return PlanResult(
            ego_lane=scene.ego_lane,
            gaps=plans,
            fallback=fallback,
            n_qp_solves=n_solves,
            n_candidates=int(cycle.problems.s_target.shape[0]),
            stats=stats,
        )

    def _plan_one(self, ego: EgoState, objects: Sequence[ObjectState], gap_id: GapId) -> GapPlan | None:
        """:meth:`plan_gap`: the work of one gap only, with the numbers of a full cycle.

        Validation is the same; of the gaps only two records are built, the ego's own gap (whose
        leader constrains every lane change while the ego is still in its lane) and the chosen
        one (:func:`~gapplanner.gaps.own_and_chosen_gap`); lateral profiles are planned for that
        gap's lane only (the own gap: keep lane alone, :meth:`_build_keep`) and candidates built
        for that gap only; no fallback, no statistics. Every per-candidate number is computed row
        by row
        (:func:`_rowwise`, element-wise operations, per-row reductions), and the branch and bound
        runs per gap, so the result equals ``plan(ego, objects, gap_id).plan_for(gap_id)``.
        """
        cfg = self.config
        scene = validate_inputs(ego, objects, self.road, cfg.lane_occupancy_margin)
        own, chosen = own_and_chosen_gap(scene, self.road, cfg, gap_id)
        if chosen is None:
            return None
        gaps = (chosen,)
        keep = own is not None and chosen.id == own.id  # the ego's own gap: keep lane alone
        cycle = self._build_keep(scene, chosen) if keep else self._build(scene, gaps, own)
        one = self._decide_one(cycle) if keep else None
        if one is not None:
            return one
        plans, _, _ = self._decide(cycle, with_stats=False)
        return plans[0]

    # ---- step 2: lateral profiles

    def _lat_batch(self, keys: tuple[int | None, ...]) -> tuple[FloatArray, BoolArray]:
        """The closed-form maps (P, N, 4) and the existence (P,) of manoeuvres ``keys``; the
        batches a cycle uses (keep lane, then the lane changes of 0, 1 or 2 lanes) come from
        ``__init__``, others are gathered."""
        batch = self._lat_batches.get(keys)
        if batch is None:
            batch = self._gather_lat_batch(keys)
        return batch

    def _gather_lat_batch(self, keys: tuple[int | None, ...]) -> tuple[FloatArray, BoolArray]:
        """:meth:`_lat_batch` by gathering the rows of ``self._lat_X``."""
        X = self._lat_X[[self._key_row[k] for k in keys]]  # (P, N, 4)
        valid = np.array([k is None or k in self._lat.x_change for k in keys], dtype=np.bool_)
        return X, valid

    def _lateral_jerks(
        self, x0: FloatArray, targets: FloatArray, keys: Sequence[int | None]
    ) -> tuple[FloatArray, IntArray, BoolArray]:
        """Optimal lateral jerks of manoeuvres ``keys`` (None = keep lane, k = ends at knot k).

        Args:
            x0: initial lateral states (d, d', d''), (P, 3) [m, m/s, m/s^2], or one (3,) for all.
            targets: target offsets, (P,) [m].
            keys: manoeuvre of each row.

        Returns:
            Jerks (P, N) [m/s^3], solver calls (P,), and whether each exists (P,).

        The closed-form minimisers come from one batched product; a row that violates the
        lateral acceleration limit is either certified infeasible in closed form
        (:func:`~gapplanner.qp.lateral_infeasible`) or handed to the solver, as the QP reduced
        to the null space of its equalities.
        """
        lat, m = self._lat, self._lat.maps
        n_p = len(keys)
        P = np.empty((n_p, 4))
        P[:, :3] = x0
        P[:, 3] = targets
        X, valid_keys = self._lat_batch(tuple(keys))
        U = np.einsum("pij,pj->pi", X, P)
        a_x0 = (x0 @ m.Fa.T)[None, :] if x0.ndim == 1 else _rowwise(x0, m.Fa.T)
        A_all = a_x0 + _rowwise(U, self._lat_Ma_T)
        n_solves = np.zeros(n_p, dtype=np.int64)
        valid = valid_keys.copy()
        amax = self.config.max_lat_accel
        for i in np.flatnonzero(
            valid & (np.abs(A_all[:, 1:]).max(axis=1) > amax + SHORTCUT_TOLERANCE)
        ).tolist():
            red = lat.reduced[keys[i]]
            x0_i = x0 if x0.ndim == 1 else x0[i]
            if lateral_infeasible(red, x0_i, float(targets[i])):  # exact, no solver needed
                valid[i] = False
                continue
            # Reduced QP in the null space of the manoeuvre's equalities (no linear term).
            a_p = A_all[i, 1 : red.n_rows + 1]
            solver = self._lat_solvers.get(keys[i])
            n_solves[i] = 1
            sol = (
                _safe_solve(solver, np.zeros(red.H.shape[0]), -amax - a_p, amax - a_p)
                if solver is not None
                else None
            )
            if sol is not None and sol.solved and sol.x is not None:
                U[i] = U[i] + red.Z @ sol.x
            else:
                valid[i] = False
        return U, n_solves, valid

    def _lateral_profiles(
        self, ego: EgoState, ego_lane: int, lanes: Sequence[int]
    ) -> tuple[list[LateralProfile], BoolArray, BoolArray, FloatArray]:
        """Keep lane (index 0), then every (delay, duration) lane change to each of ``lanes``.

        Returns the P profiles and, as arrays, their occupancy (P, n_lanes, N+1), validity (P,)
        and lateral cost (P,) (jerk + lane-centre terms).

        Immediate lane changes start from the measured lateral state. A delayed one is the hold
        (the jerk-optimal return to the current-lane centre at rest by the delay knot, under the
        lateral acceleration limit: shared by both neighbour lanes) followed by the lane change
        from rest (precomputed in ``__init__``); the state at the delay knot is fixed, so the two
        parts are solved independently and exactly.
        """
        at_rest = ego.width == self._rest_width and _is_zero(ego.lat_speed) and _is_zero(ego.lat_accel)
        if not lanes and at_rest:
            centre = self.road.lane_center(ego_lane)
            if ego.d == centre and math.copysign(1.0, ego.d) == math.copysign(1.0, centre):
                rest = self._keep_at_rest[ego_lane]
                return [rest.profile], rest.occ, rest.ok, rest.cost
        x0 = np.array([ego.d, ego.lat_speed, ego.lat_accel])
        if not lanes:
            keep = self._keep_lane_closed_form(x0, ego_lane, ego.width)
            if keep is not None:
                return [keep.profile], keep.occ, keep.ok, keep.cost
        return self._plan_lateral(x0, ego_lane, lanes, ego.width)

    def _keep_lane_closed_form(self, x0: FloatArray, ego_lane: int, width: float) -> _KeepLane | None:
        """Keep lane alone from ``x0`` (3,) when its closed-form minimiser is within the lateral
        acceleration limit (``None`` otherwise: :meth:`_plan_lateral` decides).

        The same operations as :meth:`_lateral_jerks` and :meth:`_plan_lateral` on one row, so
        the numbers are those of the general path, without its bookkeeping.
        """
        cfg = self.config
        centre = self.road.lane_center(ego_lane)
        P = np.empty((1, 4))
        P[:, :3] = x0
        P[:, 3] = centre
        U = np.einsum("pij,pj->pi", self._lat_X_keep, P)
        A = (x0 @ self._lat.maps.Fa.T)[None, :] + _rowwise(U, self._lat_Ma_T)
        amax = cfg.max_lat_accel
        if np.abs(A[:, 1:]).max() > amax + SHORTCUT_TOLERANCE:
            return None
        K = self._n + 1
        DDA = (x0 @ self._lat_F_T)[None, :] + _rowwise(U, self._lat_M_T)
        D, DV, DA = DDA[:, :K], DDA[:, K : 2 * K], DDA[:, 2 * K :]
        ok = np.abs(DA[:, 1:]).max(axis=1) <= amax + cfg.feasibility_tolerance
        w = cfg.weights
        c_jerk = w.lat_jerk * np.einsum("ij,ij->i", U, U)
        c_lane = w.lane_center * np.sum((D[:, 1:] - np.array([centre])[:, None]) ** 2, axis=1)
        occ = self._occupancy(D, width)
        ok_0 = bool(ok[0])
        if not ok_0:
            occ[:] = False
        profile = LateralProfile(
            target_lane=ego_lane,
            duration=None,
            delay=None,
            ok=ok_0,
            d=D[0],
            lat_speed=DV[0],
            lat_accel=DA[0],
            lat_jerk=U[0],
            cost_jerk=float(c_jerk[0]),
            cost_lane=float(c_lane[0]),
            occupies=occ[0],
            n_solves=0,
        )
        return _KeepLane(profile, occ, ok, c_jerk + c_lane)

    def _lat_layout(self, ego_lane: int, lanes: tuple[int, ...]) -> _LatLayout:
        """How the profiles of :meth:`_plan_lateral` are put together for an ego on ``ego_lane``
        and lane changes to ``lanes``: keep lane (profile 0), then every (delay, duration) pair
        to each lane. The rows solved from the measured state are keep lane, the immediate lane
        changes and the holds; a delayed profile is its hold up to the delay knot, then the lane
        change from rest (``self._from_rest``), then zeros."""
        road, n = self.road, self._n
        centre = road.lane_center(ego_lane)
        keys: list[int | None] = [None]
        targets = [centre]
        for lane in lanes:
            for pair in self._pairs:
                if pair.k_delay == 0:
                    keys.append(pair.k_duration)
                    targets.append(road.lane_center(lane))
        n_direct = len(keys)
        holds = self._holds if lanes else ()  # keep lane alone needs no hold
        keys.extend(holds)
        targets.extend([centre] * len(holds))
        hold_row = {k: n_direct + i for i, k in enumerate(holds)}
        n_prof = 1 + len(lanes) * len(self._pairs)
        src = np.zeros(n_prof, dtype=np.int64)
        take = np.ones((n_prof, n), dtype=np.bool_)
        template = np.zeros((n_prof, n))
        rest_ok = np.ones(n_prof, dtype=np.bool_)
        count = np.ones(n_prof, dtype=np.bool_)
        tgt = np.empty(n_prof)
        end_knot = _filled_int(n_prof, n + 1)
        tgt[0] = centre
        lanes_of = [ego_lane]
        durations: list[float | None] = [None]
        delays: list[float | None] = [None]
        hold_counted: set[int] = set()
        i, r = 1, 1
        for lane in lanes:
            for pair in self._pairs:
                tgt[i] = road.lane_center(lane)
                end_knot[i] = pair.k_delay + pair.k_duration
                lanes_of.append(lane)
                durations.append(pair.duration)
                delays.append(pair.delay)
                if pair.k_delay == 0:
                    src[i] = r
                    r += 1
                else:
                    h = hold_row[pair.k_delay]
                    u_rest, ok_rest = self._from_rest[(ego_lane, lane, pair.k_duration)]
                    src[i] = h
                    take[i, pair.k_delay :] = False
                    template[i, pair.k_delay : end_knot[i]] = u_rest[: pair.k_duration]
                    rest_ok[i] = ok_rest
                    count[i] = h not in hold_counted  # a hold shared by several profiles counts once
                    hold_counted.add(h)
                i += 1
        after_end = np.arange(n + 1)[None, :] >= end_knot[:, None]
        arrays = (src, take, template, rest_ok, count, tgt, end_knot, after_end)
        for arr in arrays:
            arr.setflags(write=False)
        targets_arr = np.array(targets)
        targets_arr.setflags(write=False)
        return _LatLayout(tuple(keys), targets_arr, *arrays, tuple(lanes_of), tuple(durations), tuple(delays))

    def _keep_lane_profile(self, x0: FloatArray, ego_lane: int, width: float) -> _KeepLane:
        """Keep lane alone from the lateral state ``x0`` (d, d', d'') (3,) [m, m/s, m/s^2]."""
        profiles, occ, ok, cost = self._plan_lateral(x0, ego_lane, (), width)
        return _KeepLane(profiles[0], occ, ok, cost)

    def _plan_lateral(
        self, x0: FloatArray, ego_lane: int, lanes: Sequence[int], width: float
    ) -> tuple[list[LateralProfile], BoolArray, BoolArray, FloatArray]:
        """:meth:`_lateral_profiles` from the lateral state ``x0`` (3,) of an ego ``width`` [m] wide."""
        cfg = self.config
        n = self._n
        lay = self._lat_layouts.get((ego_lane, tuple(lanes)))
        if lay is None:
            lay = self._lat_layout(ego_lane, tuple(lanes))
        U_direct, solves_direct, valid_direct = self._lateral_jerks(x0, lay.targets, lay.keys)
        # Assemble the profiles from the direct rows and the precomputed lane changes from rest.
        U = np.where(lay.take, U_direct[lay.src], lay.template)
        valid = valid_direct[lay.src] & lay.rest_ok
        n_solves = np.where(lay.count, solves_direct[lay.src], 0)
        tgt = lay.tgt
        lanes_of, durations, delays = lay.lanes_of, lay.durations, lay.delays
        n_prof = tgt.shape[0]
        K = n + 1
        DDA = (x0 @ self._lat_F_T)[None, :] + _rowwise(U, self._lat_M_T)
        D, DV, DA = DDA[:, :K], DDA[:, K : 2 * K], DDA[:, 2 * K :]
        tol = cfg.feasibility_tolerance
        ok = valid & (np.abs(DA[:, 1:]).max(axis=1) <= cfg.max_lat_accel + tol)
        if lanes or tol < 0.0:  # keep lane alone has no end knot (end_err would be 0)
            end_err = np.where(lay.after_end, np.abs(D - tgt[:, None]), 0.0)
            ok &= end_err.max(axis=1) <= tol
        w = cfg.weights
        c_jerk = w.lat_jerk * np.einsum("ij,ij->i", U, U)
        c_lane = w.lane_center * np.sum((D[:, 1:] - tgt[:, None]) ** 2, axis=1)
        occ = self._occupancy(D, width)  # (P, n_lanes, N+1)
        occ[~ok] = False
        ok_l, c_jerk_l, c_lane_l, solves_l = ok.tolist(), c_jerk.tolist(), c_lane.tolist(), n_solves.tolist()
        profiles = [
            LateralProfile(
                target_lane=lanes_of[i],
                duration=durations[i],
                delay=delays[i],
                ok=ok_l[i],
                d=D[i],
                lat_speed=DV[i],
                lat_accel=DA[i],
                lat_jerk=U[i],
                cost_jerk=c_jerk_l[i],
                cost_lane=c_lane_l[i],
                occupies=occ[i],
                n_solves=solves_l[i],
            )
            for i in range(n_prof)
        ]
        return profiles, occ, ok, c_jerk + c_lane

    def _occupancy(self, d: FloatArray, width: float) -> BoolArray:
        """(P, n_lanes, K) for offsets ``d`` (P, K): the body [d - w/2, d + w/2] overlaps
        lane j by more than the occupancy margin."""
        lo, hi = d - 0.5 * width, d + 0.5 * width
        overlap = np.minimum(hi[:, None, :], self._lane_right_b) - np.maximum(
            lo[:, None, :], self._lane_left_b
        )
        return np.asarray(overlap > self.config.lane_occupancy_margin)

    def _obstacles(self, scene: Scene, t: FloatArray) -> _Obstacles:
        """The vehicles the collision check covers, predicted at times ``t`` (K,) [s] from now:
        longitudinally at constant velocity, laterally with their ``lat_speed`` for at most
        ``lateral_prediction_horizon`` (clipped to the road).

        Every object is covered except (a) a follower: its centre is behind the ego's and its
        body overlaps the ego's laterally now (its distance is its own responsibility, as in
        :meth:`_build`), (b) one already inside the clearance box now (nothing the ego plans
        can change that; the leader rows deal with a vehicle ahead) and (c) one that cannot come
        near the ego's reachable positions within ``t`` (speed in [0, max_speed], acceleration
        within the limits).
        """
        cfg = self.config
        ego = scene.ego
        if not scene.objects:
            return _Obstacles.none(t.shape[0])
        half_l = 0.5 * (scene.length + ego.length) + cfg.clearance_lon
        half_w = 0.5 * (scene.width + ego.width) + cfg.clearance_lat
        lat_now = np.abs(scene.d - ego.d)
        lon_now = np.abs(scene.s - ego.s)
        follower = (scene.s < ego.s) & (lat_now < 0.5 * (scene.width + ego.width))
        inside = (lon_now < half_l) & (lat_now < half_w)
        pred = predict_constant_velocity(scene.s, scene.speed, t)
        t_lat = np.minimum(t, cfg.lateral_prediction_horizon)
        road_width = self.road.n_lanes * self.road.lane_width
        d_pred = np.clip(scene.d[:, None] + scene.lat_speed[:, None] * t_lat[None, :], 0.0, road_width)
        s_lo = ego.s + np.maximum(ego.speed * t - 0.5 * cfg.max_decel * t * t, 0.0)
        s_hi = ego.s + np.minimum(ego.speed * t + 0.5 * cfg.max_accel * t * t, cfg.max_speed * t)
        reach = half_l[:, None]
        near = ((pred > s_lo[None, :] - reach) & (pred < s_hi[None, :] + reach)).any(axis=1)
        idx = np.flatnonzero(near & ~follower & ~inside)
        return _Obstacles(idx, pred[idx], d_pred[idx], scene.length[idx], scene.width[idx])

    def _collides(
        self, scene: Scene, obs: _Obstacles, s: FloatArray, d: FloatArray, per_object: bool = False
    ) -> BoolArray:
        """Paths with centres ``s``, offsets ``d`` (C, K) that enter an obstacle's box: (C,), or
        (C, m) per obstacle with ``per_object``."""
        cfg = self.config
        hit = body_conflicts(
            s,
            d,
            scene.ego.length,
            scene.ego.width,
            obs.pred,
            obs.d,
            obs.length,
            obs.width,
            cfg.clearance_lon,
            cfg.clearance_lat,
        )
        return hit if per_object else np.asarray(hit.any(axis=1))

    # ---- step 3: candidates

    @staticmethod
    def _own_gap(scene: Scene, gaps: tuple[Gap, ...]) -> Gap | None:
        """The gap on the ego lane that contains the ego's centre."""
        current = current_gap_id(scene, gaps)
        return next((g for g in gaps if g.id == current), None)

    def _build_keep(self, scene: Scene, own: Gap) -> _Cycle:
        """:meth:`_build` of the own gap alone (keep lane, one candidate), without the general
        bookkeeping: its only relevant vehicle is the own gap's leader, so the numbers are those
        rows of :meth:`_build`'s arrays, computed by the same operations."""
        cfg, lon = self.config, self._lon
        ego = scene.ego
        n = self._n
        profiles, _, prof_ok, lat_cost = self._lateral_profiles(ego, scene.ego_lane, ())
        leader = own.leader
        n_obj = 0 if leader is None else 1
        h, d0, L, T_ttc = cfg.time_headway, cfg.min_distance, ego.length, cfg.min_ttc
        pred = np.zeros((n_obj + 1, n))
        speed = np.zeros(n_obj + 1)
        length = np.zeros(n_obj + 1)
        upper = np.full((1, n), np.inf)
        t_upper = np.full((1, n), np.inf)
        if leader is not None:
            used = np.array([scene.ids.index(leader.id)], dtype=np.int64)
            pred[:1] = predict_constant_velocity(scene.s[used], scene.speed[used], self._t1)
            speed[0] = scene.speed[used[0]]
            length[0] = scene.length[used[0]]
            half_len = (0.5 * (length + L))[:1, None]
            upper[:] = pred[:1] - half_len - d0
            t_upper[:] = pred[:1] - half_len + (T_ttc * speed[:1] - _ROW_MARGIN)[:, None]
        lower = np.full((1, n), -np.inf)
        p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
        # Target point: the free-driving end position, clipped below the leader's bound (the own
        # gap has no relevant follower); the same operations as in _build.
        lo_T = lower[:, -1]
        hi_T = upper[:, -1] - h * speed[:1]
        free_T = float(lon.free_end @ p_base)
        g_target = np.minimum(np.maximum(free_T, lo_T), hi_T)
        squeezed = lo_T > hi_T
        g_target[squeezed] = 0.5 * (lo_T[squeezed] + hi_T[squeezed])
        c_gap = np.zeros(1, dtype=np.int64)
        lead_idx = np.zeros(1, dtype=np.int64)  # the leader's row, or the sentinel (row 0 too)
        sentinel = np.full(1, n_obj, dtype=np.int64)
        problems = LongitudinalProblems(
            x0=np.array([ego.s, ego.speed, ego.accel]),
            v_des=cfg.desired_speed,
            s_target=g_target,
            lead_upper=upper,
            follow_lower=lower,
            ttc_upper=t_upper,
            ttc_lower=lower.copy(),
            gap_index=c_gap,
            profile_index=c_gap.copy(),
        )
        return _Cycle(
            scene=scene,
            gaps=(own,),
            profiles=tuple(profiles),
            prof_ok=prof_ok,
            lat_cost=lat_cost,
            problems=problems,
            blocked=np.zeros(1, dtype=np.bool_),
            pred=pred,
            speed=speed,
            length=length,
            cur_idx=lead_idx if n_obj else sentinel,
            lead_idx=lead_idx if n_obj else sentinel,
            fol_idx=sentinel,
            role_idx=lead_idx[None] if n_obj else np.zeros((0, 1), dtype=np.int64),
            role_mask=np.ones((n_obj, 1, n), dtype=np.bool_),
            obstacles=self._obstacles(scene, self._t1),
            prof_d=profiles[0].d[None, 1:],
            open_below=True,
        )

    def _build(self, scene: Scene, gaps: tuple[Gap, ...], own: Gap | None) -> _Cycle:
        """Candidates of ``gaps`` with the bounds of their relevant vehicles.

        Relevant vehicles: keep lane (the own gap ``own``) -> its leader only, at every knot; the
        follower of the ego's own lane is *not* constrained or checked: the ego cannot cure a
        tailgater (it can only brake, which makes it worse), the rear distance is the
        follower's responsibility, and braking stays bounded by ``max_decel`` anyway. Lane
        change -> the current lane's leader while the ego occupies its lane, the target gap's
        leader and follower from the knot it enters the target lane (the ego cuts in ahead of
        that follower, so keeping its safe distance is the ego's duty).
        """
        cfg, lon = self.config, self._lon
        ego = scene.ego
        current = None if own is None else own.id
        ego_lane = scene.ego_lane
        lanes = sorted({g.lane for g in gaps if g.lane != ego_lane})
        profiles, occ_all, prof_ok, lat_cost = self._lateral_profiles(ego, ego_lane, lanes)
        # A lane change without a valid lateral profile gets no candidate (its gap reports
        # "lateral" when no other manoeuvre is left; any other verdict ranks above it anyway).
        lane_profiles: dict[int, list[int]] = {}
        for i, prof in enumerate(profiles[1:], start=1):
            if prof.ok:
                lane_profiles.setdefault(prof.target_lane, []).append(i)

        # Only the vehicles bounding a gap (and the current-lane leader) are ever relevant: they
        # get compact rows 0..m-1 (first come, first served); row m is the "no vehicle" sentinel.
        slot: dict[str, int] = {}

        def row(obj: ObjectState | None) -> int:
            if obj is None:
                return -1
            k = slot.get(obj.id)
            if k is None:
                k = slot[obj.id] = len(slot)
            return k

        # Current-lane leader: the leader of the ego's own gap.
        cur_leader = row(None if own is None else own.leader)
        n_gaps = len(gaps)
        g_lead = np.empty(n_gaps, dtype=np.int64)
        g_fol = np.empty(n_gaps, dtype=np.int64)
        blocked = np.zeros(n_gaps, dtype=np.bool_)
        cand_gap: list[int] = []
        cand_prof: list[int] = []
        for gi, g in enumerate(gaps):
            g_lead[gi] = row(g.leader)
            # Keep lane (the own gap): the follower is not a relevant vehicle (see _build's doc).
            g_fol[gi] = row(None if g.id == current else g.follower)
            if g.lane == ego_lane:
                if g.id == current:
                    cand_gap.append(gi)
                    cand_prof.append(0)
                else:
                    blocked[gi] = True
            else:
                for pi in lane_profiles.get(g.lane, ()):
                    cand_gap.append(gi)
                    cand_prof.append(pi)
        c_gap = np.array(cand_gap, dtype=np.int64)
        c_prof = np.array(cand_prof, dtype=np.int64)
        n_obj = len(slot)
        sentinel = n_obj
        ids = scene.ids
        used = np.array([ids.index(oid) for oid in slot], dtype=np.int64)
        g_lead[g_lead < 0] = sentinel
        g_fol[g_fol < 0] = sentinel
        if cur_leader < 0:
            cur_leader = sentinel

        # Constant-velocity predictions on knots 1..N and the bounds they imply, per relevant
        # vehicle (row n_obj is the sentinel): [leader s+hv, follower s, leader ttc,
        # follower ttc], each (n+1, N). ttc >= T is linear: rows on s_k + T v_k (tightened by a
        # micrometre against rounding).
        h, d0, L, T_ttc = cfg.time_headway, cfg.min_distance, ego.length, cfg.min_ttc
        pred = np.zeros((n_obj + 1, self._n))
        pred[:n_obj] = predict_constant_velocity(scene.s[used], scene.speed[used], self._t1)
        speed = np.zeros(n_obj + 1)
        speed[:n_obj] = scene.speed[used]
        length = np.zeros(n_obj + 1)
        length[:n_obj] = scene.length[used]
        half_len = (0.5 * (length + L))[:, None]
        bounds = np.empty((4, n_obj + 1, self._n))
        bounds[0] = pred - half_len - d0
        bounds[1] = pred + half_len + d0 + h * speed[:, None]
        bounds[2] = pred - half_len + (T_ttc * speed - _ROW_MARGIN)[:, None]
        bounds[3] = pred + half_len + (T_ttc * speed + _ROW_MARGIN)[:, None]
        bounds[0::2, n_obj] = np.inf
        bounds[1::2, n_obj] = -np.inf
        x0 = np.array([ego.s, ego.speed, ego.accel])
        p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
        # Gap target point at T: the free-driving end position clipped into the gap's safe
        # interval [follower bound, leader bound - h * v_leader] at the last knot.
        # (The own gap has no relevant follower, so its rear end is open: -inf.)
        lo_T = bounds[1, g_fol, -1]
        hi_T = bounds[0, g_lead, -1] - h * speed[g_lead]
        free_T = float(lon.free_end @ p_base)
        g_target = np.minimum(np.maximum(free_T, lo_T), hi_T)
        squeezed = lo_T > hi_T  # both finite: the gap is too short at T, aim at its middle
        g_target[squeezed] = 0.5 * (lo_T[squeezed] + hi_T[squeezed])

        n_c = len(cand_gap)
        occ = occ_all[:, :, 1:]  # (P, n_lanes, N)
        keep = (c_prof == 0)[:, None]
        tgt_lane = np.array([gaps[gi].lane for gi in cand_gap], dtype=np.int64)
        mask_tgt = keep | occ[c_prof, tgt_lane] if n_c else np.zeros((0, self._n), np.bool_)
        # The target gap's follower only for a lane change (the ego cuts in ahead of it); the own
        # lane's follower is the follower's responsibility, so keep lane ignores it.
        mask_tfol = ~keep & mask_tgt
        mask_cur = ~keep & occ[c_prof, ego_lane] if n_c else np.zeros((0, self._n), np.bool_)
        cur_idx = _filled_int(n_c, cur_leader)
        lead_idx = g_lead[c_gap]
        fol_idx = g_fol[c_gap]
        inf = np.inf
        lead_b = bounds[0::2, lead_idx]  # (2, C, N): safe distance, ttc
        cur_b = bounds[0::2, cur_idx]
        fol_b = bounds[1::2, fol_idx]
        upper2 = np.minimum(np.where(mask_cur, cur_b, inf), np.where(mask_tgt, lead_b, inf))
        lower2 = np.where(mask_tfol, fol_b, -inf)
        upper, t_upper = upper2[0], upper2[1]
        lower, t_lower = lower2[0], lower2[1]
        problems = LongitudinalProblems(
            x0=x0,
            v_des=cfg.desired_speed,
            s_target=g_target[c_gap],
            lead_upper=upper,
            follow_lower=lower,
            ttc_upper=t_upper,
            ttc_lower=t_lower,
            gap_index=c_gap,
            profile_index=c_prof,
        )
        # The relevant roles (current-lane leader, target leader, target follower) that apply to
        # some candidate at some knot, stacked for the ttc/thw checks: (R, C) and (R, C, N).
        roles = [
            (idx, mask)
            for idx, mask in (
                (cur_idx, mask_cur & (cur_idx != sentinel)[:, None]),
                (lead_idx, mask_tgt & (lead_idx != sentinel)[:, None]),
                (fol_idx, mask_tfol & (fol_idx != sentinel)[:, None]),
            )
            if mask.any()
        ]
        role_idx = np.array([idx for idx, _ in roles], dtype=np.int64).reshape(len(roles), n_c)
        role_mask = np.array([mask for _, mask in roles], dtype=np.bool_).reshape(len(roles), n_c, self._n)
        return _Cycle(
            scene=scene,
            gaps=gaps,
            profiles=tuple(profiles),
            prof_ok=prof_ok,
            lat_cost=lat_cost,
            problems=problems,
            blocked=blocked,
            pred=pred,
            speed=speed,
            length=length,
            cur_idx=cur_idx,
            lead_idx=lead_idx,
            fol_idx=fol_idx,
            role_idx=role_idx,
            role_mask=role_mask,
            obstacles=self._obstacles(scene, self._t1),
            prof_d=np.stack([prof.d[1:] for prof in profiles]),
        )

    # ---- step 4: decide

    def _states(self, U: FloatArray, x0: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(C, N) positions, speeds, accelerations at knots 1..N for jerks ``U`` (C, N)."""
        n = self._n
        sva = (x0 @ self._F_T)[None, :] + _rowwise(U, self._M_T)
        s, v, a = sva[:, :n], sva[:, n : 2 * n], sva[:, 2 * n :]
        return s, v, a

    def _violation(
        self,
        s: FloatArray,
        v: FloatArray,
        a: FloatArray,
        pr: LongitudinalProblems,
        rows: IntArray | slice,
        open_below: bool = False,
    ) -> FloatArray:
        """Largest violation of any row of candidates ``rows``, (C,) [m, m/s, m/s^2].

        Recomputed from the states, independent of what a solver reports. ``open_below``: every
        lower bound (``follow_lower``, ``ttc_lower``) is ``-inf``, so their terms (``-inf``) are
        left out; the maximum is the same.
        """
        cfg = self.config
        viol = np.maximum(a - cfg.max_accel, -cfg.max_decel - a)
        viol = np.maximum(viol, np.maximum(v - cfg.max_speed, -v))
        viol = np.maximum(viol, s + cfg.time_headway * v - pr.lead_upper[rows])
        st = s + cfg.min_ttc * v
        if open_below:
            viol = np.maximum(viol, st - pr.ttc_upper[rows])
        else:
            viol = np.maximum(viol, pr.follow_lower[rows] - s)
            viol = np.maximum(viol, np.maximum(st - pr.ttc_upper[rows], pr.ttc_lower[rows] - st))
        return np.asarray(viol.max(axis=1))

    def _safety(
        self, cyc: _Cycle, rows: IntArray, s: FloatArray, v: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Minimum ttc and thw (C,) of candidates ``rows`` against their relevant vehicles.

        The relevant roles (current-lane leader, target leader, target follower) that apply to
        any candidate of the cycle are stacked on a leading axis and evaluated in one vectorised
        call, each at its knots (a role that never applies would only add ``inf``).
        """
        if cyc.role_idx.shape[0] == 0:
            none = _filled(rows.shape[0], np.inf)
            return none, none.copy()
        ref = cyc.role_idx[:, rows]  # (R, C)
        mask = cyc.role_mask[:, rows]
        ttc, thw = unchecked_ttc_thw(
            s[None],
            v[None],
            cyc.scene.ego.length,
            cyc.pred[ref],
            cyc.speed[ref][..., None],
            cyc.length[ref][..., None],
        )
        return (
            np.where(mask, ttc, np.inf).min(axis=(0, 2)),
            np.where(mask, thw, np.inf).min(axis=(0, 2)),
        )

    def _decide_one(self, cyc: _Cycle) -> GapPlan | None:
        """:meth:`_decide` of a cycle with one gap and one candidate (the own gap's keep lane,
        :meth:`_build_keep`), without the batch bookkeeping: the same checks, solve and
        numbers, in the same order. ``None`` when the candidate's cost bound is not finite
        (the branch and bound's corner cases are left to :meth:`_decide`)."""
        cfg, lon = self.config, self._lon
        pr = cyc.problems
        x0 = pr.x0
        upper = pr.lead_upper
        gap = cyc.gaps[0]
        inf = np.inf
        open_below = cyc.open_below
        if not open_below or pr.s_target.shape[0] != 1:
            return None
        if not bool(cyc.prof_ok[0]):
            return GapPlan(gap, False, None, None, inf, inf, None, "lateral", None)
        a_lo = min(x0[2], -cfg.max_decel)
        s_min = x0[0] + x0[1] * self._t1 + a_lo * self._half_t2
        if bool((upper < s_min[None, :]).any()):
            return GapPlan(gap, False, None, None, inf, inf, None, "infeasible", None)
        p_base = np.array([x0[0], x0[1], x0[2], pr.v_des, 0.0])
        u_base = lon.x_unc @ p_base
        U = u_base[None, :] + pr.s_target[:, None] * lon.x_unc[:, 4][None, :]
        s, v, a = self._states(U, x0)
        viol = self._violation(s, v, a, pr, slice(None), True)
        lon_terms = self._lon_cost(U, v, s, pr.s_target)
        if not float(viol[0]) <= SHORTCUT_TOLERANCE:  # to the solver
            bound = cyc.lat_cost[pr.profile_index] + lon_terms.sum(axis=0)
            if not float(bound[0]) < inf:
                return None
            n = self._n
            off = lon.B @ x0
            lo_r = self._lon_lower - off
            up_r = self._lon_upper - off
            q_base = lon.G @ p_base
            q_tgt = lon.G[:, 4]
            up_r[2 * n : 3 * n] = upper[0] - off[2 * n : 3 * n]
            lo_r[3 * n : 4 * n] = pr.follow_lower[0] - off[3 * n : 4 * n]
            up_r[4 * n :] = pr.ttc_upper[0] - off[4 * n :]
            lo_r[4 * n :] = pr.ttc_lower[0] - off[4 * n :]
            sol = _safe_solve(self._lon_solver, q_base + pr.s_target[0] * q_tgt, lo_r, up_r)
            if not (sol.solved and sol.x is not None):
                reason = "infeasible" if sol.status in _INFEASIBLE_STATUS else "solver"
                return GapPlan(gap, False, None, None, inf, inf, None, reason, None)
            U[0] = sol.x
            s, v, a = self._states(U, x0)
            viol = self._violation(s, v, a, pr, slice(None), True)
            lon_terms = self._lon_cost(U, v, s, pr.s_target)
        rows = np.zeros(1, dtype=np.int64)
        ttc_r, thw_r = self._safety(cyc, rows, s, v)
        cost = cyc.lat_cost[pr.profile_index] + lon_terms.sum(axis=0)
        vio, ttc, thw = float(viol[0]), float(ttc_r[0]), float(thw_r[0])
        if vio > cfg.feasibility_tolerance:
            reason = "constraint"
        elif ttc < cfg.min_ttc:
            reason = "ttc"
        elif thw < cfg.min_thw:
            reason = "thw"
        elif not float(cost[0]) < inf:
            reason = "infeasible"
        elif cyc.obstacles.index.shape[0] and self._collides(cyc.scene, cyc.obstacles, s, cyc.prof_d)[0]:
            reason = "collision"
        else:
            best = rows
            verdict = rows.copy()  # _OK
            return self._records(cyc, best, verdict, lon_terms, ttc_r, thw_r, U, s, v, a)[0]
        return GapPlan(gap, False, None, None, inf, inf, None, reason, None)

    def _decide(
        self, cyc: _Cycle, *, with_stats: bool = True
    ) -> tuple[tuple[GapPlan, ...], int, dict[str, float]]:
        """Verdicts and records of every gap of the cycle, the solver calls and (unless
        ``with_stats`` is false: an empty dict) the cycle's statistics."""
        cfg, lon = self.config, self._lon
        pr = cyc.problems
        C = pr.s_target.shape[0]
        n_gaps = len(cyc.gaps)
        x0 = pr.x0
        lower, upper = pr.follow_lower, pr.lead_upper
        verdict = _filled_int(C, _OK)
        prof_ok, lat_cost = cyc.prof_ok, cyc.lat_cost
        verdict[~prof_ok[pr.profile_index]] = _LATERAL

        # Exact infeasibility pre-checks (relaxations, never reject a feasible candidate):
        # s_k <= s_k + h v_k (v_k >= 0) and a(t) between min(a0,-dmax) and max(a0,amax).
        a_hi = max(x0[2], cfg.max_accel)
        a_lo = min(x0[2], -cfg.max_decel)
        s_min = x0[0] + x0[1] * self._t1 + a_lo * self._half_t2
        open_below = cyc.open_below
        if open_below:  # lower bounds all -inf: only the leader side can be unreachable
            impossible = (upper < s_min[None, :]).any(axis=1)
        else:
            s_max = x0[0] + x0[1] * self._t1 + a_hi * self._half_t2
            impossible = (
                (lower > upper).any(axis=1)
                | (pr.ttc_lower > pr.ttc_upper).any(axis=1)
                | (lower > s_max[None, :]).any(axis=1)
                | (upper < s_min[None, :]).any(axis=1)
            )
        verdict[(verdict == _OK) & impossible] = _INFEASIBLE
        live = verdict == _OK

        # Unconstrained minimisers of all candidates at once: u* = x_unc @ p (rank-1 in s_target).
        p_base = np.array([x0[0], x0[1], x0[2], pr.v_des, 0.0])
        u_base = lon.x_unc @ p_base
        U = u_base[None, :] + pr.s_target[:, None] * lon.x_unc[:, 4][None, :]
        s, v, a = self._states(U, x0)
        viol = self._violation(s, v, a, pr, slice(None), open_below)
        shortcut = live & (viol <= SHORTCUT_TOLERANCE)
        # Weighted (jerk, speed, gap fit) terms (3, C) and violations (C,) of the current U of
        # each candidate: computed once per U (the shortcut rows keep theirs, solved rows are
        # refreshed after their solve) and reused by the checks and the records.
        lon_terms = self._lon_cost(U, v, s, pr.s_target)
        lon_lb = lon_terms.sum(axis=0)
        bound = lat_cost[pr.profile_index] + lon_lb  # exact lower bound of each candidate's cost

        ttc_all = _filled(C, np.inf)
        thw_all = _filled(C, np.inf)
        best = _filled_int(n_gaps, -1)
        best_cost = _filled(n_gaps, np.inf)
        tol = cfg.feasibility_tolerance

        def evaluate(rows: IntArray) -> None:
            if rows.shape[0] == 0:
                return
            vio = viol[rows]
            ttc_r, thw_r = self._safety(cyc, rows, s[rows], v[rows])
            ttc_all[rows] = ttc_r
            thw_all[rows] = thw_r
            cost = lat_cost[pr.profile_index[rows]] + lon_terms[:, rows].sum(axis=0)
            code = np.where(
                vio > tol,
                _CONSTRAINT,
                np.where(ttc_r < cfg.min_ttc, _TTC, np.where(thw_r < cfg.min_thw, _THW, _OK)),
            )
            if cyc.obstacles.index.shape[0]:
                hit = self._collides(cyc.scene, cyc.obstacles, s[rows], cyc.prof_d[pr.profile_index[rows]])
                code = np.where((code == _OK) & hit, _COLLISION, code)
            verdict[rows] = code
            for r, c_ok, cst in zip(rows.tolist(), (code == _OK).tolist(), cost.tolist(), strict=True):
                gi = pr.gap_index[r]
                if c_ok and cst < best_cost[gi]:
                    best_cost[gi] = cst
                    best[gi] = r

        # Remaining live candidates go to the solver, cheapest lower bound first per gap;
        # a candidate whose lower bound is not below its gap's best so far is skipped.
        pending: dict[int, list[int]] = {}
        for r in np.flatnonzero(live & ~shortcut)[
            np.argsort(bound[live & ~shortcut], kind="stable")
        ].tolist():
            pending.setdefault(int(pr.gap_index[r]), []).append(r)
        n_solves = sum(p.n_solves for p in cyc.profiles)
        n_lon_solves = 0
        n_pruned = 0
        if pending:  # the solver's vectors, only when something reaches the solver
            off = lon.B @ x0
            base_lo = self._lon_lower - off
            base_up = self._lon_upper - off
            q_base = lon.G @ p_base
            q_tgt = lon.G[:, 4]
        n = self._n
        # Round 0 is evaluated together with the shortcut candidates; its picks are bounded by
        # the shortcut costs only provisionally (they may still fail ttc/thw), so nothing is
        # discarded before the real best costs are known.
        first_round = True
        provisional = _filled(n_gaps, np.inf)
        sc_rows = np.flatnonzero(shortcut)
        if sc_rows.size:
            np.minimum.at(provisional, pr.gap_index[sc_rows], bound[sc_rows])
        while pending or first_round:
            picks: list[int] = []
            for gi in list(pending):
                queue = pending[gi]
                if first_round:
                    if bound[queue[0]] < provisional[gi]:
                        picks.append(queue.pop(0))
                    if not queue:
                        del pending[gi]
                    continue
                while queue and bound[queue[0]] >= best_cost[gi]:
                    queue.pop(0)
                    n_pruned += 1
                if not queue:
                    del pending[gi]
                    continue
                picks.append(queue.pop(0))
            if not picks and not first_round:
                break
            solved: list[int] = []
            for r in picks:
                lo_r = base_lo.copy()
                up_r = base_up.copy()
                up_r[2 * n : 3 * n] = upper[r] - off[2 * n : 3 * n]
                lo_r[3 * n : 4 * n] = lower[r] - off[3 * n : 4 * n]
                up_r[4 * n :] = pr.ttc_upper[r] - off[4 * n :]
                lo_r[4 * n :] = pr.ttc_lower[r] - off[4 * n :]
                sol = _safe_solve(self._lon_solver, q_base + pr.s_target[r] * q_tgt, lo_r, up_r)
                n_lon_solves += 1
                if sol.solved and sol.x is not None:
                    U[r] = sol.x
                    solved.append(r)
                else:
                    verdict[r] = _INFEASIBLE if sol.status in _INFEASIBLE_STATUS else _SOLVER
            rows = np.array(solved, dtype=np.int64)
            if rows.size:
                U_r = U[rows]
                s_r, v_r, a_r = self._states(U_r, x0)
                s[rows], v[rows], a[rows] = s_r, v_r, a_r
                viol[rows] = self._violation(s_r, v_r, a_r, pr, rows, open_below)
                lon_terms[:, rows] = self._lon_cost(U_r, v_r, s_r, pr.s_target[rows])
            if first_round:
                rows = np.concatenate([sc_rows, rows])
                first_round = False
            evaluate(rows)

        plans = self._records(cyc, best, verdict, lon_terms, ttc_all, thw_all, U, s, v, a)
        if not with_stats:
            return plans, n_solves + n_lon_solves, {}
        stats = {
            "n_gaps": float(n_gaps),
            "n_candidates": float(C),
            "n_prechecked_infeasible": float(np.count_nonzero(impossible & (verdict != _LATERAL))),
            "n_shortcut": float(np.count_nonzero(shortcut)),
            "n_lon_solves": float(n_lon_solves),
            "n_lat_solves": float(n_solves),
            "n_pruned": float(n_pruned),
        }
        return plans, n_solves + n_lon_solves, stats

    def _lon_cost(self, U: FloatArray, v: FloatArray, s: FloatArray, s_target: FloatArray) -> FloatArray:
        """Weighted (jerk, speed, gap fit) terms, (3, C)."""
        w = self.config.weights
        out = np.empty((3, U.shape[0]))
        out[0] = w.lon_jerk * np.einsum("ij,ij->i", U, U)
        dv = v - self.config.desired_speed
        out[1] = w.speed * np.einsum("ij,ij->i", dv, dv)
        ds = s[:, -1] - s_target
        out[2] = w.gap_fit * (ds * ds)
        return out

    # ---- step 5: records

    def _records(
        self,
        cyc: _Cycle,
        best: IntArray,
        verdict: IntArray,
        lon_terms: FloatArray,
        ttc_all: FloatArray,
        thw_all: FloatArray,
        U: FloatArray,
        s: FloatArray,
        v: FloatArray,
        a: FloatArray,
    ) -> tuple[GapPlan, ...]:
        pr = cyc.problems
        x0 = pr.x0
        n_gaps = len(cyc.gaps)
        if n_gaps == 1:  # plan_gap: every candidate belongs to the one gap
            gap_reason = np.array([int(verdict.max()) if verdict.size else 0], dtype=np.int64)
        else:
            gap_reason = np.zeros(n_gaps, dtype=np.int64)
            np.maximum.at(gap_reason, pr.gap_index, verdict)
        has = np.zeros(n_gaps, dtype=np.bool_)
        has[pr.gap_index] = True
        has_candidate = has.tolist()
        plans: list[GapPlan] = []
        t = self._t
        n1 = self._n + 1
        inf = np.inf
        for gap, r, blocked, has_cand, code in zip(
            cyc.gaps, best.tolist(), cyc.blocked.tolist(), has_candidate, gap_reason.tolist(), strict=True
        ):
            if r < 0:
                if blocked:
                    reason = "blocked"
                elif not has_cand:
                    reason = "lateral"
                else:
                    reason = _REASONS[code] or "infeasible"
                plans.append(GapPlan(gap, False, None, None, inf, inf, None, reason, None))
                continue
            prof = cyc.profiles[int(pr.profile_index[r])]
            sva = np.empty((3, n1))  # (s, speed, accel) at knots 0..N, one buffer
            sva[:, 0] = x0
            sva[0, 1:] = s[r]
            sva[1, 1:] = v[r]
            sva[2, 1:] = a[r]
            traj = Trajectory(
                t=t,
                s=sva[0],
                d=prof.d,
                speed=sva[1],
                accel=sva[2],
                jerk=U[r].copy(),
                lat_speed=prof.lat_speed,
                lat_accel=prof.lat_accel,
                lat_jerk=prof.lat_jerk,
            )
            cost = CostTerms(
                lon_jerk=float(lon_terms[0, r]),
                lat_jerk=prof.cost_jerk,
                speed=float(lon_terms[1, r]),
                lane_center=prof.cost_lane,
                gap_fit=float(lon_terms[2, r]),
            )
            plans.append(
                GapPlan(
                    gap=gap,
                    reachable=True,
                    trajectory=traj,
                    cost=cost,
                    min_ttc=float(ttc_all[r]),
                    min_thw=float(thw_all[r]),
                    lane_change_duration=prof.duration,
                    lane_change_delay=prof.delay,
                )
            )
        return tuple(plans)


@dataclass(frozen=True, slots=True, eq=False)
class _Obstacles:
    """The vehicles of one collision check (see :meth:`Planner._obstacles`)."""

    index: IntArray
    """(m,) their rows in the scene."""
    pred: FloatArray
    """(m, K) predicted centres at the check's times [m]."""
    d: FloatArray
    """(m, K) predicted lateral offsets [m]."""
    length: FloatArray
    """(m,) [m]."""
    width: FloatArray
    """(m,) [m]."""

    @staticmethod
    def none(k: int) -> _Obstacles:
        """No obstacle, for ``k`` check times."""
        empty = np.zeros(0)
        return _Obstacles(np.zeros(0, dtype=np.int64), np.zeros((0, k)), np.zeros((0, k)), empty, empty)


@dataclass(slots=True, eq=False)
class _Cycle:
    """Everything one cycle derives from its input (internal; not frozen, which makes its
    construction cheaper, but never modified after it)."""

    scene: Scene
    gaps: tuple[Gap, ...]
    profiles: tuple[LateralProfile, ...]
    prof_ok: BoolArray
    """(P,) validity of each profile."""
    lat_cost: FloatArray
    """(P,) lateral cost (jerk + lane-centre terms) of each profile."""
    problems: LongitudinalProblems
    blocked: BoolArray
    pred: FloatArray
    """Predicted centres on knots 1..N of the m relevant vehicles, (m+1, N); the last row is
    the 'no vehicle' sentinel (``cur_idx``/``lead_idx``/``fol_idx`` index these rows)."""
    speed: FloatArray
    """(m+1,)."""
    length: FloatArray
    """(m+1,)."""
    cur_idx: IntArray
    lead_idx: IntArray
    fol_idx: IntArray
    role_idx: IntArray
    """(R, C) row into ``pred`` of each applying relevant role (see :meth:`Planner._safety`)."""
    role_mask: BoolArray
    """(R, C, N) knots at which each role applies to each candidate."""
    obstacles: _Obstacles
    """The vehicles of the collision check, predicted on knots 1..N."""
    prof_d: FloatArray
    """(P, N) lateral offset of each profile on knots 1..N [m]."""
    open_below: bool = False
    """Every ``follow_lower`` and ``ttc_lower`` entry is ``-inf`` (no relevant follower)."""


def _safe_solve(solver: QPSolver, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
    """A solve whose crash counts as a failed solve (a user-supplied solver may raise)."""
    try:
        return solver.solve(q, l, u)
    except Exception as exc:
        return QPSolution(None, f"error: {type(exc).__name__}", False)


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
