"""``evaluate``'s inputs are checked before any simulator starts, and a resume with other settings is
refused: one ``evaluate: error:`` line, exit code 2, nothing written."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from rlselect.cli import main
from rlselect.evaluate import (
    EpisodeRecord,
    EvalPlan,
    EvalResumeError,
    EvalUnit,
    UnitStore,
    check_resume,
    run_evaluation,
)


def fake_runner(unit: EvalUnit, plan: EvalPlan, cache: dict[str, Any]) -> EpisodeRecord:
    """A stand-in for SUMO whose result depends on the plan's episode length."""
    return EpisodeRecord(
        agent=unit.agent,
        model=unit.model,
        scenario=unit.scenario.name,
        kind=unit.scenario.kind,
        n_vehicles=unit.scenario.n_vehicles,
        seed=unit.scenario.seed,
        avg_speed=20.0,
        distance=20.0 * plan.episode_seconds,
        duration=plan.episode_seconds,
        lane_changes=0,
        collisions=0,
        min_ttc=float("inf"),
        min_thw=2.0,
        fallbacks=0,
        total_reward=1.0,
        decisions=1,
        solved=False,
        wall_s=0.0,
    )


def _checkpoint(root: Path, mode: str, gap_dim: int = 5) -> Path:
    from rlselect.network import NetworkConfig
    from rlselect.synthetic import random_transitions
    from rlselect.trainer import TrainConfig, Trainer

    data = random_transitions(32, max_vehicles=4, max_gaps=4, mode=mode)
    if gap_dim != data.obs.gaps.shape[-1]:
        pad = data.obs.gaps.new_zeros((*data.obs.gaps.shape[:-1], gap_dim - data.obs.gaps.shape[-1]))
        import torch

        data = data._replace(
            obs=data.obs._replace(gaps=torch.cat((data.obs.gaps, pad), -1)),
            next_obs=data.next_obs._replace(gaps=torch.cat((data.next_obs.gaps, pad), -1)),
        )
    config = TrainConfig(steps=1, log_every=1, checkpoint_every=1,
                         network=NetworkConfig(mode=mode, gap_dim=gap_dim))  # fmt: skip
    result = Trainer(config, data, out_dir=root / f"{mode}_{gap_dim}").train(progress=False)
    assert result.checkpoint is not None
    return result.checkpoint


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ckpt")
    text = root / "notes.txt"
    text.write_text("not a checkpoint\n")
    return {
        "options": _checkpoint(root, "options"),
        "options6": _checkpoint(root, "options", gap_dim=6),
        "highlevel": _checkpoint(root, "highlevel"),
        "text": text,
        "dir": root,
    }


BASE = ["--agents", "greedy", "--n-values", "10", "--scenarios-per-n", "1", "--critical", "--random-runs",
        "1", "--episode-seconds", "2", "--tactical-train", "0", "--tactical-held-out", "0", "--workers", "0",
        "--no-progress", "--no-plots"]  # fmt: skip


