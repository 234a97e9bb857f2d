"""DeepSets Q-networks: permutation invariance/equivariance, padding, masks, Table I sizes."""

from __future__ import annotations

import pytest
import torch

from rlselect.batch import ObsTensors
from rlselect.network import (
    GapQNetwork,
    HighLevelQNetwork,
    NetworkConfig,
    build_network,
    greedy_actions,
)
from rlselect.synthetic import random_obs


def _obs(mode: str = "options", n: int = 16, v: int = 7, g: int = 5, seed: int = 0) -> ObsTensors:
    return random_obs(n, v, g, mode, torch.Generator().manual_seed(seed))


def _net(mode: str = "options", seed: int = 0) -> GapQNetwork | HighLevelQNetwork:
    torch.manual_seed(seed)
    return build_network(NetworkConfig(mode=mode))


def test_table_one_sizes() -> None:
    net = _net()
    assert isinstance(net, GapQNetwork)
    phi = [m for m in net.encoder.phi if isinstance(m, torch.nn.Linear)]
    rho = [m for m in net.encoder.rho if isinstance(m, torch.nn.Linear)]
    head = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in phi] == [(3, 20), (20, 80)]
    assert [(m.in_features, m.out_features) for m in rho] == [(80, 80), (80, 20)]
    assert [(m.in_features, m.out_features) for m in head] == [(28, 100), (100, 100), (100, 1)]
    hl = _net("highlevel")
    hl_head = [m for m in hl.head if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in hl_head] == [(23, 100), (100, 100), (100, 3)]


def test_sizes_are_configurable_and_validated() -> None:
    net = build_network(NetworkConfig(phi_hidden=10, phi_out=50, rho_out=30, head_hidden=(50,)))
    q = net(_obs())
    assert q.shape == (16, 5)
    with pytest.raises(ValueError, match="mode"):
        NetworkConfig(mode="nope")
    with pytest.raises(ValueError, match="positive"):
        NetworkConfig(phi_out=0)
    assert NetworkConfig.from_dict(NetworkConfig(head_hidden=(7, 8)).to_dict()) == NetworkConfig(
        head_hidden=(7, 8)
    )


@pytest.mark.parametrize("mode", ["options", "highlevel"])
def test_invariant_to_vehicle_order(mode: str) -> None:
    net, obs = _net(mode), _obs(mode)
    perm = torch.randperm(obs.vehicles.shape[1], generator=torch.Generator().manual_seed(3))
    shuffled = obs._replace(vehicles=obs.vehicles[:, perm], vehicles_mask=obs.vehicles_mask[:, perm])
    torch.testing.assert_close(net(obs), net(shuffled), rtol=1e-5, atol=1e-5)


def test_equivariant_to_gap_order() -> None:
    net, obs = _net(), _obs()
    perm = torch.randperm(obs.gaps.shape[1], generator=torch.Generator().manual_seed(4))
    shuffled = obs._replace(gaps=obs.gaps[:, perm], action_mask=obs.action_mask[:, perm])
    torch.testing.assert_close(net(shuffled), net(obs)[:, perm], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["options", "highlevel"])
def test_unchanged_by_extra_padding(mode: str) -> None:
    net, obs = _net(mode), _obs(mode)
    n = obs.ego.shape[0]
    # garbage in padded vehicle slots and extra padded slots of vehicles and gaps
    junk = torch.full((n, 4, 3), 9.0)
    padded = obs._replace(
        vehicles=torch.cat((torch.where(obs.vehicles_mask[..., None], obs.vehicles, 5.0), junk), 1),
        vehicles_mask=torch.cat((obs.vehicles_mask, torch.zeros(n, 4, dtype=torch.bool)), 1),
    )
    if mode == "options":
        padded = padded._replace(
            gaps=torch.cat((obs.gaps, torch.full((n, 3, 5), 7.0)), 1),
            action_mask=torch.cat((obs.action_mask, torch.zeros(n, 3, dtype=torch.bool)), 1),
        )
    q, q_pad = net(obs), net(padded)
    torch.testing.assert_close(q_pad[:, : q.shape[1]], q, rtol=1e-5, atol=1e-5)
    assert torch.isneginf(q_pad[:, q.shape[1] :]).all()


@pytest.mark.parametrize("mode", ["options", "highlevel"])
def test_masked_actions_are_never_chosen(mode: str) -> None:
    net = _net(mode)
    for seed in range(5):
        obs = _obs(mode, n=64, seed=seed)
        q = net(obs)
        assert torch.isneginf(q[~obs.action_mask]).all()
        assert torch.isfinite(q[obs.action_mask]).all()
        actions, valid = greedy_actions(q)
        assert valid.all()
        assert obs.action_mask.gather(1, actions[:, None]).all()
    # a row with nothing proposed is flagged invalid
    obs = _obs(mode, n=2)
    obs = obs._replace(action_mask=torch.zeros_like(obs.action_mask))
    _, valid = greedy_actions(net(obs))
    assert not valid.any()


@pytest.mark.parametrize("mode", ["options", "highlevel"])
def test_q_of_matches_forward(mode: str) -> None:
    net, obs = _net(mode), _obs(mode, n=32)
    actions, _ = greedy_actions(net(obs))
    expected = net(obs).gather(1, actions[:, None]).squeeze(1)
    torch.testing.assert_close(net.q_of(obs, actions), expected, rtol=1e-5, atol=1e-6)


