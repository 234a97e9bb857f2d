"""The gymnasium environment: spaces, determinism, options semantics, modes, robustness."""

from __future__ import annotations

import gc
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium
import libsumo
import numpy as np
import psutil
import pytest
from gymnasium.utils.env_checker import check_env
from numpy.typing import NDArray

import sim
from gapplanner import GapId, ObjectState
from sim.config import STEADY_TYPE, HighwayConfig, SensorConfig
from sim.env import KEEP, LEFT, RIGHT, HighwayEnv, interval_reward
from sim.errors import InvalidActionError, PlanningError, SnapshotError
from sim.scenarios import Scenario, critical_boxed_in, critical_brake_to_merge, random, steady_traffic
from sim.traffic import EgoPlacement, VehiclePlacement

pytestmark = pytest.mark.sumo


@pytest.fixture
def make_env() -> Iterator[Any]:
    if libsumo.simulation.isLoaded():  # a test elsewhere left its simulation open
        libsumo.close()
    made: list[HighwayEnv] = []

    def make(**kwargs: Any) -> HighwayEnv:
        for e in made:
            e.close()
        env = HighwayEnv(HighwayConfig(**kwargs))
        made.append(env)
        return env

    yield make
    for e in made:
        e.close()


def _run(env: HighwayEnv, seed: int, scenario: Scenario | None = None) -> tuple[list[float], dict[str, Any]]:
    """One episode with a seeded random policy over the mask; returns the ego trace and metrics."""
    obs, info = env.reset(seed=seed, options={"scenario": scenario} if scenario else None)
    rng = np.random.default_rng(seed)
    trace: list[float] = []
    done = False
    while not done:
        a = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        obs, _, term, trunc, info = env.step(a)
        trace += [*info["trace"]["s"], *info["trace"]["d"], *info["trace"]["speed"]]
        done = term or trunc
    return trace, info["metrics"]


