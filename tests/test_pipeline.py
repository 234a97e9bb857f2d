"""The one-command pipeline: config parsing and a tiny end-to-end demo through the CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from rlselect.pipeline import CONFIG_DIR, config_from_dict, load_config

TINY: dict[str, Any] = {
    "name": "tiny",
    "workers": 1,
    "collect": {"transitions": 40, "seed": 1},
    "train": {"models": 1, "steps": 30, "checkpoint_every": 30},
    "evaluate": {
        "n_values": [10],
        "scenarios_per_n": 1,
        "random_runs": 1,
        "episode_seconds": 6.0,
        "tactical_train": 0,
        "tactical_held_out": 0,
    },
}


def test_shipped_configs_parse() -> None:
    paper = load_config(CONFIG_DIR / "paper.json")
    assert paper.collect.transitions == 500_000
    assert (paper.train.models, paper.train.steps, paper.train.lr, paper.train.tau) == (
        10,
        75_000,
        1e-4,
        1e-4,
    )
    assert paper.evaluate.n_values == (10, 20, 30, 40, 50, 60, 70, 80)
    assert len(paper.evaluate.critical) == 2 and paper.evaluate.random_runs == 10
    for name in ("paper-huber-500k.json", "rollout-labels.json", "demo.json"):
        cfg = load_config(CONFIG_DIR / name)
        assert set(cfg.evaluate.agents) == {"random", "greedy", "sumo", "highlevel", "options"}
        assert len(cfg.evaluate.critical) == 2


def test_headline_config_trains_each_agent_with_its_tau_and_the_huber_loss() -> None:
    from rlselect.pipeline import TrainJob, _train_config

    stage = load_config(CONFIG_DIR / "paper-huber-500k.json").train
    options = _train_config(TrainJob("options", 0, "d", "o", stage), 5)
    highlevel = _train_config(TrainJob("highlevel", 0, "d", "o", stage), 5)
    assert (options.tau, highlevel.tau) == (1e-3, 1e-4)
    assert options.loss == highlevel.loss == "huber"
    assert options.drop_dead_end_truncations and highlevel.drop_dead_end_truncations


def test_the_report_names_each_agents_tau() -> None:
    from rlselect.pipeline import _tau_text

    local = load_config(CONFIG_DIR / "paper-huber-500k.json").train
    assert _tau_text(local) == "tau 0.001 (options) / 0.0001 (high-level)"
    assert _tau_text(load_config(CONFIG_DIR / "paper.json").train) == "tau 0.0001"


def _headline_variant(**collect: Any) -> Any:
    """``paper-huber-500k.json`` with its collect section changed by ``collect``."""
    raw = json.loads((CONFIG_DIR / "paper-huber-500k.json").read_text())
    return config_from_dict({**raw, "collect": {**raw["collect"], **collect}})


def test_headline_config_is_table_one_with_the_validation_choices() -> None:
    cfg = load_config(CONFIG_DIR / "paper-huber-500k.json")
    paper = load_config(CONFIG_DIR / "paper.json")
    assert cfg.collect == replace(paper.collect, seed=2)
    assert cfg.evaluate == paper.evaluate
    chosen_on_validation = replace(paper.train, tau=1e-3, highlevel_tau=1e-4, loss="huber", huber_delta=1.0)
    assert cfg.train == replace(chosen_on_validation, models=5)


@pytest.mark.parametrize(
    ("name", "changes"),
    [
        ("branched", {"branch_actions": 15}),
        ("near-greedy branched", {"branch_actions": 15, "greedy_fraction": 0.8}),
    ],
)
def test_branch_variants_change_only_the_options_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, changes: dict[str, Any]
) -> None:
    import rlselect.collect as collect_module
    from rlselect.pipeline import collect_stage

    cfg = _headline_variant(**changes)
    local = load_config(CONFIG_DIR / "paper-huber-500k.json")
    assert cfg.collect == replace(local.collect, **changes)
    assert cfg.train == local.train and cfg.evaluate == local.evaluate
    seen: dict[str, tuple[int, float]] = {}

    def fake_collect(config: collect_module.CollectConfig, progress: bool = True) -> None:
        seen[config.mode] = (config.branch_actions, config.greedy_fraction)

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    monkeypatch.setattr("rlselect.dataset.read_manifest", lambda root: type("M", (), {"total": 0})())
    collect_stage(cfg, tmp_path, progress=False)
    options = (changes["branch_actions"], changes.get("greedy_fraction", 0.0))
    assert seen == {"options": options, "highlevel": (0, 0.0)}


def test_rollout_labels_and_steady_scenes_reach_their_datasets(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import rlselect.collect as collect_module
    from rlselect.pipeline import collect_stage, options_data_description

    collect = {**TINY["collect"], "transitions": 500, "options_transitions": 120, "rollout_horizon": 20.0,
               "greedy_fraction": 0.8, "steady_fraction": 0.25, "boxed_fraction": 0.4,
               "steady_episode_duration": 40.0}  # fmt: skip
    cfg = config_from_dict({**TINY, "collect": collect})
    seen: dict[str, tuple[Any, ...]] = {}

    def fake_collect(config: collect_module.CollectConfig, progress: bool = True) -> None:
        seen[config.mode] = (
            config.transitions,
            config.rollout_horizon,
            config.steady_fraction,
            config.greedy_fraction,
            config.boxed_fraction,
            config.steady_episode_duration,
        )

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    monkeypatch.setattr("rlselect.dataset.read_manifest", lambda root: type("M", (), {"total": 0})())
    collect_stage(cfg, tmp_path, progress=False)
    assert seen == {
        "options": (120, 20.0, 0.25, 0.8, 0.4, 40.0),
        "highlevel": (500, 0.0, 0.25, 0.0, 0.4, 40.0),
    }
    seen.clear()
    collect_stage(cfg, tmp_path, progress=False, modes=("options",))  # one dataset on its own
    assert set(seen) == {"options"}
    assert options_data_description(cfg.collect) == (
        "greedy gap with probability 0.8, else a random proposal, every proposal labelled with its "
        "20-s rollout return, 25% steady-traffic scenes, 40% boxed steady scenes, "
        "steady scenes in 40-s episodes"
    )
    headline = load_config(CONFIG_DIR / "paper-huber-500k.json").collect
    assert options_data_description(headline) == "random option policy"


@pytest.mark.parametrize(
    ("collect", "message"),
    [
        (
            {"rollout_horizon": 20.0, "branch_actions": 4},
            r"^collect.rollout_horizon > 0 excludes collect.branch_actions > 0, "
            r"got collect.rollout_horizon 20.0, collect.branch_actions 4$",
        ),
        ({"rollout_horizon": -1.0}, r"rollout_horizon must be >= 0"),
        ({"steady_fraction": 1.5}, r"steady_fraction must be in \[0, 1\]"),
        (
            {"steady_fraction": 0.7, "boxed_fraction": 0.4},
            r"^collect.boxed_fraction \+ collect.steady_fraction must be <= 1",
        ),
        ({"steady_episode_duration": -1.0}, r"steady_episode_duration must be > 0"),
        (
            {"options_transitions": 0},
            r"^collect.options_transitions must be >= 1, got collect.options_transitions 0$",
        ),
        ({"options_transitions": 5, "transitions": 0}, r"^collect.transitions must be >= 1"),
        ({"min_vehicles": -1}, r"^collect.min_vehicles must be >= 0, got collect.min_vehicles -1$"),
        ({"env": {"traffic": 1}}, r"^collect.env: \{'traffic': 1\} cannot be applied"),
    ],
)
def test_bad_collection_settings_are_named(collect: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict({**TINY, "collect": {**TINY["collect"], **collect}})


def test_greedy_target_variant_changes_only_the_options_training_and_the_feature() -> None:
    from rlselect.pipeline import TrainJob, _train_config

    feature = {"gap_speed_feature": True}
    raw = json.loads((CONFIG_DIR / "paper-huber-500k.json").read_text())
    cfg = config_from_dict(
        {
            **raw,
            "collect": {**raw["collect"], "branch_actions": 15, "greedy_fraction": 0.8, "env": feature},
            "train": {**raw["train"], "options_target_policy": "greedy", "options_value_offset": "auto"},
            "evaluate": {**raw["evaluate"], "env": feature},
        }
    )
    assert dict(cfg.collect.env) == dict(cfg.evaluate.env) == feature
    options = _train_config(TrainJob("options", 0, "d", "o", cfg.train), 6, value_offset=81.0)
    highlevel = _train_config(TrainJob("highlevel", 0, "d", "o", cfg.train), 6)
    assert (options.target_policy, options.network.value_offset) == ("greedy", 81.0)
    assert (highlevel.target_policy, highlevel.network.value_offset) == ("max", 0.0)


def test_the_options_value_offset_is_read_from_the_data_for_the_options_agent_only() -> None:
    from rlselect.pipeline import TrainJob, TrainStage, value_offset_of
    from rlselect.synthetic import random_transitions
    from rlselect.trainer import data_value_offset

    data = random_transitions(64, seed=0)
    auto = TrainStage(options_value_offset="auto")
    expected = data_value_offset(data, auto.gamma, auto.gamma)
    assert expected > 0
    assert value_offset_of(TrainJob("options", 0, "d", "o", auto), data) == expected
    assert value_offset_of(TrainJob("highlevel", 0, "d", "o", auto), data) == 0.0
    fixed = TrainJob("options", 0, "d", "o", TrainStage(options_value_offset=12.5))
    assert value_offset_of(fixed, data) == 12.5


def test_rollout_config_is_the_extension_in_one_dataset() -> None:
    from rlselect.pipeline import TrainJob, _train_config

    cfg = load_config(CONFIG_DIR / "rollout-labels.json")
    local = load_config(CONFIG_DIR / "paper-huber-500k.json")
    c = cfg.collect
    assert (c.target("options"), c.target("highlevel")) == (38_000, 145_000)
    assert (c.greedy_fraction, c.rollout_horizon, c.steady_episode_duration) == (0.8, 20.0, 40.0)
    assert 0 < c.steady_fraction < c.boxed_fraction and c.steady_fraction + c.boxed_fraction < 1
    assert dict(c.env) == {"episode_duration": 80.0, "gap_speed_feature": True}
    assert cfg.train.options_paper_gap_features and cfg.train.options_value_offset == "auto"
    assert (cfg.train.models, cfg.evaluate) == (10, local.evaluate)
    highlevel = _train_config(TrainJob("highlevel", 0, "d", "o", cfg.train), 5)
    assert highlevel == _train_config(TrainJob("highlevel", 0, "d", "o", local.train), 5)


@pytest.mark.parametrize(
    ("train", "message"),
    [
        ({"options_target_policy": "sarsa"}, r"options_target_policy: expected one of \('max', 'greedy'\)"),
        ({"options_target_policy": "greedy"}, r"set collect.env.gap_speed_feature = true"),
        ({"options_value_offset": "big"}, r"options_value_offset: expected a number or 'auto'"),
        ({"options_value_offset": float("inf")}, r"options_value_offset: expected a finite number"),
        ({"options_value_offset": True}, r"options_value_offset: expected a finite number"),
    ],
)
def test_bad_options_training_settings_are_named(train: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict({**TINY, "train": {**TINY["train"], **train}})


def test_the_greedy_target_needs_the_feature_in_the_evaluation_too() -> None:
    collect = {**TINY["collect"], "env": {"gap_speed_feature": True}}
    train = {**TINY["train"], "options_target_policy": "greedy"}
    with pytest.raises(ValueError, match=r"set evaluate.env.gap_speed_feature = true"):
        config_from_dict({**TINY, "collect": collect, "train": train})


def test_paper_gap_features_train_the_options_agent_on_the_five_paper_features(tmp_path: Path) -> None:
    from rlselect.collect import CollectConfig, collect
    from rlselect.pipeline import TrainJob, TrainStage, train_job
    from rlselect.trainer import TrainConfig, load_checkpoint

    root = tmp_path / "data"
    collect(CollectConfig(out=str(root), transitions=30, workers=1, env_factory="fake_highway_env:make_env",
                          env_overrides={"gap_speed_feature": True}), progress=False)  # fmt: skip
    for flag, gap_dim in ((False, 6), (True, 5)):
        stage = TrainStage(models=1, steps=4, checkpoint_every=4, options_paper_gap_features=flag)
        result = train_job(TrainJob("options", 0, str(root), str(tmp_path / f"run_{flag}"), stage))
        config = TrainConfig.from_dict(load_checkpoint(Path(result["checkpoint"]))["config"])
        assert (result["step"], config.network.gap_dim) == (4, gap_dim)
    train = {**TINY["train"], "options_paper_gap_features": True}
    assert config_from_dict({**TINY, "train": train}).train.options_paper_gap_features
    feature = {"gap_speed_feature": True}
    greedy_target = {**train, "options_target_policy": "greedy"}
    evaluate = {**TINY["evaluate"], "env": feature}
    for bad in (
        {"train": greedy_target, "collect": {**TINY["collect"], "env": feature}, "evaluate": evaluate},
        {"train": train, "evaluate": evaluate},
    ):
        with pytest.raises(ValueError, match="options_paper_gap_features drops the planned-speed feature"):
            config_from_dict({**TINY, **bad})


def test_a_train_gamma_other_than_the_collections_is_refused() -> None:
    with pytest.raises(ValueError, match=r"train.gamma = 0.95 .* collect.env.gamma = 0.99"):
        config_from_dict({**TINY, "train": {**TINY["train"], "gamma": 0.95}})
    collect = {**TINY["collect"], "env": {"gamma": 0.95}}
    both = {**TINY, "train": {**TINY["train"], "gamma": 0.95}, "collect": collect}
    assert config_from_dict(both).train.gamma == 0.95


def test_unknown_config_keys_are_named() -> None:
    with pytest.raises(ValueError, match="trainn"):
        config_from_dict({"trainn": {}})
    with pytest.raises(ValueError, match="stepz"):
        config_from_dict({"train": {"stepz": 3}})


@pytest.mark.sumo
def test_demo_cli_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``python -m rlselect demo`` with a tiny config: every stage, all five agents, a report."""
    from rlselect.cli import main

    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    assert main(["demo", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"report: {out / 'report.md'}"
    report = (out / "report.md").read_text()
    for label in ("Random", "Greedy", "SUMO (IDM)", "High-level DQN", "AQL-MAP options"):
        assert label in report
    assert "critical_boxed_in" in report and "critical_brake_to_merge" in report
    for name in ("speed_vs_density.png", "critical.png", "summary.json", "speed_by_n.csv"):
        assert (out / "eval" / name).is_file()
    assert (out / "train" / "options" / "seed_0" / "checkpoints" / "last.pt").is_file()
    assert (out / "train" / "highlevel" / "seed_0" / "checkpoints" / "last.pt").is_file()
    summary = json.loads((out / "eval" / "summary.json").read_text())
    assert summary["episodes"] == 5 * 3  # five agents x (1 random + 2 critical scenarios)
    units = sorted(p.stat().st_mtime_ns for p in (out / "eval" / "units").rglob("*.json"))
    assert main(["demo", "--config", str(config), "--out", str(out), "--no-progress"]) == 0  # resumed
    assert sorted(p.stat().st_mtime_ns for p in (out / "eval" / "units").rglob("*.json")) == units
    stored = (out / "config.json").read_text()
    config.write_text(json.dumps({**TINY, "collect": {**TINY["collect"], "seed": 2}}))
    capsys.readouterr()
    assert main(["demo", "--config", str(config), "--out", str(out), "--no-progress"]) == 2
    assert "was collected with other settings (seed)" in capsys.readouterr().out
    assert (out / "config.json").read_text() == stored


@pytest.mark.sumo
def test_reproduce_agents_option_builds_only_the_learned_agents_it_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--agents greedy,options``: no high-level dataset or model, a report of the two agents."""
    from rlselect.cli import main

    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({**TINY, "evaluate": {**TINY["evaluate"], "critical": []}}))
    out = tmp_path / "run"
    args = ["reproduce", "--config", str(config), "--out", str(out), "--no-progress"]
    assert main([*args, "--agents", "greedy,options"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"report: {out / 'report.md'}"
    assert (out / "data" / "options" / "manifest.json").is_file()
    assert (out / "train" / "options" / "seed_0" / "checkpoints" / "last.pt").is_file()
    assert not (out / "data" / "highlevel").exists() and not (out / "train" / "highlevel").exists()
    assert json.loads((out / "config.json").read_text())["evaluate"]["agents"] == ["greedy", "options"]
    report = (out / "report.md").read_text()
    assert "AQL-MAP options" in report and "Greedy" in report
    assert "High-level DQN" not in report and "high-level dataset" not in report
    assert json.loads((out / "eval" / "summary.json").read_text())["episodes"] == 2


@pytest.mark.parametrize("agents", ["greedy,pilot", ","])
def test_reproduce_names_an_unknown_agent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], agents: str
) -> None:
    from rlselect.cli import main

    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    assert main(["reproduce", "--config", str(config), "--out", str(tmp_path / "r"), "--agents", agents]) == 2
    out = capsys.readouterr().out
    assert "--agents" in out and "known" in out
    assert not (tmp_path / "r").exists()


def _with(section: str, **changes: Any) -> dict[str, Any]:
    """:data:`TINY` with ``changes`` in ``section`` (``""``: the top level)."""
    if not section:
        return {**TINY, **changes}
    return {**TINY, section: {**TINY[section], **changes}}


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (_with("train", steps="ten"), r"^train.steps: expected an integer, got 'ten'$"),
        (_with("train", lr="x"), r"^train.lr: expected a finite number, got 'x'$"),
        (_with("train", steps=30.0), r"^train.steps: expected an integer"),
        (_with("train", highlevel_tau=3.0), r"^train.highlevel_tau must be in \[0, 1\]"),
        (_with("train", batch_size=0), r"^train \(options agent\): TrainConfig.batch_size"),
        (_with("train", loss="l1"), r"TrainConfig.loss"),
        (_with("evaluate", n_values="10"), r"^evaluate.n_values: expected a list of integers, got '10'$"),
        (_with("evaluate", n_values=[10, 10]), r"^evaluate.n_values: \[10\] given more than once"),
        (
            _with("evaluate", critical=["bogus"]),
            r"^evaluate.critical: unknown critical scenarios \['bogus'\]",
        ),
        (_with("evaluate", episode_seconds=-1), r"^evaluate.episode_seconds: must be a finite number > 0"),
        (_with("evaluate", scenarios_per_n=0), r"^evaluate.scenarios_per_n: must be an integer >= 1"),
        (_with("evaluate", env={"bogus": 1}), r"^evaluate.env: env override 'bogus'"),
        (
            _with("collect", max_vehicles=-3),
            r"^collect.min_vehicles must be <= collect.max_vehicles, "
            r"got collect.min_vehicles 0, collect.max_vehicles -3$",
        ),
        (_with("train", lr=10**400), r"^train.lr: expected a finite number, got an integer of 401 digits$"),
        (_with("train", options_value_offset=-(10**400)), r"^train.options_value_offset: expected a finite"),
        (_with("evaluate", env={"traffic": None}), r"^evaluate.env: \{'traffic': None\} cannot be applied"),
        (_with("collect", env={"bogus": 1}), r"^collect.env: env override 'bogus'"),
        (_with("collect", env={"gamma": 2.0}), r"^collect.env: gamma: must be <= 1"),
        (_with("collect", transitions=True), r"^collect.transitions: expected an integer, got True$"),
        (_with("collect", seed=-1), r"^collect.seed must be >= 0"),
        (_with("collect", persistence=1.5), r"^collect.persistence must be in \[0, 1\]"),
        (_with("", collect=[]), r"^collect: expected an object of settings"),
        (_with("", workers=1.5), r"^workers: expected an integer, got 1.5$"),
        (_with("", name="../../escaped"), r"^name: '../../escaped' is not a plain directory name"),
        (_with("", name=""), r"^name: '' is not a plain directory name"),
        ({}, r"^config: missing sections \['collect', 'train', 'evaluate'\]"),
        ({"name": "x", "train": {}}, r"^config: missing sections \['collect', 'evaluate'\]"),
    ],
)
def test_bad_config_values_are_named_before_any_stage(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict(config)


def test_empty_sections_still_mean_the_paper_defaults() -> None:
    cfg = config_from_dict({"collect": {}, "train": {}, "evaluate": {}})
    assert cfg.collect.transitions == 500_000 and cfg.train.models == 10 and cfg.train.lr == 1e-4
    assert config_from_dict(_with("train", lr=1)).train.lr == 1  # an int where a float is expected


@pytest.fixture
def no_stages(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every stage fails the test if it starts."""
    import rlselect.collect as collect_module
    import rlselect.evaluate as evaluate_module
    import rlselect.pipeline as pipeline_module

    def started(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a stage started")

    monkeypatch.setattr(collect_module, "collect", started)
    monkeypatch.setattr(pipeline_module, "train_job", started)
    monkeypatch.setattr(evaluate_module, "run_evaluation", started)


def _reproduce(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, config: dict[str, Any], *args: str
) -> tuple[int, str]:
    from rlselect.cli import main

    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    capsys.readouterr()
    code = main(["reproduce", "--config", str(path), "--no-progress", *args])
    return code, capsys.readouterr().out


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (_with("train", steps="ten"), "train.steps: expected an integer"),
        (_with("train", lr=10**400), "train.lr: expected a finite number, got an integer of 401 digits"),
        (_with("evaluate", critical=["bogus"]), "evaluate.critical: unknown critical scenarios"),
        (_with("", name="../../escaped"), "name: '../../escaped' is not a plain directory name"),
        ({}, "config: missing sections ['collect', 'train', 'evaluate']"),
    ],
)
def test_reproduce_refuses_a_bad_config_in_one_line_before_any_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, no_stages: None,
    config: dict[str, Any], message: str,
) -> None:  # fmt: skip
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)  # no --out: runs/<name> under here
    code, out = _reproduce(capsys, tmp_path, config)
    assert code == 2 and out.count("\n") == 1 and out.startswith("reproduce: error: ") and message in out
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b", "config.json"]  # nothing written


