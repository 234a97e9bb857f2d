"""The evaluation agents: greedy picks the fastest gap, stay the ego's own; every agent returns
masked-in actions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from gapplanner.records import Gap, GapFeatures, GapId, GapPlan, ObjectState, Trajectory
from rlselect.agents import (
    AGENT_KINDS,
    ALL_AGENT_KINDS,
    GreedyAgent,
    QAgent,
    RandomAgent,
    StayAgent,
    SumoAgent,
    make_agent,
    masked_argmax,
    trajectory_speed_score,
)

N = 30  # planning intervals (6 s at 0.2 s)


def _trajectory(v0: float, v1: float, d: float = 1.6) -> Trajectory:
    t = np.linspace(0.0, 6.0, N + 1)
    speed = np.linspace(v0, v1, N + 1)
    s = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * 0.2)))
    z1, z = np.zeros(N + 1), np.zeros(N)
    return Trajectory(t, s, np.full(N + 1, d), speed, np.gradient(speed, t), z, z1, z1, z)


def _plan(lane: int, ego_lane: int, v_end: float, assoc: int, reachable: bool = True) -> GapPlan:
    leader = ObjectState(id=f"L{lane}", s=60.0, speed=v_end, lane=lane)
    features = GapFeatures(0.3, (v_end - 25.0) / 30.0, lane - ego_lane, 0.5, assoc)
    gap = Gap(GapId(lane, leader.id, None), lane, -80.0, 57.5, v_end, leader, None, features)
    traj = _trajectory(25.0, v_end, d=1.6 + 3.2 * lane) if reachable else None
    return GapPlan(gap, reachable, traj, None, 5.0, 2.0, None if lane == ego_lane else 4.0)


def _scene(plans: list[GapPlan], max_gaps: int = 8) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """An options-mode observation whose proposals are ``plans`` (reachable ones masked in)."""
    gaps = np.zeros((max_gaps, 5), np.float32)
    mask = np.zeros(max_gaps, np.int8)
    for i, p in enumerate(plans):
        gaps[i] = p.gap.features.as_array()
        mask[i] = 1 if p.reachable else 0
    obs = {
        "ego": np.array([25.0 / 30.0, 1.0, 1.0], np.float32),
        "vehicles": np.zeros((4, 3), np.float32),
        "vehicles_mask": np.zeros(4, np.int8),
        "gaps": gaps,
        "action_mask": mask,
    }
    return obs, {"proposals": tuple(plans), "action_mask": mask}


def test_greedy_picks_the_fastest_gap() -> None:
    plans = [_plan(1, 1, 24.0, 0), _plan(0, 1, 29.0, 1), _plan(2, 1, 27.0, 1)]
    obs, info = _scene(plans)
    agent = GreedyAgent()
    agent.reset()
    assert agent.act(obs, info) == 1
    scores = agent.scores(obs, info)
    assert scores[1] == pytest.approx(trajectory_speed_score(plans[1]))
    assert np.isneginf(scores[3:]).all()


def test_greedy_ignores_an_unreachable_faster_gap() -> None:
    plans = [_plan(1, 1, 24.0, 0), _plan(2, 1, 33.0, 1, reachable=False), _plan(0, 1, 26.0, 1)]
    obs, info = _scene(plans)
    assert GreedyAgent().act(obs, info) == 2


def test_greedy_keeps_its_gap_on_a_tie() -> None:
    """Equal speeds (paper, first critical scenario): stay in the current gap."""
    plans = [_plan(2, 1, 25.0, 1), _plan(1, 1, 25.0, 0)]
    obs, info = _scene(plans)
    assert GreedyAgent().act(obs, info) == 1


def _bounded(
    lane: int, rear: float, front: float, v_end: float, assoc: int = 1, reachable: bool = True
) -> GapPlan:
    """A gap of ``lane`` (the ego in lane 1 at s = 0) between ``rear`` and ``front`` [m]."""
    leader = ObjectState(id=f"L{lane}_{front:g}", s=front + 2.5, speed=v_end, lane=lane)
    features = GapFeatures(0.5 * (rear + front) / 80.0, (v_end - 25.0) / 30.0, lane - 1, 0.5, assoc)
    gap = Gap(GapId(lane, leader.id, None), lane, rear, front, v_end, leader, None, features)
    traj = _trajectory(25.0, v_end, d=1.6 + 3.2 * lane) if reachable else None
    return GapPlan(gap, reachable, traj, None, 5.0, 2.0, None if lane == 1 else 4.0)


def test_stay_takes_the_own_gap_where_greedy_takes_a_faster_one() -> None:
    """The own gap contains the ego's centre (s = 0): not the own lane's gap ahead, not the faster
    neighbour, whatever the order of the proposals."""
    plans = [
        _bounded(1, 60.0, 140.0, 30.0),  # own lane, ahead of the leader
        _bounded(2, -30.0, 40.0, 29.0),  # faster, left
        _bounded(1, -20.0, 57.5, 24.0, assoc=1),  # the own gap
    ]
    obs, info = _scene(plans)
    assert GreedyAgent().act(obs, info) == 0
    stay = make_agent("stay")
    assert isinstance(stay, StayAgent)
    stay.reset()
    assert stay.act(obs, info) == 2


def test_stay_without_its_own_gap_on_offer() -> None:
    """Own gap unreachable: the own lane's gap nearest the ego; no own-lane gap: the previous
    choice; nothing of either: index 0, as the environment substitutes."""
    stay = StayAgent()
    unreachable_own = _bounded(1, -20.0, 57.5, 24.0, reachable=False)
    plans = [_bounded(1, 150.0, 260.0, 30.0), unreachable_own, _bounded(1, 60.0, 140.0, 30.0)]
    obs, info = _scene(plans)
    assert stay.act(obs, info) == 2  # centre 100 m ahead beats 205 m
    plans = [_bounded(0, -40.0, 30.0, 28.0), _bounded(2, -30.0, 40.0, 29.0, assoc=0)]
    obs, info = _scene(plans)
    assert stay.act(obs, info) == 1
    plans = [_bounded(0, -40.0, 30.0, 28.0), _bounded(2, -30.0, 40.0, 29.0)]
    obs, info = _scene(plans)
    assert stay.act(obs, info) == 0
    obs["action_mask"][:] = 0
    assert stay.act(obs, info) == 0


def test_masked_argmax() -> None:
    q = np.array([5.0, 1.0, 3.0, np.inf * -1])
    assert masked_argmax(q, np.array([0, 1, 1, 1])) == 2
    assert masked_argmax(q, np.array([0, 0, 0, 0])) == 0
    assert masked_argmax(np.array([np.nan, -np.inf]), np.array([0, 1])) == 1


class _FixedQ:
    """A q-function preferring masked-out actions, to prove the agent still obeys the mask."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        mask = np.asarray(obs["action_mask"])
        return np.where(mask > 0, 0.0, 100.0) + np.arange(mask.size)