def _evaluate(capsys: pytest.CaptureFixture[str], out: Path, *args: str) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["evaluate", "--out", str(out), *BASE, *args])
    return code, capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--checkpoint", "options={missing}", "--agents", "options"], "--checkpoint options={missing}"),
        (["--checkpoint", "options={text}", "--agents", "options"], "--checkpoint options={text}"),
        (["--checkpoint", "options={dir}", "--agents", "options"], "--checkpoint options={dir}"),
        (["--checkpoint", "highlevel={options}", "--agents", "highlevel"], "holds the 'options' network"),
        (["--checkpoint", "options={highlevel}", "--agents", "options"], "holds the 'highlevel' network"),
        (["--checkpoint", "options={options}"], "given for agent 'options'"),
        (
            ["--checkpoint", "options={options}", "--agents", "options", "--env", "gap_speed_feature=true"],
            "reads 5 features per gap, the environment gives 6",
        ),
        (["--checkpoint", "options={options6}", "--agents", "options"], "reads 6 features per gap"),
        (["--critical", "bogus"], "--critical: unknown critical scenarios ['bogus']"),
        (["--critical", "critical_boxed_in", "critical_boxed_in"], "--critical: ['critical_boxed_in'] given"),
        (["--episode-seconds", "-1"], "--episode-seconds: must be a finite number > 0, got -1.0"),
        (["--episode-seconds", "nan"], "--episode-seconds: must be a finite number > 0, got nan"),
        (["--env", "bogus=1"], "--env: env override 'bogus'"),
        (["--env", "n_lanes=1"], "--env: n_lanes: must be >= 2"),
        (["--n-values", "-5"], "--n-values: numbers of vehicles must be integers >= 0, got [-5]"),
        (["--n-values", "10", "10"], "--n-values: [10] given more than once"),
        (["--n-values", "900"], "cannot place 900 vehicles"),
        (["--scenarios-per-n", "0"], "--scenarios-per-n: must be an integer >= 1, got 0"),
        (["--scenarios-per-n", "-1"], "--scenarios-per-n: must be an integer >= 1, got -1"),
        (["--agents", "random", "--random-runs", "0"], "--random-runs: must be an integer >= 1"),
        (["--suite-seed", "-1"], "--suite-seed: must be an integer >= 0"),
        (["--tactical-train", "-1"], "--tactical-train: must be an integer >= 0, got -1"),
        (["--tactical-held-out", "-2"], "--tactical-held-out: must be an integer >= 0, got -2"),
        (["--tactical-seed", "-1"], "--tactical-seed: must be an integer >= 0, got -1"),
        (["--tactical-control-fraction", "1.5"], "--tactical-control-fraction: must be a number in [0, 1]"),
        (["--workers", "-1"], "--workers: must be >= 0"),
        (["--agents", "options"], "learned agent 'options' needs at least one"),
    ],
)
def test_bad_inputs_are_refused_before_any_simulator_starts(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    checkpoints: dict[str, Path],
    args: list[str],
    message: str,
) -> None:
    paths = {k: str(v) for k, v in checkpoints.items()} | {"missing": str(tmp_path / "nope.pt")}
    out = tmp_path / "eval"
    code, printed = _evaluate(capsys, out, *(a.format(**paths) for a in args))
    assert code == 2, printed
    lines = printed.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("evaluate: error: "), printed
    assert message.format(**paths) in lines[0]
    assert not out.exists()  # no unit, CSV or summary.json


def test_good_checkpoints_of_both_agents_pass_the_checks(checkpoints: dict[str, Path]) -> None:
    from rlselect.evaluate import check_checkpoints, check_plan

    plan = EvalPlan(
        agents=("greedy", "highlevel", "options"),
        checkpoints=(
            ("highlevel", (str(checkpoints["highlevel"]),)),
            ("options", (str(checkpoints["options"]),)),
        ),
    )
    check_plan(plan)
    check_checkpoints(plan)
    feature = EvalPlan(agents=("options",), checkpoints=(("options", (str(checkpoints["options6"]),)),),
                       env_overrides=(("gap_speed_feature", True),))  # fmt: skip
    check_plan(feature)
    check_checkpoints(feature)


def _cli_plan(**changes: Any) -> EvalPlan:
    """The plan of ``evaluate`` with :data:`BASE`."""
    base: dict[str, Any] = dict(agents=("greedy",), n_values=(10,), scenarios_per_n=1, critical=(),
                                random_runs=1, episode_seconds=2.0, tactical_train=0,
                                tactical_held_out=0)  # fmt: skip
    return EvalPlan(**{**base, **changes})


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--episode-seconds", "5"],
            "episode_seconds 2.0 (now 5.0) in 1 stored unit, e.g. greedy/m000/eval_n10_0",
        ),
        (["--suite-seed", "200000"], "scenario_seed 101000 (now 201000)"),
        (["--env", "speed_limit=30"], 'env_overrides {} (now {"speed_limit": 30})'),
    ],
)
def test_a_resume_with_other_settings_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "eval"
    first = run_evaluation(_cli_plan(), out, workers=0, runner=fake_runner, progress=False)
    assert first.ran == 1
    code, printed = _evaluate(capsys, out, *args)
    assert code == 2, printed
    assert printed.startswith(f"evaluate: error: {out} was evaluated with other settings: ")
    assert message in printed and printed.strip().endswith("use another --out")
    assert not (out / "summary.json").exists()
    code, printed = _evaluate(capsys, out)  # the same settings: the stored unit is reused
    assert code == 0, printed
    assert json.loads(printed.strip().splitlines()[-1])["ran"] == 0


