"""Collection's tactical mixture: training-part scenes only, the held-out guard, determinism."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from rlselect import collect_config, environments
from rlselect.collect import collect
from rlselect.collect_config import (
    CollectConfig,
    CollectConfigError,
    episode_task,
    reset_options,
    tactical_task,
)
from rlselect.dataset import read_manifest
from rlselect.environments import ScenarioResetEnv, tactical_scenario
from sim import tactical_split
from sim.tactical import parse_name
from sim.tactical_split import HELD_OUT, HeldOutSceneError, is_held_out


def test_tactical_fraction_draws_named_training_scenes_only() -> None:
    config = CollectConfig(out="x", transitions=1, seed=3, tactical_fraction=1.0)
    tasks = [episode_task(config, i) for i in range(300)]
    assert {t.scene for t in tasks} == {"tactical"}
    patterns = set()
    for task in tasks:
        assert task.tactical is not None
        parsed = parse_name(task.tactical)
        assert parsed is not None
        patterns.add(parsed[0])
        scenario = tactical_scenario(task.tactical)
        assert not is_held_out(scenario)
        assert task.episode_duration == scenario.episode_duration
        assert reset_options(task) == {"scene": "tactical", "tactical": task.tactical}
    assert patterns.isdisjoint(HELD_OUT.patterns) and len(patterns) >= 3
    assert [episode_task(config, i) for i in range(300)] == tasks  # a function of the index


def test_a_mixture_keeps_the_tasks_of_the_other_scenes() -> None:
    """Adding a tactical share only turns some random episodes into tactical ones."""
    base = CollectConfig(out="x", transitions=1, seed=5, steady_fraction=0.2, boxed_fraction=0.3)
    mixed = CollectConfig(
        out="x", transitions=1, seed=5, steady_fraction=0.2, boxed_fraction=0.3, tactical_fraction=0.25
    )
    n_tactical = 0
    for i in range(400):
        a, b = episode_task(base, i), episode_task(mixed, i)
        if b.scene == "tactical":
            n_tactical += 1
            assert a.scene == "random"
        else:
            assert a == b
    assert 60 < n_tactical < 140  # about 25 % of 400


def test_the_sampler_is_guarded_against_held_out_scenes(monkeypatch: pytest.MonkeyPatch) -> None:
    (held,) = tactical_split.sample("held-out", 1, seed=11)
    monkeypatch.setattr(tactical_split, "sample", lambda split, n, seed: [held])
    with pytest.raises(HeldOutSceneError, match="held out"):
        tactical_task(0, 123, 0)


class _NeverReset:
    unwrapped = type("U", (), {"config": type("C", (), {"n_lanes": 3})()})()

    def reset(self, **kwargs: Any) -> Any:
        raise AssertionError("a held-out scene reached the simulator")


def test_the_env_adapter_refuses_a_held_out_scene_before_the_simulator() -> None:
    (held,) = tactical_split.sample("held-out", 1, seed=12)
    env = ScenarioResetEnv(_NeverReset())
    with pytest.raises(HeldOutSceneError, match=held.name):
        env.reset(seed=1, options={"scene": "tactical", "tactical": held.name})
    with pytest.raises(environments.CollectError, match="tactical scene"):
        env.reset(seed=1, options={"scene": "tactical", "tactical": "n40_s3"})


def test_tactical_fraction_is_validated() -> None:
    with pytest.raises(CollectConfigError, match="tactical"):
        CollectConfig(out="x", transitions=1, tactical_fraction=1.5)
    with pytest.raises(CollectConfigError, match="tactical"):
        CollectConfig(out="x", transitions=1, steady_fraction=0.5, boxed_fraction=0.3, tactical_fraction=0.3)
    assert collect_config.CollectConfig(out="x", transitions=1).identity()["tactical_fraction"] == 0.0


def test_a_real_collection_of_tactical_scenes(tmp_path: Path) -> None:
    """SUMO drives training-part tactical scenes; the dataset's episodes are those scenes."""
    config = CollectConfig(out=str(tmp_path / "ds"), transitions=12, workers=0, seed=2, tactical_fraction=1.0)
    summary = collect(config, progress=False)
    assert summary.transitions >= 12
    manifest = read_manifest(Path(config.out))
    assert manifest.chunks
    for record in manifest.chunks:
        task = episode_task(config, record.episode)
        assert task.scene == "tactical" and task.seed == record.seed
        scenario = tactical_scenario(task.tactical)
        # the observations saw the scene's few cars, not random traffic of 0..70 vehicles
        assert 0 < record.vehicles_used <= len(scenario.vehicles)
