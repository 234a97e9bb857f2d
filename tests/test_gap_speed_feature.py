"""The optional sixth gap feature (HighwayConfig.gap_speed_feature, an extension of the paper)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

import sim  # noqa: F401  (registers sim/Highway-v0)
from rlselect.network import NetworkConfig
from rlselect.synthetic import random_transitions
from rlselect.trainer import TrainConfig, Trainer, paper_gap_features
from sim.config import HighwayConfig


def test_speed_feature_is_the_planned_mean_speed_relative_to_the_ego() -> None:
    cfg = HighwayConfig(mode="options", gap_speed_feature=True)
    env = gymnasium.make("sim/Highway-v0", config=cfg)
    try:
        for step in range(3):
            obs, info = env.reset(seed=3) if step == 0 else env.step(0)[::4]
            assert obs["gaps"].shape == (cfg.max_gaps, 6)
            assert info["proposals"], "the scene must offer gaps, else nothing is checked"
            ego_speed = float(obs["ego"][0]) * cfg.desired_speed
            for i, plan in enumerate(info["proposals"]):
                expected = (np.mean(plan.trajectory.speed) - ego_speed) / cfg.desired_speed
                assert obs["gaps"][i, 5] == pytest.approx(expected, abs=1e-5)
            n = len(info["proposals"])
            assert not obs["gaps"][n:].any()
    finally:
        env.close()


def test_paper_observation_keeps_five_features() -> None:
    env = gymnasium.make("sim/Highway-v0", config=HighwayConfig(mode="options"))
    try:
        obs, _ = env.reset(seed=3)
        assert obs["gaps"].shape[1] == 5 == env.observation_space["gaps"].shape[1]
    finally:
        env.close()


def test_trainer_names_a_gap_feature_mismatch() -> None:
    data = random_transitions(50, max_vehicles=5, max_gaps=4, seed=1)
    six = data._replace(
        obs=data.obs._replace(gaps=data.obs.gaps.new_zeros((50, 4, 6))),
        next_obs=data.next_obs._replace(gaps=data.next_obs.gaps.new_zeros((50, 4, 6))),
    )
    with pytest.raises(ValueError, match="6 features per gap"):
        Trainer(TrainConfig(steps=1, network=NetworkConfig(gap_dim=5)), six)
    Trainer(TrainConfig(steps=1, network=NetworkConfig(gap_dim=6)), six).train(progress=False)


def test_paper_gap_features_drops_only_the_planned_speed_column() -> None:
    data = random_transitions(20, max_vehicles=5, max_gaps=4, seed=2)
    speed = data.obs.gaps.new_full((20, 4, 1), 7.0)
    six = data._replace(
        obs=data.obs._replace(gaps=torch.cat([data.obs.gaps, speed], -1)),
        next_obs=data.next_obs._replace(gaps=torch.cat([data.next_obs.gaps, speed], -1)),
    )
    five = paper_gap_features(six)
    assert tuple(five.obs.gaps.shape) == (20, 4, 5) == tuple(five.next_obs.gaps.shape)
    np.testing.assert_array_equal(five.obs.gaps, data.obs.gaps)
    np.testing.assert_array_equal(five.next_obs.gaps, data.next_obs.gaps)
    assert paper_gap_features(data).obs.gaps.shape == data.obs.gaps.shape  # the paper's data: as is


def test_pipeline_and_tune_size_the_network_from_the_data() -> None:
    """Data collected with the speed feature (6 per gap) trains through every entry point."""
    from rlselect.pipeline import TrainJob, TrainStage, _train_config
    from rlselect.tune import TuneConfig, train_config_for

    job = TrainJob(mode="options", seed=0, data="", out="", stage=TrainStage())
    assert _train_config(job, 6).network.gap_dim == 6
    params = {
        "lr": 1e-4,
        "tau": 1e-3,
        "phi_hidden": 20,
        "phi_out": 80,
        "rho_hidden": 80,
        "rho_out": 20,
        "fc": 100,
    }
    cfg = TuneConfig(dataset="", out_dir="")
    assert train_config_for(params, cfg, 0, gap_dim=6).network.gap_dim == 6
    assert train_config_for(params, cfg, 0).network.gap_dim == 5
