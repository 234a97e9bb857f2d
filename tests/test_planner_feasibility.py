"""Every returned trajectory satisfies every bound and safe distance at every knot (1 cm).

The checker below is written from first principles and shares no code with the planner: it
re-integrates the jerks itself, decides lane occupancy from the lane edges itself, picks the
relevant vehicles by the paper's rule itself, and evaluates ttc/thw from their definitions.

Relevant-vehicle rule checked here (docs/planner.md, "Relevant vehicles"): keep lane -> the
leader of the ego's own gap at every knot (the own lane's follower is not the ego's to keep
away: it is neither constrained nor checked); lane change -> the current lane's leader while
the ego's body is in its lane, the target gap's leader and follower while it is in the target
lane.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, GapId, GapPlan, ObjectState, Planner, PlannerConfig, StraightRoad

TOL = 0.01  # the 1 cm (and 1 cm/s, 1 cm/s^2)
ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
CONFIG = PlannerConfig()
PLANNER = Planner(CONFIG, ROAD)
# Lane-change timings exercised by the property test (all other parameters as CONFIG).
DELAY_PLANNERS = {
    delays: Planner(PlannerConfig(lane_change_delays=delays), ROAD)
    for delays in ((0.0,), CONFIG.lane_change_delays, (0.0, 1.0, 3.0))
}


def integrate(p0: float, v0: float, a0: float, jerk: np.ndarray, dt: float) -> tuple[list[float], ...]:
    """Exact integration of piecewise-constant jerk, one interval at a time."""
    p, v, a = [p0], [v0], [a0]
    for j in jerk:
        p.append(p[-1] + v[-1] * dt + a[-1] * dt**2 / 2 + j * dt**3 / 6)
        v.append(v[-1] + a[-1] * dt + j * dt**2 / 2)
        a.append(a[-1] + j * dt)
    return p, v, a


def occupies(d: float, width: float, lane: int) -> bool:
    left, right = lane * ROAD.lane_width, (lane + 1) * ROAD.lane_width
    return min(d + width / 2, right) - max(d - width / 2, left) > CONFIG.lane_occupancy_margin


def ego_lane_of(d: float) -> int:
    return min(int(d // ROAD.lane_width), ROAD.n_lanes - 1)


def own_leader(ego: EgoState, objects: list[ObjectState]) -> ObjectState | None:
    """Nearest vehicle ahead of the ego in its lane within sensor range (its own gap's leader)."""
    lane = ego_lane_of(ego.d)
    ahead = [o for o in objects if in_lane(o, lane) and ego.s < o.s <= ego.s + CONFIG.sensor_range]
    return min(ahead, key=lambda o: o.s) if ahead else None


def in_lane(obj: ObjectState, lane: int) -> bool:
    d = obj.d if obj.d is not None else ROAD.lane_center(obj.lane or 0)
    return ego_lane_of(d) == lane or occupies(d, obj.width, lane)


def check_plan(ego: EgoState, objects: list[ObjectState], plan: GapPlan) -> list[str]:
    """All violations of one reachable plan (empty list = fine)."""
    cfg, traj, problems = CONFIG, plan.trajectory, []
    assert traj is not None
    dt, n = cfg.dt, cfg.n_steps
    s, v, a = integrate(ego.s, ego.speed, ego.accel, traj.jerk, dt)
    d, _dv, da = integrate(ego.d, ego.lat_speed, ego.lat_accel, traj.lat_jerk, dt)
    for name, mine, theirs in (
        ("s", s, traj.s),
        ("v", v, traj.speed),
        ("a", a, traj.accel),
        ("d", d, traj.d),
    ):
        if np.max(np.abs(np.asarray(mine) - theirs)) > TOL:
            problems.append(f"{name} is not the integral of the jerks")
    lane0, target = ego_lane_of(ego.d), plan.gap.lane
    keep = target == lane0
    cur_leader = own_leader(ego, objects)
    for k in range(1, n + 1):
        t = k * dt
        if not (-cfg.max_decel - TOL <= a[k] <= cfg.max_accel + TOL):
            problems.append(f"accel {a[k]:.3f} at k={k}")
        if not (-TOL <= v[k] <= cfg.max_speed + TOL):
            problems.append(f"speed {v[k]:.3f} at k={k}")
        if abs(da[k]) > cfg.max_lat_accel + TOL:
            problems.append(f"lateral accel {da[k]:.3f} at k={k}")
        relevant: list[tuple[ObjectState, str]] = []
        if (keep or occupies(d[k], ego.width, target)) and plan.gap.leader is not None:
            relevant.append((plan.gap.leader, "leader"))
        if not keep and occupies(d[k], ego.width, target) and plan.gap.follower is not None:
            relevant.append((plan.gap.follower, "follower"))
        if not keep and occupies(d[k], ego.width, lane0) and cur_leader is not None:
            relevant.append((cur_leader, "leader"))
        for obj, role in relevant:
            s_obj = obj.s + obj.speed * t
            half = (obj.length + ego.length) / 2
            if role == "leader" and s[k] + cfg.time_headway * v[k] > (s_obj - half - cfg.min_distance + TOL):
                problems.append(f"too close to leader {obj.id} at k={k}")
            if role == "follower" and s[k] < (
                s_obj + half + cfg.min_distance + cfg.time_headway * obj.speed - TOL
            ):
                problems.append(f"too close to follower {obj.id} at k={k}")
            # ttc / thw from their definitions (bumper-to-bumper distance).
            gap = abs(s[k] - s_obj) - half
            v_f, v_l = (v[k], obj.speed) if s_obj > s[k] else (obj.speed, v[k])
            ttc = gap / (v_f - v_l) if v_f > v_l else math.inf
            thw = gap / v_f if v_f > 0 else math.inf
            if gap <= 0 or ttc < cfg.min_ttc - 1e-9 or thw < cfg.min_thw - 1e-9:
                problems.append(f"ttc {ttc:.2f} / thw {thw:.2f} against {obj.id} at k={k}")
    if plan.lane_change_duration is not None:
        delay = plan.lane_change_delay
        assert delay is not None
        k_delay = round(delay / dt)
        k_end = k_delay + round(plan.lane_change_duration / dt)
        centre = ROAD.lane_center(target)
        if k_end > n or max(abs(x - centre) for x in d[k_end:]) > TOL:
            problems.append("lane change does not end on the target lane centre")
        if k_delay > 0 and (abs(d[k_delay] - ROAD.lane_center(lane0)) > TOL or abs(_dv[k_delay]) > TOL):
            problems.append("a delayed lane change does not start at rest on the current lane centre")
    return problems


def random_traffic(
    seed: int, n_vehicles: int, same_speed: bool = False
) -> tuple[EgoState, list[ObjectState]]:
    """Random 3-lane traffic; ``same_speed``: every vehicle drives at the ego's speed (the scenes
    where a gap beside or behind needs braking in lane first: delayed lane changes)."""
    rng = np.random.default_rng(seed)
    lane = int(rng.integers(3))
    ego = EgoState(
        s=0.0,
        d=ROAD.lane_center(lane) + float(rng.uniform(-0.3, 0.3)),
        speed=float(rng.uniform(5.0, 34.0)),
        accel=float(rng.uniform(-1.5, 1.5)),
        lat_speed=float(rng.choice([0.0, rng.uniform(-0.3, 0.3)])),
    )
    taken: dict[int, list[float]] = {0: [], 1: [], 2: []}
    taken[lane].append(0.0)
    objects: list[ObjectState] = []
    while len(objects) < n_vehicles:
        ln = int(rng.integers(3))
        s = float(rng.uniform(-90.0, 90.0))
        if all(abs(s - o) > 7.0 for o in taken[ln]):
            taken[ln].append(s)
            objects.append(
                ObjectState(
                    id=f"o{len(objects)}",
                    s=s,
                    d=ROAD.lane_center(ln),
                    speed=ego.speed if same_speed else float(rng.uniform(8.0, 34.0)),
                )
            )
    return ego, objects


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n_vehicles=st.integers(0, 14),
    same_speed=st.booleans(),
    delays=st.sampled_from(sorted(DELAY_PLANNERS)),
)
def test_every_returned_trajectory_satisfies_every_bound_and_safe_distance(
    seed: int, n_vehicles: int, same_speed: bool, delays: tuple[float, ...]
) -> None:
    ego, objects = random_traffic(seed, n_vehicles, same_speed)
    result = DELAY_PLANNERS[delays].plan(ego, objects)
    for plan in result.gaps:
        assert plan.reachable == (plan.trajectory is not None)
        if plan.reachable:
            assert check_plan(ego, objects, plan) == [], plan.gap.id


