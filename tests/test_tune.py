"""Hyper-parameter search: two tiny trials sharing an sqlite study."""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest

from rlselect.synthetic import random_transitions
from rlselect.tune import FC_CHOICES, LR_CHOICES, TuneConfig, run_tuning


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
