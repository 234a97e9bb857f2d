"""Stage 4's checks of a planning cycle: every candidate trajectory against every constraint.

Independent of what a solver reports, each candidate's states are recomputed from its jerks
and checked against the acceleration and speed limits and its safe-distance and ttc rows
(:meth:`CandidateChecks.violation`), its time-to-collision and time headway against its
relevant vehicles (:meth:`CandidateChecks.safety`, paper, "Trajectory Planning") and its body
against every vehicle it could reach (:func:`collision_obstacles`, :meth:`CandidateChecks.collides`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gapplanner._kernels_build import obstacles as obstacle_kernel
from gapplanner._numerics import BoolArray, IntArray, filled, rowwise
from gapplanner.config import PlannerConfig
from gapplanner.qp import IntegratorMaps
from gapplanner.records import FloatArray
from gapplanner.road import Road
from gapplanner.safety import body_conflicts, unchecked_masked_min_ttc_thw
from gapplanner.validation import Scene

if TYPE_CHECKING:
    from gapplanner.candidates import LongitudinalProblems

# Verdict codes of a candidate; a gap reports the largest code among its candidates.
OK, LATERAL, INFEASIBLE, SOLVER, CONSTRAINT, THW, TTC, COLLISION, CURVATURE = range(9)
REASONS = ("", "lateral", "infeasible", "solver", "constraint", "thw", "ttc", "collision", "curvature")
"""The reason string of each verdict code."""
PRECHECK_MARGIN = 1e-6
"""A candidate is certified infeasible only where a relaxation misses a bound by more [m]."""


@dataclass(frozen=True, slots=True, eq=False)
class Obstacles:
    """The vehicles of one collision check (see :func:`collision_obstacles`)."""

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
    def none(k: int) -> Obstacles:
        """No obstacle, for ``k`` check times."""
        empty = np.zeros(0)
        return Obstacles(np.zeros(0, dtype=np.int64), np.zeros((0, k)), np.zeros((0, k)), empty, empty)


@dataclass(frozen=True, slots=True, eq=False)
class Roles:
    """The relevant vehicles of a cycle's candidates for the ttc/thw checks (``m`` vehicles,
    ``R`` roles, ``C`` candidates)."""

    pred: FloatArray
    """Predicted centres on knots 1..N, (m+1, N) [m]; the last row is the 'no vehicle' sentinel."""
    speed: FloatArray
    """(m+1,) [m/s]."""
    length: FloatArray
    """(m+1,) [m]."""
    index: IntArray
    """(R, C) row into ``pred`` of each applying role (current-lane leader, target leader,
    target follower)."""
    mask: BoolArray
    """(R, C, N) knots at which each role applies to each candidate."""


def collision_obstacles(scene: Scene, t: FloatArray, config: PlannerConfig, road: Road) -> Obstacles:
    """The vehicles the collision check covers, predicted at times ``t`` (K,) [s] from now:
    longitudinally at constant velocity, laterally with their ``lat_speed`` for at most
    ``lateral_prediction_horizon`` (clipped to the road).

    Every object is covered except (a) a follower: its centre is behind the ego's and its
    body overlaps the ego's laterally now (its distance is its own responsibility, as in
    :meth:`~gapplanner.candidates.CandidateBuilder.build`), (b) one already inside the clearance
    box now (nothing the ego plans can change that; the leader rows deal with a vehicle ahead)
    and (c) one that cannot come near the ego's reachable positions within ``t`` (speed in
    [0, max_speed], acceleration within the limits).
    """
    cfg = config
    ego = scene.ego
    par = np.array(
        [
            cfg.clearance_lon,
            cfg.clearance_lat,
            cfg.max_decel,
            cfg.max_accel,
            cfg.max_speed,
            cfg.lateral_prediction_horizon,
            road.n_lanes * road.lane_width,
        ]
    )
    ego_row = np.array([ego.s, ego.d, ego.speed, ego.length, ego.width], dtype=np.float64)
    idx, pred, size = obstacle_kernel(
        scene.s, scene.d, scene.speed, scene.length, scene.width, scene.lat_speed, ego_row, t, par
    )
    return Obstacles(idx, pred[0], pred[1], size[0], size[1])


class CandidateChecks:
    """The solver-independent checks of longitudinal candidates (``C`` candidates, knots 1..N), in
    numpy: the reference formulation of the planning cycle's compiled kernels
    (:mod:`gapplanner._kernels`, compared with these methods by ``tests/test_kernels.py``);
    :meth:`collides` also serves :meth:`gapplanner.planner.Planner.conflicts`.

    Args:
        config: the planner parameters.
        maps: the longitudinal integrator maps (:attr:`gapplanner.qp.LongitudinalQP.maps`).
    """

    def __init__(self, config: PlannerConfig, maps: IntegratorMaps) -> None:
        self.config = config
        self._n = config.n_steps
        m = maps
        # Rows of the knots 1..N, transposed for (C, N) = (C, N_u) @ (N_u, N) products.
        # Stacked [s | v | a] maps: (N_u, 3N) and (3, 3N), one product per batch of candidates.
        self._M_T = np.ascontiguousarray(np.concatenate([m.Mp[1:], m.Mv[1:], m.Ma[1:]]).T)
        self._F_T = np.ascontiguousarray(np.concatenate([m.Fp[1:], m.Fv[1:], m.Fa[1:]]).T)
        t = np.arange(1, self._n + 1) * config.dt  # knots 1..N [s]
        self._t1 = t
        self._half_t2 = 0.5 * t * t

    def certified_infeasible(self, x0: FloatArray, pr: LongitudinalProblems, rows: IntArray) -> BoolArray:
        """(L,) candidates ``rows`` that no jerk sequence can take through their rows, from the
        ego state ``x0`` (3,): exact relaxations of the QP's constraint set (a candidate they
        reject has no feasible point; a feasible one is never rejected).

        The acceleration is piecewise linear between its knot values, so ``a(t)`` stays in
        ``[a_lo, a_hi] = [min(a0, -max_decel), max(a0, max_accel)]``; with the knot speed limits
        ``v_k`` lies in ``[max(v0 + a_lo t_k, 0), min(v0 + a_hi t_k, max_speed)]`` and ``s_k`` at
        least ``s0 + v0 t_k + a_lo t_k^2 / 2``, at most the same with ``a_hi``. Rejected: a leader
        row ``s_k + h v_k <= U_k`` or a ttc row (``s_k + T v_k`` within its bounds) that these
        bounds miss by more than :data:`PRECHECK_MARGIN` at some knot. (Bounds between knots, a
        follower's bound beyond the reach of a leader's earlier one, certify a few more, but cost
        more numpy calls than the solves they save.)
        """
        cfg = self.config
        s0, v0, a0 = x0.tolist()
        a_lo, a_hi = min(a0, -cfg.max_decel), max(a0, cfg.max_accel)
        t, h, T = self._t1, cfg.time_headway, cfg.min_ttc
        v_min = np.maximum(v0 + a_lo * t, 0.0)
        v_max = np.minimum(v0 + a_hi * t, cfg.max_speed)
        s_min = s0 + v0 * t + a_lo * self._half_t2
        s_max = s0 + v0 * t + a_hi * self._half_t2
        m = PRECHECK_MARGIN
        upper = pr.lead_upper.take(rows, axis=0)
        bad = (s_min + h * v_min > upper + m) | (s_min + T * v_min > pr.ttc_upper.take(rows, axis=0) + m)
        bad |= s_max + T * v_max < pr.ttc_lower.take(rows, axis=0) - m
        return np.logical_or.reduce(bad, axis=1)

    def states(self, U: FloatArray, x0: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(C, N) positions, speeds, accelerations at knots 1..N for jerks ``U`` (C, N) from the
        ego state ``x0`` (3,)."""
        n = self._n
        sva = (x0 @ self._F_T)[None, :] + rowwise(U, self._M_T)
        s, v, a = sva[:, :n], sva[:, n : 2 * n], sva[:, 2 * n :]
        return s, v, a

    def violation(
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
        mx = np.maximum
        if isinstance(rows, slice):
            lead_upper, ttc_upper = pr.lead_upper[rows], pr.ttc_upper[rows]
        else:  # take: the rows of fancy indexing, at less overhead
            lead_upper, ttc_upper = pr.lead_upper.take(rows, axis=0), pr.ttc_upper.take(rows, axis=0)
        viol = mx(a - cfg.max_accel, -cfg.max_decel - a)
        viol = mx(viol, mx(v - cfg.max_speed, -v))
        viol = mx(viol, s + cfg.time_headway * v - lead_upper)
        st = s + cfg.min_ttc * v
        if open_below:
            viol = mx(viol, st - ttc_upper)
        else:
            if isinstance(rows, slice):
                follow_lower, ttc_lower = pr.follow_lower[rows], pr.ttc_lower[rows]
            else:
                follow_lower, ttc_lower = pr.follow_lower.take(rows, axis=0), pr.ttc_lower.take(rows, axis=0)
            viol = mx(viol, follow_lower - s)
            viol = mx(viol, mx(st - ttc_upper, ttc_lower - st))
        return np.maximum.reduce(viol, axis=1)

    @staticmethod
    def safety(
        roles: Roles, ego_length: float, rows: IntArray, s: FloatArray, v: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Minimum ttc and thw (C,) [s] of candidates ``rows`` (their states ``s``, ``v`` (C, N))
        against their relevant vehicles.

        The relevant roles (current-lane leader, target leader, target follower) that apply to
        any candidate of the cycle are stacked on a leading axis and evaluated in one vectorised
        call, each at its knots (a role that never applies would only add ``inf``).
        """
        if roles.index.shape[0] == 0:
            none = filled(rows.shape[0], np.inf)
            return none, none.copy()
        ref = roles.index.take(rows, axis=1)  # (R, C)
        return unchecked_masked_min_ttc_thw(
            s[None],
            v[None],
            ego_length,
            roles.pred.take(ref, axis=0),
            roles.speed.take(ref)[..., None],
            roles.length.take(ref)[..., None],
            roles.mask.take(rows, axis=1),
            (0, 2),
        )

    def lon_cost(self, U: FloatArray, v: FloatArray, s: FloatArray, s_target: FloatArray) -> FloatArray:
        """Weighted (jerk, speed, gap fit) terms (3, C) of jerks ``U``, speeds ``v``, positions
        ``s`` (C, N) and targets ``s_target`` (C,) [m]."""
        w = self.config.weights
        out = np.empty((3, U.shape[0]))
        out[0] = w.lon_jerk * np.einsum("ij,ij->i", U, U)
        dv = v - self.config.desired_speed
        out[1] = w.speed * np.einsum("ij,ij->i", dv, dv)
        ds = s[:, -1] - s_target
        out[2] = w.gap_fit * (ds * ds)
        return out

    def collides(
        self, scene: Scene, obs: Obstacles, s: FloatArray, d: FloatArray, per_object: bool = False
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
        return hit if per_object else np.logical_or.reduce(hit, axis=1)
