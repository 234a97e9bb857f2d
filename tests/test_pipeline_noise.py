"""The pipeline's tactical fields and its noise stage: config parsing and errors, the noise runs'
plans, the noisy options dataset and its models, resume checks, and a small end-to-end run of
the noise stage (fake collection environment, real training, a fake episode runner)."""

from __future__ import annotations

import functools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from rlselect.eval_noise import NoiseCondition, condition_overrides
from rlselect.pipeline import (
    CONFIG_DIR,
    NOISY_DATASET,
    ResumeError,
    check_resume,
    collect_config,
    config_from_dict,
    eval_plan,
    load_config,
    noise_runs,
    noisy_collect_config,
    noisy_train_jobs,
)

MIDDLE = {
    "sensor.position_std": 1.0,
    "sensor.lateral_std": 0.2,
    "sensor.speed_std": 0.6,
    "sensor.dropout_prob": 0.05,
}
"""The middle level's overrides (tracker on), as the dataset being collected uses them."""

TINY: dict[str, Any] = {
    "name": "tiny-noise",
    "workers": 1,
    "collect": {"transitions": 40, "seed": 1},
    "train": {"models": 2, "steps": 30, "checkpoint_every": 30},
    "evaluate": {"agents": ["greedy", "options"], "n_values": [10], "scenarios_per_n": 1, "random_runs": 1,
                 "critical": [], "episode_seconds": 6.0, "tactical_train": 0, "tactical_held_out": 0},
    "noise": {"levels": ["middle"], "scenarios_per_n": 2, "tactical_held_out": 0, "models": 1,
              "transitions": 30},
}  # fmt: skip


@functools.cache
def _shipped(name: str) -> Any:
    """``rlselect/configs/<name>``, parsed once (its checks place every scenario: seconds)."""
    return load_config(CONFIG_DIR / name)


def _with_noise(**changes: Any) -> dict[str, Any]:
    return {**TINY, "noise": {**TINY["noise"], **changes}}


def _with_eval(**changes: Any) -> dict[str, Any]:
    return {**TINY, "evaluate": {**TINY["evaluate"], **changes}}


# ----------------------------------------------------------------------------- config


def test_the_shipped_configs_hold_their_tactical_and_noise_settings() -> None:
    full = _shipped("tactical-noise.json")
    e, noise = full.evaluate, full.noise
    assert (e.scenarios_per_n, e.tactical_train, e.tactical_held_out, e.tactical_seed) == (
        30,
        40,
        40,
        400_000,
    )
    assert noise is not None
    assert (noise.levels, noise.tracker_off, noise.scenarios_per_n, noise.tactical_held_out) == (
        ("low", "middle", "high"), True, 3, 0,
    )  # fmt: skip
    assert (noise.models, noise.train_level, noise.transitions) == (2, "middle", None)
    assert noise.agents == ("greedy", "highlevel", "options")
    demo = _shipped("demo.json")
    assert (demo.evaluate.tactical_train, demo.evaluate.tactical_held_out) == (3, 3)
    assert demo.noise is not None and demo.noise.levels == ("middle",) and demo.noise.tracker_off
    assert (demo.noise.models, demo.noise.transitions) == (1, 1000)
    for name in ("paper.json", "paper-huber-500k.json", "rollout-labels.json"):
        cfg = _shipped(name)
        assert cfg.noise is None and cfg.evaluate.scenarios_per_n == 10  # a config that says 10 keeps 10


def test_the_evaluate_defaults_are_the_larger_suite_with_the_tactical_family() -> None:
    e = config_from_dict({"collect": {}, "train": {}, "evaluate": {}}).evaluate
    assert (e.scenarios_per_n, e.tactical_train, e.tactical_held_out, e.tactical_seed) == (
        30,
        40,
        40,
        400_000,
    )
    assert e.tactical_control_fraction == 0.25


