"""Typed configuration errors and scenario construction (no SUMO needed)."""

from __future__ import annotations

import itertools

import pytest

from gapplanner import PlannerConfig
from sim.config import HighwayConfig, SensorConfig, TrafficConfig, VehicleTypeSpec
from sim.errors import HighwayConfigError, ScenarioError
from sim.scenarios import (
    EVAL_COUNTS,
    critical_scenarios,
    evaluation_suite,
    materialize,
    random,
)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: HighwayConfig(step_length=-0.2), "step_length"),
        (lambda: HighwayConfig(step_length="fast"), "step_length"),  # type: ignore[arg-type]
        (lambda: HighwayConfig(decision_interval=0.3), "decision_interval"),
        (lambda: HighwayConfig(mode="chaos"), "mode"),  # type: ignore[arg-type]
        (lambda: HighwayConfig(gamma=1.5), "gamma"),
        (lambda: HighwayConfig(change_penalty=0.1), "change_penalty"),
        (lambda: HighwayConfig(max_gaps=0), "max_gaps"),
        (lambda: HighwayConfig(n_lanes=2.5), "n_lanes"),  # type: ignore[arg-type]
        (lambda: HighwayConfig(desired_speed=float("nan")), "desired_speed"),
        (lambda: HighwayConfig(planner=PlannerConfig(dt=0.1)), "planner.dt"),
        (lambda: SensorConfig(dropout_prob=1.0), "sensor.dropout_prob"),
        (lambda: SensorConfig(position_std=-1.0), "sensor.position_std"),
        (lambda: TrafficConfig(speed_min=40.0), "traffic.speed_min"),
        (lambda: TrafficConfig(types=()), "traffic.types"),
        (lambda: VehicleTypeSpec(id="x", sigma=2.0), "types[x].sigma"),
        (lambda: HighwayConfig.from_dict({"no_such_field": 1}), "no_such_field"),
        (lambda: HighwayConfig.from_dict({"sensor": {"range": -5}}), "sensor.range"),
        (lambda: HighwayConfig.from_dict({"planner": {"horizon": -1.0}}), "planner.horizon"),
    ],
)
def test_wrong_config_raises_typed_error_naming_the_field(make: object, field: str) -> None:
    with pytest.raises(HighwayConfigError) as err:
        make()  # type: ignore[operator]
    assert err.value.field == field
    assert field in str(err.value)


def test_defaults_are_valid_and_planner_follows_mode() -> None:
    c = HighwayConfig()
    assert c.steps_per_decision == 5
    assert c.planner_config().dt == c.step_length
    high = HighwayConfig(mode="high_level").planner_config()
    assert high.lane_change_durations == (3.0,) and high.lane_change_delays == (0.0,)


def test_evaluation_suite_is_ten_scenarios_per_count() -> None:
    suite = evaluation_suite()
    assert len(suite) == 10 * len(EVAL_COUNTS) == 80
    assert len({s.seed for s in suite}) == 80
    for n in EVAL_COUNTS:
        assert sum(s.n_vehicles == n for s in suite) == 10


def test_random_placement_is_seeded_and_keeps_clearance() -> None:
    c = HighwayConfig()
    ego_a, a = materialize(random(80, seed=5), c)
    ego_b, b = materialize(random(80, seed=5), c)
    assert (ego_a, a) == (ego_b, b)
    assert materialize(random(80, seed=6), c) != (ego_a, a)
    assert len(a) == 80
    for lane in range(c.n_lanes):
        row = sorted((p.s, p.length) for p in a if p.lane == lane)
        for (s1, l1), (s2, l2) in itertools.pairwise(row):
            assert s2 - s1 >= 0.5 * (l1 + l2) + c.traffic.min_clearance - 1e-9
    speeds = [p.desired_speed for p in a]
    assert min(speeds) >= c.traffic.speed_min and max(speeds) <= c.traffic.speed_max
    assert len({p.type_id for p in a}) == len(c.traffic.types)  # several driver behaviours


def test_too_many_vehicles_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError, match="cannot place"):
        materialize(random(400, seed=1), HighwayConfig())


def test_critical_scenarios_are_explicit() -> None:
    a, b = critical_scenarios()
    assert a.vehicle_count == 7 and b.vehicle_count == 3
    assert a.ego is not None and a.ego.lane == 2 and a.ego.speed == 20.0
    assert b.ego is not None and b.ego.lane == 0 and b.ego.speed == 22.0
    assert all(v.speed == v.desired_speed < 30.0 for v in (*(a.vehicles or ()), *(b.vehicles or ())))