def _manifest_with(root: Path, counts: dict[int, int]) -> None:
    """A manifest listing episodes ``counts`` (index -> transitions); no chunk files needed."""
    from rlselect.dataset import ChunkRecord, Manifest, write_manifest

    records = tuple(ChunkRecord(f"chunks/ep_{i:07d}.npz", i, 0, n, 0, "") for i, n in counts.items())
    root.mkdir(parents=True, exist_ok=True)
    write_manifest(root, Manifest(chunks=records))


def test_collect_stage_asks_collect_even_for_a_complete_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``collect`` itself refuses a dataset collected with other settings; a count is no check."""
    import rlselect.collect as collect_module
    from rlselect.pipeline import collect_stage

    seen: list[int] = []
    monkeypatch.setattr(collect_module, "collect", lambda config, progress=True: seen.append(config.seed))
    for mode in ("options", "highlevel"):  # two complete datasets: episodes 0 and 1
        _manifest_with(tmp_path / "data" / mode, {0: 10**6, 1: 10**6})
    sizes = collect_stage(config_from_dict(TINY), tmp_path, progress=False)
    assert seen == [1, 2] and sizes == {"options": 2 * 10**6, "highlevel": 2 * 10**6}


def test_collect_stage_keeps_a_dataset_made_before_the_prefix_rule(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Episodes 0 and 2 hold the target but not its prefix, and the metadata has no prefix-rule
    marker (collected before that rule existed): ``collect`` keeps the dataset as it is, starting no
    worker, after the settings check."""
    import rlselect.collect as collect_module
    from rlselect.collect import CollectError
    from rlselect.dataset import write_metadata
    from rlselect.pipeline import collect_config, collect_stage

    def no_worker(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a worker was started")

    monkeypatch.setattr(collect_module, "make_pool", no_worker)
    cfg = config_from_dict(TINY)
    sizes = {}
    for mode in ("options", "highlevel"):
        root, config = tmp_path / "data" / mode, collect_config(cfg, tmp_path, mode)
        _manifest_with(root, {0: config.transitions - 1, 2: config.transitions})
        write_metadata(root, {"mode": mode, "collect": config.identity()})
        sizes[mode] = 2 * config.transitions - 1
    assert collect_stage(cfg, tmp_path, progress=False) == sizes
    other = config_from_dict({**TINY, "collect": {**TINY["collect"], "seed": 99}})
    with pytest.raises(CollectError, match="other settings"):
        collect_stage(other, tmp_path, progress=False)


def _learned(config: dict[str, Any]) -> dict[str, Any]:
    return {**config, "evaluate": {**config["evaluate"], "agents": ["greedy", "options"], "critical": []}}


def test_reproduce_refuses_a_dataset_collected_with_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_stages: None
) -> None:
    from rlselect.dataset import write_metadata
    from rlselect.pipeline import collect_config

    out = tmp_path / "run"
    old = config_from_dict(_learned(TINY))
    write_metadata(
        out / "data" / "options",
        {"mode": "options", "collect": collect_config(old, out, "options").identity()},
    )
    (out / "config.json").write_text("the first call's config")
    code, printed = _reproduce(capsys, tmp_path, _learned(_with("collect", seed=7)), "--out", str(out))
    assert code == 2, printed
    data = out / "data" / "options"
    assert f"reproduce: error: {out} cannot be resumed with this config: {data} was collected with " \
        "other settings (seed): {'seed': 1} vs {'seed': 7}; use another --out" in printed  # fmt: skip
    assert (out / "config.json").read_text() == "the first call's config"


