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

import numpy as np

from gapplanner._numerics import SHORTCUT_TOLERANCE, BoolArray, IntArray, filled, filled_int, safe_solve
from gapplanner.assembly import gap_plans
from gapplanner.candidates import Cycle
from gapplanner.checks import (
    COLLISION,
    CONSTRAINT,
    CURVATURE,
    INFEASIBLE,
    LATERAL,
    OK,
    SOLVER,
    THW,
    TTC,
    CandidateChecks,
)
from gapplanner.config import PlannerConfig
from gapplanner.lateral import LateralProfiles
from gapplanner.prediction import planning_grid
from gapplanner.qp import LongitudinalQP
from gapplanner.records import FloatArray, GapPlan
from gapplanner.road import Road
from gapplanner.solvers import QPSolver

INFEASIBLE_STATUS = frozenset({"infeasible", "primal infeasible"})
"""Solver statuses that mean the candidate's QP has no solution."""


class CandidateDecider:
    """Decides the candidates of a :class:`~gapplanner.candidates.Cycle`.

    Args:
        config: the planner parameters.
        lon: the longitudinal QP.
        solver: its solver (set up once with the constant ``(H, A)``).
        checks: the candidate checks.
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
        checks: CandidateChecks,
        road: Road | None = None,
    ) -> None:
        cfg = self.config = config
        self._road = road
        self._curved = road is not None and not getattr(road, "is_straight", True)
        self._lon = lon
        self._solver = solver
        self._checks = checks
        n = self._n = cfg.n_steps
        self._t = planning_grid(cfg.horizon, cfg.dt)
        """Knot times (N+1,) [s]."""
        self._t1 = self._t[1:]
        # Reachable-set relaxation for the exact pre-check: a(t) between the knot bounds.
        self._half_t2 = 0.5 * self._t1**2
        self._lon_lower = np.concatenate([np.full(n, -cfg.max_decel), np.zeros(n), np.full(3 * n, -np.inf)])
        self._lon_upper = np.concatenate(
            [np.full(n, cfg.max_accel), np.full(n, cfg.max_speed), np.full(3 * n, np.inf)]
        )
        # The s_target columns of the linear term and of the unconstrained minimiser, (N,).
        self._q_tgt = np.ascontiguousarray(lon.G[:, 4])
        self._u_tgt = np.ascontiguousarray(lon.x_unc[:, 4])

    def decide_one(self, cyc: Cycle) -> GapPlan | None:
        """:meth:`decide` of a cycle with one gap and one candidate (the own gap's keep lane,
        :meth:`~gapplanner.candidates.CandidateBuilder.build_keep`), without the batch
        bookkeeping: the same checks, solve and numbers, in the same order. ``None`` when the
        candidate's cost bound is not finite (the branch and bound's corner cases are left to
        :meth:`decide`)."""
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
        if bool(np.logical_or.reduce(upper < s_min[None, :], axis=None)) or bool(
            self._checks.certified_infeasible(x0, pr, np.zeros(1, dtype=np.int64))[0]
        ):
            return GapPlan(gap, False, None, None, inf, inf, None, "infeasible", None)
        p_base = np.array([x0[0], x0[1], x0[2], pr.v_des, 0.0])
        u_base = lon.x_unc @ p_base
        U = u_base[None, :] + pr.s_target[:, None] * self._u_tgt[None, :]
        s, v, a = self._checks.states(U, x0)
        viol = self._checks.violation(s, v, a, pr, slice(None), True)
        lon_terms = self._checks.lon_cost(U, v, s, pr.s_target)
        if not float(viol[0]) <= SHORTCUT_TOLERANCE:  # to the solver
            bound = cyc.lat_cost[pr.profile_index] + lon_terms.sum(axis=0)
            if not float(bound[0]) < inf:
                return None
            n = self._n
            off = lon.B @ x0
            lo_r = self._lon_lower - off
            up_r = self._lon_upper - off
            q_base = lon.G @ p_base
            q_tgt = self._q_tgt
            up_r[2 * n : 3 * n] = upper[0] - off[2 * n : 3 * n]
            lo_r[3 * n : 4 * n] = pr.follow_lower[0] - off[3 * n : 4 * n]
            up_r[4 * n :] = pr.ttc_upper[0] - off[4 * n :]
            lo_r[4 * n :] = pr.ttc_lower[0] - off[4 * n :]
            sol = safe_solve(self._solver, q_base + pr.s_target[0] * q_tgt, lo_r, up_r)
            if not (sol.solved and sol.x is not None):
                reason = "infeasible" if sol.status in INFEASIBLE_STATUS else "solver"
                return GapPlan(gap, False, None, None, inf, inf, None, reason, None)
            U[0] = sol.x
            s, v, a = self._checks.states(U, x0)
            viol = self._checks.violation(s, v, a, pr, slice(None), True)
            lon_terms = self._checks.lon_cost(U, v, s, pr.s_target)
        rows = np.zeros(1, dtype=np.int64)
        ttc_r, thw_r = self._checks.safety(cyc.roles, cyc.scene.ego.length, rows, s, v)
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
        elif (
            cyc.obstacles.index.shape[0] and self._checks.collides(cyc.scene, cyc.obstacles, s, cyc.prof_d)[0]
        ):
            reason = "collision"
        elif self._curved and not self._curvature_ok(x0, s, v, a, cyc.profiles, pr.profile_index)[0]:
            reason = "curvature"
        else:
            best = rows
            verdict = rows.copy()  # OK
            return gap_plans(cyc, self._t, rows, best, verdict, lon_terms, ttc_r, thw_r, U, s, v, a)[0]
        return GapPlan(gap, False, None, None, inf, inf, None, reason, None)

    def decide(
        self, cyc: Cycle, *, with_stats: bool = True
    ) -> tuple[tuple[GapPlan, ...], int, dict[str, float]]:
        """Verdicts and records of every gap of the cycle, the solver calls and (unless
        ``with_stats`` is false: an empty dict) the cycle's statistics."""
        cfg, lon = self.config, self._lon
        pr = cyc.problems
        C = pr.s_target.shape[0]
        n_gaps = len(cyc.gaps)
        x0 = pr.x0
        lower, upper = pr.follow_lower, pr.lead_upper
        verdict = filled_int(C, OK)
        prof_ok, lat_cost = cyc.prof_ok, cyc.lat_cost
        verdict[~prof_ok.take(pr.profile_index)] = LATERAL

        # Exact infeasibility pre-checks (relaxations, never reject a feasible candidate):
        # s_k <= s_k + h v_k (v_k >= 0) and a(t) between min(a0,-dmax) and max(a0,amax).
        a_hi = max(x0[2], cfg.max_accel)
        a_lo = min(x0[2], -cfg.max_decel)
        s_min = x0[0] + x0[1] * self._t1 + a_lo * self._half_t2
        open_below = cyc.open_below
        if open_below:  # lower bounds all -inf: only the leader side can be unreachable
            impossible = np.logical_or.reduce(upper < s_min[None, :], axis=1)
        else:
            s_max = x0[0] + x0[1] * self._t1 + a_hi * self._half_t2
            impossible = (
                np.logical_or.reduce(lower > upper, axis=1)
                | np.logical_or.reduce(pr.ttc_lower > pr.ttc_upper, axis=1)
                | np.logical_or.reduce(lower > s_max[None, :], axis=1)
                | np.logical_or.reduce(upper < s_min[None, :], axis=1)
            )
        verdict[(verdict == OK) & impossible] = INFEASIBLE
        open_rows = (verdict == OK).nonzero()[0]
        if open_rows.shape[0]:  # the stronger relaxations, on what the cheap ones left
            certified = self._checks.certified_infeasible(x0, pr, open_rows)
            verdict[open_rows[certified]] = INFEASIBLE
            impossible[open_rows[certified]] = True
        # Everything below works on the live candidates only (``L`` rows, local index j, candidate
        # ``rows[j]``): every per-candidate number is computed row by row, so it is the same as
        # on all candidates.
        rows = (verdict == OK).nonzero()[0]
        L = rows.shape[0]
        gap_of = pr.gap_index.take(rows).tolist()

        # Unconstrained minimisers of all candidates at once: u* = x_unc @ p (rank-1 in s_target).
        p_base = np.array([x0[0], x0[1], x0[2], pr.v_des, 0.0])
        u_base = lon.x_unc @ p_base
        s_target = pr.s_target.take(rows)
        U = u_base[None, :] + s_target[:, None] * self._u_tgt[None, :]
        s, v, a = self._checks.states(U, x0)
        viol = self._checks.violation(s, v, a, pr, rows, open_below)
        shortcut = viol <= SHORTCUT_TOLERANCE
        # Weighted (jerk, speed, gap fit) terms (3, L) and violations (L,) of the current U of
        # each candidate: computed once per U (the shortcut rows keep theirs, solved rows are
        # refreshed after their solve) and reused by the checks and the records.
        lon_terms = self._checks.lon_cost(U, v, s, s_target)
        lon_lb = lon_terms.sum(axis=0)
        prof_of = pr.profile_index.take(rows)
        bound = lat_cost.take(prof_of) + lon_lb  # exact lower bound of each candidate's cost

        ttc_all = filled(L, np.inf)
        thw_all = filled(L, np.inf)
        best = filled_int(n_gaps, -1)
        best_cost = filled(n_gaps, np.inf)
        tol = cfg.feasibility_tolerance

        def evaluate(local: IntArray) -> None:
            if local.shape[0] == 0:
                return
            cand = rows.take(local)
            vio = viol.take(local)
            s_l = s.take(local, axis=0)
            prof_l = prof_of.take(local)
            ttc_r, thw_r = self._checks.safety(
                cyc.roles, cyc.scene.ego.length, cand, s_l, v.take(local, axis=0)
            )
            ttc_all[local] = ttc_r
            thw_all[local] = thw_r
            cost = lat_cost.take(prof_l) + lon_terms.take(local, axis=1).sum(axis=0)
            code = np.where(
                vio > tol,
                CONSTRAINT,
                np.where(ttc_r < cfg.min_ttc, TTC, np.where(thw_r < cfg.min_thw, THW, OK)),
            )
            if cyc.obstacles.index.shape[0]:
                hit = self._checks.collides(cyc.scene, cyc.obstacles, s_l, cyc.prof_d.take(prof_l, axis=0))
                code = np.where((code == OK) & hit, COLLISION, code)
            if self._curved:
                v_l, a_l = v.take(local, axis=0), a.take(local, axis=0)
                bent = ~self._curvature_ok(x0, s_l, v_l, a_l, cyc.profiles, prof_l)
                code = np.where((code == OK) & bent, CURVATURE, code)
            verdict[cand] = code
            for j, c_ok, cst in zip(local.tolist(), (code == OK).tolist(), cost.tolist(), strict=True):
                gi = gap_of[j]
                if c_ok and cst < best_cost[gi]:
                    best_cost[gi] = cst
                    best[gi] = j

        # Remaining live candidates go to the solver, cheapest lower bound first per gap;
        # a candidate whose lower bound is not below its gap's best so far is skipped.
        pending: dict[int, list[int]] = {}
        to_solve = (~shortcut).nonzero()[0]
        for j in to_solve.take(bound.take(to_solve).argsort(kind="stable")).tolist():
            pending.setdefault(gap_of[j], []).append(j)
        n_solves = int(np.add.reduce(cyc.profiles.n_solves))
        n_lon_solves = 0
        n_pruned = 0
        if pending:  # the solver's vectors, only when something reaches the solver
            off = lon.B @ x0
            base_lo = self._lon_lower - off
            base_up = self._lon_upper - off
            q_base = lon.G @ p_base
            q_tgt = self._q_tgt
        n = self._n
        # Round 0 is evaluated together with the shortcut candidates; its picks are bounded by
        # the shortcut costs only provisionally (they may still fail ttc/thw), so nothing is
        # discarded before the real best costs are known.
        first_round = True
        provisional = filled(n_gaps, np.inf)
        sc_rows = shortcut.nonzero()[0]
        if sc_rows.size:
            np.minimum.at(provisional, pr.gap_index.take(rows.take(sc_rows)), bound.take(sc_rows))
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
                lo_r = base_lo.copy()
                up_r = base_up.copy()
                up_r[2 * n : 3 * n] = upper[r] - off[2 * n : 3 * n]
                lo_r[3 * n : 4 * n] = lower[r] - off[3 * n : 4 * n]
                up_r[4 * n :] = pr.ttc_upper[r] - off[4 * n :]
                lo_r[4 * n :] = pr.ttc_lower[r] - off[4 * n :]
                sol = safe_solve(self._solver, q_base + pr.s_target[r] * q_tgt, lo_r, up_r)
                n_lon_solves += 1
                if sol.solved and sol.x is not None:
                    U[j] = sol.x
                    solved.append(j)
                else:
                    verdict[r] = INFEASIBLE if sol.status in INFEASIBLE_STATUS else SOLVER
            local = np.array(solved, dtype=np.int64)
            if local.size:
                U_r = U.take(local, axis=0)
                s_r, v_r, a_r = self._checks.states(U_r, x0)
                s[local], v[local], a[local] = s_r, v_r, a_r
                viol[local] = self._checks.violation(s_r, v_r, a_r, pr, rows.take(local), open_below)
                lon_terms[:, local] = self._checks.lon_cost(U_r, v_r, s_r, s_target.take(local))
            if first_round:
                local = np.concatenate([sc_rows, local])
                first_round = False
            evaluate(local)

        plans = gap_plans(cyc, self._t, rows, best, verdict, lon_terms, ttc_all, thw_all, U, s, v, a)
        if not with_stats:
            return plans, n_solves + n_lon_solves, {}
        stats = {
            "n_gaps": float(n_gaps),
            "n_candidates": float(C),
            "n_prechecked_infeasible": float(np.count_nonzero(impossible & (verdict != LATERAL))),
            "n_shortcut": float(np.count_nonzero(shortcut)),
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
