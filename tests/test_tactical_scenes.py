"""The tactical scene family: determinism, split, mirroring, controls, validity, success."""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.config import STEADY_TYPE
from sim.errors import ScenarioError
from sim.scenarios import CRITICAL_EGO_S, Scenario, critical_boxed_in, critical_brake_to_merge, random
from sim.tactical import (
    EpisodeOutcome,
    OutcomeError,
    generate,
    parse_name,
    scene_name,
    validate_scenario,
)
from sim.tactical_patterns import PATTERNS, TacticalParams, TacticalParamsError, mirror_lane
from sim.tactical_split import (
    HELD_OUT,
    HeldOutSceneError,
    assert_not_held_out,
    held_out_reason,
    is_held_out,
    sample,
    scene,
)
from sim.traffic import safe_follow_speed

PATTERN_NAMES = sorted(PATTERNS)


@st.composite
def pattern_params(draw: Any, control: bool | None = None) -> tuple[str, TacticalParams]:
    """Any pattern with parameters anywhere in its full range."""
    name = draw(st.sampled_from(PATTERN_NAMES))
    spec = PATTERNS[name]
    params = TacticalParams(
        speed=draw(st.floats(*spec.speed_range)),
        shift=draw(st.floats(*spec.shift_range)),
        timing=draw(st.floats(*spec.timing_range)),
        distractors=draw(st.integers(0, 4)),
        mirrored=draw(st.booleans()),
        control=draw(st.booleans()) if control is None else control,
    )
    return name, params


def test_five_patterns_exist_and_the_trap_is_held_out_whole() -> None:
    assert {"boxed_in", "brake_to_merge", "slow_platoon", "closing_gap", "trap_lane"} <= set(PATTERNS)
    assert HELD_OUT.patterns == ("trap_lane",)
    assert all(s.pattern != "trap_lane" for s in sample("train", 100, 0))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 12))
def test_same_seed_gives_identical_scenes(seed: int, n: int) -> None:
    assert sample("train", n, seed) == sample("train", n, seed)
    assert sample("held-out", n, seed) == sample("held-out", n, seed)


def test_different_seeds_give_different_scenes() -> None:
    names = {s.name for seed in range(5) for s in sample("train", 20, seed)}
    assert len(names) == 100


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30))
def test_no_training_sample_falls_in_the_held_out_part(seed: int, n: int) -> None:
    for sc in sample("train", n, seed):
        assert sc.split == "train" and not is_held_out(sc) and not is_held_out(sc.scenario)
        lo, hi = HELD_OUT.speed_band
        assert not lo <= sc.params.speed <= hi
        band = HELD_OUT.timing_band(sc.pattern)
        assert band is None or not band[0] <= sc.params.timing <= band[1]
    assert_not_held_out(sample("train", n, seed))
    for sc in sample("held-out", n, seed):
        assert sc.split == "held-out" and is_held_out(sc) and is_held_out(sc.scenario)


def test_the_guard_names_the_held_out_scene_and_passes_everything_else() -> None:
    held = sample("held-out", 1, 3)[0]
    for item in (held, held.scenario):
        with pytest.raises(HeldOutSceneError, match=held.name) as err:
            assert_not_held_out([*sample("train", 3, 3), item])
        assert err.value.scene == held.name and err.value.reason
    assert_not_held_out([random(10, 1), critical_boxed_in(), critical_brake_to_merge()])
    with pytest.raises(TacticalParamsError, match="name"):
        is_held_out(Scenario(name="tac__nonsense", seed=1))


def test_held_out_reasons_cover_pattern_speed_and_timing_bands() -> None:
    base = TacticalParams(speed=18.0, shift=0.0, timing=2.2)
    assert held_out_reason("boxed_in", base) is None
    assert "pattern" in str(held_out_reason("trap_lane", dataclasses.replace(base, timing=5.0)))
    assert "speed" in str(held_out_reason("boxed_in", dataclasses.replace(base, speed=22.0)))
    assert "timing" in str(held_out_reason("boxed_in", dataclasses.replace(base, timing=2.6)))
    assert scene("boxed_in", dataclasses.replace(base, timing=2.6)).split == "held-out"
    assert scene("boxed_in", base).split == "train"


