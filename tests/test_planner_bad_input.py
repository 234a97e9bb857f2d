"""Bad input at every public entry point raises a typed error naming the offending field.

Found by probing the public API: before these checks some of these calls silently returned
"safe"/"clear" results on garbage (a NaN trajectory had no conflicts, a NaN speed had infinite
ttc), others leaked numpy/solver exceptions.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gapplanner import (
    CostWeights,
    EgoState,
    GapId,
    ObjectState,
    Planner,
    PlannerConfig,
    PlannerConfigError,
    PlannerInputError,
    StraightRoad,
    Trajectory,
    braking_trajectory,
    candidate_lanes,
    make_solver,
    objects_from_arrays,
    planning_grid,
    ttc_thw,
    validate_inputs,
)
from gapplanner.errors import SolverInputError
from gapplanner.qp import build_longitudinal_qp
from gapplanner.tracking import Detection, KalmanTracker
from gapplanner.validation import MAX_ABS_S

ROAD = StraightRoad()
PLANNER = Planner(PlannerConfig(), ROAD)
EGO = EgoState(s=0.0, d=ROAD.lane_center(1), speed=25.0)
STOPPED = [ObjectState("x", s=20.0, speed=0.0, lane=1)]


def field_of(call: object, error: type[Exception] = PlannerInputError) -> str:
    """The ``.field`` of the error that ``call()`` raises."""
    with pytest.raises(error) as info:
        call()  # type: ignore[operator]
    return info.value.field  # type: ignore[attr-defined,no-any-return]


@pytest.fixture(scope="module")
def trajectory() -> Trajectory:
    traj = PLANNER.plan(EGO, []).trajectory_to(GapId(1, None, None))
    assert not traj.is_fallback
    return traj


# ---- 1. silent wrong results


def test_conflicts_rejects_a_non_finite_trajectory_instead_of_reporting_clear(trajectory: Trajectory) -> None:
    assert PLANNER.conflicts(EGO, STOPPED, trajectory) == ("x",)
    nan_s = dataclasses.replace(trajectory, s=np.full_like(trajectory.s, np.nan))
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, nan_s)) == "trajectory.s"
    nan_t = dataclasses.replace(trajectory, t=np.full_like(trajectory.t, np.nan))
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, nan_t)) == "trajectory.t"
    inf_d = dataclasses.replace(trajectory, d=np.where(trajectory.t > 1.0, np.inf, trajectory.d))
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, inf_d)) == "trajectory.d"


def test_conflicts_rejects_a_trajectory_with_inconsistent_lengths(trajectory: Trajectory) -> None:
    short_s = dataclasses.replace(trajectory, s=trajectory.s[:-3])
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, short_s)) == "trajectory.s"
    long_jerk = dataclasses.replace(trajectory, jerk=np.zeros(trajectory.t.shape[0]))
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, long_jerk)) == "trajectory.jerk"
    backwards = dataclasses.replace(trajectory, t=trajectory.t[::-1].copy())
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, backwards)) == "trajectory.t"


@pytest.mark.parametrize("elapsed", [None, "0.1", True, math.nan, -0.1, 99.0])
def test_conflicts_rejects_a_bad_elapsed(trajectory: Trajectory, elapsed: object) -> None:
    assert field_of(lambda: PLANNER.conflicts(EGO, STOPPED, trajectory, elapsed)) == "elapsed"  # type: ignore[arg-type]


def test_conflicts_accepts_numpy_elapsed(trajectory: Trajectory) -> None:
    assert PLANNER.conflicts(EGO, STOPPED, trajectory, np.float32(0.4)) == PLANNER.conflicts(  # type: ignore[arg-type]
        EGO, STOPPED, trajectory, float(np.float32(0.4))
    )


@pytest.mark.parametrize(
    ("args", "field"),
    [
        ((0.0, math.nan, 5.0, 30.0, 15.0, 5.0), "host_v"),  # was (inf, inf): "safe"
        ((0.0, 20.0, 5.0, math.nan, 15.0, 5.0), "ref_s"),  # was (0, 0)
        ((0.0, -20.0, 5.0, 30.0, 15.0, 5.0), "host_v"),
        ((0.0, 20.0, 5.0, 30.0, -1.0, 5.0), "ref_v"),
        ((0.0, 20.0, 0.0, 30.0, 15.0, 5.0), "host_length"),
        ((0.0, 20.0, 5.0, 30.0, 15.0, math.inf), "ref_length"),
        ((np.zeros(3), np.zeros(3), 5.0, np.zeros(2), np.zeros(2), 5.0), "ref_s"),
        ((0.0, "20", 5.0, 30.0, 15.0, 5.0), "host_v"),
        ((0.0, True, 5.0, 30.0, 15.0, 5.0), "host_v"),
    ],
)
def test_ttc_thw_rejects_bad_input(args: tuple[object, ...], field: str) -> None:
    assert field_of(lambda: ttc_thw(*args)) == field  # type: ignore[arg-type]


def test_ttc_thw_still_broadcasts() -> None:
    ttc, thw = ttc_thw(np.zeros((1, 3)), np.full((1, 3), 20.0), 5.0, np.array([[30.0], [60.0]]), 15.0, 5.0)  # type: ignore[arg-type]
    assert ttc.shape == thw.shape == (2, 3)
    np.testing.assert_allclose(ttc[0], 5.0)


def test_object_lane_must_agree_with_d() -> None:
    """lane=1 with d at the centre of lane 2 used to bound gaps in both lanes."""
    wrong = ObjectState("a", s=40.0, speed=20.0, lane=1, d=ROAD.lane_center(2))
    assert field_of(lambda: PLANNER.plan(EGO, [wrong])) == "objects[0].lane"
    # The vectorised path (objects given by lane only, by d only, and by both) agrees.
    mixed = [
        ObjectState("b", s=-40.0, speed=20.0, lane=0),
        ObjectState("c", s=70.0, speed=20.0, d=8.0),
        wrong,
    ]
    assert field_of(lambda: validate_inputs(EGO, mixed, ROAD)) == "objects[2].lane"
    # The scalar path (a numpy d) too.
    wrong_np = dataclasses.replace(wrong, d=np.float32(ROAD.lane_center(2)))
    assert field_of(lambda: validate_inputs(EGO, [wrong_np], ROAD)) == "objects[0].lane"


@pytest.mark.parametrize("d", [ROAD.lane_width * 2, ROAD.lane_width * 2 + 0.9, ROAD.lane_width - 0.9, 4.8])
def test_object_mid_lane_change_with_its_lane_is_accepted(d: float) -> None:
    """A body (1.8 m wide) that still overlaps its lane 1 [3.2, 6.4] m is legitimate."""
    for lane_only in ([], [ObjectState("b", s=-40.0, speed=20.0, lane=0)]):  # scalar and vectorised paths
        scene = validate_inputs(EGO, [ObjectState("a", s=40.0, speed=20.0, lane=1, d=d), *lane_only], ROAD)
        assert int(scene.lane[0]) == 1 and float(scene.d[0]) == d
    beyond = ObjectState("a", s=40.0, speed=20.0, lane=1, d=ROAD.lane_width * 2 + 0.91)
    assert field_of(lambda: validate_inputs(EGO, [beyond], ROAD)) == "objects[0].lane"


@pytest.mark.parametrize("name", ["daqp", "osqp"])
def test_solver_checks_its_vectors(name: str) -> None:
    lon = build_longitudinal_qp(PlannerConfig())
    n, m = lon.A.shape[1], lon.A.shape[0]
    solver = make_solver(name, lon.H, lon.A)
    q, lo, up = np.zeros(n), np.full(m, -np.inf), np.full(m, np.inf)
    assert solver.solve(q, lo, up).solved
    assert field_of(lambda: solver.solve(np.zeros(n + 1), lo, up), SolverInputError) == "q"
    assert field_of(lambda: solver.solve(q, lo[:-1], up), SolverInputError) == "l"
    assert field_of(lambda: solver.solve(q, lo, up[:-1]), SolverInputError) == "u"
    crossed = np.zeros(m)
    crossed[3] = 1.0  # l > u in one row: used to return 'solved' with garbage
    assert field_of(lambda: solver.solve(q, crossed, np.zeros(m)), SolverInputError) == "l"
    nan_lo = lo.copy()
    nan_lo[0] = np.nan
    assert field_of(lambda: solver.solve(q, nan_lo, up), SolverInputError) == "l"
    assert field_of(lambda: solver.solve(np.full(n, np.nan), lo, up), SolverInputError) == "q"
    assert solver.solve(q, lo, up).solved  # a rejected call leaves nothing behind


@pytest.mark.parametrize("name", ["daqp", "osqp"])
def test_make_solver_checks_its_matrices(name: str) -> None:
    assert field_of(lambda: make_solver(name, np.ones((2, 3)), np.eye(2)), SolverInputError) == "H"
    assert field_of(lambda: make_solver(name, np.eye(2), np.ones((3, 3))), SolverInputError) == "A"
    assert field_of(lambda: make_solver(name, np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(2))) == "H"
    assert field_of(lambda: make_solver(name, np.eye(2) * np.nan, np.eye(2))) == "H"
    assert isinstance(SolverInputError("H", "x"), PlannerInputError)


def test_make_solver_needs_a_positive_definite_hessian_for_daqp() -> None:
    assert field_of(lambda: make_solver("daqp", -np.eye(2), np.eye(2)), SolverInputError) == "H"


@pytest.mark.parametrize("name", [3, None])
def test_solver_name_must_be_a_string(name: object) -> None:
    assert field_of(lambda: make_solver(name, np.eye(2), np.eye(2)), PlannerConfigError) == "solver"  # type: ignore[arg-type]
    assert field_of(lambda: PlannerConfig(solver=name), PlannerConfigError) == "solver"  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"ego": EgoState(s=0.0, d=4.8, speed=math.nan)}, "ego.speed"),  # was an all-NaN trajectory
        ({"ego": EgoState(s=0.0, d=4.8, speed=-10.0)}, "ego.speed"),
        ({"ego": None}, "ego"),
        ({"jerk": 0.0}, "jerk"),
        ({"jerk": -1.0}, "jerk"),
        ({"jerk": math.nan}, "jerk"),
        ({"jerk": "10"}, "jerk"),
        ({"config": None}, "config"),
        ({"road": "road"}, "road"),
    ],
)
def test_braking_trajectory_rejects_bad_arguments(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"ego": EgoState(s=0.0, d=4.8, speed=20.0), "config": PlannerConfig(), **kwargs}
    assert field_of(lambda: braking_trajectory(**args)) == field  # type: ignore[arg-type]


def test_braking_trajectory_accepts_numpy_scalars() -> None:
    a = braking_trajectory(EgoState(s=0.0, d=4.8, speed=np.float32(20.0)), PlannerConfig(), jerk=np.int64(10))  # type: ignore[arg-type]
    b = braking_trajectory(EgoState(s=0.0, d=4.8, speed=20.0), PlannerConfig(), jerk=10.0)
    np.testing.assert_array_equal(a.s, b.s)


@pytest.mark.parametrize("time", [math.nan, math.inf, "1", True, None])
def test_state_at_rejects_a_bad_time(trajectory: Trajectory, time: object) -> None:
    assert field_of(lambda: trajectory.state_at(time)) == "time"  # type: ignore[arg-type]


def test_state_at_clamps_outside_the_plan_as_documented(trajectory: Trajectory) -> None:
    last = (trajectory.s[-1], trajectory.d[-1], trajectory.speed[-1], trajectory.accel[-1])
    assert trajectory.state_at(trajectory.t[-1] + 5.0) == pytest.approx(last)
    assert trajectory.state_at(np.float32(0.0)) == trajectory.state_at(0.0)  # type: ignore[arg-type]


def test_result_lookups_need_a_gap_id() -> None:
    result = PLANNER.plan(EGO, STOPPED)
    assert field_of(lambda: result.trajectory_to("bogus")) == "gap_id"  # type: ignore[arg-type]
    assert field_of(lambda: result.plan_for(("lane", 1))) == "gap_id"  # type: ignore[arg-type]
    assert field_of(lambda: result.trajectory_to(GapId("1", "x", None))) == "gap_id.lane"  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("gap_id", "field"),
    [
        (GapId("1", "lead", None), "gap_id.lane"),  # used to return None
        (GapId(True, None, None), "gap_id.lane"),
        (GapId(1, 5, None), "gap_id.leader"),  # type: ignore[arg-type]
        (GapId(1, None, 5), "gap_id.follower"),  # type: ignore[arg-type]
    ],
)
def test_plan_gap_rejects_a_malformed_gap_id(gap_id: GapId, field: str) -> None:
    assert field_of(lambda: PLANNER.plan_gap(EGO, STOPPED, gap_id)) == field
    assert field_of(lambda: PLANNER.plan(EGO, STOPPED, gap_id)) == field.replace("gap_id", "previous_gap")


def test_plan_gap_accepts_a_numpy_lane() -> None:
    gap = GapId(1, "x", None)
    assert PLANNER.plan_gap(EGO, STOPPED, GapId(np.int64(1), "x", None)) == PLANNER.plan_gap(
        EGO, STOPPED, gap
    )  # type: ignore[arg-type]


# ---- types: numpy reals are numbers, bools and strings never are


@pytest.mark.parametrize(
    ("ego", "objects", "field"),
    [
        (EGO, [ObjectState("a", s="40", speed=20.0, lane=1)], "objects[0].s"),  # type: ignore[arg-type]
        (EGO, [ObjectState("a", s=40.0, speed=True, lane=1)], "objects[0].speed"),
        (EGO, [ObjectState("a", s=40.0, speed=20.0, lane=1, lat_speed="0")], "objects[0].lat_speed"),  # type: ignore[arg-type]
        (EGO, [ObjectState("a", s=40.0, speed=20.0, lane=1, width=None)], "objects[0].width"),  # type: ignore[arg-type]
        (EGO, [ObjectState("a", s=40.0, speed=20.0, lane=True)], "objects[0].lane"),
        (EGO, [ObjectState("a", s=40.0, speed=20.0, d=True)], "objects[0].d"),
        (EGO, [ObjectState("a", s=40.0, speed=20.0, lane=1.0)], "objects[0].lane"),  # type: ignore[arg-type]
        (EgoState(s=0.0, d=4.8, speed=True), [], "ego.speed"),
        (EgoState(s=0.0, d=4.8, speed="25"), [], "ego.speed"),  # type: ignore[arg-type]
    ],
)
def test_bools_and_strings_are_not_numbers(ego: EgoState, objects: list[ObjectState], field: str) -> None:
    assert field_of(lambda: PLANNER.plan(ego, objects)) == field


@pytest.mark.parametrize("make", [np.float32, np.float64, np.int64])
def test_numpy_scalars_are_numbers_everywhere(make: type) -> None:
    objects = [ObjectState("a", s=40.0, speed=20.0, lane=1), ObjectState("b", s=-30.0, speed=22.0, d=8.0)]
    expected = PLANNER.plan(EGO, objects)
    ego_np = EgoState(s=make(0), d=EGO.d, speed=make(25), accel=make(0))
    objs_np = [
        ObjectState("a", s=make(40), speed=make(20), lane=np.int64(1)),  # type: ignore[arg-type]
        ObjectState("b", s=make(-30), speed=make(22), d=make(8), lat_speed=make(0)),
    ]
    got = PLANNER.plan(ego_np, objs_np)
    assert [(g.gap.id, g.reachable, g.reason) for g in got.gaps] == [
        (g.gap.id, g.reachable, g.reason) for g in expected.gaps
    ]
    assert all(type(v) is float for g in got.gaps for v in (g.gap.speed, g.gap.features.rel_velocity))
    assert StraightRoad(n_lanes=np.int64(3), lane_width=make(3)).n_lanes == 3  # type: ignore[arg-type]
    assert PlannerConfig(horizon=make(6), desired_speed=make(30)).n_steps == 30


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_lanes": True}, "road.n_lanes"),
        ({"n_lanes": 2.0}, "road.n_lanes"),
        ({"lane_width": "3.2"}, "road.lane_width"),
        ({"lane_width": None}, "road.lane_width"),
        ({"lane_width": True}, "road.lane_width"),
    ],
)
def test_bad_road_raises_config_error(kwargs: dict[str, object], field: str) -> None:
    assert field_of(lambda: StraightRoad(**kwargs), PlannerConfigError) == field  # type: ignore[arg-type]


def test_validate_inputs_checks_the_road_and_the_margin() -> None:
    assert (
        field_of(lambda: validate_inputs(EGO, STOPPED, ROAD, occupancy_margin=math.nan)) == "occupancy_margin"
    )
    assert field_of(lambda: validate_inputs(EGO, STOPPED, ROAD, occupancy_margin="0.1")) == "occupancy_margin"  # type: ignore[arg-type]
    assert field_of(lambda: validate_inputs(EGO, STOPPED, "x")) == "road"  # type: ignore[arg-type]


# ---- 2. constructors and helpers raise typed errors, not TypeError/ZeroDivisionError


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"horizon": "6"}, "horizon"),
        ({"horizon": None}, "horizon"),
        ({"feasibility_tolerance": "x"}, "feasibility_tolerance"),
        ({"max_speed": True}, "max_speed"),  # used to blame desired_speed
        ({"lane_change_durations": 3.0}, "lane_change_durations"),
        ({"lane_change_durations": ("3",)}, "lane_change_durations"),
        ({"lane_change_durations": ()}, "lane_change_durations"),
        ({"lane_change_delays": (True,)}, "lane_change_delays"),
        ({"weights": None}, "weights"),
    ],
)
def test_bad_config_types_raise_config_error(kwargs: dict[str, object], field: str) -> None:
    assert field_of(lambda: PlannerConfig(**kwargs), PlannerConfigError) == field  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["a", None, True, math.nan, -1.0])
def test_bad_cost_weights_raise_config_error(value: object) -> None:
    assert field_of(lambda: CostWeights(lon_jerk=value), PlannerConfigError) == "weights.lon_jerk"  # type: ignore[arg-type]


def test_objects_from_arrays_checks_ids_and_column_types() -> None:
    assert field_of(lambda: objects_from_arrays(["a", "b"], ["x", "y"], [1.6, 1.6], [1.0, 1.0])) == "s"  # type: ignore[arg-type]
    assert field_of(lambda: objects_from_arrays(["a", "b"], ["1", "2"], [1.6, 1.6], [1.0, 1.0])) == "s"  # type: ignore[arg-type]
    assert field_of(lambda: objects_from_arrays(["a"], [1.0], [True], [1.0])) == "d"  # type: ignore[arg-type]
    assert field_of(lambda: objects_from_arrays(5, [1.0], [1.6], [1.0])) == "ids"  # type: ignore[arg-type]
    assert field_of(lambda: objects_from_arrays("ab", [1.0, 2.0], [1.6, 1.6], [1.0, 1.0])) == "ids"
    objs = objects_from_arrays(
        np.array(["a", "b"]), [10, 30], np.array([1.6, 1.6], dtype=np.float32), [1.0, 1.0]
    )  # type: ignore[arg-type]
    assert [(o.id, o.s, type(o.d)) for o in objs] == [("a", 10.0, float), ("b", 30.0, float)]


@pytest.mark.parametrize(
    ("horizon", "dt", "field"),
    [
        (6.0, 0.0, "dt"),
        (math.nan, 0.2, "horizon"),
        (6.0, -0.2, "dt"),
        (6.0, 0.7, "dt"),
        ("6", 0.2, "horizon"),
    ],
)
def test_planning_grid_rejects_a_bad_grid(horizon: object, dt: object, field: str) -> None:
    assert field_of(lambda: planning_grid(horizon, dt)) == field  # type: ignore[arg-type]


@pytest.mark.parametrize("lane", [-1, 3, True, "1"])
def test_candidate_lanes_rejects_a_lane_off_the_road(lane: object) -> None:
    assert field_of(lambda: candidate_lanes(lane, ROAD)) == "ego_lane"  # type: ignore[arg-type]
    assert candidate_lanes(np.int64(0), ROAD) == (0, 1)  # type: ignore[arg-type]


def test_positions_beyond_the_coordinate_range_are_rejected_by_name() -> None:
    """s ~ 1e17 used to fail deep inside the overlap check ("repeats may not contain negative values")."""
    far_ego = EgoState(s=1e17, d=EGO.d, speed=25.0)
    assert (
        field_of(lambda: PLANNER.plan(far_ego, [ObjectState("a", s=1e17 + 40.0, speed=1.0, lane=1)]))
        == "ego.s"
    )
    assert field_of(lambda: PLANNER.plan(far_ego, [])) == "ego.s"
    assert (
        field_of(lambda: PLANNER.plan(EGO, [ObjectState("a", s=-1e17, speed=1.0, lane=1)])) == "objects[0].s"
    )
    # The edge of the range still plans (and gives the same verdicts as at s = 0).
    edge = PLANNER.plan(
        dataclasses.replace(EGO, s=MAX_ABS_S - 100.0),
        [ObjectState("a", s=MAX_ABS_S - 60.0, speed=20.0, lane=1)],
    )
    near = PLANNER.plan(dataclasses.replace(EGO, s=-100.0), [ObjectState("a", s=-60.0, speed=20.0, lane=1)])
    assert [(g.gap.id, g.reachable) for g in edge.gaps] == [(g.gap.id, g.reachable) for g in near.gaps]


def test_tracker_rejects_bad_arguments_without_changing_state() -> None:
    assert field_of(lambda: KalmanTracker({"a": 1}), PlannerConfigError) == "config"  # type: ignore[arg-type]
    tracker = KalmanTracker()
    tracker.update([Detection(s=10.0, d=1.6, speed=20.0, sensor_id="a")], 0.0)
    before = [(t.id, t.mean.tolist(), t.hits) for t in tracker.tracks]
    assert field_of(lambda: tracker.update(None, 0.1)) == "detections"  # type: ignore[arg-type]
    assert field_of(lambda: tracker.update(Detection(s=1.0, d=1.6), 0.1)) == "detections"  # type: ignore[arg-type]
    assert field_of(lambda: tracker.update(["x"], 0.1)) == "detections[0]"  # type: ignore[list-item]
    assert field_of(lambda: tracker.update([], "0.1")) == "t"  # type: ignore[arg-type]
    assert field_of(lambda: tracker.update([], True)) == "t"  # type: ignore[arg-type]
    assert [(t.id, t.mean.tolist(), t.hits) for t in tracker.tracks] == before
    assert tracker.time == 0.0


def test_tracker_drops_detections_whose_numbers_are_strings_or_bools() -> None:
    tracker = KalmanTracker()
    tracker.update(
        [Detection(s="10", d=1.6), Detection(s=10.0, d=True), Detection(s=10.0, d=1.6, speed="20")], 0.0
    )  # type: ignore[arg-type]
    assert tracker.rejected == 3 and tracker.tracks == ()
    tracker.update([Detection(s=np.float32(10.0), d=np.float64(1.6), speed=np.int64(20))], 0.1)  # type: ignore[arg-type]
    assert tracker.rejected == 3 and len(tracker.tracks) == 1
