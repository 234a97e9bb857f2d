"""The CommonRoad adapter: road building, perception, the KS ego, the closed loop and the checks.

The scenarios are in ``tests/data/commonroad/`` (README there). The drivability checker runs
in process (``commonroad-io<2026``, as pyproject pins it): its tests never skip.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad")

from commonroad.common.file_reader import CommonRoadFileReader

from gapplanner.integrations.commonroad import (
    CommonRoadInputError,
    DriveConfig,
    GreedySelector,
    ObstacleTable,
    build_route_road,
    desired_speed,
    drive,
    perceive,
)
from gapplanner.integrations.commonroad_check import (
    check_reference,
    check_run,
    check_solution,
    solution_from_states,
    write_solution,
)
from gapplanner.integrations.commonroad_vehicle import (
    PlannedPath,
    rear_state,
    track_step,
    vehicle_parameters,
)
from gapplanner.records import Trajectory
from gapplanner.reference_path import ReferencePath

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "commonroad"
EXID = DATA / "DEU_AachenBrand-1_431052_T-1127.cr.xml"
HIGHD = DATA / "DEU_LocationAUpper26-1_261805_T-1880.cr.xml"
CHECK_MODULE = "gapplanner.integrations.commonroad_check"


def _open(path: Path) -> tuple[object, object]:
    return CommonRoadFileReader(str(path)).open()


def _problem(problems: object) -> object:
    return next(iter(problems.planning_problem_dict.values()))  # type: ignore[attr-defined]


def test_highd_road_is_three_straight_lanes_with_the_ego_on_its_lanelet() -> None:
    scenario, problems = _open(HIGHD)
    route = build_route_road(scenario, problems)
    assert route.road.n_lanes == 3
    assert route.road.lane_width == pytest.approx(3.8, abs=0.15)
    assert all(ext == ((0.0, pytest.approx(route.reference.length)),) for ext in route.lane_extents)
    init = _problem(problems).initial_state  # type: ignore[attr-defined]
    s, d = route.reference.project(np.asarray(init.position)[None, :])
    # the ego's lanelet holds the centre of the ego's lane
    assert route.road.lane_of(float(d[0])) == route.ego_lane
    assert abs(float(d[0]) - route.road.lane_center(route.ego_lane)) < 0.5 * route.road.lane_width
    # the goal lies ahead on a lane of the road
    assert route.goal_s is not None and route.goal_s > float(s[0])
    assert len(route.goal_lanes) == 1


def test_exid_route_follows_successors_from_the_ego_lanelet_to_the_goal() -> None:
    scenario, problems = _open(EXID)
    route = build_route_road(scenario, problems)
    network = scenario.lanelet_network  # type: ignore[attr-defined]
    ids = route.lanelet_ids
    for a, b in itertools.pairwise(ids):
        assert b in network.find_lanelet_by_id(a).successor
    init = _problem(problems).initial_state  # type: ignore[attr-defined]
    assert set(network.find_lanelet_by_position([init.position])[0]) & set(ids)
    assert not route.reference.is_straight  # a curved carriageway


def test_perception_sees_only_the_current_step_within_range() -> None:
    scenario, problems = _open(HIGHD)
    route = build_route_road(scenario, problems)
    ego_s = 150.0
    ego_xy = route.reference.to_cartesian(np.array([ego_s]), np.array([route.road.lane_center(1)]))[0]
    objects = perceive(ObstacleTable.from_scenario(scenario), route, 10, ego_xy, ego_s, 60.0)
    recorded = [o for o in objects if not o.id.startswith("closed")]
    assert recorded
    for obj in recorded:
        obstacle = scenario.obstacle_by_id(int(obj.id))  # type: ignore[attr-defined]
        now = obstacle.state_at_time(10)
        s, _ = route.reference.project(np.asarray(now.position)[None, :])
        assert obj.s == pytest.approx(float(s[0]))
        assert abs(obj.s - ego_s) <= 60.0
        # speed from the displacement since step 9, not the recorded future
        before = obstacle.state_at_time(9)
        if before is not None:
            step = float(np.hypot(*(np.asarray(now.position) - np.asarray(before.position))))
            assert math.hypot(obj.speed, obj.lat_speed) == pytest.approx(step / scenario.dt, rel=1e-6)  # type: ignore[attr-defined]
        assert obj.length == pytest.approx(obstacle.obstacle_shape.length)
    # a vehicle that enters later is not seen yet
    late = [o for o in scenario.dynamic_obstacles if o.initial_state.time_step > 10]  # type: ignore[attr-defined]
    assert late and not ({str(o.obstacle_id) for o in late} & {o.id for o in recorded})


def test_bad_inputs_raise_typed_errors_naming_them() -> None:
    scenario, problems = _open(HIGHD)
    problem = _problem(problems)
    with pytest.raises(CommonRoadInputError, match="planning_problem"):
        build_route_road(scenario, None)
    off_road = copy.deepcopy(problem)
    off_road.initial_state.position = np.array([100.0, 500.0])  # type: ignore[attr-defined]
    with pytest.raises(CommonRoadInputError, match=r"initial_state\.position"):
        build_route_road(scenario, off_road)
    backwards = copy.deepcopy(problem)
    backwards.initial_state.orientation = 0.0  # type: ignore[attr-defined]  # the lanes run towards -x
    with pytest.raises(CommonRoadInputError, match="lanelet_network"):
        build_route_road(scenario, backwards)
    shapeless = copy.deepcopy(scenario)
    shapeless.dynamic_obstacles[0]._obstacle_shape = None  # type: ignore[attr-defined]
    with pytest.raises(CommonRoadInputError, match="obstacle_shape"):
        ObstacleTable.from_scenario(shapeless)


def test_ks_ego_tracks_a_straight_plan_at_constant_speed() -> None:
    params, model = vehicle_parameters(2)
    reference = ReferencePath.straight(500.0)
    t = np.arange(16, dtype=np.float64) * 0.2
    plan = Trajectory(
        t=t,
        s=10.0 + 20.0 * t,
        d=np.full(16, 2.0),
        speed=np.full(16, 20.0),
        accel=np.zeros(16),
        jerk=np.zeros(15),
        lat_speed=np.zeros(16),
        lat_accel=np.zeros(16),
        lat_jerk=np.zeros(15),
    )
    path = PlannedPath.from_trajectory(plan, reference, 0.0, params.rear)
    x = rear_state(np.array([10.0, 2.0]), 0.0, 20.0, params.rear)
    for k in range(20):
        x, accel = track_step(x, path, 0.1 * k, 0.1, params, model)
        assert accel == pytest.approx(0.0, abs=1e-9)
    # 2 s at 20 m/s on the line y = 2
    assert x[0] + params.rear == pytest.approx(50.0, abs=1e-6)
    assert x[1] == pytest.approx(2.0, abs=1e-9)
    assert x[2] == pytest.approx(0.0, abs=1e-9)


def test_desired_speed_is_the_top_of_the_goal_velocity_interval() -> None:
    _, problems = _open(EXID)
    problem = _problem(problems)
    interval = problem.goal.state_list[0].velocity  # type: ignore[attr-defined]
    assert desired_speed(problem) == pytest.approx(interval.end - 1.0)


@pytest.fixture(scope="module")
def exid_run() -> tuple[object, object, object]:
    scenario, problems = _open(EXID)
    run = drive(scenario, problems, config=DriveConfig(max_seconds=6.0))
    return scenario, problems, run


def test_closed_loop_reaches_the_exid_goal_with_a_state_every_step(exid_run: tuple) -> None:
    _, problems, run = exid_run
    assert run.status == "goal"
    steps = [s.time_step for s in run.states]
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    init = _problem(problems).initial_state  # type: ignore[attr-defined]
    first = run.states[0]
    assert (first.x, first.y, first.velocity) == (init.position[0], init.position[1], init.velocity)
    # one cycle per replanning period of 0.2 s (the exiD step) until the goal
    assert len(run.cycle_s) == len(run.states) - 1
    assert _problem(problems).goal.is_reached  # type: ignore[attr-defined]


def test_custom_selector_is_called_every_cycle_and_none_drives_the_fallback() -> None:
    scenario, problems = _open(EXID)
    calls: list[int] = []

    def always_fallback(result: object) -> None:
        calls.append(len(result.reachable))  # type: ignore[attr-defined]
        return None

    run = drive(scenario, problems, selector=always_fallback, config=DriveConfig(max_seconds=1.0))
    assert len(calls) == len(run.cycle_s) == 5
    # the fallback brakes: the speed falls
    assert run.states[-1].velocity < run.states[0].velocity


def test_greedy_selector_prefers_goal_lanes_then_speed() -> None:
    scenario, problems = _open(EXID)
    run = drive(scenario, problems, config=DriveConfig(max_seconds=0.4, keep_plans=True))
    _, result, choice = run.plans[0]
    speeds = {
        g.gap.id: float(np.mean(g.trajectory.speed)) for g in result.reachable if g.trajectory is not None
    }
    assert speeds
    # without goal lanes: the fastest reachable gap
    picked = GreedySelector()(result)
    assert picked is not None and speeds[picked] >= max(speeds.values()) - 0.05
    # the run's selector: the fastest of the goal lanes' reachable gaps
    in_goal = {gid: v for gid, v in speeds.items() if gid.lane in run.route.goal_lanes}
    assert in_goal and choice in in_goal
    assert in_goal[choice] >= max(in_goal.values()) - 0.05
    # nothing reachable: no gap
    assert GreedySelector()(replace(result, gaps=())) is None


def test_solution_is_written_as_commonroad_xml(exid_run: tuple, tmp_path: Path) -> None:
    from commonroad.common.solution import CommonRoadSolutionReader, VehicleModel, VehicleType

    scenario, problems, run = exid_run
    problem_id = next(iter(problems.planning_problem_dict))
    solution = solution_from_states(scenario, problem_id, run.as_json()["states"])
    write_solution(solution, str(tmp_path), "run.xml")
    back = CommonRoadSolutionReader.open(str(tmp_path / "run.xml")).planning_problem_solutions[0]
    assert back.vehicle_model == VehicleModel.KS and back.vehicle_type == VehicleType.BMW_320i
    assert len(back.trajectory.state_list) == len(run.states)
    assert back.trajectory.state_list[-1].velocity == pytest.approx(run.states[-1].velocity)


def test_drivability_checker_accepts_the_reference_and_our_exid_run(exid_run: tuple) -> None:
    scenario, problems, run = exid_run
    reference = check_reference(str(EXID), str(EXID.with_name(EXID.name.replace(".cr.xml", ".solution.xml"))))
    assert reference.success, reference.messages
    problem_id = next(iter(problems.planning_problem_dict))
    report = check_solution(
        scenario, problems, solution_from_states(scenario, problem_id, run.as_json()["states"])
    )
    assert report.success, report.messages
    assert (report.collision_free, report.road_compliant, report.feasible, report.goal_reached) == (
        True,
        True,
        True,
        True,
    )


def test_drivability_checker_flags_a_run_that_leaves_the_road(exid_run: tuple) -> None:
    _, _, run = exid_run
    record = run.as_json()
    for i, state in enumerate(record["states"][1:], start=1):
        state["y"] += 4.0 * i  # drifts sideways off the carriageway (40 m in 2 s), infeasibly fast
    report = check_run(str(EXID), record)
    assert report.success is False
    assert report.feasible is False
    assert report.road_compliant is False


def test_checker_command_line_judges_a_run_file(exid_run: tuple, tmp_path: Path) -> None:
    _, _, run = exid_run
    run_file = tmp_path / "run.json"
    run_file.write_text(json.dumps(run.as_json()))
    out = subprocess.run(
        [sys.executable, "-m", CHECK_MODULE, str(EXID), str(run_file)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    verdict = json.loads(out.stdout.strip().splitlines()[-1])
    assert verdict["success"] is True and verdict["collision_free"] is True


def test_observe_is_ego_state_and_perceive_in_one_projection() -> None:
    from gapplanner.integrations.commonroad_road import ego_state, observe

    scenario, problems = _open(HIGHD)
    route = build_route_road(scenario, problems)
    table = ObstacleTable.from_scenario(scenario)
    params, _ = vehicle_parameters(2)
    centre = route.reference.to_cartesian(np.array([150.0]), np.array([route.road.lane_center(1)]))[0]
    ego, objects = observe(table, route, 12, (centre, math.pi, 20.0, 0.5, 0.1), params, 80.0)
    alone = ego_state(route, centre, math.pi, 20.0, 0.5, params, 0.1)
    assert ego == alone
    assert objects == perceive(table, route, 12, centre, alone.s, 80.0)


# --------------------------------------------------------------------------- curved roads


def _arc_scenario(radius: float, speed: float, goal_speeds: tuple[float, float]) -> tuple[object, object]:
    """Two same-direction lanelets (3.5 m) along a left-turning arc of ``radius`` [m] over 60
    degrees, the ego at ``speed`` [m/s] in the right one, 30 m in; the goal asks for
    ``goal_speeds`` [m/s] from 5 s on."""
    from commonroad.common.util import Interval
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.scenario import Scenario
    from commonroad.scenario.state import CustomState, InitialState

    theta = np.radians(np.arange(0.0, 60.01, 0.5))

    def line(r: float) -> np.ndarray:
        return np.c_[r * np.sin(theta), radius - r * np.cos(theta)]

    w = 3.5
    right = Lanelet(line(radius + w), line(radius + 0.5 * w), line(radius), 1, adjacent_left=2,
                    adjacent_left_same_direction=True)  # fmt: skip
    left = Lanelet(line(radius + 2 * w), line(radius + 1.5 * w), line(radius + w), 2, adjacent_right=1,
                   adjacent_right_same_direction=True)  # fmt: skip
    scenario = Scenario(dt=0.1)
    scenario.add_objects([right, left])
    start = line(radius + 0.5 * w)[int(np.searchsorted(radius * theta, 30.0))]
    heading = 30.0 / radius
    init = InitialState(position=start, orientation=heading, velocity=speed, time_step=0, yaw_rate=0.0,
                        slip_angle=0.0, acceleration=0.0)  # fmt: skip
    goal = GoalRegion([CustomState(time_step=Interval(50, 200), velocity=Interval(*goal_speeds))])
    return scenario, PlanningProblemSet([PlanningProblem(1, init, goal)])


def test_the_exid_route_is_a_curved_road_with_the_curvature_check_live() -> None:
    from gapplanner.curved_road import CurvedRoad

    scenario, problems = _open(EXID)
    route = build_route_road(scenario, problems)
    assert isinstance(route.road, CurvedRoad) and not route.road.is_straight
    s = np.linspace(0.0, route.reference.length, 500)
    assert 0.0 < float(np.abs(route.road.curvature(s)).max()) < 1.0e-3  # smoothed map noise
    run = drive(scenario, problems, config=DriveConfig(max_seconds=0.4, keep_plans=True))
    assert run.plans[0][1].road is run.route.road and not run.route.road.is_straight


def test_a_candidate_too_fast_for_the_curve_is_rejected_for_curvature() -> None:
    """Radius 300 m at 30 m/s: 3 m/s^2 centripetal > max_lat_accel 1.5 m/s^2, so no gap is
    reachable and the reason is "curvature"; at 12 m/s (0.5 m/s^2) the own lane is reachable."""
    fast = drive(
        *_arc_scenario(300.0, 30.0, (28.0, 32.0)), config=DriveConfig(max_seconds=0.2, keep_plans=True)
    )
    assert not fast.route.road.is_straight
    np.testing.assert_allclose(fast.route.road.curvature(np.array([50.0, 100.0])), 1.0 / 300.0, rtol=5e-2)
    _, result, choice = fast.plans[0]
    assert result.gaps and not result.reachable and choice is None
    assert "curvature" in {g.reason for g in result.gaps}
    slow = drive(
        *_arc_scenario(300.0, 12.0, (10.0, 14.0)), config=DriveConfig(max_seconds=0.2, keep_plans=True)
    )
    _, result, choice = slow.plans[0]
    own = [g for g in result.reachable if g.gap.lane == result.ego_lane]
    assert own and choice is not None


def test_rear_threat_is_a_faster_follower_in_the_own_lane_within_the_ttc() -> None:
    from gapplanner.integrations.commonroad import REAR_TTC, rear_threat
    from gapplanner.records import EgoState, ObjectState

    ego = EgoState(s=100.0, d=1.75, speed=10.0, length=4.5, width=1.8)

    def follower(gap: float, speed: float, d: float = 1.75) -> ObjectState:
        return ObjectState(id="f", s=100.0 - 4.5 - gap, d=d, speed=speed, length=4.5, width=1.8)

    closing = 8.0  # m/s
    assert rear_threat(ego, [follower(0.9 * REAR_TTC * closing, 10.0 + closing)], lane=0)
    assert not rear_threat(ego, [follower(1.1 * REAR_TTC * closing, 10.0 + closing)], lane=0)
    assert not rear_threat(ego, [follower(5.0, 9.0)], lane=0)  # slower: falls back
    assert not rear_threat(ego, [follower(5.0, 30.0, d=5.25)], lane=0)  # the next lane
    ahead = ObjectState(id="a", s=120.0, d=1.75, speed=30.0, length=4.5, width=1.8)
    assert not rear_threat(ego, [ahead], lane=0)


def test_the_tabulated_projection_matches_the_reference_path() -> None:
    from gapplanner.integrations.commonroad_projection import RouteProjection

    scenario, problems = _arc_scenario(300.0, 20.0, (18.0, 22.0))
    route = build_route_road(scenario, problems)
    exid = build_route_road(*_open(EXID))
    highd = build_route_road(*_open(HIGHD))
    assert route.projection is not None and exid.projection is not None and highd.projection is not None
    rng = np.random.default_rng(3)
    for reference in (route.reference, exid.reference, highd.reference):
        s = rng.uniform(-10.0, reference.length + 10.0, 400)  # beyond both ends too
        d = rng.uniform(-3.0, 10.0, 400)
        xy = reference.to_cartesian(s, d)
        s_fast, d_fast, heading = RouteProjection.of(reference).project(xy)
        s_exact, d_exact = reference.project(xy)
        np.testing.assert_allclose(s_fast, s_exact, atol=1e-4)
        np.testing.assert_allclose(d_fast, d_exact, atol=1e-4)
        np.testing.assert_allclose(heading, reference.heading(s_exact), atol=1e-5)


def test_lane_closures_trimmed_against_nearby_bodies_equal_those_against_all() -> None:
    """``_closures`` hands ``lane_boundary_obstacles`` only the bodies near a closed stretch:
    on the exiD route with a lane that starts and ends and one that ends (an on-ramp, a
    merge) the virtual obstacles equal those trimmed against every body, for random windows
    and bodies (some inside the closed stretches)."""
    from gapplanner.curved_road import CurvedRoad
    from gapplanner.integrations.commonroad_road import _near_closed
    from gapplanner.records import ObjectState

    exid = build_route_road(*_open(EXID))
    extents = ((-math.inf, math.inf), (50.0, 250.0), (-math.inf, 120.0))
    road = CurvedRoad(exid.reference, exid.road.lane_width, extents)
    route = replace(exid, road=road)
    rng = np.random.default_rng(7)
    length = route.reference.length
    closed_seen = 0
    for case in range(300):
        ego_s = float(rng.uniform(0.0, length))
        lo, hi = ego_s - 150.0, ego_s + 150.0
        bodies = [
            ObjectState(
                id=f"o{i}",
                s=float(rng.uniform(lo - 20.0, hi + 20.0)),
                d=float(rng.uniform(0.0, road.n_lanes * road.lane_width)),
                speed=20.0,
                length=float(rng.uniform(3.0, 15.0)),
                width=1.8,
            )
            for i in range(int(rng.integers(0, 40)))
        ]
        full = road.lane_boundary_obstacles(lo, hi, around=bodies)
        near = _near_closed(route, lo, hi, bodies)
        if near is None:
            assert full == [], case
            continue
        closed_seen += 1
        assert len(near) <= len(bodies)
        assert road.lane_boundary_obstacles(lo, hi, around=near) == full, case
    assert closed_seen > 50  # the windows met closed lanes often


def test_the_dense_path_sampling_is_scipy_s_hermite_spline_and_np_interp() -> None:
    from scipy.interpolate import CubicHermiteSpline

    from gapplanner.integrations.commonroad_vehicle import _sample

    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.1, 0.4, 16)) - 0.1
    s, s_dot = np.cumsum(rng.uniform(0.0, 8.0, 16)), rng.uniform(0.0, 40.0, 16)
    d, d_dot = rng.uniform(-2.0, 9.0, 16), rng.uniform(-1.5, 1.5, 16)
    query = np.concatenate([[t[0]], np.sort(rng.uniform(t[0], t[-1], 200)), t[1:-1], [t[-1]]])
    query.sort()
    out = _sample(t, s, s_dot, d, d_dot, query)
    np.testing.assert_allclose(out[0], CubicHermiteSpline(t, s, s_dot)(query), rtol=0, atol=1e-9)
    np.testing.assert_allclose(out[1], CubicHermiteSpline(t, d, d_dot)(query), rtol=0, atol=1e-9)
    np.testing.assert_allclose(out[2], np.interp(query, t, s_dot), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[3], np.interp(query, t, d_dot), rtol=0, atol=1e-12)


def test_the_tabulated_cartesian_map_matches_the_reference_path_and_inverts_the_projection() -> None:
    """``RouteProjection.to_cartesian`` (the dense path's map) against ``ReferencePath`` on a
    curved route (radius 300 m) and on exiD, beyond both ends too; and a planned path made
    through it lies within 0.1 mm of the one made through ``ReferencePath``."""
    from gapplanner.integrations.commonroad_projection import RouteProjection

    scenario, problems = _arc_scenario(300.0, 20.0, (18.0, 22.0))
    rng = np.random.default_rng(5)
    for route in (build_route_road(scenario, problems), build_route_road(*_open(EXID))):
        reference = route.reference
        table = RouteProjection.of(reference)
        s = rng.uniform(-10.0, reference.length + 10.0, 400)
        d = rng.uniform(-3.0, 12.0, 400)
        xy, heading, kappa = table.to_cartesian(s, d)
        np.testing.assert_allclose(xy, reference.to_cartesian(s, d), rtol=0, atol=1e-4)
        np.testing.assert_allclose(heading, reference.heading(s), rtol=0, atol=1e-5)
        inside = (s >= 0.0) & (s <= reference.length)
        np.testing.assert_allclose(kappa[inside], reference.curvature(s[inside]), rtol=0, atol=1e-5)
        s_back, d_back, _ = table.project(xy)
        np.testing.assert_allclose(s_back, s, rtol=0, atol=1e-4)
        np.testing.assert_allclose(d_back, d, rtol=0, atol=1e-4)
        t = np.arange(16, dtype=np.float64) * 0.2
        plan = Trajectory(
            t=t,
            s=40.0 + 25.0 * t + 0.5 * t**2,
            d=2.0 + 0.25 * t**2,
            speed=25.0 + t,
            accel=np.ones(16),
            jerk=np.zeros(15),
            lat_speed=0.5 * t,
            lat_accel=np.full(16, 0.5),
            lat_jerk=np.zeros(15),
        )
        params, _ = vehicle_parameters(2)
        fast = PlannedPath.from_trajectory(plan, reference, 1.0, params.rear, table)
        exact = PlannedPath.from_trajectory(plan, reference, 1.0, params.rear)
        np.testing.assert_allclose(fast.rear_xy, exact.rear_xy, rtol=0, atol=1e-4)
        np.testing.assert_allclose(fast.speed, exact.speed, rtol=0, atol=1e-4)
        np.testing.assert_allclose(fast.arc, exact.arc, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(fast.t, exact.t)