def _options_checkpoint(tmp_path: Path, mode: str) -> Path | None:
    """A real (untrained) checkpoint from the trainer, if its agent module is present."""
    pytest.importorskip("rlselect.trained_agent")
    from rlselect.synthetic import random_transitions
    from rlselect.trainer import TrainConfig, Trainer, with_mode

    data = random_transitions(64, max_vehicles=6, max_gaps=8, mode=mode)
    cfg = with_mode(TrainConfig(steps=2, log_every=1, checkpoint_every=2), mode)
    result = Trainer(cfg, data, out_dir=tmp_path / mode).train(progress=False)
    return result.checkpoint


@pytest.mark.parametrize("seed", range(25))
def test_every_agent_returns_masked_in_actions(seed: int, tmp_path_factory: pytest.TempPathFactory) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    plans = [
        _plan(
            int(rng.integers(0, 3)),
            1,
            float(rng.uniform(15, 33)),
            int(rng.integers(0, 2)),
            reachable=bool(rng.random() < 0.7),
        )
        for _ in range(n)
    ]
    if not any(p.reachable for p in plans):
        plans.append(_plan(1, 1, 20.0, 0))
    obs, info = _scene(plans)
    hl_mask = np.array([1, int(rng.integers(0, 2)), int(rng.integers(0, 2))], np.int8)
    hl_obs = dict(obs, action_mask=hl_mask)
    agents: list[tuple[Any, dict[str, np.ndarray]]] = [
        (RandomAgent(seed), obs),
        (GreedyAgent(), obs),
        (SumoAgent(), obs),
        (StayAgent(), obs),
        (QAgent(_FixedQ()), obs),
        (QAgent(_FixedQ()), hl_obs),
    ]
    for agent, o in agents:
        agent.reset()
        for _ in range(5):
            a = agent.act(o, info)
            assert isinstance(a, int)
            assert o["action_mask"][a] == 1, (type(agent).__name__, a, o["action_mask"])


