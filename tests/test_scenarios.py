"""The steady-traffic training family (pure: no SUMO)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.config import STEADY_TYPE, HighwayConfig
from sim.errors import ScenarioError
from sim.scenarios import (
    BOX_BLOCKER_RANGE,
    CRITICAL_EGO_S,
    STEADY_LEADER_RANGE,
    STEADY_OTHERS,
    STEADY_SPACING,
    STEADY_SPAN,
    STEADY_SPEED_RANGE,
    materialize,
    steady_traffic,
)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_lanes=st.integers(2, 4), boxed=st.booleans())
def test_steady_scene_is_a_blocked_ego_among_equal_speed_steady_vehicles(
    seed: int, n_lanes: int, boxed: bool
) -> None:
    sc = steady_traffic(seed, n_lanes=n_lanes, boxed=boxed)
    assert sc == steady_traffic(seed, n_lanes=n_lanes, boxed=boxed)  # deterministic in the seed
    assert sc.ego is not None and sc.vehicles is not None
    v = sc.ego.speed
    assert STEADY_SPEED_RANGE[0] <= v <= STEADY_SPEED_RANGE[1]
    assert 0 <= sc.ego.lane < n_lanes and sc.ego.s == CRITICAL_EGO_S
    assert 2 <= len(sc.vehicles) <= STEADY_OTHERS[1] + 1 + int(boxed)
    if boxed:  # an outer lane, and a blocker next to the ego in the lane beside it
        blocker = sc.vehicles[1]
        assert sc.ego.lane in (0, n_lanes - 1) and abs(blocker.lane - sc.ego.lane) == 1
        assert BOX_BLOCKER_RANGE[0] <= blocker.s - CRITICAL_EGO_S <= BOX_BLOCKER_RANGE[1]
    for p in sc.vehicles:
        assert p.speed == p.desired_speed == v
        assert p.type_id == STEADY_TYPE.id and 0 <= p.lane < n_lanes
        assert min(STEADY_SPAN[0], BOX_BLOCKER_RANGE[0]) <= p.s - CRITICAL_EGO_S <= STEADY_SPAN[1]
    leader = sc.vehicles[0]
    assert leader.lane == sc.ego.lane
    assert STEADY_LEADER_RANGE[0] <= leader.s - CRITICAL_EGO_S <= STEADY_LEADER_RANGE[1]
    centres = [(sc.ego.lane, sc.ego.s)] + [(p.lane, p.s) for p in sc.vehicles]
    for i, (lane_a, s_a) in enumerate(centres):
        for lane_b, s_b in centres[i + 1 :]:
            assert lane_a != lane_b or abs(s_a - s_b) >= STEADY_SPACING - 1e-9


def test_steady_scenes_differ_and_materialize_on_the_default_road() -> None:
    config = HighwayConfig()
    scenes = [steady_traffic(seed) for seed in range(40)]
    assert len({sc.ego.speed for sc in scenes if sc.ego is not None}) == 40
    assert {sc.ego.lane for sc in scenes if sc.ego is not None} == {0, 1, 2}
    assert steady_traffic(3).name == "steady_s3" and steady_traffic(3, boxed=True).name == "boxed_s3"
    assert steady_traffic(3, boxed=True).vehicles != steady_traffic(3).vehicles
    for sc in scenes:
        ego, vehicles = materialize(sc, config)
        assert ego == sc.ego and vehicles == sc.vehicles


@pytest.mark.parametrize(("seed", "n_lanes"), [(-1, 3), (True, 3), (2.5, 3), (3, 1)])
def test_bad_steady_arguments_are_scenario_errors(seed: object, n_lanes: int) -> None:
    with pytest.raises(ScenarioError):
        steady_traffic(seed, n_lanes=n_lanes)  # type: ignore[arg-type]