@settings(max_examples=80, deadline=None)
@given(pp=pattern_params())
def test_every_scene_is_valid_for_sim_and_its_name_encodes_it(pp: tuple[str, TacticalParams]) -> None:
    name, params = pp
    sc = scene(name, params)
    validate_scenario(sc.scenario)  # sim's materialize, spacing within lanes, speeds
    assert parse_name(sc.name) == (name, sc.params) and sc.name == scene_name(name, params)
    assert (
        sc.scenario == generate(name, params)
        and sc.scenario.episode_duration == PATTERNS[name].episode_duration
    )
    assert sc.scenario.ego is not None and sc.scenario.ego.s == CRITICAL_EGO_S
    assert sc.scenario.vehicles is not None
    assert all(p.type_id == STEADY_TYPE.id and p.speed == p.desired_speed for p in sc.scenario.vehicles)
    assert len([p for p in sc.scenario.vehicles if p.id.startswith("Z")]) == params.distractors


def test_validation_refuses_overlapping_vehicles() -> None:
    sc = generate("boxed_in", TacticalParams(speed=20.0, timing=2.3))
    assert sc.vehicles is not None and sc.ego is not None
    clash = dataclasses.replace(sc.vehicles[0], lane=sc.ego.lane, s=sc.ego.s + 6.0)
    with pytest.raises(ScenarioError, match="apart in lane"):
        validate_scenario(dataclasses.replace(sc, vehicles=(clash, *sc.vehicles[1:])))


def test_critical_scenes_are_points_of_their_patterns() -> None:
    boxed = generate("boxed_in", TacticalParams(speed=20.0, timing=2.325))
    paper = critical_boxed_in()
    assert paper.vehicles is not None and boxed.vehicles is not None
    theirs = {(p.id, p.lane, round(p.s, 6)) for p in paper.vehicles}
    # timing is quantised to 0.01 s: D sits 0.1 m off the figure's -35 m
    ours = {(p.id, p.lane, round(p.s, 6)) for p in boxed.vehicles if p.id != "D"}
    assert ours == {t for t in theirs if t[0] != "D"}
    assert abs(next(p.s for p in boxed.vehicles if p.id == "D") - (CRITICAL_EGO_S - 35.0)) < 0.15
    merge = generate("brake_to_merge", TacticalParams(speed=22.0, timing=0.4545))
    fig = critical_brake_to_merge()
    assert merge.vehicles is not None and fig.vehicles is not None and fig.ego is not None
    assert merge.ego == fig.ego
    assert [(p.id, p.lane) for p in merge.vehicles] == [(p.id, p.lane) for p in fig.vehicles]
    # Q's lead 0.4545 s is quantised to 0.45 s: Q and S sit 0.1 m behind the figure's
    assert all(abs(a.s - b.s) < 0.15 for a, b in zip(merge.vehicles, fig.vehicles, strict=True))


@settings(max_examples=60, deadline=None)
@given(pp=pattern_params())
def test_mirroring_swaps_left_and_right_and_keeps_everything_else(pp: tuple[str, TacticalParams]) -> None:
    name, params = pp
    plain = scene(name, dataclasses.replace(params, mirrored=False))
    mirrored = scene(name, dataclasses.replace(params, mirrored=True))
    a, b = plain.scenario, mirrored.scenario
    assert a.ego is not None and b.ego is not None and a.vehicles is not None and b.vehicles is not None
    assert b.ego == dataclasses.replace(a.ego, lane=mirror_lane(a.ego.lane))
    assert b.vehicles == tuple(dataclasses.replace(p, lane=mirror_lane(p.lane)) for p in a.vehicles)
    if not plain.is_control:
        assert plain.escape_lane is not None and mirrored.escape_lane == mirror_lane(plain.escape_lane)
    assert mirrored.criterion == plain.criterion


@settings(max_examples=80, deadline=None)
@given(pp=pattern_params(control=True))
def test_controls_have_no_alternative_better_than_staying(pp: tuple[str, TacticalParams]) -> None:
    """By construction: every vehicle ahead drives the common speed, and every other lane holds
    a vehicle at that speed that the ego, behind its own leader, can never get in front of
    (its centre at most 10 m behind the leader's: 5 m of ego body + 5 m of its own)."""
    name, params = pp
    sc = scene(name, params)
    assert sc.is_control and sc.criterion.control
    s = sc.scenario
    assert s.ego is not None and s.vehicles is not None
    v = s.ego.speed
    ahead = [p for p in s.vehicles if p.s > s.ego.s]
    assert all(p.speed == v for p in ahead)
    leader = min((p for p in ahead if p.lane == s.ego.lane), key=lambda p: p.s)
    for lane in set(range(3)) - {s.ego.lane}:
        assert any(p.lane == lane and p.speed == v and leader.s - 10.0 <= p.s <= leader.s for p in s.vehicles)