def test_no_vehicles_and_batch_independence() -> None:
    net, obs = _net(), _obs(n=8)
    empty = obs._replace(vehicles_mask=torch.zeros_like(obs.vehicles_mask))
    assert torch.isfinite(net(empty)[empty.action_mask]).all()
    single = ObsTensors(*(t[3:4] for t in obs))
    torch.testing.assert_close(net(single)[0], net(obs)[3], rtol=1e-5, atol=1e-6)


def _dueling(seed: int = 0) -> GapQNetwork:
    torch.manual_seed(seed)
    net = build_network(NetworkConfig(dueling=True))
    assert isinstance(net, GapQNetwork) and net.value is not None
    return net


def test_dueling_q_centres_the_advantage_on_the_proposals() -> None:
    """mean over the proposed gaps of q is V(s); with one proposal q equals V(s)."""
    net, obs = _dueling(), _obs(n=32, seed=5)
    q = net(obs)
    assert torch.isneginf(q[~obs.action_mask]).all()
    v = net.value(net.state_features(obs)).squeeze(-1)  # type: ignore[misc]
    mean_q = torch.where(obs.action_mask, q, 0.0).sum(-1) / obs.action_mask.sum(-1)
    torch.testing.assert_close(mean_q, v, rtol=1e-5, atol=1e-5)
    one = obs._replace(action_mask=torch.zeros_like(obs.action_mask).index_fill(1, torch.tensor([2]), True))
    torch.testing.assert_close(net(one)[:, 2], v, rtol=1e-5, atol=1e-5)


def test_dueling_keeps_the_set_properties_and_q_of() -> None:
    net, obs = _dueling(1), _obs(n=16, seed=6)
    perm = torch.randperm(obs.gaps.shape[1], generator=torch.Generator().manual_seed(4))
    shuffled = obs._replace(gaps=obs.gaps[:, perm], action_mask=obs.action_mask[:, perm])
    torch.testing.assert_close(net(shuffled), net(obs)[:, perm], rtol=1e-5, atol=1e-5)
    actions, _ = greedy_actions(net(obs))
    torch.testing.assert_close(net.q_of(obs, actions), net(obs).gather(1, actions[:, None]).squeeze(1))
    with pytest.raises(ValueError, match="dueling"):
        NetworkConfig(mode="highlevel", dueling=True)


def _obs_with_planned_speed(n: int = 16, seed: int = 7) -> ObsTensors:
    obs = _obs(n=n, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    planned = torch.rand((*obs.gaps.shape[:2], 1), generator=gen) * 0.6 - 0.3  # (v_g - v_ego) / v_des
    return obs._replace(gaps=torch.cat((obs.gaps, planned), dim=-1))


@pytest.mark.parametrize("dueling", [False, True])
def test_planner_prior_adds_the_reward_of_the_planned_speed(dueling: bool) -> None:
    """q - q_without_prior = w * min(1, v_g / v_des) on every proposed gap; q_of agrees."""
    obs = _obs_with_planned_speed()
    torch.manual_seed(0)
    with_prior = build_network(NetworkConfig(gap_dim=6, planner_prior=6.0, dueling=dueling))
    torch.manual_seed(0)
    without = build_network(NetworkConfig(gap_dim=6, dueling=dueling))
    speed_ratio = obs.gaps[..., 5] + obs.ego[:, :1]  # v_g / v_des
    expected = 6.0 * speed_ratio.clamp(max=1.0)
    m = obs.action_mask
    torch.testing.assert_close((with_prior(obs) - without(obs))[m], expected[m], rtol=1e-5, atol=1e-5)
    actions, _ = greedy_actions(with_prior(obs))
    torch.testing.assert_close(
        with_prior.q_of(obs, actions), with_prior(obs).gather(1, actions[:, None]).squeeze(1)
    )


def test_planner_prior_needs_the_planned_speed_feature() -> None:
    with pytest.raises(ValueError, match="planned-speed"):
        NetworkConfig(planner_prior=6.0)  # gap_dim 5: the paper's features only
    with pytest.raises(ValueError, match="planned-speed"):
        NetworkConfig(mode="highlevel", gap_dim=6, planner_prior=1.0)
    with pytest.raises(ValueError, match=">= 0"):
        NetworkConfig(gap_dim=6, planner_prior=-1.0)


@pytest.mark.parametrize("mode", ["options", "highlevel"])
def test_value_offset_shifts_every_proposed_q_by_a_constant(mode: str) -> None:
    """q = layers + value_offset in forward and q_of; masked actions stay -inf."""
    obs = _obs(mode=mode)
    torch.manual_seed(0)
    shifted = build_network(NetworkConfig(mode=mode, value_offset=80.0))
    torch.manual_seed(0)
    plain = build_network(NetworkConfig(mode=mode))
    m = obs.action_mask
    torch.testing.assert_close((shifted(obs) - plain(obs))[m], torch.full((int(m.sum()),), 80.0))
    assert torch.isneginf(shifted(obs)[~m]).all()
    actions, _ = greedy_actions(shifted(obs))
    assert torch.equal(actions, greedy_actions(plain(obs))[0])  # a constant moves no argmax
    torch.testing.assert_close(shifted.q_of(obs, actions), plain.q_of(obs, actions) + 80.0)
    with pytest.raises(ValueError, match="value_offset"):
        NetworkConfig(mode=mode, value_offset=float("nan"))