def test_learned_agents_from_checkpoints_obey_the_mask(tmp_path: Path) -> None:
    torch.manual_seed(0)
    for kind, mode in (("options", "options"), ("highlevel", "highlevel")):
        ckpt = _options_checkpoint(tmp_path, mode)
        assert ckpt is not None
        agent = make_agent(kind, checkpoint=ckpt)
        rng = np.random.default_rng(1)
        for _ in range(20):
            plans = [_plan(int(rng.integers(0, 3)), 1, float(rng.uniform(15, 33)), 1) for _ in range(3)]
            obs, info = _scene(plans)
            if mode == "highlevel":
                obs["action_mask"] = np.array([1, int(rng.integers(0, 2)), int(rng.integers(0, 2))], np.int8)
            else:
                obs["action_mask"] = (rng.random(8) < 0.4).astype(np.int8)
                obs["action_mask"][int(rng.integers(0, 3))] = 1
            agent.reset()
            a = agent.act(obs, info)
            assert obs["action_mask"][a] == 1


def test_random_agent_is_reproducible_and_covers_the_valid_set() -> None:
    plans = [_plan(1, 1, 25.0, 0), _plan(0, 1, 26.0, 1), _plan(2, 1, 27.0, 1)]
    obs, info = _scene(plans)
    a, b = RandomAgent(3), RandomAgent(3)
    a.reset()
    b.reset()
    xs = [a.act(obs, info) for _ in range(60)]
    assert xs == [b.act(obs, info) for _ in range(60)]
    assert set(xs) == {0, 1, 2}


def test_agent_kinds_and_factory() -> None:
    assert list(AGENT_KINDS) == ["random", "greedy", "sumo", "highlevel", "options"]
    assert AGENT_KINDS["sumo"].env_mode == "sumo"
    assert AGENT_KINDS["highlevel"].env_mode == "high_level"
    assert list(ALL_AGENT_KINDS) == [*AGENT_KINDS, "stay"]  # a reference agent, not among the paper's
    assert ALL_AGENT_KINDS["stay"].env_mode == "options" and not ALL_AGENT_KINDS["stay"].learned
    with pytest.raises(ValueError, match="checkpoint"):
        make_agent("options")
    with pytest.raises(ValueError, match="unknown"):
        make_agent("nope")


def test_a_learned_agent_refuses_the_other_agents_checkpoint(tmp_path: Path) -> None:
    options, highlevel = _options_checkpoint(tmp_path, "options"), _options_checkpoint(tmp_path, "highlevel")
    with pytest.raises(ValueError, match="holds the 'options' network, agent 'highlevel' needs 'highlevel'"):
        make_agent("highlevel", checkpoint=options)
    with pytest.raises(ValueError, match="holds the 'highlevel' network, agent 'options' needs 'options'"):
        make_agent("options", checkpoint=highlevel)