def test_checker_catches_a_trajectory_that_runs_into_its_leader() -> None:
    """The independent checker is not vacuous: a too-close leader is reported."""
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=20.0)
    objects = [ObjectState("lead", s=60.0, speed=20.0, lane=1)]
    plan = PLANNER.plan(ego, objects).plan_for(GapId(lane=1, leader="lead", follower=None))
    assert plan is not None and plan.reachable and plan.gap.leader is not None
    close = ObjectState("lead", s=20.0, speed=10.0, lane=1)
    bad = GapPlan(
        plan.gap.__class__(plan.gap.id, 1, 0.0, 17.5, 10.0, close, None, plan.gap.features),
        True,
        plan.trajectory,
        plan.cost,
        0.0,
        0.0,
        None,
    )
    assert any("leader" in p for p in check_plan(ego, [close], bad))


def test_random_traffic_checks_are_not_vacuous() -> None:
    """Over fixed seeds the same checker sees many reachable keep-lane and lane-change plans."""
    keeps = changes = 0
    for seed in range(40):
        ego, objects = random_traffic(seed, 8)
        for plan in PLANNER.plan(ego, objects).reachable:
            assert check_plan(ego, objects, plan) == []
            keeps += plan.lane_change_duration is None
            changes += plan.lane_change_duration is not None
    assert keeps >= 10 and changes >= 10


