"""Stage 4 of a planning cycle: decide every longitudinal candidate exactly and cheaply.

Infeasibility pre-checks (relaxations that never reject a feasible candidate: the reachable
positions per knot, then :meth:`~gapplanner.checks.CandidateChecks.certified_infeasible`), the
unconstrained minimiser (optimal whenever it satisfies every constraint), the QP solver for
the rest, branch and bound over the candidates of a gap (a candidate whose unconstrained cost
already exceeds the gap's best is skipped), the independent checks of
:mod:`gapplanner.checks`; a gap is reachable iff one of its candidates passes, and its cheapest
passing candidate is its best trajectory.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gapplanner import _kernels as kernels
from gapplanner import _kernels_decide as decide_kernels
from gapplanner._numerics import SHORTCUT_TOLERANCE, BoolArray, IntArray, filled, filled_int, safe_solve
from gapplanner.assembly import gap_plans
from gapplanner.candidates import Cycle
from gapplanner.checks import (
    COLLISION,
    CURVATURE,
    INFEASIBLE,
    OK,
    PRECHECK_MARGIN,
    REASONS,
    SOLVER,
)
from gapplanner.config import PlannerConfig
from gapplanner.lateral import LateralProfiles
from gapplanner.prediction import planning_grid
from gapplanner.qp import LongitudinalQP
from gapplanner.records import FloatArray, GapPlan
from gapplanner.road import Road
from gapplanner.solvers import QPSolution, QPSolver

INFEASIBLE_STATUS = frozenset({"infeasible", "primal infeasible"})
"""Solver statuses that mean the candidate's QP has no solution."""


class _Prepared(NamedTuple):
    """What :func:`kernels.prepare` found for a cycle's ``C`` candidates (``L`` live)."""

    verdict: IntArray
    """(C,) verdict codes (written by the later steps)."""
    rows: IntArray
    """(L,) the live candidates."""
    sva: FloatArray
    """(L, 4N) [jerks | s | v | a] of each live candidate's current jerks."""
    aux: FloatArray
    """(AUX_ROWS, L) cost terms, violation, bound, cost, min ttc/thw (``kernels.AUX_*``)."""
    order: IntArray
    """(L,) the shortcut rows, then the others by lower bound."""
    provisional: FloatArray
    """(G,) smallest lower bound of a shortcut row per gap."""
    n_shortcut: int
    n_prechecked: int
    """Candidates with a valid lateral profile that a pre-check proved infeasible."""


