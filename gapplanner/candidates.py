"""Stage 3 of a planning cycle: the longitudinal candidates, one per (gap, manoeuvre).

Keep lane for the ego's own gap, every valid lane change for a neighbour-lane gap (other
ego-lane gaps are "blocked"), each with the safe-distance and ttc bounds of its relevant
vehicles on the knots 1..N (the paper's footnote; keep lane ignores the own lane's follower, a
lane change respects the target lane's follower) and its gap target point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapplanner import _kernels_build as kernels
from gapplanner._numerics import BoolArray, IntArray
from gapplanner.checks import Obstacles, Roles, collision_obstacles
from gapplanner.config import PlannerConfig
from gapplanner.lateral import LateralPlanner, LateralProfiles
from gapplanner.prediction import planning_grid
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
        """:meth:`build` of the own gap alone (keep lane, one candidate): its only relevant
        vehicle is the own gap's leader, and every number of its row is computed from that
        leader alone, so it equals the own gap's row of a full cycle's :meth:`build`."""
        return self.build(scene, (own,), own)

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

        # Current-lane leader: the leader of the ego's own gap. Per gap: its lane, whether it is
        # the own gap (gap identities are unique within a cycle, so it is ``own`` itself), its
        # leader and its relevant follower (keep lane, the own gap: none, see above).
        cur_leader = row(None if own is None else own.leader)
        gap_rows = np.array(
            [(g.lane, g is own, row(g.leader), row(None if g is own else g.follower)) for g in gaps],
            dtype=np.int64,
        ).reshape(len(gaps), 4)
        position = {oid: i for i, oid in enumerate(scene.ids)}
        used = np.array([position[oid] for oid in slot], dtype=np.int64)

        # The candidates (a lane change without a valid lateral profile gets none: its gap
        # reports "lateral" when no other manoeuvre is left; any other verdict ranks above it),
        # the constant-velocity predictions on knots 1..N and the bounds they imply, per
        # relevant vehicle: leader s + h v, follower s, and the ttc rows on s_k + T v_k (ttc >= T
        # is linear; tightened by a micrometre against rounding); the gap target point at T, the
        # free-driving end position clipped into the gap's safe interval [follower bound,
        # leader bound - h * v_leader] (the own gap has no relevant follower: its rear end is
        # open); per candidate the rows of its relevant vehicles where they apply and the
        # stacked roles of the ttc/thw checks (:func:`gapplanner._kernels_build.candidate_bounds`).
        p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
        free_T = float(lon.free_end @ p_base)
        par = np.array([cfg.time_headway, cfg.min_distance, cfg.min_ttc, ROW_MARGIN, free_T, ego.length])
        pred, speed_length, bounds, s_target, role_idx, role_mask, open_below, cands, blocked = (
            kernels.candidate_bounds(
                scene.s,
                scene.speed,
                scene.length,
                used,
                self._t1,
                gap_rows,
                cur_leader,
                profiles.ok,
                np.array(profiles.target_lane, dtype=np.int64),
                ego_lane,
                profiles.occupies,
                par,
            )
        )
        c_gap, c_prof = cands[0], cands[1]
        problems = LongitudinalProblems(
            x0=np.array([ego.s, ego.speed, ego.accel], dtype=np.float64),
            v_des=cfg.desired_speed,
            s_target=s_target,
            lead_upper=bounds[0],
            follow_lower=bounds[1],
            ttc_upper=bounds[2],
            ttc_lower=bounds[3],
            gap_index=c_gap,
            profile_index=c_prof,
        )
        return Cycle(
            scene=scene,
            gaps=gaps,
            profiles=profiles,
            prof_ok=profiles.ok,
            lat_cost=profiles.cost,
            problems=problems,
            blocked=blocked,
            roles=Roles(
                pred=pred, speed=speed_length[0], length=speed_length[1], index=role_idx, mask=role_mask
            ),
            obstacles=collision_obstacles(scene, self._t1, cfg, self.road),
            prof_d=np.ascontiguousarray(profiles.d[:, 1:]),
            open_below=open_below,
        )