def _outcome(**kw: Any) -> EpisodeOutcome:
    base: dict[str, Any] = {"avg_speed": 25.0, "lane_changes": 2, "collisions": 0}
    return EpisodeOutcome(**(base | kw))


def test_boxed_in_success_needs_the_box_passed_and_speed() -> None:
    sc = scene("boxed_in", TacticalParams(speed=20.0, timing=2.3))
    passed = {"A": 40.0, "C": 50.0, "E": 5.0}
    assert sc.escape_lane == 0 and sc.criterion.min_speed == 21.0 and sc.criterion.ahead_of == ("A", "C", "E")
    assert sc.success(_outcome(final_ds=passed))
    assert not sc.success(_outcome(final_ds=passed | {"E": -3.0}))
    assert not sc.success(_outcome(final_ds=passed, avg_speed=20.5))
    assert "collision" in sc.failures(_outcome(final_ds=passed, collisions=1))[0]
    with pytest.raises(OutcomeError, match="final_ds"):
        sc.success(_outcome(final_ds={"A": 1.0}))
    assert scene("boxed_in", TacticalParams(speed=20.0, timing=2.3, mirrored=True)).escape_lane == 2


def test_control_success_is_nothing_lost_against_staying_and_no_needless_changes() -> None:
    sc = scene("closing_gap", TacticalParams(speed=20.0, timing=7.0, control=True))
    ok = _outcome(avg_speed=19.81, stay_speed=20.0, lane_changes=1, greedy_lane_changes=0)
    assert sc.success(ok)
    assert not sc.success(dataclasses.replace(ok, avg_speed=19.79))
    assert not sc.success(dataclasses.replace(ok, lane_changes=2))
    with pytest.raises(OutcomeError, match="stay_speed"):
        sc.success(_outcome())


def test_bad_parameters_are_typed_errors_naming_the_field() -> None:
    cases: tuple[tuple[dict[str, Any], str], ...] = (
        ({"speed": 31.0}, "speed"),
        ({"speed": 20.0, "timing": 0.0}, "timing"),
        ({"speed": 20.0, "distractors": 9}, "distractors"),
        ({"speed": float("nan")}, "speed"),
        ({"speed": 20.0, "mirrored": 1}, "mirrored"),
    )
    for kwargs, field in cases:
        with pytest.raises(TacticalParamsError) as err:
            TacticalParams(**kwargs)
        assert err.value.field == field
    with pytest.raises(TacticalParamsError, match="unknown pattern"):
        generate("zigzag", TacticalParams(speed=20.0))
    with pytest.raises(TacticalParamsError, match="split"):
        sample("test", 1, 0)  # type: ignore[arg-type]


@pytest.mark.sumo
def test_a_generated_scene_runs_in_sumo_with_the_greedy_agent() -> None:
    import libsumo

    from rlselect.agents import GreedyAgent
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv

    if libsumo.simulation.isLoaded():
        libsumo.close()
    sc = scene("boxed_in", TacticalParams(speed=20.0, timing=2.3, distractors=2))
    env = HighwayEnv(HighwayConfig(mode="options"))
    try:
        obs, info = env.reset(options={"scenario": sc.scenario})
        agent = GreedyAgent()
        for _ in range(4):  # 4 decisions = 4 s of simulation
            obs, _, terminated, truncated, info = env.step(agent.act(obs, info))
            assert not terminated and not truncated
        world = env.world
        seen = {o.id for o in world.objects}
        assert {"A", "B", "C", "D", "Z1", "Z2"} <= seen
        final_ds = {o.id: world.ego.s - o.s for o in world.objects if o.id in sc.criterion.ahead_of}
        metrics = env.metrics.summary()
        outcome = EpisodeOutcome(
            avg_speed=metrics.average_speed,
            lane_changes=metrics.lane_changes,
            collisions=metrics.collisions,
            final_ds=final_ds,
        )
        assert outcome.collisions == 0 and metrics.duration == pytest.approx(4.0)
        assert set(final_ds) == {"A", "C", "E"}
        assert not sc.success(outcome)  # 4 s is far too short to leave the box
    finally:
        env.close()


@settings(max_examples=40, deadline=None)
@given(pp=pattern_params(control=False))
def test_every_vehicle_a_pattern_judges_is_in_the_scene(pp: tuple[str, TacticalParams]) -> None:
    sc = scene(*pp)
    assert sc.scenario.vehicles is not None and sc.criterion.ahead_of
    ids = {p.id for p in sc.scenario.vehicles}
    assert set(sc.criterion.ahead_of) <= ids
    assert sc.criterion.min_speed is not None and sc.criterion.min_speed > sc.params.speed


