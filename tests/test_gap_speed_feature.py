"""The optional sixth gap feature (HighwayConfig.gap_speed_feature, an extension of the paper)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import sim  # noqa: F401  (registers sim/Highway-v0)
from rlselect.network import NetworkConfig
from rlselect.synthetic import random_transitions
from rlselect.trainer import TrainConfig, Trainer
from sim.config import HighwayConfig


def test_speed_feature_is_the_planned_mean_speed_relative_to_the_ego() -> None:
    cfg = HighwayConfig(mode="options", gap_speed_feature=True)
    env = gymnasium.make("sim/Highway-v0", config=cfg)
    try:
        for step in range(3):
            obs, info = env.reset(seed=3) if step == 0 else env.step(0)[::4]
            assert obs["gaps"].shape == (cfg.max_gaps, 6)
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
