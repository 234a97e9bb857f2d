"""Tuning trials as Ray tasks on a real local Ray with two workers, sharing one sqlite study."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pytest

from rlselect.execution import Execution
from rlselect.synthetic import random_transitions
from rlselect.tune import DEFAULT_STORAGE_FILE, TuneConfig, run_tuning, storage_url


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """One local Ray with 2 CPUs for the module; ``run_tuning`` uses it as it is."""
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield ray
    ray.shutdown()


def test_the_default_storage_is_an_absolute_sqlite_file_in_out(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = TuneConfig(dataset="", out_dir="trials")
    assert storage_url(cfg) == f"sqlite:///{tmp_path / 'trials' / DEFAULT_STORAGE_FILE}"
    assert (
        storage_url(TuneConfig(dataset="", out_dir="t", storage="sqlite:///s.db"))
        == f"sqlite:///{tmp_path}/s.db"
    )
    url = "postgresql://user:secret@db.example/aql"
    assert storage_url(TuneConfig(dataset="", out_dir="t", storage=url)) == url


def test_two_trials_run_as_ray_tasks_on_one_sqlite_study(local_ray: Any, tmp_path: Path) -> None:
    data = random_transitions(200, max_vehicles=8, max_gaps=6, seed=1)
    cfg = TuneConfig(
        dataset="", out_dir=str(tmp_path / "trials"), n_trials=2, steps=20, reports=2, objective="td",
        study_name="on-ray",
    )  # fmt: skip
    result = run_tuning(cfg, data, execution=Execution(workers=2))
    assert (result.n_trials, result.errors) == (2, ())
    assert result.n_complete + result.n_pruned == 2 and result.best_value is not None
    study = optuna.load_study(study_name="on-ray", storage=storage_url(cfg))
    assert len(study.trials) == 2
    assert study.trials[0].params != study.trials[1].params, "every trial task draws its own point"
    for trial in study.trials:
        assert sorted(trial.intermediate_values)[0] == 10, "each trial reported to the shared study"
        assert (tmp_path / "trials" / f"trial_{trial.number:04d}").is_dir()
    more = run_tuning(cfg, data, execution=Execution(workers=0))  # an in-process job joins the study
    assert more.n_trials == 4
    params = [
        tuple(sorted(t.params.items()))
        for t in optuna.load_study(study_name="on-ray", storage=storage_url(cfg)).trials
    ]
    assert len(set(params)) == 4, "a joining job does not replay the trial tasks' draws"


def test_tune_command_runs_its_trials_on_ray_into_the_default_sqlite_study(
    local_ray: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from rlselect.cli import main
    from rlselect.collect import CollectConfig, collect

    data = tmp_path / "data"
    collect(CollectConfig(out=str(data), transitions=30, workers=0, env_factory="fake_highway_env:make_env"),
            progress=False)  # fmt: skip
    out = tmp_path / "tune"
    args = ["tune", "--data", str(data), "--out", str(out), "--objective", "td", "--trials", "2",
            "--steps", "10", "--reports", "1", "--workers", "2", "--no-progress"]  # fmt: skip
    capsys.readouterr()
    assert main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert (printed["n_trials"], printed["errors"]) == (2, [])
    assert (out / DEFAULT_STORAGE_FILE).is_file() and (out / "tune_result.json").is_file()
