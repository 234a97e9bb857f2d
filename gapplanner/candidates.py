"""Stage 3 of a planning cycle: the longitudinal candidates, one per (gap, manoeuvre).

Keep lane for the ego's own gap, every valid lane change for a neighbour-lane gap (other
ego-lane gaps are "blocked"), each with the safe-distance and ttc bounds of its relevant
vehicles on the knots 1..N (the paper's footnote; keep lane ignores the own lane's follower, a
lane change respects the target lane's follower) and its gap target point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapplanner._numerics import BoolArray, IntArray, filled_int
from gapplanner.checks import Obstacles, Roles, collision_obstacles
from gapplanner.config import PlannerConfig
from gapplanner.lateral import LateralPlanner, LateralProfiles
from gapplanner.prediction import planning_grid, predict_constant_velocity
from gapplanner.qp import LongitudinalQP
from gapplanner.records import FloatArray, Gap, ObjectState
from gapplanner.road import Road
from gapplanner.validation import Scene

ROW_MARGIN = 1e-6
"""The ttc rows are tightened by this [m] so rounding never tips a solution below min_ttc."""


@dataclass(frozen=True, slots=True, eq=False)
class LongitudinalProblems:
    """The longitudinal candidates of one cycle as arrays (``C`` candidates, knots 1..N).

    Exposed for benchmarks and cross-checks (:meth:`gapplanner.planner.Planner.longitudinal_problems`).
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


@dataclass(slots=True, eq=False)
class Cycle:
    """Everything one cycle derives from its input (internal; not frozen, which makes its
    construction cheaper, but never modified after it)."""

    scene: Scene
    gaps: tuple[Gap, ...]
    profiles: LateralProfiles
    """The cycle's ``P`` lateral profiles."""
    prof_ok: BoolArray
    """(P,) validity of each profile."""
    lat_cost: FloatArray
    """(P,) lateral cost (jerk + lane-centre terms) of each profile."""
    problems: LongitudinalProblems
    blocked: BoolArray
    """(G,) the gap is on the ego lane but not the own gap (no candidate)."""
    roles: Roles
    """The relevant vehicles of the ttc/thw checks."""
    obstacles: Obstacles
    """The vehicles of the collision check, predicted on knots 1..N."""
    prof_d: FloatArray
    """(P, N) lateral offset of each profile on knots 1..N [m]."""
    open_below: bool = False
    """Every ``follow_lower`` and ``ttc_lower`` entry is ``-inf`` (no relevant follower)."""


def own_gap(scene: Scene, gaps: tuple[Gap, ...]) -> Gap | None:
    """The gap on the ego lane that contains the ego's centre: the record of ``gaps`` whose
    identity :func:`~gapplanner.gaps.current_gap_id` names (gap identities are unique)."""
    ego_lane, ego_s = scene.ego_lane, scene.ego.s
    return next((g for g in gaps if g.lane == ego_lane and g.rear_s <= ego_s <= g.front_s), None)