def test_reproduce_refuses_a_model_trained_with_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_stages: None
) -> None:
    from rlselect.pipeline import TrainJob, _train_config, train_conflict

    out = tmp_path / "run"
    run = out / "train" / "options" / "seed_0"
    run.mkdir(parents=True)
    old = config_from_dict(_learned(_with("train", steps=60))).train
    job = TrainJob("options", 0, str(out / "data" / "options"), str(run), old)
    (run / "config.json").write_text(json.dumps(_train_config(job, 5).to_dict()))
    assert train_conflict(job, 5) is None
    code, printed = _reproduce(capsys, tmp_path, _learned(TINY), "--out", str(out))
    assert code == 2, printed
    assert f"{run} was trained with other settings (steps): {{'steps': 60}} vs {{'steps': 30}}" in printed
    assert not (out / "config.json").exists()


def test_a_stored_model_matches_the_job_that_trained_it(tmp_path: Path) -> None:
    """No false alarm on resume: a model's stored config equals what its job would train, with
    an ``auto`` value offset and the paper's gap features too; another lr is named."""
    from rlselect.collect import CollectConfig, collect
    from rlselect.pipeline import TrainJob, TrainStage, train_conflict, train_job

    root = tmp_path / "data"
    collect(CollectConfig(out=str(root), transitions=30, workers=1, env_factory="fake_highway_env:make_env",
                          env_overrides={"gap_speed_feature": True}), progress=False)  # fmt: skip
    stage = TrainStage(models=1, steps=4, checkpoint_every=4, options_value_offset="auto",
                       options_paper_gap_features=True, tau=1e-3, highlevel_tau=1e-2)  # fmt: skip
    job = TrainJob("options", 0, str(root), str(tmp_path / "run"), stage)
    train_job(job)
    assert train_conflict(job, 5) is None
    assert train_conflict(replace(job, stage=replace(stage, checkpoint_every=2)), 5) is None
    conflict = train_conflict(replace(job, stage=replace(stage, lr=1e-3)), 5)
    assert conflict is not None and "(lr): {'lr': 0.0001} vs {'lr': 0.001}" in conflict


