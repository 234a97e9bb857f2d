"""Bellman targets: the greedy agent's choice from the speed feature, greedy-policy evaluation."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from rlselect.agents import GREEDY_TIE_TOLERANCE_MPS, GreedyAgent
from rlselect.batch import ObsTensors, TransitionTensors
from rlselect.network import PLANNED_SPEED_COLUMN, NetworkConfig
from rlselect.synthetic import random_transitions
from rlselect.targets import (
    FEATURE_SPEED_SCALE,
    GREEDY_TIE_TOLERANCE,
    bellman_targets,
    double_q_targets,
    greedy_actions,
    greedy_policy_targets,
)
from rlselect.trainer import TrainConfig, Trainer
from sim.config import HighwayConfig

V_DES = HighwayConfig().desired_speed  # [m/s], the feature scale of the planned speed
G = 5


class FeatureGreedy(GreedyAgent):
    """The greedy agent scoring each proposal by the observation's planned-speed feature [m/s]."""

    def scores(self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]) -> NDArray[np.float64]:
        mask = np.asarray(obs["action_mask"]) > 0
        speed = np.asarray(obs["gaps"], dtype=np.float64)[:, PLANNED_SPEED_COLUMN] * V_DES
        return np.where(mask, speed, -np.inf)


scene = st.lists(
    st.tuples(
        st.integers(0, 6),  # planned speed in steps of 0.03 m/s: 0 and 0.03 tie, 0.06 does not
        st.booleans(),  # association flag (1: not the previous gap)
        st.sampled_from([-1.0, 0.0, 1.0]),  # rel_lane
        st.booleans(),  # proposed
    ),
    min_size=G,
    max_size=G,
)


@settings(max_examples=200, deadline=None)
@given(scenes=st.lists(scene, min_size=1, max_size=8))
def test_greedy_actions_match_the_greedy_agent(scenes: list[list[tuple[int, bool, float, bool]]]) -> None:
    gaps = torch.zeros(len(scenes), G, 6)
    mask = torch.zeros(len(scenes), G, dtype=torch.bool)
    for b, rows in enumerate(scenes):
        for i, (speed, other_gap, lane, proposed) in enumerate(rows):
            gaps[b, i, 2], gaps[b, i, 4] = lane, float(other_gap)
            gaps[b, i, PLANNED_SPEED_COLUMN] = 0.5 + speed * 0.03 / V_DES
            mask[b, i] = proposed
    obs = ObsTensors(torch.zeros(len(scenes), 3), torch.zeros(len(scenes), 1, 3),
                     torch.zeros(len(scenes), 1, dtype=torch.bool), gaps, mask)  # fmt: skip
    agent = FeatureGreedy()
    expected = [
        agent.act({"gaps": gaps[b].numpy(), "action_mask": mask[b].numpy().astype(np.int8)}, {})
        for b in range(len(scenes))
    ]
    assert greedy_actions(obs).tolist() == expected


def test_greedy_actions_tie_tolerance_is_the_agents() -> None:
    assert FEATURE_SPEED_SCALE == V_DES  # the scale the environment divides the feature by
    assert pytest.approx(GREEDY_TIE_TOLERANCE_MPS) == GREEDY_TIE_TOLERANCE * V_DES
    assert GreedyAgent().tie_tolerance == GREEDY_TIE_TOLERANCE_MPS
    gaps = torch.zeros(1, 3, 6)
    gaps[0, :, 4] = 1.0  # no previous gap among them
    gaps[0, :, 2] = torch.tensor([1.0, 0.0, -1.0])
    gaps[0, :, PLANNED_SPEED_COLUMN] = torch.tensor([0.10, 0.10 - 0.04 / V_DES, 0.0])
    obs = ObsTensors(torch.zeros(1, 3), torch.zeros(1, 1, 3), torch.zeros(1, 1, dtype=torch.bool),
                     gaps, torch.ones(1, 3, dtype=torch.bool))  # fmt: skip
    assert int(greedy_actions(obs)) == 1  # 0.04 m/s slower: a tie, won by the own lane
    assert int(greedy_actions(obs, tie_tolerance=0.0)) == 0


def test_greedy_actions_needs_the_speed_feature() -> None:
    data = random_transitions(4, max_vehicles=2, max_gaps=3, seed=0)  # 5 gap features
    with pytest.raises(ValueError, match="planned-speed gap feature"):
        greedy_actions(data.next_obs)


def _with_speed_feature(data: TransitionTensors, seed: int = 0) -> TransitionTensors:
    gen = torch.Generator().manual_seed(seed)

    def extend(obs: ObsTensors) -> ObsTensors:
        speed = torch.rand(obs.gaps.shape[:-1], generator=gen).unsqueeze(-1) * obs.action_mask.unsqueeze(-1)
        return obs._replace(gaps=torch.cat([obs.gaps, speed], dim=-1))

    return data._replace(obs=extend(data.obs), next_obs=extend(data.next_obs))


GREEDY_CFG = TrainConfig(target_policy="greedy", network=NetworkConfig(gap_dim=6))


