"""The semi-MDP's rules of choice: action indices, the interval reward, which gap *keep*,
*left* and *right* aim at, and when an option's gap counts as reached (``sim.env``'s docs)."""

from __future__ import annotations

from gapplanner import EgoState, Gap, GapPlan, PlanResult
from gapplanner.road import Road

KEEP, LEFT, RIGHT = 0, 1, 2
"""High-level actions (``mode="high_level"``): keep the lane, change left, change right."""


def interval_reward(speed: float, desired_speed: float, penalty: float) -> float:
    """The paper's reward of one interval with mean ego ``speed`` [m/s]."""
    if speed < desired_speed:
        return 1.0 - abs(speed - desired_speed) / desired_speed + penalty
    return 1.0 + penalty


def current_gap(result: PlanResult, ego: EgoState) -> GapPlan | None:
    """The ego's own gap: the gap of its lane that contains its centre ``s``, else the one of
    its lane whose centre is nearest (``None`` when its lane has no gap)."""
    lane = result.ego_lane
    best: GapPlan | None = None
    for g in result.gaps:
        if g.gap.lane == lane and g.gap.rear_s <= ego.s <= g.gap.front_s:
            return g
        if g.gap.lane == lane and (best is None or abs(g.gap.center - ego.s) < abs(best.gap.center - ego.s)):
            best = g
    return best


def best_in_lane(result: PlanResult, lane: int) -> GapPlan | None:
    """The cheapest reachable gap of ``lane`` (``None`` when there is none)."""
    best: GapPlan | None = None
    for g in result.reachable:
        if (
            g.gap.lane == lane
            and g.cost is not None
            and (best is None or best.cost is None or g.cost.total < best.cost.total)
        ):
            best = g
    return best


def gap_reached(road: Road, ego: EgoState, gap: Gap, lateral_tolerance: float) -> bool:
    """Whether the ego has reached ``gap``: its centre in the gap's lane within
    ``lateral_tolerance`` [m] of the centre line, its body between the follower's front and the
    leader's rear."""
    if road.lane_of(ego.d) != gap.lane:
        return False
    if abs(ego.d - road.lane_center(gap.lane)) > lateral_tolerance:
        return False
    half = 0.5 * ego.length
    return gap.rear_s <= ego.s - half and ego.s + half <= gap.front_s