class CandidateDecider:
    """Decides the candidates of a :class:`~gapplanner.candidates.Cycle`.

    The numeric work is done by the compiled kernels of :mod:`gapplanner._kernels` (one call
    for the pre-checks and the unconstrained minimisers, one per QP for its vectors, one per
    round of the branch and bound for the checks); the solver calls and the records stay here.

    Args:
        config: the planner parameters.
        lon: the longitudinal QP.
        solver: its solver (set up once with the constant ``(H, A)``).
        road: the road; on a curved one (``road.is_straight`` false) every candidate that passes
            the other checks must also keep the lateral-acceleration and steering limits in the
            plane (:func:`gapplanner.curvature.curvature_feasible`), else its reason is
            ``"curvature"``. A straight road (or a road without ``is_straight``) skips that check.
    """

    def __init__(
        self,
        config: PlannerConfig,
        lon: LongitudinalQP,
        solver: QPSolver,
        road: Road | None = None,
    ) -> None:
        cfg = self.config = config
        self._road = road
        self._curved = road is not None and not getattr(road, "is_straight", True)
        self._solver = solver
        n = self._n = cfg.n_steps
        self._t = planning_grid(cfg.horizon, cfg.dt)
        """Knot times (N+1,) [s]."""
        self._t1 = np.ascontiguousarray(self._t[1:])
        self._lon_lower = np.concatenate([np.full(n, -cfg.max_decel), np.zeros(n), np.full(3 * n, -np.inf)])
        self._lon_upper = np.concatenate(
            [np.full(n, cfg.max_accel), np.full(n, cfg.max_speed), np.full(3 * n, np.inf)]
        )
        self._x_unc = np.ascontiguousarray(lon.x_unc)
        self._G = np.ascontiguousarray(lon.G)
        self._B = np.ascontiguousarray(lon.B)
        w = cfg.weights
        self._par = kernels.lon_parameters(
            cfg.max_accel,
            cfg.max_decel,
            cfg.max_speed,
            cfg.time_headway,
            cfg.min_ttc,
            cfg.min_thw,
            cfg.desired_speed,
            (w.lon_jerk, w.speed, w.gap_fit),
            cfg.feasibility_tolerance,
            PRECHECK_MARGIN,
            SHORTCUT_TOLERANCE,
            (cfg.clearance_lon, cfg.clearance_lat),
            cfg.dt,
        )

    def _prepare(self, cyc: Cycle) -> _Prepared:
        """The pre-checks and unconstrained minimisers of every candidate (:func:`kernels.prepare`)."""
        pr = cyc.problems
        C = pr.s_target.shape[0]
        ints, sva, aux, order, provisional = kernels.prepare(
            pr.x0,
            pr.s_target,
            pr.lead_upper,
            pr.follow_lower,
            pr.ttc_upper,
            pr.ttc_lower,
            pr.profile_index,
            pr.gap_index,
            len(cyc.gaps),
            cyc.prof_ok,
            cyc.lat_cost,
            cyc.open_below,
            self._t1,
            self._x_unc,
            self._par,
        )
        live = int(ints[3 * C])
        return _Prepared(
            ints[:C],
            ints[2 * C : 2 * C + live],
            sva,
            aux,
            order,
            provisional,
            int(ints[3 * C + 1]),
            int(ints[3 * C + 2]),
        )

    def _solve(self, cyc: Cycle, c: int) -> QPSolution:
        """The QP of candidate ``c`` (:func:`decide_kernels.qp_vectors`, then the solver)."""
        pr = cyc.problems
        n = self._n
        vec = decide_kernels.qp_vectors(
            c,
            pr.x0,
            pr.s_target,
            pr.lead_upper,
            pr.follow_lower,
            pr.ttc_upper,
            pr.ttc_lower,
            self._lon_lower,
            self._lon_upper,
            self._G,
            self._B,
            self._par,
        )
        return safe_solve(self._solver, vec[:n], vec[n : 6 * n], vec[6 * n :])

    def _evaluate(
        self,
        cyc: Cycle,
        prep: _Prepared,
        refresh: IntArray,
        local: IntArray,
        best: IntArray,
        best_cost: FloatArray,
    ) -> None:
        """Refresh rows ``refresh`` after their solve and decide rows ``local``
        (:func:`decide_kernels.evaluate`); on a curved road also the curvature limits, before the
        gap's best is updated."""
        pr = cyc.problems
        roles, obs = cyc.roles, cyc.obstacles
        ego = cyc.scene.ego
        decide_kernels.evaluate(
            refresh,
            local,
            pr.x0,
            prep.sva,
            prep.aux,
            prep.rows,
            pr.profile_index,
            pr.gap_index,
            cyc.lat_cost,
            pr.s_target,
            pr.lead_upper,
            pr.follow_lower,
            pr.ttc_upper,
            pr.ttc_lower,
            cyc.open_below,
            self._par,
            roles.pred,
            roles.speed,
            roles.length,
            roles.index,
            roles.mask,
            obs.pred,
            obs.d,
            obs.length,
            obs.width,
            cyc.prof_d,
            float(ego.length),
            float(ego.width),
            prep.verdict,
            best,
            best_cost,
            not self._curved,
        )
        if not self._curved or local.shape[0] == 0:
            return
        cand = prep.rows.take(local)
        passing = prep.verdict.take(cand) == OK
        if passing.any():
            n = self._n
            sva = prep.sva.take(local[passing], axis=0)
            bent = ~self._curvature_ok(
                pr.x0,
                sva[:, n : 2 * n],
                sva[:, 2 * n : 3 * n],
                sva[:, 3 * n :],
                cyc.profiles,
                pr.profile_index.take(cand[passing]),
            )
            prep.verdict[cand[passing][bent]] = CURVATURE
        cost = prep.aux[kernels.AUX_COST]
        for j, c in zip(local.tolist(), cand.tolist(), strict=True):
            gi = int(pr.gap_index[c])
            if prep.verdict[c] == OK and cost[j] < best_cost[gi]:
                best_cost[gi] = cost[j]
                best[gi] = j

    def decide_one(self, cyc: Cycle) -> GapPlan | None:
        """:meth:`decide` of a cycle with one gap and one candidate (the own gap's keep lane,
        :meth:`~gapplanner.candidates.CandidateBuilder.build_keep`), without the branch and
        bound: the same kernels, solve and numbers, in the same order. ``None`` when the
        candidate's cost bound is not finite (the branch and bound's corner cases are left to
        :meth:`decide`)."""
        pr = cyc.problems
        gap = cyc.gaps[0]
        inf = np.inf
        if not cyc.open_below or pr.s_target.shape[0] != 1:
            return None
        prep = self._prepare(cyc)
        code = int(prep.verdict[0])
        if code != OK:
            return GapPlan(gap, False, None, None, inf, inf, None, REASONS[code], None)
        row = prep.rows  # [0]: the one candidate is live
        refresh = row[:0]
        if prep.n_shortcut == 0:  # to the solver
            if not float(prep.aux[kernels.AUX_BOUND, 0]) < inf:
                return None
            sol = self._solve(cyc, 0)
            if not (sol.solved and sol.x is not None):
                reason = "infeasible" if sol.status in INFEASIBLE_STATUS else "solver"
                return GapPlan(gap, False, None, None, inf, inf, None, reason, None)
            prep.sva[0, : self._n] = sol.x
            refresh = row
        best = filled_int(1, -1)
        best_cost = filled(1, inf)
        self._evaluate(cyc, prep, refresh, row, best, best_cost)
        code = int(prep.verdict[0])
        if code in (OK, COLLISION, CURVATURE) and not float(prep.aux[kernels.AUX_COST, 0]) < inf:
            code = INFEASIBLE  # decided before the collision and curvature checks
        if code != OK:
            return GapPlan(gap, False, None, None, inf, inf, None, REASONS[code], None)
        return gap_plans(cyc, self._t, prep.rows, best, prep.verdict, prep.sva, prep.aux)[0]

    def decide(
        self, cyc: Cycle, *, with_stats: bool = True
    ) -> tuple[tuple[GapPlan, ...], int, dict[str, float]]:
        """Verdicts and records of every gap of the cycle, the solver calls and (unless
        ``with_stats`` is false: an empty dict) the cycle's statistics.

        Exact infeasibility pre-checks (relaxations, never reject a feasible candidate), the
        unconstrained minimisers (:func:`kernels.prepare`); the rest go to the solver, cheapest
        lower bound first per gap, and a candidate whose lower bound is not below its gap's best
        so far is skipped (branch and bound). Round 0 is evaluated together with the shortcut
        candidates; its picks are bounded by the shortcut costs only provisionally (they may
        still fail ttc/thw), so nothing is discarded before the real best costs are known.
        """
        pr = cyc.problems
        C = pr.s_target.shape[0]
        n_gaps = len(cyc.gaps)
        prep = self._prepare(cyc)
        rows, sva, verdict = prep.rows, prep.sva, prep.verdict
        bound = prep.aux[kernels.AUX_BOUND].tolist()
        gap_of = pr.gap_index.take(rows).tolist()
        n_short = prep.n_shortcut
        best = filled_int(n_gaps, -1)
        best_cost = filled(n_gaps, np.inf)
        pending: dict[int, list[int]] = {}
        order = prep.order.tolist()
        for j in order[n_short:]:
            pending.setdefault(gap_of[j], []).append(j)
        provisional = prep.provisional.tolist()
        n_solves = int(np.add.reduce(cyc.profiles.n_solves))
        n_lon_solves = 0
        n_pruned = 0
        n = self._n
        first_round = True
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
            for j in picks:
                r = int(rows[j])
                sol = self._solve(cyc, r)
                n_lon_solves += 1
                if sol.solved and sol.x is not None:
                    sva[j, :n] = sol.x
                    solved.append(j)
                else:
                    verdict[r] = INFEASIBLE if sol.status in INFEASIBLE_STATUS else SOLVER
            refresh = np.array(solved, dtype=np.int64)
            local = np.array(order[:n_short] + solved if first_round else solved, dtype=np.int64)
            first_round = False
            if local.shape[0]:
                self._evaluate(cyc, prep, refresh, local, best, best_cost)

        plans = gap_plans(cyc, self._t, rows, best, verdict, sva, prep.aux)
        if not with_stats:
            return plans, n_solves + n_lon_solves, {}
        stats = {
            "n_gaps": float(n_gaps),
            "n_candidates": float(C),
            "n_prechecked_infeasible": float(prep.n_prechecked),
            "n_shortcut": float(n_short),
            "n_lon_solves": float(n_lon_solves),
            "n_lat_solves": float(n_solves),
            "n_pruned": float(n_pruned),
        }
        return plans, n_solves + n_lon_solves, stats

    def _curvature_ok(
        self,
        x0: FloatArray,
        s: FloatArray,
        v: FloatArray,
        a: FloatArray,
        lateral: LateralProfiles,
        profile_index: IntArray,
    ) -> BoolArray:
        """(C,) the candidates (longitudinal states ``s``, ``v``, ``a`` (C, N) on knots 1..N from
        ``x0`` (3,), lateral profiles ``profile_index`` (C,)) keep the curvature limits on the
        (curved) road: :func:`gapplanner.curvature.curvature_feasible` with ``max_lat_accel``,
        ``max_curvature`` and the feasibility tolerance."""
        from gapplanner.curvature import curvature_feasible  # only on curved roads

        cfg = self.config
        n_c = s.shape[0]

        def with_start(x: FloatArray, start: float) -> FloatArray:
            out = np.empty((n_c, x.shape[1] + 1))
            out[:, 0] = start
            out[:, 1:] = x
            return out

        s0, v0, a0 = x0.tolist()
        return curvature_feasible(
            self._road,
            with_start(s, s0),
            with_start(v, v0),
            with_start(a, a0),
            lateral.d.take(profile_index, axis=0),
            lateral.lat_speed.take(profile_index, axis=0),
            lateral.lat_accel.take(profile_index, axis=0),
            cfg.max_lat_accel,
            cfg.max_curvature,
            tolerance=cfg.feasibility_tolerance,
        )