class CandidateBuilder:
    """Builds a :class:`Cycle`: the lateral profiles and the longitudinal candidates of gaps.

    Args:
        config: the planner parameters.
        road: lane numbering and widths.
        lon: the longitudinal QP (its free-driving end point sets the gap target points).
        lateral: the lateral stage.
    """

    def __init__(
        self, config: PlannerConfig, road: Road, lon: LongitudinalQP, lateral: LateralPlanner
    ) -> None:
        self.config = config
        self.road = road
        self._lon = lon
        self._lateral = lateral
        self._n = config.n_steps
        self._t1 = planning_grid(config.horizon, config.dt)[1:]

    def build_keep(self, scene: Scene, own: Gap) -> Cycle:
        """:meth:`build` of the own gap alone (keep lane, one candidate), without the general
        bookkeeping: its only relevant vehicle is the own gap's leader, so the numbers are those
        rows of :meth:`build`'s arrays, computed by the same operations."""
        cfg, lon = self.config, self._lon
        ego = scene.ego
        n = self._n
        profiles = self._lateral.profiles(ego, scene.ego_lane, ())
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
            t_upper[:] = pred[:1] - half_len + (T_ttc * speed[:1] - ROW_MARGIN)[:, None]
        lower = np.full((1, n), -np.inf)
        p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
        # Target point: the free-driving end position, clipped below the leader's bound (the own
        # gap has no relevant follower); the same operations as in build.
        lo_T = lower[:, -1]
        hi_T = upper[:, -1] - h * speed[:1]
        free_T = float(lon.free_end @ p_base)
        g_target = np.minimum(np.maximum(free_T, lo_T), hi_T)
        squeezed = lo_T > hi_T
        g_target[squeezed] = 0.5 * (lo_T[squeezed] + hi_T[squeezed])
        c_gap = np.zeros(1, dtype=np.int64)
        lead_idx = np.zeros(1, dtype=np.int64)  # the leader's row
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
        return Cycle(
            scene=scene,
            gaps=(own,),
            profiles=profiles,
            prof_ok=profiles.ok,
            lat_cost=profiles.cost,
            problems=problems,
            blocked=np.zeros(1, dtype=np.bool_),
            roles=Roles(
                pred=pred,
                speed=speed,
                length=length,
                index=lead_idx[None] if n_obj else np.zeros((0, 1), dtype=np.int64),
                mask=np.ones((n_obj, 1, n), dtype=np.bool_),
            ),
            obstacles=collision_obstacles(scene, self._t1, cfg, self.road),
            prof_d=np.ascontiguousarray(profiles.d[:, 1:]),
            open_below=True,
        )

    def build(self, scene: Scene, gaps: tuple[Gap, ...], own: Gap | None) -> Cycle:
        """Candidates of ``gaps`` with the bounds of their relevant vehicles.

        Relevant vehicles: keep lane (the own gap ``own``) -> its leader only, at every knot; the
        follower of the ego's own lane is *not* constrained or checked: the ego cannot cure a
        tailgater (it can only brake, which makes it worse), the rear distance is the
        follower's responsibility, and braking stays bounded by ``max_decel`` anyway. Lane
        change -> the current lane's leader while the ego occupies its lane, the target gap's
        leader and follower from the knot it enters the target lane (the ego cuts in ahead of
        that follower, so keeping its safe distance is the ego's duty). ``own`` is the record of
        ``gaps`` itself when the own gap is among them (:func:`own_gap`).
        """
        cfg, lon = self.config, self._lon
        ego = scene.ego
        ego_lane = scene.ego_lane
        lanes = sorted({g.lane for g in gaps if g.lane != ego_lane})
        profiles = self._lateral.profiles(ego, ego_lane, lanes)
        occ_all = profiles.occupies
        # A lane change without a valid lateral profile gets no candidate (its gap reports
        # "lateral" when no other manoeuvre is left; any other verdict ranks above it anyway).
        lane_profiles: dict[int, list[int]] = {}
        for i, (ok, lane) in enumerate(zip(profiles.ok.tolist(), profiles.target_lane, strict=True)):
            if ok and i:
                lane_profiles.setdefault(lane, []).append(i)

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
            # Keep lane (the own gap): the follower is not a relevant vehicle (see build's doc).
            # (Gap identities are unique within a cycle, so the own gap is ``own`` itself.)
            g_fol[gi] = row(None if g is own else g.follower)
            if g.lane == ego_lane:
                if g is own:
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
        position = {oid: i for i, oid in enumerate(scene.ids)}
        used = np.array([position[oid] for oid in slot], dtype=np.int64)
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
        speed = np.zeros(n_obj + 1)
        speed[:n_obj] = scene.speed.take(used)
        pred[:n_obj] = predict_constant_velocity(scene.s.take(used), speed[:n_obj], self._t1)
        length = np.zeros(n_obj + 1)
        length[:n_obj] = scene.length.take(used)
        half_len = (0.5 * (length + L))[:, None]
        bounds = np.empty((4, n_obj + 1, self._n))
        bounds[0] = pred - half_len - d0
        bounds[1] = pred + half_len + d0 + h * speed[:, None]
        bounds[2] = pred - half_len + (T_ttc * speed - ROW_MARGIN)[:, None]
        bounds[3] = pred + half_len + (T_ttc * speed + ROW_MARGIN)[:, None]
        bounds[0::2, n_obj] = np.inf
        bounds[1::2, n_obj] = -np.inf
        x0 = np.array([ego.s, ego.speed, ego.accel])
        p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
        # Gap target point at T: the free-driving end position clipped into the gap's safe
        # interval [follower bound, leader bound - h * v_leader] at the last knot.
        # (The own gap has no relevant follower, so its rear end is open: -inf.)
        lo_T = bounds[1, :, -1].take(g_fol)
        hi_T = bounds[0, :, -1].take(g_lead) - h * speed.take(g_lead)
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
        cur_idx = filled_int(n_c, cur_leader)
        lead_idx = g_lead.take(c_gap)
        fol_idx = g_fol.take(c_gap)
        inf = np.inf
        lead_b = bounds[0::2].take(lead_idx, axis=1)  # (2, C, N): safe distance, ttc
        cur_b = bounds[0::2, cur_leader, None, :]  # (2, 1, N): the same vehicle for every candidate
        fol_b = bounds[1::2].take(fol_idx, axis=1)
        upper2 = np.minimum(np.where(mask_cur, cur_b, inf), np.where(mask_tgt, lead_b, inf))
        lower2 = np.where(mask_tfol, fol_b, -inf)
        upper, t_upper = upper2[0], upper2[1]
        lower, t_lower = lower2[0], lower2[1]
        problems = LongitudinalProblems(
            x0=x0,
            v_des=cfg.desired_speed,
            s_target=g_target.take(c_gap),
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
            if np.logical_or.reduce(mask, axis=None)
        ]
        role_idx = np.array([idx for idx, _ in roles], dtype=np.int64).reshape(len(roles), n_c)
        role_mask = np.array([mask for _, mask in roles], dtype=np.bool_).reshape(len(roles), n_c, self._n)
        return Cycle(
            scene=scene,
            gaps=gaps,
            profiles=profiles,
            prof_ok=profiles.ok,
            lat_cost=profiles.cost,
            problems=problems,
            blocked=blocked,
            roles=Roles(pred=pred, speed=speed, length=length, index=role_idx, mask=role_mask),
            obstacles=collision_obstacles(scene, self._t1, cfg, self.road),
            prof_d=np.ascontiguousarray(profiles.d[:, 1:]),
        )