def test_reproduce_refuses_models_of_a_dataset_it_would_extend(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import rlselect.collect as collect_module
    import rlselect.pipeline as pipeline_module
    from rlselect.collect import collect

    def fake_config(cfg: Any, out: Path, mode: str, real: Any = pipeline_module.collect_config) -> Any:
        return replace(real(cfg, out, mode), env_factory="fake_highway_env:make_env", workers=1)

    out = tmp_path / "run"
    monkeypatch.setattr(pipeline_module, "collect_config", fake_config)
    first = config_from_dict(_learned(TINY))
    collect(fake_config(first, out, "options"), progress=False)
    run = out / "train" / "options" / "seed_0"
    run.mkdir(parents=True)
    from rlselect.pipeline import TrainJob, _train_config

    job = TrainJob("options", 0, "", str(run), first.train)
    (run / "config.json").write_text(json.dumps(_train_config(job, 5).to_dict()))
    monkeypatch.setattr(collect_module, "collect", None)  # not to be called
    code, printed = _reproduce(
        capsys, tmp_path, _learned(_with("collect", transitions=4000)), "--out", str(out)
    )
    assert (
        code == 2
        and "does not hold the episode prefix of 4000 transitions" in printed
        and str(run) in printed
    ), printed


def test_reproduce_refuses_episodes_evaluated_with_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_stages: None
) -> None:
    from rlselect.evaluate import EpisodeRecord, UnitStore, unit_settings
    from rlselect.pipeline import eval_plan

    greedy = {**TINY, "evaluate": {**TINY["evaluate"], "agents": ["greedy"], "critical": []}}
    out = tmp_path / "run"
    plan = eval_plan(config_from_dict(greedy), {})
    (unit,) = plan.units()
    seed = unit.scenario.seed
    record = EpisodeRecord("greedy", 0, unit.scenario.name, "random", 10, seed, 20.0, 120.0, 6.0, 0, 0,
                           float("inf"), 2.0, 0, 1.0, 6, False, 0.0)  # fmt: skip
    UnitStore(out / "eval").save(unit, record, unit_settings(unit, plan))  # as run_evaluation stores it
    longer = {**greedy, "evaluate": {**greedy["evaluate"], "episode_seconds": 9.0}}
    code, printed = _reproduce(capsys, tmp_path, longer, "--out", str(out))
    assert code == 2, printed
    assert "episode_seconds 6.0 (now 9.0) in 1 stored unit, e.g. greedy/m000/eval_n10_0" in printed
    assert not (out / "config.json").exists()


