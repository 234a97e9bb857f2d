"""The noise evaluation: levels and overrides, the paired noise table, gap switches in sim's
metrics, and ``rlselect evaluate --noise middle --no-tracker`` on real SUMO."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rlselect.eval_episode import env_config
from rlselect.eval_noise import (
    CLEAN,
    NOISE_LEVELS,
    NoiseCondition,
    NoiseError,
    condition_overrides,
    noise_conditions,
    noise_markdown,
    noise_rows,
)
from rlselect.eval_plan import EvalPlan
from rlselect.eval_records import EpisodeRecord
from rlselect.evaluate import noise_env_overrides

MIDDLE = {
    "sensor.position_std": 1.0,
    "sensor.lateral_std": 0.2,
    "sensor.speed_std": 0.6,
    "sensor.dropout_prob": 0.05,
}


def test_condition_overrides_are_the_agreed_dicts() -> None:
    assert condition_overrides(NoiseCondition("middle")) == MIDDLE
    assert condition_overrides(NoiseCondition("middle", tracker=False)) == {**MIDDLE, "sensor.tracker": False}
    assert condition_overrides(NoiseCondition("low")) == {
        "sensor.position_std": 0.5,
        "sensor.lateral_std": 0.1,
        "sensor.speed_std": 0.3,
        "sensor.dropout_prob": 0.0,
    }
    assert condition_overrides(NoiseCondition("high")) == {
        "sensor.position_std": 2.0,
        "sensor.lateral_std": 0.4,
        "sensor.speed_std": 1.0,
        "sensor.dropout_prob": 0.10,
    }
    assert list(NOISE_LEVELS) == ["low", "middle", "high"]


def test_conditions_are_named_and_ordered() -> None:
    names = [c.name for c in noise_conditions()]
    assert names == ["low", "low-raw", "middle", "middle-raw", "high", "high-raw"]
    assert [c.name for c in noise_conditions(("middle",), tracker_off=False)] == ["middle"]
    with pytest.raises(NoiseError, match="level"):
        NoiseCondition("extreme")
    with pytest.raises(NoiseError, match="twice"):
        noise_conditions(("low", "low"))


def test_overrides_build_the_sensor_of_the_condition() -> None:
    for tracker in (True, False):
        overrides = condition_overrides(NoiseCondition("middle", tracker))
        plan = EvalPlan(env_overrides=tuple(sorted(overrides.items())))
        sensor = env_config("options", plan).sensor
        assert (sensor.position_std, sensor.lateral_std, sensor.speed_std, sensor.dropout_prob) == (
            1.0,
            0.2,
            0.6,
            0.05,
        )
        assert sensor.noisy and sensor.tracker is tracker


def test_cli_noise_overrides_merge_with_env() -> None:
    assert noise_env_overrides({"traffic.speed_std": 3.0}, "middle", False) == {
        "traffic.speed_std": 3.0,
        **MIDDLE,
    }
    assert noise_env_overrides({"a": 1}, "none", False) == {"a": 1}
    assert noise_env_overrides({"sensor.position_std": 1.0}, "middle", True)["sensor.tracker"] is False
    with pytest.raises(ValueError, match="--no-tracker"):
        noise_env_overrides({}, "none", True)
    with pytest.raises(ValueError, match="contradicts"):
        noise_env_overrides({"sensor.position_std": 2.0}, "middle", False)


def _record(agent: str, model: int, scenario: str, n: int, speed: float, **kw: Any) -> EpisodeRecord:
    base: dict[str, Any] = {
        "agent": agent,
        "model": model,
        "scenario": scenario,
        "kind": "random",
        "n_vehicles": n,
        "seed": 0,
        "avg_speed": speed,
        "distance": 60.0 * speed,
        "duration": 60.0,
        "lane_changes": 0,
        "collisions": 0,
        "min_ttc": float("inf"),
        "min_thw": 1.0,
        "fallbacks": 0,
        "total_reward": 0.0,
        "decisions": 20,
        "solved": False,
        "wall_s": 1.0,
    }
    base.update(kw)
    return EpisodeRecord(**base)


def _suite() -> tuple[list[EpisodeRecord], list[EpisodeRecord]]:
    """Clean and middle-noise records: 2 agents x 2 models x 6 scenarios (2 densities)."""
    scenarios = [(f"s{k}", 10 if k < 3 else 40) for k in range(6)]
    clean, noisy = [], []
    for agent, base in (("options", 25.0), ("greedy", 22.0)):
        for model in (0, 1):
            for k, (name, n) in enumerate(scenarios):
                speed = base + k + 0.1 * model
                loss = 0.5 + 0.1 * k if agent == "options" else 1.0  # greedy: a constant loss
                clean.append(_record(agent, model, name, n, speed, gap_switches=2))
                noisy.append(
                    _record(
                        agent,
                        model,
                        name,
                        n,
                        speed - loss,
                        fallbacks=15 if k == 0 else 0,
                        collisions=1 if (agent, model, k) == ("options", 1, 5) else 0,
                        gap_switches=5,
                    )
                )
    return clean, noisy


def test_noise_rows_pair_per_agent_model_scenario() -> None:
    clean, noisy = _suite()
    rows = noise_rows(clean, {"middle": noisy}, label="noise-free model")
    assert [(r.agent, r.condition) for r in rows] == [
        ("options", CLEAN),
        ("options", "middle"),
        ("greedy", CLEAN),
        ("greedy", "middle"),
    ]
    ref, opt, _, greedy = rows
    assert all(r.label == "noise-free model" for r in rows)
    assert ref.n == 12 and ref.speed_loss == 0.0 and ref.collisions == 0
    assert ref.gap_switch_rate == pytest.approx(2 / 20)
    # options: loss 0.5 + 0.1 k per scenario (both models), mean 0.75 m/s.
    assert opt.n == 12 and opt.speed_loss == pytest.approx(0.75)
    clean_mean = np.mean([r.avg_speed for r in clean if r.agent == "options"])
    assert opt.speed_loss_pct == pytest.approx(100 * 0.75 / clean_mean)
    assert opt.mean_speed == pytest.approx(clean_mean - 0.75)
    assert 0.5 <= opt.loss_lo < opt.speed_loss < opt.loss_hi <= 1.0
    assert opt.collisions == 1
    # 15 fallback steps of 0.2 s in 2 of 12 one-minute episodes.
    assert opt.fallback_rate == pytest.approx(2 * 15 * 0.2 / (12 * 60.0))
    assert opt.gap_switch_rate == pytest.approx(5 / 20)
    # greedy: the same loss everywhere gives a point interval.
    assert greedy.speed_loss == pytest.approx(1.0)
    assert greedy.loss_lo == pytest.approx(1.0) and greedy.loss_hi == pytest.approx(1.0)


def test_noise_rows_leave_out_unpaired_episodes_and_refuse_duplicates() -> None:
    clean, noisy = _suite()
    extra = _record("options", 7, "s0", 10, 1.0)  # model 7 has no clean episode
    rows = noise_rows(clean, {"middle-raw": [r for r in noisy if r.agent == "options"] + [extra]})
    assert [(r.agent, r.condition, r.n) for r in rows] == [
        ("options", CLEAN, 12),
        ("options", "middle-raw", 12),
        ("greedy", CLEAN, 12),
    ]
    with pytest.raises(NoiseError, match="two records"):
        noise_rows(clean, {"middle": [*noisy, noisy[0]]})
    with pytest.raises(NoiseError, match="noise-free"):
        noise_rows(clean, {CLEAN: noisy})


def test_noise_markdown_renders_one_line_per_row() -> None:
    clean, noisy = _suite()
    rows = noise_rows(clean, {"middle": noisy})
    text = noise_markdown(rows)
    lines = text.strip().splitlines()
    assert len(lines) == 2 + len(rows)
    assert lines[0].startswith("| agent | condition | n |") and "gap switches / decision" in lines[0]
    assert "| options | middle | 12 |" in text and "+0.75 [" in text
    labelled = noise_markdown([dataclasses.replace(r, label="noisy data") for r in rows])
    assert labelled.splitlines()[0].startswith("| model | agent |") and "| noisy data | greedy |" in labelled


# ----------------------------------------------------------------------------- SUMO


@pytest.fixture
def fresh_sumo() -> None:
    import libsumo

    if libsumo.simulation.isLoaded():  # a test elsewhere left its simulation open
        libsumo.close()


@pytest.mark.sumo
@pytest.mark.usefixtures("fresh_sumo")
@pytest.mark.parametrize("tracker", [True, False])
def test_options_gap_switches_count_chosen_proposals_not_associated(tracker: bool) -> None:
    """A switch is a decision after the first whose chosen proposal has association flag 1."""
    from sim.config import HighwayConfig, SensorConfig
    from sim.env import HighwayEnv
    from sim.scenarios import random

    sensor = SensorConfig(
        **{k.split(".")[1]: v for k, v in condition_overrides(NoiseCondition("high", tracker)).items()}
    )
    env = HighwayEnv(HighwayConfig(episode_duration=30.0, sensor=sensor))
    try:
        obs, info = env.reset(options={"scenario": random(40, 3)})
        rng = np.random.default_rng(3)
        flags: list[float] = []
        while "metrics" not in info:
            a = int(rng.choice(np.flatnonzero(obs["action_mask"])))
            flags.append(float(obs["gaps"][a, 4]))  # the association flag of the chosen proposal
            obs, _, _, _, info = env.step(a)
        assert flags[0] == 1.0  # nothing chosen before the first decision
        switches = int(sum(flags[1:]))
        assert 0 < switches < len(flags) - 1
        assert info["metrics"]["gap_switches"] == switches
    finally:
        env.close()


@pytest.mark.sumo
@pytest.mark.usefixtures("fresh_sumo")
def test_high_level_gap_switches_count_changed_target_gaps() -> None:
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv
    from sim.scenarios import random

    env = HighwayEnv(HighwayConfig(mode="high_level", episode_duration=30.0))
    try:
        obs, info = env.reset(options={"scenario": random(40, 5)})
        rng = np.random.default_rng(5)
        targets = []
        while "metrics" not in info:
            obs, _, _, _, info = env.step(int(rng.choice(np.flatnonzero(obs["action_mask"]))))
            targets.append(info["chosen_gap"])
        expected = sum(1 for p, c in itertools.pairwise(targets) if p is not None and c != p)
        assert expected > 0 and info["metrics"]["gap_switches"] == expected
    finally:
        env.close()
    sumo = HighwayEnv(HighwayConfig(mode="sumo", episode_duration=5.0))
    try:
        obs, info = sumo.reset(options={"scenario": random(20, 5)})
        while "metrics" not in info:
            obs, _, _, _, info = sumo.step(0)
        assert info["metrics"]["gap_switches"] == 0
    finally:
        sumo.close()


@pytest.mark.sumo
@pytest.mark.usefixtures("fresh_sumo")
def test_evaluate_cli_runs_with_noise_and_no_tracker(tmp_path: Path) -> None:
    """``rlselect evaluate --noise middle --no-tracker``: greedy on one short random scenario, in
    this process; the unit stores the raw-sensor overrides, and resuming it under another noise
    condition is refused."""
    from rlselect.cli import main

    out = tmp_path / "noise"
    argv = ["evaluate", "--out", str(out), "--agents", "greedy", "--n-values", "20",
            "--scenarios-per-n", "1", "--critical", "--episode-seconds", "10",
            "--workers", "0", "--no-progress", "--no-plots",
            "--tactical-train", "0", "--tactical-held-out", "0"]  # fmt: skip
    assert main([*argv, "--noise", "middle", "--no-tracker"]) == 0
    units = sorted((out / "units").rglob("*.json"))
    assert len(units) == 1
    data = json.loads(units[0].read_text())
    assert data["settings"]["env_overrides"] == {**MIDDLE, "sensor.tracker": False}
    record = EpisodeRecord.from_json(data)
    assert record.agent == "greedy" and record.duration == pytest.approx(10.0) and record.gap_switches >= 0
    assert main([*argv, "--noise", "middle"]) == 2  # other overrides: not a resume
    assert main([*argv, "--no-tracker"]) == 2