def test_greedy_policy_targets_bootstrap_greedys_gap_with_the_target_network() -> None:
    torch.manual_seed(0)
    batch = _with_speed_feature(random_transitions(64, max_vehicles=3, max_gaps=4, seed=1))
    trainer = Trainer(GREEDY_CFG, batch)
    with torch.no_grad():
        for p in trainer.target.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    y = greedy_policy_targets(trainer.target, batch, gamma=0.9)
    a_g = greedy_actions(batch.next_obs)
    q_t = trainer.target(batch.next_obs).gather(1, a_g[:, None]).squeeze(1)
    boot = ~batch.terminal
    torch.testing.assert_close(y, batch.reward + torch.where(boot, 0.9**batch.duration * q_t, 0.0))
    torch.testing.assert_close(bellman_targets("greedy", trainer.online, trainer.target, batch, 0.9), y)
    y_trainer = bellman_targets("greedy", trainer.online, trainer.target, batch, 0.99)
    torch.testing.assert_close(trainer.targets(batch), y_trainer)
    # the online network plays no part: only the max rule depends on it
    with torch.no_grad():
        for p in trainer.online.parameters():
            p.add_(torch.randn_like(p))
    torch.testing.assert_close(greedy_policy_targets(trainer.target, batch, gamma=0.9), y)
    assert not torch.allclose(double_q_targets(trainer.online, trainer.target, batch, 0.9), y)


def test_target_policy_is_validated() -> None:
    with pytest.raises(ValueError, match="target_policy"):
        TrainConfig(target_policy="greedy")  # 5 gap features: greedy's choice is unknown
    with pytest.raises(ValueError, match="target_policy"):
        TrainConfig(target_policy="softmax", network=NetworkConfig(gap_dim=6))
    data = random_transitions(2, max_vehicles=1, max_gaps=2, seed=0)
    trainer = Trainer(TrainConfig(), data)
    with pytest.raises(ValueError, match="unknown target policy"):
        bellman_targets("softmax", trainer.online, trainer.target, data, 0.9)


# ----------------------------------------------------------------------------- a two-step scene
# s0 proposes one gap (r = 0, 1 interval) into s1. s1 proposes FASTPLAN, the gap with the
# higher planned speed (greedy's pick), paying 0.5, and SLOWPLAN paying 1.0; both end the
# episode. Q*(s0) = gamma * 1.0; Q^greedy(s0) = gamma * 0.5. In s1 both rules learn the
# true one-step values, so acting on Q^greedy picks SLOWPLAN: one step of improvement.

GAMMA = 0.9
ONLY = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
FASTPLAN = (1.0, 0.0, 0.0, 0.0, 1.0, 0.2)
SLOWPLAN = (0.0, 1.0, 0.0, 0.0, 1.0, -0.2)


def _obs(ego: float, gaps: list[tuple[float, ...]], n: int) -> ObsTensors:
    g = torch.zeros(n, 2, 6)
    for i, feats in enumerate(gaps):
        g[:, i] = torch.tensor(feats)
    mask = torch.arange(2).expand(n, 2) < len(gaps)
    return ObsTensors(torch.tensor([ego, 0.0, 0.0]).expand(n, 3), torch.zeros(n, 1, 3),
                      torch.zeros(n, 1, dtype=torch.bool), g, mask)  # fmt: skip


def _cat(parts: list[ObsTensors]) -> ObsTensors:
    return ObsTensors(*(torch.cat(t) for t in zip(*parts, strict=True)))


def two_step_scene(n: int = 200) -> TransitionTensors:
    s0, s1, end = _obs(1.0, [ONLY], n), _obs(0.0, [FASTPLAN, SLOWPLAN], n), _obs(0.5, [], n)
    action = torch.cat([torch.zeros(n), torch.zeros(n), torch.ones(n)]).long()
    reward = torch.cat([torch.zeros(n), torch.full((n,), 0.5), torch.ones(n)])
    return TransitionTensors(
        obs=_cat([s0, s1, s1]),
        action=action,
        reward=reward,
        next_obs=_cat([s1, end, end]),
        duration=torch.ones(3 * n),
        terminal=torch.cat([torch.zeros(n), torch.ones(2 * n)]).bool(),
    )


@pytest.mark.parametrize(("policy", "q_s0"), [("max", GAMMA * 1.0), ("greedy", GAMMA * 0.5)])
def test_greedy_evaluation_learns_q_of_greedy_and_improves_on_it(policy: str, q_s0: float) -> None:
    config = TrainConfig(steps=2500, gamma=GAMMA, lr=2e-3, tau=0.02, seed=1, target_policy=policy,
                         network=NetworkConfig(gap_dim=6))  # fmt: skip
    trainer = Trainer(config, two_step_scene())
    trainer.train(progress=False)
    with torch.no_grad():
        q0 = trainer.online(_obs(1.0, [ONLY], 1))[0, 0]
        q1 = trainer.online(_obs(0.0, [FASTPLAN, SLOWPLAN], 1))[0]
    assert float(q0) == pytest.approx(q_s0, abs=0.08)
    assert q1.tolist() == pytest.approx([0.5, 1.0], abs=0.08)
    assert int(greedy_actions(_obs(0.0, [FASTPLAN, SLOWPLAN], 1))) == 0  # greedy takes FASTPLAN