def test_eval_plan_passes_the_tactical_fields_on() -> None:
    cfg = config_from_dict(_with_eval(tactical_train=3, tactical_held_out=2, tactical_seed=7,
                                      tactical_control_fraction=0.5))  # fmt: skip
    plan = eval_plan(cfg, {})
    assert (plan.tactical_train, plan.tactical_held_out, plan.tactical_seed) == (3, 2, 7)
    assert plan.tactical_control_fraction == 0.5


def test_a_config_without_a_noise_section_has_none_and_round_trips() -> None:
    plain = {k: v for k, v in TINY.items() if k != "noise"}
    cfg = config_from_dict(plain)
    assert cfg.noise is None and "noise" not in cfg.to_json()
    assert config_from_dict({**plain, "noise": None}).noise is None
    noisy = config_from_dict(TINY)
    assert config_from_dict(noisy.to_json()) == noisy
    assert noise_runs(cfg, {}, ()) == [] and noisy_train_jobs(cfg, Path("OUT")) == []


def test_the_noise_agents_default_to_the_evaluated_ones_but_random() -> None:
    from rlselect.pipeline import noise_agents

    cfg = config_from_dict(_with_eval(agents=["random", "greedy", "sumo", "options"]))
    assert noise_agents(cfg) == ("greedy", "sumo", "options")
    assert noise_agents(config_from_dict(_with_noise(agents=["options"]))) == ("options",)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (_with_noise(levels=["extreme"]), r"^noise.levels: unknown levels \['extreme'\]; known: \['low'"),
        (_with_noise(levels=[]), r"^noise.levels: no level"),
        (_with_noise(levels=["low", "low"]), r"^noise.levels: a level given more than once"),
        (_with_noise(levels="middle"), r"^noise.levels: expected a list of strings, got 'middle'$"),
        (_with_noise(tracker_off=1), r"^noise.tracker_off: expected true or false, got 1$"),
        (_with_noise(train_level="loud"), r"^noise.train_level: unknown level 'loud'"),
        (_with_noise(train_level=3), r"^noise.train_level: expected a string or null, got 3$"),
        (_with_noise(agents=["sumo"]), r"^noise.agents: \['sumo'\] not among evaluate.agents"),
        (_with_noise(agents=[]), r"^noise.agents: no agent"),
        (_with_noise(agents=["greedy", "greedy"]), r"^noise.agents: an agent given more than once"),
        (_with_noise(models=0), r"^noise.models must be >= 1, got 0$"),
        (_with_noise(models=3), r"^noise.models must be <= train.models \(2\)"),
        (_with_noise(scenarios_per_n=0), r"^noise.scenarios_per_n must be >= 1, got 0$"),
        (_with_noise(tactical_held_out=-1), r"^noise.tactical_held_out must be >= 0, got -1$"),
        (_with_noise(transitions=0), r"^noise.transitions must be >= 1, got 0$"),
        (_with_noise(transitions=1.5), r"^noise.transitions: expected an integer or null, got 1.5$"),
        (_with_noise(bogus=1), r"^noise: unknown keys \['bogus'\]"),
        ({**TINY, "noise": []}, r"^noise: expected an object of settings"),
        (_with_eval(tactical_train=-1), r"^evaluate.tactical_train must be >= 0, got -1$"),
        (_with_eval(tactical_held_out=2.0), r"^evaluate.tactical_held_out: expected an integer, got 2.0$"),
        (
            _with_eval(tactical_control_fraction=1.5),
            r"^evaluate.tactical_control_fraction must be in \[0, 1\]",
        ),
    ],
)
def test_bad_noise_and_tactical_settings_are_named(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict(config)


# ----------------------------------------------------------------------------- stage plans


def test_the_noisy_dataset_is_the_options_dataset_at_the_middle_level_with_its_own_seed() -> None:
    """interfaces.md's definition, on the config whose noisy dataset is being collected."""
    cfg = _shipped("tactical-noise.json")
    out = Path("runs/tactical-noise")
    defined = replace(
        collect_config(cfg, out, "options"),
        out=str(out / "data" / "options_noisy"),
        seed=cfg.collect.seed + 2,
        env_overrides={**cfg.collect.env, **MIDDLE},
    )
    ours = noisy_collect_config(cfg, out)
    assert ours == defined and ours.identity() == defined.identity()
    assert condition_overrides(NoiseCondition("middle", True)) == MIDDLE
    small = noisy_collect_config(config_from_dict(TINY), out)
    assert small.transitions == 30 and small.seed == 3 and small.env_overrides == MIDDLE
    high = noisy_collect_config(config_from_dict(_with_noise(train_level="high")), out)
    assert high.env_overrides == condition_overrides(NoiseCondition("high", True))


def test_the_noisy_models_are_the_options_training_on_the_noisy_data() -> None:
    cfg = _shipped("tactical-noise.json")
    out = Path("OUT")
    jobs = noisy_train_jobs(cfg, out)
    assert [j.out for j in jobs] == [f"OUT/train/{NOISY_DATASET}/seed_0", f"OUT/train/{NOISY_DATASET}/seed_1"]
    assert {(j.mode, j.data, j.stage) for j in jobs} == {("options", f"OUT/data/{NOISY_DATASET}", cfg.train)}
    off = config_from_dict(_with_noise(train_level=None))
    assert noisy_train_jobs(off, out) == []
    no_options = config_from_dict({**_with_eval(agents=["greedy"]), "noise": TINY["noise"]})
    assert noisy_train_jobs(no_options, out) == []  # no options agent evaluated: no noisy model


def test_the_noise_runs_cover_every_condition_with_the_first_models() -> None:
    cfg = _shipped("tactical-noise.json")
    clean = {"options": [f"o{k}" for k in range(5)], "highlevel": [f"h{k}" for k in range(5)]}
    runs = noise_runs(cfg, clean, ["n0", "n1"])
    conditions = ["none", "low", "low-raw", "middle", "middle-raw", "high", "high-raw"]
    assert [r.name for r in runs] == conditions + [f"{c}-noisy-data" for c in conditions]
    for run in runs:
        plan = run.plan
        assert (plan.scenarios_per_n, plan.tactical_train, plan.tactical_held_out) == (3, 0, 0)
        assert (plan.n_values, plan.critical) == (cfg.evaluate.n_values, cfg.evaluate.critical)
        expected = {} if run.condition == "none" else condition_overrides(_condition(run.condition))
        assert dict(plan.env_overrides) == {**cfg.evaluate.env, **expected}
        if run.noisy_data:
            assert plan.agents == ("options",) and dict(plan.checkpoints) == {"options": ("n0", "n1")}
        else:
            assert plan.agents == ("greedy", "highlevel", "options")
            assert dict(plan.checkpoints) == {"options": ("o0", "o1"), "highlevel": ("h0", "h1")}
    middle = next(r for r in runs if r.name == "middle")
    assert dict(middle.plan.env_overrides) == MIDDLE
    assert dict(next(r for r in runs if r.name == "high-raw").plan.env_overrides)["sensor.tracker"] is False
    assert [r.name for r in noise_runs(cfg, clean, ())] == conditions  # no noisy model yet: clean runs only


def _condition(name: str) -> NoiseCondition:
    level, _, raw = name.partition("-")
    return NoiseCondition(level, tracker=not raw)


# ----------------------------------------------------------------------------- resume


def _store_noisy_dataset(cfg: Any, out: Path) -> Path:
    """A noisy dataset's metadata as ``collect`` writes it (its identity) under ``out``."""
    from rlselect.dataset_metadata import write_metadata

    config = noisy_collect_config(cfg, out)
    root = Path(config.out)
    root.mkdir(parents=True)
    write_metadata(root, {"collect": config.identity()})
    return root


def test_resume_refuses_a_noise_setting_that_changes_the_noisy_data(tmp_path: Path) -> None:
    cfg = config_from_dict(TINY)
    root = _store_noisy_dataset(cfg, tmp_path)
    check_resume(cfg, tmp_path)  # the same settings: resumed
    check_resume(config_from_dict(_with_noise(levels=["low", "middle", "high"], scenarios_per_n=3)), tmp_path)
    check_resume(config_from_dict(_with_noise(transitions=500)), tmp_path)  # a larger target: collected on
    with pytest.raises(ResumeError, match=rf"{root} was collected with other settings \(env_overrides\)"):
        check_resume(config_from_dict(_with_noise(train_level="high")), tmp_path)
    with pytest.raises(ResumeError, match=r"options_noisy was collected with other settings \(env_overrides"):
        sensor_range = {**TINY["collect"], "env": {"sensor.range": 60.0}}
        check_resume(config_from_dict({**TINY, "collect": sensor_range}), tmp_path)
    check_resume(config_from_dict(_with_noise(train_level=None)), tmp_path)  # not reused: not checked


def test_resume_refuses_noise_episodes_evaluated_with_other_settings(tmp_path: Path) -> None:
    from rlselect.eval_checks import EvalResumeError
    from rlselect.evaluate import UnitStore, unit_settings

    cfg = config_from_dict(TINY)
    run = next(r for r in noise_runs(cfg, {"options": ["o0"]}, ()) if r.name == "middle")
    unit = next(u for u in run.plan.units() if u.agent == "greedy")
    low = replace(run.plan, env_overrides=tuple(sorted(condition_overrides(NoiseCondition("low")).items())))
    UnitStore(tmp_path / "noise" / "middle").save(unit, _record(unit, 20.0), unit_settings(unit, low))
    with pytest.raises(
        EvalResumeError, match=r"noise/middle was evaluated with other settings: env_overrides"
    ):
        check_resume(cfg, tmp_path)


# ----------------------------------------------------------------------------- end to end


def _record(unit: Any, speed: float) -> Any:
    from rlselect.evaluate import EpisodeRecord

    s = unit.scenario
    return EpisodeRecord(
        agent=unit.agent, model=unit.model, scenario=s.name, kind=s.kind, n_vehicles=s.n_vehicles,
        seed=s.seed, avg_speed=speed, distance=speed * 6.0, duration=6.0, lane_changes=0, collisions=0,
        min_ttc=float("inf"), min_thw=2.0, fallbacks=0, total_reward=1.0, decisions=6, solved=False,
        wall_s=0.0, gap_switches=1,
    )  # fmt: skip


def fake_runner(unit: Any, plan: Any, cache: dict[str, Any]) -> Any:
    """An episode whose speed falls with the sensor noise: 25 m/s less 2 x the position std, 1 m/s
    more without the tracker, 0.5 m/s more for a noisy-data model (its checkpoint directory)."""
    env = dict(plan.env_overrides)
    speed = (
        25.0
        - 2.0 * env.get("sensor.position_std", 0.0)
        - (1.0 if env.get("sensor.tracker") is False else 0.0)
    )
    if unit.checkpoint is not None and NOISY_DATASET in unit.checkpoint:
        speed -= 0.5
    cache.setdefault("runs", []).append(unit.key)
    return _record(unit, speed)


def test_the_noise_stage_end_to_end_and_resumed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rlselect.evaluate as evaluate_module
    import rlselect.pipeline as pipeline_module
    from rlselect.dataset import read_manifest, read_metadata
    from rlselect.pipeline_facts import noise_section

    real_collect_config, real_run = pipeline_module.noisy_collect_config, evaluate_module.run_evaluation
    ran: list[tuple[str, str, str]] = []  # (run directory, overrides, unit key) of every episode run

    def fake_collect_config(cfg: Any, out: Path) -> Any:  # the fake environment, in this process
        return replace(real_collect_config(cfg, out), env_factory="fake_highway_env:make_env", workers=0)

    def in_process(plan: Any, out_dir: Path, **kwargs: Any) -> Any:
        def counted(unit: Any, plan: Any, cache: dict[str, Any]) -> Any:
            ran.append((Path(out_dir).name, json.dumps(dict(plan.env_overrides), sort_keys=True), unit.key))
            return fake_runner(unit, plan, cache)

        return real_run(plan, out_dir, workers=0, runner=counted, progress=False)

    monkeypatch.setattr(pipeline_module, "noisy_collect_config", fake_collect_config)
    monkeypatch.setattr(evaluate_module, "run_evaluation", in_process)
    cfg = config_from_dict(_with_noise(tactical_held_out=2))
    out = tmp_path / "run"
    clean = {
        "options": [str(out / "train" / "options" / f"seed_{k}" / "checkpoints" / "last.pt") for k in (0, 1)]
    }
    result = pipeline_module.noise_stage(cfg, out, clean, progress=False)

    data = out / "data" / NOISY_DATASET
    identity = read_metadata(data)["collect"]
    assert (identity["seed"], identity["env_overrides"]) == (cfg.collect.seed + 2, MIDDLE)
    assert read_manifest(data).total >= 30 and result.noisy_size == read_manifest(data).total
    noisy_ckpt = out / "train" / NOISY_DATASET / "seed_0" / "checkpoints" / "last.pt"
    assert (
        noisy_ckpt.is_file()
        and json.loads((noisy_ckpt.parent.parent / "result.json").read_text())["step"] == 30
    )
    names = ["none", "middle", "middle-raw", "none-noisy-data", "middle-noisy-data", "middle-raw-noisy-data"]
    assert sorted(p.name for p in (out / "noise").iterdir()) == sorted([*names, "summary.json"])
    for name in names:
        assert any((out / "noise" / name / "units").rglob("*.json")), name
    # the reduced suite: 2 random scenarios, 2 held-out tactical scenes; greedy + options model 0
    rows = {(r.label, r.agent, r.condition): r for r in result.rows}
    assert set(rows) == {
        (label, agent, condition)
        for label, agent in (("", "greedy"), ("", "options"), ("options (noisy data)", "options"))
        for condition in ("none", "middle", "middle-raw")
    }  # no row of the reference runs (stay, greedy) the plans add on tactical controls
    assert rows[("", "options", "none")].n == rows[("options (noisy data)", "options", "none")].n == 4
    assert rows[("", "greedy", "middle")].speed_loss == pytest.approx(2.0)
    assert rows[("", "options", "middle-raw")].speed_loss == pytest.approx(3.0)
    noisy_middle = rows[("options (noisy data)", "options", "middle")]
    assert noisy_middle.mean_speed == pytest.approx(22.5) and noisy_middle.speed_loss == pytest.approx(2.0)
    assert "options (noisy data)" in result.markdown and "middle-raw" in result.markdown
    section = noise_section(result.markdown, result.rows)  # 2 m/s of 25 m/s lost: 8 %
    assert "AQL-MAP options: speed loss 8.0 % (target <= 5 %: missed by 3.0 points), 0 collisions" in section
    assert "options (noisy data): speed loss 8.2 % (target <= 5 %: missed by 3.2 points)" in section
    assert section.count("(target 0: met)") == 2
    summary = json.loads(result.summary_json.read_text())
    assert summary["conditions"] == ["none", "middle", "middle-raw"]
    assert (
        len(summary["rows"]) == len(result.rows)
        and summary["noisy_dataset"]["transitions"] == result.noisy_size
    )
    assert summary["runs"]["middle-noisy-data"]["plan"]["checkpoints"] == {"options": [str(noisy_ckpt)]}
    assert result.episodes == sum(run["episodes"] for run in summary["runs"].values())
    raw = {**MIDDLE, "sensor.tracker": False}
    seen = {(name, env) for name, env, _ in ran}
    envs = [json.dumps(e, sort_keys=True) for e in ({}, MIDDLE, raw)]
    assert seen == {(name, envs[k % 3]) for k, name in enumerate(names)}  # each run with its condition
    assert len(ran) == len(set(ran))

    count, stamp = len(ran), noisy_ckpt.stat().st_mtime_ns
    again = pipeline_module.noise_stage(cfg, out, clean, progress=False)  # resumed: nothing runs again
    assert len(ran) == count and noisy_ckpt.stat().st_mtime_ns == stamp
    assert again.rows == result.rows
