"""Gap enumeration (paper, "AQL-MAP Framework" and "Action space").

A gap is the free space between two consecutive vehicles of one lane. Within the sensor
range, on the ego lane and the lanes directly left and right, we list: every gap between
consecutive vehicles, the open gap ahead of the first and behind the last vehicle, and the
whole visible stretch of an empty lane. Each gap keeps a stable identity
``GapId(lane, leader id, follower id)`` so an option can follow it across cycles.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from gapplanner._checks import is_int
from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.records import Gap, GapFeatures, GapId, ObjectState
from gapplanner.road import Road
from gapplanner.validation import Scene


def candidate_lanes(ego_lane: int, road: Road) -> tuple[int, ...]:
    """The ego lane and its existing direct neighbours, right to left.

    Raises:
        PlannerInputError: ``road`` is not a :class:`Road`, or ``ego_lane`` is not a lane
            index of it.
    """
    if not isinstance(road, Road):
        raise PlannerInputError("road", f"must implement the Road protocol, got {type(road).__name__}")
    if not (is_int(ego_lane) and 0 <= ego_lane < road.n_lanes):
        raise PlannerInputError("ego_lane", f"must be a lane index in [0, {road.n_lanes}), got {ego_lane!r}")
    return _candidate_lanes(int(ego_lane), road)


def _candidate_lanes(ego_lane: int, road: Road) -> tuple[int, ...]:
    """:func:`candidate_lanes` for a valid ``ego_lane`` (the scene's)."""
    return tuple(lane for lane in (ego_lane - 1, ego_lane, ego_lane + 1) if 0 <= lane < road.n_lanes)


def _features(
    scene: Scene,
    gap_id: GapId,
    rear_s: float,
    front_s: float,
    speed: float,
    config: PlannerConfig,
    previous_gap: GapId | None,
) -> GapFeatures:
    ego = scene.ego
    sr = config.sensor_range
    return GapFeatures(
        (0.5 * (rear_s + front_s) - ego.s) / sr,
        (speed - ego.speed) / config.desired_speed,
        gap_id.lane - scene.ego_lane,
        (front_s - rear_s) / sr,
        0 if previous_gap is not None and gap_id == previous_gap else 1,
    )


def _gap(
    scene: Scene,
    config: PlannerConfig,
    lane: int,
    leader: ObjectState | None,
    follower: ObjectState | None,
    rear_s: float,
    front_s: float,
    previous_gap: GapId | None,
) -> Gap:
    """The gap of ``lane`` between ``follower`` and ``leader`` (bounds [m]) with its features."""
    gap_id = GapId(lane, None if leader is None else leader.id, None if follower is None else follower.id)
    speed = config.desired_speed if leader is None else leader.speed
    features = _features(scene, gap_id, rear_s, front_s, speed, config, previous_gap)
    return Gap(gap_id, lane, rear_s, front_s, speed, leader, follower, features)


def _visible_by_s(
    scene: Scene, sensor_range: float
) -> tuple[list[int], list[float], list[float], list[list[bool]]]:
    """The objects within ``sensor_range`` [m] of the ego (``|s - ego s| <= range``), stably
    sorted by ``s``: their indices, front bumpers ``s + L/2`` (the rear bound of the gap ahead
    of each) and rear bumpers ``s - L/2`` (the front bound of the gap behind each) [m], and
    their lane occupancy rows (``Scene.in_lane``). Filtered to one lane, the order is that
    lane's stable sort by ``s``."""
    s = scene.s
    idx = (np.abs(s - scene.ego.s) <= sensor_range).nonzero()[0]
    order = idx.take(s.take(idx).argsort(kind="stable"))
    s_sorted = s.take(order)
    half = 0.5 * scene.length.take(order)
    return (
        order.tolist(),
        (s_sorted + half).tolist(),
        (s_sorted - half).tolist(),
        scene.in_lane.take(order, axis=0).tolist(),
    )


def enumerate_gaps(
    scene: Scene,
    road: Road,
    config: PlannerConfig,
    previous_gap: GapId | None = None,
    lanes: Collection[int] | None = None,
) -> tuple[Gap, ...]:
    """Every gap within sensor range on the ego lane and its neighbours.

    Ordered by (lane, rear_s). Open ends are bounded by ego s -/+ sensor range; gaps with no
    free length (vehicles touching or beyond the sensor edge) are left out. A gap moves with
    its leader's speed, or with the desired speed when it has no leader. ``lanes`` restricts
    the result to those of the candidate lanes (the gaps of a lane do not depend on the others).
    """
    ego = scene.ego
    sr = config.sensor_range
    lo, hi = ego.s - sr, ego.s + sr
    order, front_bumpers, rear_bumpers, occupancy = _visible_by_s(scene, sr)
    objects = scene.objects
    gaps: list[Gap] = []
    # The features of _features, inlined (the same expressions): one Gap per loop iteration.
    ego_s, ego_speed, v_des, ego_lane = ego.s, ego.speed, config.desired_speed, scene.ego_lane
    for lane in _candidate_lanes(ego_lane, road):
        if lanes is not None and lane not in lanes:
            continue
        here = [k for k, row in enumerate(occupancy) if row[lane]]  # positions in ``order``
        members: list[ObjectState | None] = [None, *(objects[order[k]] for k in here), None]
        rears = [lo, *(front_bumpers[k] for k in here)]  # follower front bumpers
        fronts = [*(rear_bumpers[k] for k in here), hi]  # leader rear bumpers
        rel_lane = lane - ego_lane
        for k in range(len(here) + 1):
            follower, leader = members[k], members[k + 1]
            rear_s, front_s = rears[k], fronts[k]
            if front_s - rear_s <= 0.0:
                continue
            gap_id = GapId(
                lane, None if leader is None else leader.id, None if follower is None else follower.id
            )
            speed = v_des if leader is None else leader.speed
            features = GapFeatures(
                (0.5 * (rear_s + front_s) - ego_s) / sr,
                (speed - ego_speed) / v_des,
                rel_lane,
                (front_s - rear_s) / sr,
                0 if previous_gap is not None and gap_id == previous_gap else 1,
            )
            gaps.append(Gap(gap_id, lane, rear_s, front_s, speed, leader, follower, features))
    return tuple(gaps)


def own_and_chosen_gap(
    scene: Scene, road: Road, config: PlannerConfig, gap_id: GapId
) -> tuple[Gap | None, Gap | None]:
    """The ego's own gap and the gap ``gap_id``, each ``None`` when it does not exist.

    Both are the very records :func:`enumerate_gaps` (with ``previous_gap=gap_id``) lists,
    but only these two are built: the ego's own gap is the first ego-lane gap containing the
    ego's centre (:func:`current_gap_id`), the chosen one is found by its identity.
    """
    ego = scene.ego
    sr = config.sensor_range
    lo, hi = ego.s - sr, ego.s + sr
    ego_lane = scene.ego_lane
    if gap_id.lane not in _candidate_lanes(ego_lane, road):
        return None, None
    order, front_bumpers, rear_bumpers, occupancy = _visible_by_s(scene, sr)
    objects = scene.objects
    own: Gap | None = None
    chosen: Gap | None = None
    for lane in dict.fromkeys((ego_lane, gap_id.lane)):
        here = [k for k, row in enumerate(occupancy) if row[lane]]  # positions in ``order``
        members = [objects[order[k]] for k in here]
        rears = [lo, *(front_bumpers[k] for k in here)]  # follower front bumpers
        fronts = [*(rear_bumpers[k] for k in here), hi]  # leader rear bumpers
        ids: list[str | None] = [None, *(o.id for o in members), None]
        for k in range(len(members) + 1):
            rear_s, front_s = rears[k], fronts[k]
            if front_s - rear_s <= 0.0:
                continue
            is_own = lane == ego_lane and own is None and rear_s <= ego.s <= front_s
            is_chosen = (
                lane == gap_id.lane
                and chosen is None
                and (ids[k + 1], ids[k]) == (gap_id.leader, gap_id.follower)
            )
            if is_own or is_chosen:
                follower = None if k == 0 else members[k - 1]
                leader = None if k == len(members) else members[k]
                gap = _gap(scene, config, lane, leader, follower, rear_s, front_s, gap_id)
                own = gap if is_own else own
                chosen = gap if is_chosen else chosen
    return own, chosen


def current_gap_id(scene: Scene, gaps: tuple[Gap, ...]) -> GapId | None:
    """Identity of the gap on the ego lane that contains the ego's centre, if any."""
    for gap in gaps:
        if gap.lane == scene.ego_lane and gap.rear_s <= scene.ego.s <= gap.front_s:
            return gap.id
    return None