class _ComparableInfo(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Replaces the planner records in ``info`` (trajectories compare by identity) by their
    gap ids and arrays, so check_env's determinism check can compare infos."""

    @staticmethod
    def _strip(info: dict[str, Any]) -> dict[str, Any]:
        out = dict(info)
        out["proposals"] = [p.gap.id for p in info["proposals"]]
        t = info.get("trajectory")
        out["trajectory"] = None if t is None else np.stack([t.t, t.s, t.d, t.speed])
        return out

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        return obs, self._strip(info)

    def step(self, action: Any) -> Any:
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, self._strip(info)


def test_registered_and_passes_gymnasium_check_env(make_env: Any) -> None:
    assert sim.ENV_ID in gymnasium.registry
    env = make_env(episode_duration=8.0, invalid_action="keep")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
        with pytest.warns(UserWarning, match="infinity"):  # unbounded feature boxes, by design
            check_env(_ComparableInfo(env), skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["gaps"].shape == (16, 5) and obs["vehicles"].shape == (40, 3)
    np.testing.assert_array_equal(obs["action_mask"], info["action_mask"])
    n = int(obs["action_mask"].sum())
    assert n == len(info["proposals"]) >= 1
    np.testing.assert_allclose(
        obs["gaps"][:n], [p.gap.features.as_array() for p in info["proposals"]], rtol=1e-6, atol=1e-6
    )
    assert not obs["gaps"][n:].any()
    vis = obs["vehicles"][obs["vehicles_mask"] == 1]
    assert np.all(np.abs(vis[:, 0]) <= 1.0) and np.all(np.diff(np.abs(vis[:, 0])) >= 0)  # nearest first


def test_gymnasium_make_with_mapping_config() -> None:
    env = gymnasium.make(sim.ENV_ID, config={"mode": "high_level", "episode_duration": 5.0})
    try:
        assert env.action_space == gymnasium.spaces.Discrete(3)
        obs, _ = env.reset(seed=1)
        assert obs["action_mask"].shape == (3,) and obs["action_mask"][0] == 1
    finally:
        env.close()


def test_same_seed_gives_the_same_trajectory(make_env: Any) -> None:
    env = make_env(episode_duration=15.0)
    first, m1 = _run(env, seed=21, scenario=random(40, 21))
    second, m2 = _run(env, seed=21, scenario=random(40, 21))
    assert first == second and m1 == m2
    third, _ = _run(env, seed=22, scenario=random(40, 22))
    assert third != first


def _same_obs(a: dict[str, NDArray[Any]], b: dict[str, NDArray[Any]]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_restored_snapshot_gives_back_the_decision_and_the_same_sample_each_time(make_env: Any) -> None:
    env = make_env(episode_duration=20.0)
    obs, _ = env.reset(seed=5, options={"scenario": random(50, 5)})
    obs, *_ = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
    snap = env.snapshot()
    assert snap.time == env.world.time > 0.0
    metrics_at_snapshot = env.metrics.summary()
    outcomes = []
    for action in [*np.flatnonzero(obs["action_mask"]), int(np.flatnonzero(obs["action_mask"])[0])]:
        restored = env.restore(snap)
        assert _same_obs(restored, obs)
        assert env.world.time == snap.time and env.metrics.summary() == metrics_at_snapshot
        outcomes.append((int(action), *env.step(int(action))))
    first, repeat = outcomes[0], outcomes[-1]
    assert first[0] == repeat[0] and _same_obs(first[1], repeat[1]) and first[2:4] == repeat[2:4]
    assert all(o[5]["duration"] >= 1 for o in outcomes)
    # After a restore the episode continues to its end as usual.
    env.restore(snap)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
        done = terminated or truncated
    with pytest.raises(SnapshotError, match="finished"):
        env.snapshot()


def test_stale_snapshots_are_refused(make_env: Any) -> None:
    env = make_env(episode_duration=10.0)
    obs, _ = env.reset(seed=6, options={"scenario": random(20, 6)})
    old = env.snapshot()  # the decision at time 0 can be saved too
    env.step(int(np.flatnonzero(obs["action_mask"])[0]))
    env.snapshot()
    with pytest.raises(SnapshotError, match="stale"):
        env.restore(old)
    newest = env.snapshot()
    env.reset(seed=7, options={"scenario": random(20, 7)})
    with pytest.raises(SnapshotError, match="stale"):
        env.restore(newest)


@pytest.mark.parametrize("n", [0, 10, 80])
def test_episodes_run_to_the_end(make_env: Any, n: int) -> None:
    env = make_env(episode_duration=12.0)
    _, m = _run(env, seed=n + 1, scenario=random(n, n + 1))
    report = f"{n} vehicles: {m['collisions']} collision(s), end {m['end_reason']!r} at {m['duration']} s"
    if n <= 10:  # the planner-driven ego must not crash in free or light traffic
        assert m["collisions"] == 0 and m["end_reason"] == "time_limit", report
        assert m["duration"] == pytest.approx(12.0), report
    else:  # dense traffic: SUMO's vehicles may still drive into the ego; the count is reported
        assert m["end_reason"] in ("time_limit", "collision"), report
        assert m["duration"] == pytest.approx(12.0) or m["collisions"] == 1, report
    assert m["distance"] > 0 and m["decisions"] >= 1, report


def test_a_scenarios_own_time_limit_overrides_the_configs(make_env: Any) -> None:
    env = make_env(episode_duration=12.0)
    _, m = _run(env, seed=5, scenario=steady_traffic(5, boxed=True, episode_duration=4.0))
    assert (m["end_reason"], m["duration"]) == ("time_limit", pytest.approx(4.0))
    _, m = _run(env, seed=5, scenario=steady_traffic(5, boxed=True))
    assert (m["end_reason"], m["duration"]) == ("time_limit", pytest.approx(12.0))


def test_options_duration_discounting_and_reasking(make_env: Any) -> None:
    env = make_env(episode_duration=30.0)
    sc = Scenario(name="empty", seed=1, ego=EgoPlacement(lane=1, s=300.0, speed=25.0), vehicles=())
    obs, info = env.reset(options={"scenario": sc})
    ids = [p.gap.id for p in info["proposals"]]
    assert ids == [GapId(0, None, None), GapId(1, None, None), GapId(2, None, None)]
    gamma, vdes = env.config.gamma, env.config.desired_speed

    def check(info: dict[str, Any], reward: float, penalty: float) -> None:
        v = info["trace"]["speed"].reshape(info["duration"], 5).mean(axis=1)
        expected = sum(
            gamma**i * interval_reward(float(vi), vdes, penalty if i == 0 else 0.0) for i, vi in enumerate(v)
        )
        assert reward == pytest.approx(expected, rel=1e-12)

    # Change to the left: the option runs several seconds without asking, until reached.
    obs, r, _term, _trunc, info = env.step(ids.index(GapId(2, None, None)))
    assert info["option_end"] == "reached" and 3 <= info["duration"] <= 6
    assert info["ego_lane"] == 2 and info["chosen_gap"] == GapId(2, None, None)
    check(info, float(r), 0.0)  # first choice of the episode: no p_ac
    # The gap the ego now sits in is reached at the first check: a 1-s option, same gap, no p_ac.
    ids = [p.gap.id for p in info["proposals"]]
    assert obs["gaps"][ids.index(GapId(2, None, None)), 4] == 0.0  # association flag
    obs, r, *_, info = env.step(ids.index(GapId(2, None, None)))
    assert info["duration"] == 1 and info["option_end"] == "reached"
    check(info, float(r), 0.0)
    # A different gap: p_ac in its first interval.
    ids = [p.gap.id for p in info["proposals"]]
    obs, r, *_, info = env.step(ids.index(GapId(1, None, None)))
    assert info["duration"] >= 3
    check(info, float(r), env.config.change_penalty)


def test_option_ends_when_its_gap_vanishes(make_env: Any) -> None:
    env = make_env()
    fast = VehiclePlacement("Z", 2, 210.0, 34.0, 34.0, STEADY_TYPE.id)  # enters sensor range in 1 s
    lead = VehiclePlacement("X", 2, 340.0, 22.0, 22.0, STEADY_TYPE.id)
    sc = Scenario(name="vanish", seed=1, ego=EgoPlacement(lane=1, s=300.0, speed=22.0), vehicles=(lead, fast))
    _, info = env.reset(options={"scenario": sc})
    ids = [p.gap.id for p in info["proposals"]]
    _, _, _, _, info = env.step(ids.index(GapId(2, "X", None)))
    # Z closed the open end: the gap's identity became (X, Z); the option ended at the first check.
    assert info["duration"] == 1 and info["option_end"] == "unavailable"
    assert GapId(2, "X", None) not in [p.gap.id for p in info["proposals"]]


def test_masked_action_raises_by_default(make_env: Any) -> None:
    env = make_env(episode_duration=5.0)
    obs, _ = env.reset(seed=2, options={"scenario": random(0, 2)})
    bad = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    with pytest.raises(InvalidActionError):
        env.step(bad)


def _state(env: HighwayEnv) -> dict[str, tuple[int, float, float]]:
    road = env.road
    return {
        o.id: (road.lane_of(o.d or 0.0), round(o.s - env.world.ego.s, 6), o.speed) for o in env.world.objects
    }


def test_critical_scenarios_start_in_their_documented_states(make_env: Any) -> None:
    env = make_env()
    obs, info = env.reset(options={"scenario": critical_boxed_in()})
    assert env.world.ego_lane == 2 and env.world.ego.speed == 20.0 and env.world.ego.s == 300.0
    assert _state(env) == {
        "A": (2, 22.0, 20.0),
        "B": (2, -25.0, 20.0),
        "C": (1, 11.5, 20.0),
        "D": (1, -35.0, 20.0),
        "E": (1, 60.0, 20.0),
        "F": (0, -40.0, 20.0),
        "G": (0, -90.0, 20.0),
    }
    assert {p.gap.id for p in info["proposals"]} == {GapId(2, "A", "B"), GapId(1, "C", "D")}
    obs, info = env.reset(options={"scenario": critical_brake_to_merge()})
    assert env.world.ego_lane == 0 and env.world.ego.speed == 22.0
    assert _state(env) == {"P": (0, 25.0, 22.0), "Q": (1, 10.0, 22.0), "S": (1, 40.0, 22.0)}
    assert {p.gap.id for p in info["proposals"]} == {GapId(0, "P", None), GapId(1, "Q", None)}
    # The high-level agent keeps; whether its 3 s change into g1 is feasible depends on the
    # planner's safety rules (docs/environment.md); there is never a second gap to reach.
    env = make_env(mode="high_level")
    for sc, impossible in ((critical_boxed_in(), LEFT), (critical_brake_to_merge(), RIGHT)):
        obs, info = env.reset(options={"scenario": sc})
        assert obs["action_mask"][KEEP] == 1 and obs["action_mask"][impossible] == 0


@pytest.mark.parametrize(
    ("scenario", "first", "then"),
    [
        (critical_boxed_in(), GapId(1, "C", "D"), 0),  # middle lane first, then the right lane
        (critical_brake_to_merge(), GapId(1, "Q", None), 2),  # brake behind Q, then the left lane
    ],
)
def test_critical_scenarios_reward_the_long_term_choice(
    make_env: Any, scenario: Scenario, first: GapId, then: int
) -> None:
    env = make_env()

    def drive(long_term: bool) -> dict[str, Any]:
        _, info = env.reset(options={"scenario": scenario})
        done = False
        while not done:
            ids = [p.gap.id for p in info["proposals"]]
            lane = env.world.ego_lane
            if long_term:
                a = next((i for i, g in enumerate(ids) if g.lane == then), None)
                a = ids.index(first) if a is None and first in ids else a
            else:
                a = None
            a = a if a is not None else next(i for i, g in enumerate(ids) if g.lane == lane)
            _, _, term, trunc, info = env.step(a)
            done = term or trunc
        return dict(info["metrics"])

    stay, long_term = drive(False), drive(True)
    assert stay["goal_reached"] and long_term["goal_reached"]
    assert stay["lane_changes"] == 0 and long_term["lane_changes"] == 2
    assert long_term["duration"] < 0.85 * stay["duration"]  # paper: only planning ahead pays


def test_high_level_left_changes_lane_in_three_seconds(make_env: Any) -> None:
    env = make_env(mode="high_level", episode_duration=20.0)
    sc = Scenario(name="empty", seed=1, ego=EgoPlacement(lane=0, s=300.0, speed=25.0), vehicles=())
    obs, _ = env.reset(options={"scenario": sc})
    assert obs["action_mask"].tolist() == [1, 1, 0]
    lanes = []
    for a in (1, 1, 0, 0, 0):  # two 'left', then keep: one lane change
        obs, _r, _, _, info = env.step(a)
        assert info["duration"] == 1
        lanes.append(info["ego_lane"])
    assert lanes[0] == 0 and lanes[-1] == 1 and abs(env.world.ego.d - env.road.lane_center(1)) < 0.3
    assert info["trace"]["speed"].shape == (5,)


def test_sumo_controlled_ego_is_measured_by_the_same_metrics(make_env: Any) -> None:
    env = make_env(mode="sumo", episode_duration=20.0)
    _, m = _run(env, seed=5, scenario=random(30, 5))
    assert m["mode"] == "sumo" and m["duration"] == pytest.approx(20.0)
    assert m["average_speed"] > 5.0 and m["planner_fallbacks"] == 0
    assert set(m) >= {
        "average_speed",
        "distance",
        "duration",
        "lane_changes",
        "collisions",
        "min_ttc",
        "min_thw",
        "planner_fallbacks",
    }


def test_noisy_sensor_runs_on_the_kalman_tracker(make_env: Any) -> None:
    env = make_env(
        episode_duration=6.0,
        sensor=SensorConfig(position_std=0.5, lateral_std=0.1, speed_std=0.3, dropout_prob=0.1),
    )
    obs, _info = env.reset(options={"scenario": random(40, 9)})
    assert env.sensor.tracker is not None and obs["vehicles_mask"].sum() > 0
    truth = {o.id: o.s for o in env.world.objects}
    seen = env._objects
    assert seen and all(o.id in truth for o in seen)
    assert np.mean([abs(o.s - truth[o.id]) for o in seen]) < 1.0
    _, m = _run(env, seed=9, scenario=random(40, 9))
    assert m["duration"] > 0


def test_reset_and_close_many_times_without_leaking(make_env: Any) -> None:
    """Issue 3.12: hundreds of resets and closes in one process, without errors or growing
    memory (200 cycles, SUMO closed every 3rd; the growth is measured after a warm-up of 20)."""
    env = make_env(episode_duration=2.0)
    proc = psutil.Process()
    cycles, warmup = 200, 20
    for i in range(cycles):
        env.reset(seed=i, options={"scenario": random(20, i)})
        env.step(0)
        if i % 3 == 0:
            env.close()
        if i == warmup - 1:
            gc.collect()
            base = proc.memory_info().rss
    gc.collect()
    growth = proc.memory_info().rss - base
    assert growth < 20e6, f"memory grew by {growth / 1e6:.1f} MB over {cycles - warmup} resets"


@pytest.mark.parametrize(("start", "target"), [(0, 1), (1, 2)])
def test_high_level_repeated_left_continues_the_same_lane_change(
    make_env: Any, start: int, target: int
) -> None:
    """A 'left' repeated while the change is unfinished (centre already across the boundary,
    not yet at the target lane's centre line) keeps the target lane instead of aiming one
    lane further (a double lane change), and the mask allows it (also into the leftmost lane)."""
    env = make_env(mode="high_level", episode_duration=20.0)
    sc = Scenario(name="empty", seed=1, ego=EgoPlacement(lane=start, s=300.0, speed=25.0), vehicles=())
    obs, _ = env.reset(options={"scenario": sc})
    road = env.road
    obs, *_ = env.step(LEFT)
    obs, *_, info = env.step(LEFT)
    assert info["ego_lane"] == target  # the centre crossed at ~1.5 s
    assert abs(env.world.ego.d - road.lane_center(target)) > env.config.reach_lateral_tolerance
    assert obs["action_mask"][LEFT] == 1
    obs, *_, info = env.step(LEFT)
    assert info["trajectory"].d[-1] == pytest.approx(road.lane_center(target), abs=0.05)
    assert max(info["trace"]["d"]) < road.lane_center(target) + 0.3
    assert abs(env.world.ego.d - road.lane_center(target)) <= env.config.reach_lateral_tolerance
    # Finished: 'left' targets the next lane again (masked at the left road edge).
    has_next = target + 1 < env.config.n_lanes
    assert obs["action_mask"][LEFT] == int(has_next)
    if has_next:
        obs, *_, info = env.step(LEFT)
        assert info["trajectory"].d[-1] == pytest.approx(road.lane_center(target + 1), abs=0.05)


def test_lane_only_objects_are_observed_on_their_lane(make_env: Any) -> None:
    env = make_env(episode_duration=5.0)
    sc = Scenario(name="empty", seed=1, ego=EgoPlacement(lane=1, s=300.0, speed=25.0), vehicles=())
    env.reset(options={"scenario": sc})
    env._objects = (
        ObjectState("L", s=320.0, speed=25.0, lane=2),
        ObjectState("R", s=280.0, speed=25.0, lane=0),
    )
    obs = env._observation()
    assert obs["vehicles"][:2, 2].tolist() == [1.0, -1.0]  # relative lanes (at d = 0: -1, -1)


def test_only_overlaps_are_separated_other_planner_rejections_raise(make_env: Any) -> None:
    env = make_env(episode_duration=5.0)
    sc = Scenario(name="plan_errors", seed=4321, ego=EgoPlacement(lane=1, s=300.0, speed=25.0), vehicles=())
    env.reset(options={"scenario": sc})
    ego = env.world.ego
    # A (noise-sized) overlap with the ego: separated, planned again.
    env._objects = (ObjectState("T", s=ego.s + 4.9, speed=25.0, d=ego.d),)
    result = env._plan(None)  # (nothing is reachable 5 cm behind T; the plan itself succeeds)
    assert result.ego_lane == 1 and env._objects[0].s == pytest.approx(ego.s + 5.05)
    # Anything else propagates, named, and the objects are left as they were.
    bad = (ObjectState("X", s=ego.s + 30.0, speed=25.0, d=-4.0),)  # off the road
    env._objects = bad
    for call in (lambda: env._plan(None), lambda: env._plan_gap(GapId(1, None, None))):
        with pytest.raises(PlanningError) as err:
            call()
        assert err.value.scenario == "plan_errors" and err.value.seed == 4321
        assert err.value.field == "objects[0].d"
        assert "plan_errors" in str(err.value) and "4321" in str(err.value)
        assert env._objects is bad


def test_proposals_beyond_max_gaps_are_counted_and_keep_their_order(make_env: Any) -> None:
    env = make_env(max_gaps=2, episode_duration=3.0)
    sc = Scenario(name="empty", seed=1, ego=EgoPlacement(lane=1, s=300.0, speed=25.0), vehicles=())
    obs, info = env.reset(options={"scenario": sc})
    assert env._result is not None and len(env._result.reachable) == 3  # one gap per lane
    assert info["proposals"] == env._result.reachable[:2] and obs["gaps"].shape == (2, 5)
    assert env.metrics.truncated_proposals == 1
    done = False
    while not done:  # stay in the own gap: 1-s options, three reachable gaps at every decision
        own = next(i for i, p in enumerate(info["proposals"]) if p.gap.lane == env.world.ego_lane)
        _, _, term, trunc, info = env.step(own)
        done = term or trunc
    m = info["metrics"]
    assert m["decisions"] == 3 and m["truncated_proposals"] == 4  # the reset's and 3 more
    env = make_env(episode_duration=3.0)
    _, m = _run(env, seed=1, scenario=sc)
    assert m["truncated_proposals"] == 0


def _persistent_policy(seed: int, persistence: float = 0.8) -> Callable[[NDArray[np.int8]], int]:
    """rlselect's high-level behaviour policy: keep the previous action with probability
    ``persistence`` if it is allowed, else uniform over the allowed ones (rng [seed, 1])."""
    rng = np.random.default_rng([seed, 1])
    previous: list[int] = []

    def act(mask: NDArray[np.int8]) -> int:
        valid = np.flatnonzero(mask)
        keep = rng.random() < persistence
        if previous and keep and previous[-1] in valid:
            return previous[-1]
        previous.append(int(rng.choice(valid)))
        return previous[-1]

    return act


def test_high_level_collection_episode_that_lost_the_ego_runs_past_the_old_failure(make_env: Any) -> None:
    """Regression: high-level collection of this episode (episode 595 of run seed 2) failed 3 times
    with "the ego vehicle left the simulation" at t = 56.6 s (planner of eb5838d: a 3 s lane
    change started at standstill; see test_slow_lane_change_out_of_the_middle_lane_keeps_the_ego_on_the_road
    for the cause). Replayed with collection's policy until shortly after that point."""
    seed = 244258142
    env = make_env(mode="high_level", episode_duration=58.0)
    obs, _ = env.reset(seed=seed, options={"scenario": random(33, seed)})
    act = _persistent_policy(seed)
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(act(obs["action_mask"]))
        done = term or trunc
    m = info["metrics"]
    assert m["end_reason"] == "time_limit" and m["duration"] == pytest.approx(58.0)