def _store_models(cfg: Any, out: Path, stage: Any) -> None:
    """A ``config.json`` in every model directory of ``cfg``, as trained with ``stage``."""
    from rlselect.pipeline import _train_config, train_jobs

    for job in train_jobs(cfg, out):
        Path(job.out).mkdir(parents=True, exist_ok=True)
        config = _train_config(replace(job, stage=stage), 5).to_dict()
        (Path(job.out) / "config.json").write_text(json.dumps(config))


def test_reproduce_trains_stored_models_on_to_more_steps_and_names_other_settings_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_stages: None
) -> None:
    from rlselect.pipeline import check_resume, train_conflict, train_jobs

    out = tmp_path / "run"
    three = _learned(_with("train", models=3))
    cfg = config_from_dict(three)
    _store_models(cfg, out, replace(cfg.train, steps=20))  # fewer steps: resumed to 30 by train_job
    assert all(train_conflict(job, 5) is None for job in train_jobs(cfg, out))
    check_resume(cfg, out)
    _store_models(cfg, out, replace(cfg.train, steps=20, lr=1e-3))
    code, printed = _reproduce(capsys, tmp_path, three, "--out", str(out))
    assert code == 2, printed
    first = out / "train" / "options" / "seed_0"
    assert (
        f"reproduce: error: {out} cannot be resumed with this config: 3 models under {out / 'train'} "
        f"(e.g. {first}) were trained with other settings (lr): {{'lr': 0.001}} vs {{'lr': 0.0001}}; "
        "use another --out"
    ) in printed
    assert not (out / "config.json").exists()