def test_random_traffic_checks_exercise_delayed_lane_changes() -> None:
    """Over fixed same-speed seeds the checker sees delayed lane changes (ego mid-lane offsets
    and lateral speeds included) and finds nothing wrong with them."""
    planner = DELAY_PLANNERS[(0.0, 1.0, 3.0)]
    delayed = 0
    for seed in range(40):
        ego, objects = random_traffic(seed, 8, same_speed=True)
        for plan in planner.plan(ego, objects).reachable:
            assert check_plan(ego, objects, plan) == []
            delayed += (plan.lane_change_delay or 0.0) > 0.0
    assert delayed >= 5


def test_checker_catches_a_lane_change_that_cuts_in_too_close_ahead_of_the_follower() -> None:
    """The target lane's follower is still checked: a lane change ending right ahead of it fails."""
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=20.0)
    objects = [ObjectState("far", s=-60.0, speed=20.0, lane=2)]
    plan = PLANNER.plan(ego, objects).plan_for(GapId(lane=2, leader=None, follower="far"))
    assert plan is not None and plan.reachable
    close = ObjectState("far", s=-6.0, speed=26.0, lane=2)
    bad = GapPlan(
        plan.gap.__class__(plan.gap.id, 2, -3.5, 80.0, 30.0, None, close, plan.gap.features),
        True,
        plan.trajectory,
        plan.cost,
        0.0,
        0.0,
        plan.lane_change_duration,
        lane_change_delay=plan.lane_change_delay,
    )
    assert any("follower" in p for p in check_plan(ego, [close], bad))


def test_certified_infeasible_never_rejects_a_feasible_candidate() -> None:
    """The stronger infeasibility relaxations (``CandidateChecks.certified_infeasible``) agree
    with the QP solver: every candidate they reject is infeasible for the solver (none is
    solved), on random scenes that give many of both; and they reject most infeasible ones."""
    from test_planner_exactness import benchmark_scene_generator

    bench_scene = benchmark_scene_generator()
    planner = Planner(CONFIG, ROAD)
    lon, checks, solver = planner._lon, planner._checks, planner._decider._solver
    n = CONFIG.n_steps
    inf = np.full(n, np.inf)
    rejected = solver_infeasible = caught = 0
    for seed in range(60):
        ego, objects = bench_scene(10 + (seed % 8) * 10, seed, ROAD)
        pr, _, _ = planner.longitudinal_problems(ego, objects)
        rows = np.arange(pr.s_target.shape[0])
        if not rows.size:
            continue
        certified = checks.certified_infeasible(pr.x0, pr, rows)
        off = lon.B @ pr.x0
        p = np.array([*pr.x0, pr.v_des, 0.0])
        for r in rows.tolist():
            # Rows (acceleration, speed, leader, follower, ttc) as in gapplanner.qp.
            lo = np.concatenate(
                [np.full(n, -CONFIG.max_decel), np.zeros(n), -inf, pr.follow_lower[r], pr.ttc_lower[r]]
            )
            up = np.concatenate(
                [
                    np.full(n, CONFIG.max_accel),
                    np.full(n, CONFIG.max_speed),
                    pr.lead_upper[r],
                    inf,
                    pr.ttc_upper[r],
                ]
            )
            lo, up = lo - off, up - off
            if np.any(lo > up):
                continue  # the cheap pre-check's case (crossed bounds), not a solver question
            sol = solver.solve(lon.G @ p + pr.s_target[r] * lon.G[:, 4], lo, up)
            if certified[r]:
                rejected += 1
                assert not sol.solved, (seed, r)
            if sol.status == "infeasible":
                solver_infeasible += 1
                caught += bool(certified[r])
    assert rejected > 20
    assert caught >= 0.75 * solver_infeasible  # 349 of 423 at the commit that added it
