"""Hyper-parameter search: two tiny trials sharing an sqlite study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import optuna
import pytest

from rlselect.synthetic import random_transitions
from rlselect.tune import (
    FC_CHOICES,
    LR_CHOICES,
    TuneConfig,
    TuneConfigError,
    TuneError,
    open_storage,
    run_tuning,
)


def test_two_tiny_trials_share_an_sqlite_study(tmp_path: Path) -> None:
    data = random_transitions(200, max_vehicles=8, max_gaps=6, seed=1)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    cfg = TuneConfig(
        dataset="",
        out_dir=str(tmp_path / "trials"),
        n_trials=1,
        steps=20,
        reports=2,
        objective="td",
        storage=storage,
        study_name="tiny",
    )
    first = run_tuning(cfg, data)
    second = run_tuning(cfg, data)  # a second "machine" joins the same study
    assert (first.n_trials, second.n_trials) == (1, 2)
    study = optuna.load_study(study_name="tiny", storage=storage)
    assert len(study.trials) == 2
    params = [t.params for t in study.trials]
    assert params[0] != params[1], "a joining job must not replay the first job's draws"
    for t in study.trials:
        assert t.params["lr"] in LR_CHOICES and t.params["tau"] in LR_CHOICES
        assert t.params["fc"] in FC_CHOICES
        assert 10 <= t.params["phi_hidden"] <= 100 and t.params["phi_hidden"] % 10 == 0
        assert 50 <= t.params["phi_out"] <= 130 and 50 <= t.params["rho_hidden"] <= 130
        assert 10 <= t.params["rho_out"] <= 100
        if t.state == optuna.trial.TrialState.COMPLETE:
            assert sorted(t.intermediate_values) == [10, 20]
    assert second.best_value is not None
    assert (tmp_path / "trials" / "tune_result.json").is_file()


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="objective"):
        TuneConfig(dataset="", out_dir="", objective="loss")
    bad: list[tuple[dict[str, Any], str]] = [
        ({"steps": 0}, "steps"),
        ({"reports": 0}, "reports"),
        ({"n_trials": -1}, "n_trials"),
        ({"eval_seconds": -1.0}, "eval_seconds"),
        ({"eval_seconds": float("nan")}, "eval_seconds"),
        ({"reduction_factor": 1}, "reduction_factor"),
    ]
    for kw, field in bad:
        with pytest.raises(TuneConfigError, match=rf"TuneConfig\.{field}: {field} must be") as info:
            TuneConfig(dataset="", out_dir="", **kw)
        flag = {"n_trials": "--trials"}.get(field, "--" + field.replace("_", "-"))
        assert info.value.command_line_message().startswith(f"{flag} must be")


def test_a_storage_that_cannot_be_opened_is_a_tune_error(tmp_path: Path) -> None:
    data = random_transitions(50, max_vehicles=4, max_gaps=4, seed=1)
    for url in ("bogus://x", "bogus", f"sqlite:///{tmp_path / 'no' / 'such' / 'dir.db'}"):
        cfg = TuneConfig(dataset="", out_dir=str(tmp_path / "t"), objective="td", storage=url)
        with pytest.raises(TuneError, match="cannot be opened"):
            open_storage(cfg)
        with pytest.raises(TuneError, match="cannot be opened"):
            run_tuning(cfg, data)
    assert not (tmp_path / "t").exists()  # refused before anything is written


@pytest.mark.sumo
def test_eval_objective_drives_the_trained_network_in_sumo(tmp_path: Path) -> None:
    """The real objective: a trial's network drives a validation scenario; value = avg speed."""
    data = random_transitions(100, max_vehicles=8, max_gaps=6, seed=2)
    cfg = TuneConfig(
        dataset="", out_dir=str(tmp_path / "trials"), n_trials=1, steps=10, reports=1,
        objective="eval", eval_scenarios=((10, 0),), eval_seconds=5.0,
    )  # fmt: skip
    result = run_tuning(cfg, data)
    assert result.n_complete == 1
    assert result.best_value is not None and 0.0 < result.best_value < 40.0