def test_more_agents_reuse_the_stored_units_but_a_changed_checkpoint_is_refused(
    tmp_path: Path, checkpoints: dict[str, Path]
) -> None:
    import shutil

    out = tmp_path / "eval"
    ckpt = tmp_path / "model.pt"
    shutil.copy(checkpoints["options"], ckpt)
    plan = _cli_plan(agents=("greedy", "options"), checkpoints=(("options", (str(ckpt),)),))
    assert run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False).ran == 2
    more = _cli_plan(agents=("random", "greedy", "options"), checkpoints=plan.checkpoints,
                     n_values=(10, 20), random_runs=2)  # fmt: skip
    again = run_evaluation(more, out, workers=0, runner=fake_runner, progress=False)
    assert again.ran == len(more.units()) - 2 and len(again.records) == len(more.units())
    stored = json.loads(UnitStore(out).path(more.units()[-1]).read_text())
    assert stored["settings"]["checkpoint"].startswith("sha256:")
    shutil.copy(checkpoints["highlevel"], ckpt)  # another model under the same path
    with pytest.raises(EvalResumeError, match=r"checkpoint of options model 0 sha256:\w{12} \(now sha256:"):
        check_resume(plan, out)
    with pytest.raises(EvalResumeError):
        run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False)
    check_resume(_cli_plan(agents=("random", "greedy"), n_values=(10, 20), random_runs=2), out)


def test_units_stored_without_settings_are_still_reused(tmp_path: Path) -> None:
    """Units of evaluations made before the settings were stored carry none: they are trusted."""
    out = tmp_path / "eval"
    plan = _cli_plan()
    store = UnitStore(out)
    unit = plan.units()[0]
    store.save(unit, fake_runner(unit, plan, {}))
    assert "settings" not in json.loads(store.path(unit).read_text())
    report = run_evaluation(
        _cli_plan(episode_seconds=9.0), out, workers=0, runner=fake_runner, progress=False
    )
    assert report.ran == 0 and len(report.records) == 1


def test_overrides_that_give_the_same_environment_reuse_the_stored_units(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The resume check compares the environment the overrides give (``gamma=0.99`` is the
    default), so both units stored with ``{}`` and with the default spelled out are reused."""
    out = tmp_path / "eval"
    assert run_evaluation(_cli_plan(), out, workers=0, runner=fake_runner, progress=False).ran == 1
    code, printed = _evaluate(
        capsys, out, "--env", "gamma=0.99", "--env", "traffic.speed_std=" + json.dumps(_default_speed_std())
    )
    assert code == 0, printed
    assert json.loads(printed.strip().splitlines()[-1])["ran"] == 0
    spelled = tmp_path / "spelled"
    plan = _cli_plan(env_overrides=(("gamma", 0.99),))
    assert run_evaluation(plan, spelled, workers=0, runner=fake_runner, progress=False).ran == 1
    check_resume(_cli_plan(), spelled)
    with pytest.raises(EvalResumeError, match=r'env_overrides \{"gamma": 0.99\} \(now \{"gamma": 0.9\}\)'):
        check_resume(_cli_plan(env_overrides=(("gamma", 0.9),)), spelled)


def _default_speed_std() -> float:
    from sim.config import HighwayConfig

    return float(HighwayConfig().traffic.speed_std)


def test_units_of_a_checkpoint_that_will_be_trained_further_are_refused_up_front(
    tmp_path: Path, checkpoints: dict[str, Path]
) -> None:
    """``reproduce`` trains a stored model on to more steps before it evaluates: the episodes
    stored for its checkpoint would be refused only after the training, so they are now."""
    import shutil

    out = tmp_path / "eval"
    ckpt = tmp_path / "model.pt"
    shutil.copy(checkpoints["options"], ckpt)
    plan = _cli_plan(
        agents=("greedy", "options"), checkpoints=(("options", (str(ckpt),)),), n_values=(10, 20)
    )
    assert run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False).ran == 4
    check_resume(plan, out)  # nothing changes
    check_resume(plan, out, trained_further=[str(tmp_path / "other.pt")])
    with pytest.raises(EvalResumeError) as info:
        check_resume(plan, out, trained_further=[str(ckpt)])
    assert str(info.value) == (
        f"{out} holds 2 evaluated episodes of 1 model that this run trains further (e.g. "
        f"options/m000/eval_n10_0, of {ckpt}): their checkpoints will change, so the evaluation "
        f"would refuse them after the training; remove {out} or use another --out"
    )
    old = tmp_path / "old"  # units stored before settings were: never compared, so not refused
    store = UnitStore(old)
    for unit in plan.units():
        store.save(unit, fake_runner(unit, plan, {}))
    check_resume(plan, old, trained_further=[str(ckpt)])
