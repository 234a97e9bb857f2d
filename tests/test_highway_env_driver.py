"""The HighwayEnv driver: frame mapping, tracking controllers, a seeded smoke episode."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, GapId, Planner, PlannerConfigError, PlannerInputError
from gapplanner.integrations.highway_env_control import (
    TrackingConfig,
    lateral_command,
    longitudinal_command,
    normalised_action,
)
from gapplanner.integrations.highway_env_episode import (
    TrafficSetting,
    classify_crash,
    run_episode,
    settled_lane,
)
from gapplanner.integrations.highway_env_frame import (
    HighwayFrame,
    chord_speed,
    ego_state,
    motion_of,
    perceive,
)

highway_env = pytest.importorskip("highway_env")
from highway_env.road.road import RoadNetwork  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from gapplanner.integrations.highway_env import (  # noqa: E402
    HighwayDriverConfig,
    PlannerDriver,
    greedy_gap,
    install_idm_ego,
    make_env,
)


def fake_vehicle(
    x: float, y: float, heading: float = 0.0, speed: float = 25.0, steering: float = 0.0
) -> SimpleNamespace:
    """A stand-in with the attributes the frame reads from a highway-env vehicle."""
    action = {"steering": steering, "acceleration": 0.0}
    return SimpleNamespace(
        position=np.array([x, y]), heading=heading, speed=speed, action=action, LENGTH=5.0, WIDTH=2.0
    )


# -- frame mapping ------------------------------------------------------------------------------


def test_highway_lanes_map_onto_planner_lanes_from_the_right() -> None:
    frame = HighwayFrame(n_lanes=4)
    road = frame.road
    for hw_lane in range(4):
        y = hw_lane * 4.0  # highway-env's centre line of its lane hw_lane
        lane = frame.planner_lane(hw_lane)
        assert lane == 3 - hw_lane
        assert frame.d_of_y(y) == pytest.approx(road.lane_center(lane))
        assert frame.highway_lane(lane) == hw_lane
    assert frame.d_of_y(frame.y_of_d(1.3)) == pytest.approx(1.3)
    with pytest.raises(PlannerInputError):
        frame.planner_lane(4)


def test_the_frame_agrees_with_highway_env_lanes_and_its_right_lane() -> None:
    """highway-env's lane 3 of 4 (the one its right_lane_reward prefers) is the planner's lane 0."""
    net = RoadNetwork.straight_road_network(4)
    frame = HighwayFrame(n_lanes=4)
    for hw_lane in range(4):
        lane = net.get_lane(("0", "1", hw_lane))
        x, y = lane.position(100.0, 0.0)
        assert x == pytest.approx(100.0)
        assert frame.road.lane_of(frame.d_of_y(float(y))) == frame.planner_lane(hw_lane)
    assert frame.planner_lane(3) == 0


def test_motion_flips_lateral_speed_and_heading_into_the_planner_frame() -> None:
    frame = HighwayFrame(n_lanes=3)
    # heading +0.1 rad in highway-env turns toward +y, i.e. to the right: d decreases.
    m = motion_of(fake_vehicle(10.0, 4.0, heading=0.1, speed=20.0), frame)
    assert m.s == 10.0 and m.d == pytest.approx(6.0)
    assert m.speed_s == pytest.approx(20.0 * math.cos(0.1))
    assert m.speed_d == pytest.approx(-20.0 * math.sin(0.1))
    assert m.heading == pytest.approx(-0.1)
    # steering adds the slip angle to the course at once
    steer = motion_of(fake_vehicle(0.0, 4.0, steering=0.2, speed=20.0), frame)
    assert steer.speed_d == pytest.approx(-20.0 * math.sin(math.atan(0.5 * math.tan(0.2))))


def test_the_mapping_matches_highway_env_motion() -> None:
    """A real highway-env Vehicle steering right (+y) moves to lower d at the mapped lateral speed."""
    frame = HighwayFrame(n_lanes=4)
    v = Vehicle(None, np.array([0.0, 4.0]), heading=0.0, speed=20.0)
    v.act({"steering": 0.05, "acceleration": 0.0})
    before = motion_of(v, frame)
    v.step(0.01)
    after = motion_of(v, frame)
    assert (after.d - before.d) / 0.01 == pytest.approx(before.speed_d, rel=1e-3)
    assert after.d < before.d


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-100, 100), st.floats(-1.0, 13.0), st.floats(-0.5, 0.5)), max_size=25))
def test_perceive_always_gives_a_valid_planner_input(cars: list[tuple[float, float, float]]) -> None:
    """Overlapping (crashed, turned) cars never make the planner reject the scene."""
    frame = HighwayFrame(n_lanes=4)
    ego = fake_vehicle(0.0, 8.0)
    vehicles = [ego] + [fake_vehicle(x, y, heading=h) for x, y, h in cars]
    state, objects = perceive(vehicles, ego, frame, sensor_range=80.0)
    assert all(o.id != "v0" for o in objects)
    Planner(road=frame.road).plan(state, objects)  # raises PlannerInputError on an invalid scene


def test_perceive_keeps_far_cars_out_and_uses_the_turned_bounding_box() -> None:
    frame = HighwayFrame(n_lanes=4)
    ego = fake_vehicle(0.0, 8.0)
    turned = fake_vehicle(30.0, 4.0, heading=math.pi / 2)
    _, objects = perceive([ego, turned, fake_vehicle(200.0, 0.0)], ego, frame, sensor_range=80.0)
    assert [o.id for o in objects] == ["v1"]
    assert objects[0].length == pytest.approx(2.0) and objects[0].width == pytest.approx(5.0)


def test_ego_state_clips_onto_the_road_and_keeps_the_given_accelerations() -> None:
    frame = HighwayFrame(n_lanes=2)
    state = ego_state(fake_vehicle(5.0, -2.3), frame, accel=1.5, lat_accel=-0.2)
    assert isinstance(state, EgoState)
    assert state.d == pytest.approx(8.0) and state.accel == 1.5 and state.lat_accel == -0.2


# -- controllers -------------------------------------------------------------------------------


def test_longitudinal_command_is_feed_forward_plus_feedback_and_clipped() -> None:
    cfg = TrackingConfig(speed_gain=1.0, position_gain=0.5)
    assert longitudinal_command(10.0, 20.0, 0.5, 10.0, 20.0, cfg) == pytest.approx(0.5)
    assert longitudinal_command(12.0, 21.0, 0.5, 10.0, 20.0, cfg) == pytest.approx(0.5 + 1.0 + 1.0)
    assert longitudinal_command(0.0, 0.0, -9.0, 0.0, 10.0, cfg) == -cfg.max_decel


def test_normalised_action_inverts_highway_env_lmap_and_flips_steering() -> None:
    from highway_env import utils

    cfg = TrackingConfig()
    action = normalised_action(2.0, 0.3, cfg)
    assert utils.lmap(action[0], [-1, 1], [-6.0, 6.0]) == pytest.approx(2.0)
    assert utils.lmap(action[1], [-1, 1], [-math.pi / 4, math.pi / 4]) == pytest.approx(-0.3)
    assert np.all(np.abs(normalised_action(99.0, -9.0, cfg)) <= 1.0)


def test_lateral_controller_converges_onto_an_offset_straight_path() -> None:
    """A real highway-env kinematic bicycle at 30 m/s, 15 Hz, starting 3 m right of a straight
    path (planner frame: d_ref = 3 m above), settles onto it within 3 s without overshooting
    by more than 5 cm, heading back along the road."""
    frame = HighwayFrame(n_lanes=4)
    cfg = TrackingConfig()
    v = Vehicle(None, np.array([0.0, frame.y_of_d(6.0)]), heading=0.0, speed=30.0)
    d_ref, dt = 9.0, 1.0 / 15.0
    history = []
    for _ in range(int(6.0 / dt)):
        m = motion_of(v, frame)
        steering = lateral_command(d_ref, 0.0, m.d, m.heading, v.speed, cfg)
        action = normalised_action(0.0, steering, cfg)
        v.act({"steering": float(action[1]) * math.pi / 4, "acceleration": 0.0})
        v.step(dt)
        history.append(motion_of(v, frame))
    assert max(h.d for h in history) <= d_ref + 0.05
    assert all(abs(h.d - d_ref) < 0.1 for h in history[int(3.0 / dt) :])
    assert abs(history[-1].heading) < 1e-2 and abs(history[-1].d - d_ref) < 1e-2


def test_tracking_config_rejects_bad_gains() -> None:
    with pytest.raises(PlannerConfigError, match="speed_gain"):
        TrackingConfig(speed_gain=-1.0)


# -- episodes ----------------------------------------------------------------------------------


def test_smoke_episode_with_the_planner_driver() -> None:
    env = make_env(vehicles_count=20, duration=3.0)
    env.reset(seed=3)
    driver = PlannerDriver()
    driver.reset(env)
    x0 = float(env.unwrapped.vehicle.position[0])
    steps = 0
    while True:
        action = driver.act(env)
        assert action.shape == (2,) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    assert steps == 45  # 3 s at 15 Hz
    assert env.unwrapped.vehicle.position[0] > x0 + 50.0
    assert driver.stats.plans >= 3 and driver.trajectory is not None
    assert isinstance(driver.chosen_gap, GapId)


def test_the_driver_refuses_a_policy_frequency_below_the_simulation_frequency() -> None:
    import gymnasium

    env = gymnasium.make("highway-v0", config={"action": {"type": "ContinuousAction"}, "policy_frequency": 5})
    env.reset(seed=0)
    with pytest.raises(PlannerConfigError, match="policy_frequency"):
        PlannerDriver().reset(env)
    five = {"action": {"type": "ContinuousAction"}, "policy_frequency": 15}  # +-5 m/s^2, not +-6
    env = gymnasium.make("highway-v0", config=five)
    env.reset(seed=0)
    with pytest.raises(PlannerConfigError, match="ranges"):
        PlannerDriver().reset(env)


def test_idm_ego_replaces_the_ego_and_ignores_the_action() -> None:
    from highway_env.vehicle.behavior import IDMVehicle

    states = []
    for action in (np.array([-1.0, 1.0]), np.array([1.0, -1.0])):
        env = make_env(vehicles_count=10, duration=1.0)
        env.reset(seed=1)
        old = env.unwrapped.vehicle
        ego = install_idm_ego(env, 30.0)
        assert isinstance(ego, IDMVehicle) and env.unwrapped.vehicle is ego and ego.target_speed == 30.0
        assert old not in env.unwrapped.road.vehicles and ego in env.unwrapped.road.vehicles
        for _ in range(5):
            env.step(action)
        states.append((*ego.position, ego.heading, ego.speed))
    assert states[0] == states[1]  # opposite actions, the same motion: the action is ignored


def test_run_episode_reports_metrics_for_both_drivers() -> None:
    setting = TrafficSetting("tiny", vehicles_count=10, duration=2.0)
    for driver in ("planner", "idm"):
        m = run_episode(driver, setting, seed=5)
        assert m.driver == driver
        assert 2.0 - 1e-9 <= m.time <= 2.0 + 1.0 / 15.0 + 1e-9  # highway-env ends at time >= duration
        assert 15.0 < m.mean_speed < 35.0
        assert not m.crashed and m.crash_kind == "none"
    with pytest.raises(PlannerConfigError):
        run_episode("human", setting, seed=0)


def test_crash_classification_and_settled_lane() -> None:
    frame = HighwayFrame(n_lanes=4)
    ego = fake_vehicle(100.0, 4.0)
    assert classify_crash(ego, fake_vehicle(95.5, 4.3), frame).kind == "struck_from_behind"
    assert classify_crash(ego, fake_vehicle(104.0, 3.8), frame).kind == "rear_end"
    assert classify_crash(ego, fake_vehicle(101.0, 6.5), frame).kind == "side"
    assert settled_lane(frame.road.lane_center(2), frame, 1) == 2
    assert settled_lane(frame.road.lane_center(2) - 1.6, frame, 1) == 1  # mid-change: unchanged


def test_greedy_gap_prefers_the_fastest_reachable_gap() -> None:
    from gapplanner import ObjectState, PlannerConfig

    frame = HighwayFrame(n_lanes=3)
    planner = Planner(PlannerConfig(desired_speed=30.0), frame.road)
    ego = EgoState(s=0.0, d=frame.road.lane_center(1), speed=25.0)
    slow = ObjectState("slow", s=30.0, speed=18.0, d=frame.road.lane_center(1))
    result = planner.plan(ego, [slow])
    choice = greedy_gap(result)
    assert choice is not None and choice.lane != 1  # an open neighbour lane beats the slow leader
    assert greedy_gap(planner.plan(ego, [slow])) == choice


def test_the_selector_hook_chooses_the_gap() -> None:
    """A selector that always keeps the own lane is asked at every decision and keeps the ego in it."""
    from gapplanner import PlanResult

    calls: list[int] = []

    def own_lane(result: PlanResult) -> GapId | None:
        calls.append(result.ego_lane)
        own = [p for p in result.reachable if p.gap.lane == result.ego_lane]
        return own[0].gap.id if own else None

    env = make_env(vehicles_count=20, duration=3.0)
    env.reset(seed=3)
    driver = PlannerDriver(selector=own_lane)
    driver.reset(env)
    lane = env.unwrapped.vehicle.lane_index
    while True:
        _, _, terminated, truncated, _ = env.step(driver.act(env))
        assert env.unwrapped.vehicle.lane_index == lane
        if terminated or truncated:
            break
    assert len(calls) >= 3 and set(calls) == {HighwayFrame().planner_lane(lane[2])}


def test_a_stopped_ego_backs_off_a_leader_reversing_into_it() -> None:
    """HighwayEnv's IDM cars reverse when stopped too close to their leader (dense seed 8 of the
    benchmark: the leader backed 4 m into the stopped ego); the guard reverses the ego with it and
    a stopped ego plans with the jam distance."""
    env = make_env(vehicles_count=1, duration=5.0)
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    ego.speed = 0.0
    other = next(v for v in u.road.vehicles if v is not ego)
    other.position = ego.position + np.array([8.0, 0.0])
    other.speed = -1.5
    driver = PlannerDriver()
    driver.reset(env)
    action = driver.act(env)
    accel = (action[0] + 1.0) / 2.0 * 12.0 - 6.0  # the +-6 m/s^2 range of highway_config
    assert accel == pytest.approx(driver.config.tracking.speed_gain * -1.5)
    assert driver.stats.reverse_steps == 1 and driver.stats.jam_switches == 1
    other.speed = 0.0
    driver.act(env)
    assert driver.stats.reverse_steps == 1  # a leader at rest: the plan drives again


# -- hard-braking leaders (dense seed 77) -------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 40.0),
    st.floats(-8.0, -0.01),
    st.floats(0.5, 10.0),
    st.floats(0.0, 1.0),
)
def test_the_chord_speed_never_puts_a_braking_vehicle_ahead_of_its_path(
    speed: float, accel: float, horizon: float, fraction: float
) -> None:
    """At the chord speed a constant-speed prediction is behind the braking vehicle (``v t +
    a t^2 / 2`` until it stops) at every time of the horizon and meets it at the end."""
    v_eff = chord_speed(speed, accel, horizon)

    def path(t: float) -> float:
        stop = speed / -accel
        return speed * min(t, stop) + 0.5 * accel * min(t, stop) ** 2

    t = fraction * horizon
    assert 0.0 <= v_eff <= speed
    assert v_eff * t <= path(t) + 1e-9
    assert v_eff * horizon == pytest.approx(path(horizon), abs=1e-9)


def test_chord_speed_of_dense_seed_77s_leader() -> None:
    """23.12 m/s at -6 m/s^2 stops after 3.85 s and 44.5 m: 7.42 m/s over the 6 s horizon."""
    assert chord_speed(23.12, -6.0, 6.0) == pytest.approx(23.12**2 / 12.0 / 6.0)
    assert chord_speed(20.0, -1.0, 6.0) == pytest.approx(20.0 - 3.0)  # still moving at 6 s
    assert chord_speed(20.0, 0.5, 6.0) == 20.0


def test_perceive_predicts_hard_braking_vehicles_ahead_by_their_chord_speed() -> None:
    frame = HighwayFrame(n_lanes=3)
    ego = fake_vehicle(100.0, 4.0)
    braking_ahead = fake_vehicle(140.0, 4.0, speed=23.0)
    braking_ahead.action["acceleration"] = -6.0
    mild_ahead = fake_vehicle(160.0, 0.0, speed=23.0)
    mild_ahead.action["acceleration"] = -0.5
    braking_behind = fake_vehicle(60.0, 4.0, speed=30.0)
    braking_behind.action["acceleration"] = -6.0
    cars = [ego, braking_ahead, mild_ahead, braking_behind]
    _, plain = perceive(cars, ego, frame, 150.0)
    assert [o.speed for o in plain] == pytest.approx([23.0, 30.0, 23.0])  # sorted by distance
    _, seen = perceive(cars, ego, frame, 150.0, braking_threshold=1.0, horizon=6.0)
    speeds = {o.id: o.speed for o in seen}
    assert speeds["v1"] == pytest.approx(chord_speed(23.0, -6.0, 6.0))
    assert speeds["v2"] == pytest.approx(23.0)  # braking below the threshold
    assert speeds["v3"] == pytest.approx(30.0)  # behind the ego: its present speed
    with pytest.raises(PlannerConfigError):
        HighwayDriverConfig(braking_threshold=0.0)


def _leader_braking_to_a_stop(config: HighwayDriverConfig) -> tuple[bool, float]:
    """Dense seed 77's situation on one lane: the ego at 25 m/s, 47 m (bumpers) behind a car at
    23.1 m/s that brakes at 6 m/s^2 (HighwayEnv's ``IDMVehicle.ACC_MAX``) to a standstill.
    Returns (crashed, smallest bumper gap [m])."""
    env = make_env(vehicles_count=1, duration=8.0, lanes_count=1)
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    ego.speed = 25.0
    leader = next(v for v in u.road.vehicles if v is not ego)
    leader.position = ego.position + np.array([52.0, 0.0])
    leader.heading, leader.lane_index, leader.speed = ego.heading, ego.lane_index, 23.1
    dt = 1.0 / u.config["simulation_frequency"]

    def brake(action: object = None) -> None:
        leader.action = {"steering": 0.0, "acceleration": -min(6.0, max(float(leader.speed), 0.0) / dt)}

    leader.act = brake
    driver = PlannerDriver(config)
    driver.reset(env)
    smallest = math.inf
    while True:
        _, _, terminated, truncated, info = env.step(driver.act(env))
        smallest = min(smallest, float(leader.position[0] - ego.position[0]) - 5.0)
        if info["crashed"] or terminated or truncated:
            break
    env.close()
    return bool(info["crashed"]), smallest


def test_the_ego_stops_behind_a_leader_braking_hard_to_a_standstill() -> None:
    """The cause of dense seed 77's rear-end collision, constructed: predicted at its present
    speed, the braking leader looks 95 m further on after 6 s than where it stops, the ego
    brakes a second too late and hits it after 4.3 s; predicted at its chord speed, the ego
    stops behind it."""
    crashed, smallest = _leader_braking_to_a_stop(HighwayDriverConfig())
    assert not crashed and smallest > 2.0
    crashed, _ = _leader_braking_to_a_stop(HighwayDriverConfig(braking_threshold=math.inf))
    assert crashed