def _run_to_the_end(sc: Any, escape: bool) -> EpisodeOutcome:
    """One full episode in options mode: the greedy agent, or (``escape``) a scripted escape
    that takes any proposed gap toward the scene's escape lane, else acts greedily."""
    import libsumo
    import numpy as np

    from rlselect.agents import GreedyAgent
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv

    if libsumo.simulation.isLoaded():
        libsumo.close()
    env = HighwayEnv(HighwayConfig(mode="options"))
    try:
        obs, info = env.reset(options={"scenario": sc.scenario})
        agent, done = GreedyAgent(), False
        while not done:
            action = agent.act(obs, info)
            lane, gaps = env.world.ego_lane, np.asarray(obs["gaps"])
            if escape and lane != sc.escape_lane:
                toward = [
                    int(i)
                    for i in np.flatnonzero(obs["action_mask"])
                    if gaps[i, 2] * (sc.escape_lane - lane) > 0.5  # relative lane toward the escape
                ]
                if toward:
                    action = min(toward, key=lambda i: abs(gaps[i, 0]))
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        m, ego_s = env.metrics.summary(), env.world.ego.s
        start = {p.id: p for p in sc.scenario.vehicles}
        # the judged vehicles lead their lanes, so they keep their constant speed (measured where in range)
        final_ds = {v: ego_s - (start[v].s + start[v].speed * m.duration) for v in sc.criterion.ahead_of}
        final_ds |= {o.id: ego_s - o.s for o in env.world.objects if o.id in final_ds}
        return EpisodeOutcome(m.average_speed, m.lane_changes, m.collisions, final_ds=final_ds)
    finally:
        env.close()


@pytest.mark.sumo
def test_boxed_in_defeats_greedy_and_a_scripted_escape_succeeds() -> None:
    sc = scene("boxed_in", TacticalParams(speed=20.0, timing=2.3))
    greedy = _run_to_the_end(sc, escape=False)
    assert not sc.success(greedy) and greedy.lane_changes == 0
    escaped = _run_to_the_end(sc, escape=True)
    assert sc.success(escaped), sc.failures(escaped)


@settings(max_examples=80, deadline=None)
@given(pp=pattern_params())
def test_no_pattern_vehicle_brakes_behind_an_equally_fast_leader(pp: tuple[str, TacticalParams]) -> None:
    """Krauss keeps a follower's speed v behind a leader at v iff the gap beyond minGap is at
    least v * tau (safe_follow_speed(v, g, b, tau) >= v <=> g >= v tau). Distractors (Z*) and
    the ego's own follower are exempt: they may drop back a little at the start."""
    s = scene(*pp).scenario
    assert s.vehicles is not None
    for lane in range(3):
        in_lane = [p for p in s.vehicles if p.lane == lane and not p.id.startswith("Z")]
        cars = sorted(in_lane, key=lambda p: p.s)
        for follower, leader in itertools.pairwise(cars):
            if follower.speed > leader.speed:
                continue  # closing in by design (the fast platoon of closing_gap in a control)
            gap = leader.s - follower.s - 0.5 * (leader.length + follower.length) - STEADY_TYPE.min_gap
            safe = safe_follow_speed(leader.speed, gap, STEADY_TYPE.decel, STEADY_TYPE.tau)
            assert safe >= follower.speed - 1e-9, (follower.id, leader.id, gap)


COLLECTION_MODULES = ("collect*.py", "environments.py", "dataset.py", "synthetic.py", "targets.py")
"""rlselect modules that make training data (globs under rlselect/)."""


def test_collection_never_uses_tactical_scenes_without_the_held_out_guard() -> None:
    """A trip-wire for the wiring: any module that makes training data and imports the
    tactical family (``sim.tactical*``) must call :func:`assert_not_held_out` on what it runs."""
    import ast
    from pathlib import Path

    def imports_tactical(source: str) -> bool:
        for node in ast.walk(ast.parse(source)):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            names += [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if any(n.startswith("sim.tactical") for n in names):
                return True
        return False

    root = Path(__file__).resolve().parents[1] / "rlselect"
    modules = sorted({p for pattern in COLLECTION_MODULES for p in root.glob(pattern)})
    assert len(modules) >= 4  # the globs still find collection
    for path in modules:
        text = path.read_text(encoding="utf-8")
        if imports_tactical(text):
            assert "assert_not_held_out" in text, f"{path.name} uses tactical scenes without the guard"