def _record(unit: Any) -> Any:
    from rlselect.evaluate import EpisodeRecord

    sc = unit.scenario
    return EpisodeRecord(unit.agent, unit.model, sc.name, sc.kind, sc.n_vehicles, sc.seed, 20.0, 120.0, 6.0,
                         0, 0, float("inf"), 2.0, 0, 1.0, 6, False, 0.0)  # fmt: skip


def test_reproduce_refuses_episodes_of_a_model_it_would_train_further(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_stages: None
) -> None:
    """Its checkpoint changes with the training, so the evaluation would refuse the stored
    episodes only after it: refused before any stage."""
    from rlselect.evaluate import UnitStore, unit_settings
    from rlselect.pipeline import check_resume, eval_plan, train_jobs

    out = tmp_path / "run"
    cfg = config_from_dict(_learned(TINY))
    _store_models(cfg, out, replace(cfg.train, steps=20))
    (job,) = train_jobs(cfg, out)
    last = Path(job.out) / "checkpoints" / "last.pt"
    last.parent.mkdir(parents=True)
    last.write_bytes(b"the 20-step model")
    (Path(job.out) / "result.json").write_text(json.dumps({"step": 20}))
    plan = eval_plan(cfg, {"options": [str(last)]})
    for unit in plan.units():  # greedy's and the options model's episode
        UnitStore(out / "eval").save(unit, _record(unit), unit_settings(unit, plan))
    code, printed = _reproduce(capsys, tmp_path, _learned(TINY), "--out", str(out))
    assert code == 2, printed
    held = (
        f"reproduce: error: {out / 'eval'} holds 1 evaluated episode of 1 model that this run trains further"
    )
    assert held in printed and printed.strip().endswith(f"remove {out / 'eval'} or use another --out")
    assert not (out / "config.json").exists()
    (Path(job.out) / "result.json").write_text(json.dumps({"step": 30}))  # done: evaluated as stored
    check_resume(cfg, out)


def test_train_job_resumes_a_model_of_the_commit_ordered_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A model trained before the episode-order loader (rows in commit order) is trained on bit-exactly."""
    import torch

    from rlselect.collect import CollectConfig, collect
    from rlselect.dataset import Manifest, load_tensors, read_manifest, write_manifest
    from rlselect.pipeline import TrainJob, TrainStage, _train_config, train_job, value_offset_of
    from rlselect.trainer import Trainer, commit_order

    root = tmp_path / "data"
    collect(CollectConfig(out=str(root), transitions=30, workers=1, env_factory="fake_highway_env:make_env"),
            progress=False)  # fmt: skip
    manifest = read_manifest(root)
    write_manifest(
        root, Manifest(chunks=manifest.chunks[::-1], failed=manifest.failed, schema=manifest.schema)
    )
    stage = TrainStage(models=1, steps=20, checkpoint_every=10, options_value_offset="auto")
    job = TrainJob("options", 0, str(root), str(tmp_path / "run"), stage)
    data = load_tensors(root, mode="options", gamma=stage.gamma)
    old = data.index(commit_order([root]))  # the rows the loader read before the episode order
    config = _train_config(job, int(old.obs.gaps.shape[-1]), value_offset_of(job, old))
    Trainer(config, old, out_dir=Path(job.out)).train(steps=10, progress=False)  # stopped at 10
    straight = Trainer(config, old)
    straight.train(progress=False)
    capsys.readouterr()
    assert train_job(job)["step"] == 20
    assert capsys.readouterr().out.startswith("train: note: ")
    ckpt = torch.load(Path(job.out) / "checkpoints" / "last.pt", weights_only=True)
    assert all(torch.equal(ckpt["model"][k], v) for k, v in straight.online.state_dict().items())
