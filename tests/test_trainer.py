"""Fixed-batch trainer: known-optimum semi-MDP, double-Q targets, gamma^k, bit-exact resume."""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from rlselect.batch import ObsTensors, TransitionTensors
from rlselect.network import NetworkConfig
from rlselect.synthetic import random_transitions
from rlselect.targets import double_q_targets
from rlselect.trained_agent import GapAgent, HighLevelAgent, NoProposalError, OptionsAgent
from rlselect.trainer import (
    CheckpointError,
    TrainConfig,
    Trainer,
    commit_order,
    dead_end_truncations,
    load_checkpoint,
    resume_trainer,
    shift_change_penalty,
    with_mode,
)

# ----------------------------------------------------------------------------- the semi-MDP
# s0 proposes two gaps (in random order):
#   FAST: r = 1.0 now, option lasts 1 interval, leads to s_fast whose only gap pays 0 -> end
#   SLOW: r = 0.3 over an option of k intervals, leads to s_slow whose only gap pays 2 -> end
# Q*(s0, FAST) = 1.0 and Q*(s0, SLOW) = 0.3 + gamma^k * 2. A one-step greedy choice (largest
# immediate reward) takes FAST; with gamma = 0.9 and k = 3 the optimum is SLOW (1.758), with
# k = 12 it is FAST again (0.865), which only a learner that discounts with gamma^k gets right.

V, G = 3, 4
FAST, SLOW, ONLY = (1.0, 0, 0, 0, 0), (0, 1.0, 0, 0, 0), (0, 0, 1.0, 0, 0)
EGO = {"s0": (1.0, 0, 0), "fast": (0, 1.0, 0), "slow": (0, 0, 1.0), "end": (0, 0, 0)}


def _state(name: str, gaps: list[tuple[float, ...]], gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    n_veh = int(torch.randint(0, V + 1, (1,), generator=gen))
    vehicles = torch.zeros(V, 3)
    vehicles[:n_veh] = torch.rand(n_veh, 3, generator=gen) * 0.2  # irrelevant traffic
    g = torch.zeros(G, 5)
    for i, feats in enumerate(gaps):
        g[i] = torch.tensor(feats)
    mask = torch.arange(G) < len(gaps)
    return torch.tensor(EGO[name]), vehicles, torch.arange(V) < n_veh, g, mask


def semi_mdp(k_slow: float, n: int = 600, seed: int = 0) -> TransitionTensors:
    gen = torch.Generator().manual_seed(seed)
    rows: list[tuple[tuple[torch.Tensor, ...], int, float, tuple[torch.Tensor, ...], float, bool]] = []
    for i in range(n):
        kind = i % 4
        if kind in (0, 1):  # s0, FAST (kind 0) or SLOW (kind 1), gap order random
            order = [FAST, SLOW] if torch.rand(1, generator=gen) < 0.5 else [SLOW, FAST]
            s = _state("s0", order, gen)
            chosen = FAST if kind == 0 else SLOW
            action = order.index(chosen)
            nxt = _state("fast" if kind == 0 else "slow", [ONLY], gen)
            r, k = (1.0, 1.0) if kind == 0 else (0.3, k_slow)
            rows.append((s, action, r, nxt, k, False))
        else:  # the single follow-up decision, then the episode ends
            name, r = ("fast", 0.0) if kind == 2 else ("slow", 2.0)
            rows.append((_state(name, [ONLY], gen), 0, r, _state("end", [], gen), 1.0, True))

    def stack(col: int) -> ObsTensors:
        return ObsTensors(*(torch.stack([row[col][j] for row in rows]) for j in range(5)))  # type: ignore[index]

    return TransitionTensors(
        obs=stack(0),
        action=torch.tensor([row[1] for row in rows]),
        reward=torch.tensor([row[2] for row in rows]),
        next_obs=stack(3),
        duration=torch.tensor([row[4] for row in rows]),
        terminal=torch.tensor([row[5] for row in rows]),
    )


def _s0_obs(order: list[tuple[float, ...]]) -> dict[str, object]:
    gen = torch.Generator().manual_seed(5)
    ego, vehicles, vmask, gaps, amask = _state("s0", order, gen)
    return {"ego": ego.numpy(), "vehicles": vehicles.numpy(), "vehicles_mask": vmask.numpy(),
            "gaps": gaps.numpy(), "action_mask": amask.numpy()}  # fmt: skip


FAST_CFG = TrainConfig(steps=2500, gamma=0.9, lr=2e-3, tau=0.02, log_every=500, seed=1)


@pytest.mark.parametrize(("k_slow", "best"), [(3.0, SLOW), (12.0, FAST)])
def test_learns_the_optimal_gap_of_a_semi_mdp(k_slow: float, best: tuple[float, ...], tmp_path: Path) -> None:
    data = semi_mdp(k_slow)
    trainer = Trainer(FAST_CFG, data, out_dir=tmp_path)
    result = trainer.train(progress=False)
    agent = OptionsAgent.from_checkpoint(result.checkpoint)  # type: ignore[arg-type]
    q_slow_true = 0.3 + 0.9**k_slow * 2.0
    for order in ([FAST, SLOW], [SLOW, FAST]):
        obs = _s0_obs(order)
        assert order[agent.act(obs)] == best
        q = agent.q_values(obs)
        assert q[order.index(FAST)] == pytest.approx(1.0, abs=0.15)
        assert q[order.index(SLOW)] == pytest.approx(q_slow_true, abs=0.15)
        assert (q[2:] == float("-inf")).all()
    # a one-step greedy choice (largest mean immediate reward in the data) takes FAST, which
    # misses the optimum when the slow option pays off later (k = 3)
    assert one_step_greedy(data) == FAST
    assert (one_step_greedy(data) == best) == (k_slow == 12.0)


def one_step_greedy(data: TransitionTensors) -> tuple[float, ...]:
    """The s0 gap with the largest mean immediate reward in ``data``."""
    s0 = data.obs.ego[:, 0] == 1.0
    chosen = data.obs.gaps[torch.arange(data.size), data.action][s0]
    reward = data.reward[s0]
    means = {gap: float(reward[chosen[:, i] == 1.0].mean()) for i, gap in enumerate((FAST, SLOW))}
    return max(means, key=lambda gap: means[gap])


def _batch(n: int = 5) -> TransitionTensors:
    return random_transitions(n, max_vehicles=3, max_gaps=4, seed=2)


def test_double_q_target_online_chooses_target_evaluates() -> None:
    torch.manual_seed(0)
    batch = _batch(64)._replace(terminal=torch.zeros(64, dtype=torch.bool))
    trainer = Trainer(TrainConfig(), batch)
    online, target = trainer.online, trainer.target
    with torch.no_grad():  # make the two networks differ
        for p in target.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    y = double_q_targets(online, target, batch, gamma=0.9)
    a_star = online(batch.next_obs).argmax(1)
    q_t = target(batch.next_obs).gather(1, a_star[:, None]).squeeze(1)
    expected = batch.reward + 0.9**batch.duration * q_t
    torch.testing.assert_close(y, expected)
    # not the plain max of the target network
    assert not torch.allclose(y, batch.reward + 0.9**batch.duration * target(batch.next_obs).max(1).values)


def test_terminal_and_no_next_action_do_not_bootstrap() -> None:
    batch = _batch(4)
    no_next = batch.next_obs._replace(action_mask=batch.next_obs.action_mask.clone())
    no_next.action_mask[1] = False  # s' of row 1 proposes nothing
    batch = batch._replace(next_obs=no_next, terminal=torch.tensor([True, False, False, False]))
    trainer = Trainer(TrainConfig(), batch)
    y = double_q_targets(trainer.online, trainer.target, batch, gamma=0.99)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[:2], batch.reward[:2])
    assert not torch.allclose(y[2:], batch.reward[2:])


def _with_dead_ends(batch: TransitionTensors, rows: list[int]) -> TransitionTensors:
    mask = batch.next_obs.action_mask.clone()
    mask[rows] = False
    return batch._replace(next_obs=batch.next_obs._replace(action_mask=mask))


def test_dead_end_truncations_are_left_out_of_the_minibatches() -> None:
    """A time-limit cut whose s' proposes nothing has no target: it is never sampled."""
    batch = _batch(40)._replace(terminal=torch.zeros(40, dtype=torch.bool))
    batch = _with_dead_ends(batch, [3, 7, 8])
    batch.terminal[8] = True  # a collision: terminal, a real target y = r, kept
    assert dead_end_truncations(batch).nonzero().squeeze(1).tolist() == [3, 7]
    trainer = Trainer(TrainConfig(batch_size=512), batch)
    assert trainer.sample_index.numel() == 38
    assert not torch.isin(trainer.sample_index, torch.tensor([3, 7])).any()
    for _ in range(5):  # 2 560 draws: a dead end (2 of 40) would show up ~128 times
        sampled = trainer.sample()
        assert bool(sampled.next_obs.action_mask.any(dim=-1).logical_or(sampled.terminal).all())
    keep_all = Trainer(TrainConfig(drop_dead_end_truncations=False), batch)
    assert keep_all.sample_index.tolist() == list(range(40))


def test_change_penalty_shift_moves_only_the_rewards_of_gap_changes() -> None:
    batch = _batch(50)
    rows = torch.arange(batch.size)
    batch.obs.gaps[rows, batch.action, 4] = (rows % 2).float()  # odd rows change gap
    shifted = shift_change_penalty(batch, -0.2)
    torch.testing.assert_close(shifted.reward - batch.reward, -0.2 * (rows % 2).float())
    assert shift_change_penalty(batch, 0.0) is batch
    trainer = Trainer(TrainConfig(change_penalty_shift=-0.2), batch)
    torch.testing.assert_close(trainer.data.reward, shifted.reward)
    with pytest.raises(ValueError, match="change_penalty_shift"):
        TrainConfig(change_penalty_shift=-0.2, network=NetworkConfig(mode="highlevel"))
    with pytest.raises(ValueError, match="change_penalty_shift"):
        TrainConfig(change_penalty_shift=float("nan"))


def test_only_dead_end_truncations_is_a_clear_error() -> None:
    batch = _batch(4)._replace(terminal=torch.zeros(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="dead-end truncation"):
        Trainer(TrainConfig(), _with_dead_ends(batch, [0, 1, 2, 3]))


def _run(tmp: Path | None, steps: int, total: int | None = None) -> Trainer:
    data = random_transitions(300, max_vehicles=5, max_gaps=4, seed=3)
    cfg = TrainConfig(steps=steps, lr=1e-3, tau=0.05, log_every=7, checkpoint_every=25, seed=11)
    trainer = Trainer(cfg, data, out_dir=tmp)
    trainer.train(steps=total, progress=False)
    return trainer


def test_resume_is_bit_exact(tmp_path: Path) -> None:
    n = 60
    straight = _run(None, 2 * n)
    _run(tmp_path, n)  # stops (and checkpoints) at step n
    torch.manual_seed(12345)  # disturb the global RNGs: the checkpoint must restore them
    data = random_transitions(300, max_vehicles=5, max_gaps=4, seed=3)
    cfg = TrainConfig(steps=2 * n, lr=1e-3, tau=0.05, log_every=7, checkpoint_every=25, seed=99)
    resumed = Trainer(cfg, data, out_dir=tmp_path)
    assert resumed.resume()
    assert resumed.step == n
    resumed.train(progress=False)
    for a, b in zip(straight.online.state_dict().values(), resumed.online.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(straight.target.state_dict().values(), resumed.target.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    s_opt, r_opt = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    for key in s_opt:
        assert torch.equal(s_opt[key]["exp_avg_sq"], r_opt[key]["exp_avg_sq"])
    # the log has one row per logged step, no duplicates from the resume
    with open(tmp_path / "train_log.csv") as handle:
        steps = [int(row["step"]) for row in csv.DictReader(handle)]
    assert steps == sorted(set(steps)) and steps[-1] == 2 * n
    assert list((tmp_path / "tb").iterdir())


def test_checkpoint_loads_with_weights_only_and_refuses_other_data(tmp_path: Path) -> None:
    trainer = _run(tmp_path, 30)
    ckpt = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert ckpt["step"] == 30
    torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert set(ckpt["rng"]) == {"sampler"}
    other = Trainer(trainer.config, random_transitions(300, max_vehicles=5, max_gaps=4, seed=4))
    with pytest.raises(CheckpointError, match="other data"):
        other.load_state(ckpt)
    wrong_net = Trainer(TrainConfig(network=NetworkConfig(head_hidden=(50, 50))), trainer.data)
    with pytest.raises(CheckpointError, match="network"):
        wrong_net.load_state(ckpt)


def test_load_checkpoint_refuses_what_is_not_a_checkpoint(tmp_path: Path) -> None:
    """Every way a path can fail to be a checkpoint is a CheckpointError naming it (the
    evaluation loads checkpoints with the same function)."""
    _run(tmp_path, 5)
    good = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    cases: list[tuple[Path, str]] = [
        (tmp_path / "missing.pt", "no such checkpoint file"),
        (tmp_path / "checkpoints", "is a directory"),
    ]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk junk junk")
    cases.append((junk, "is not a readable checkpoint"))
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    cases.append((empty, "is not a readable checkpoint"))
    for name, obj, message in (
        ("list.pt", [1, 2], "not an aql-map-checkpoint-v1 checkpoint"),
        ("other.pt", {"format": "other"}, "not an aql-map-checkpoint-v1 checkpoint"),
        ("bare.pt", {"format": good["format"]}, "lacks step, config, model"),
        ("cfg.pt", {**good, "config": {"steps": -3}}, "training config is invalid"),
    ):
        torch.save(obj, tmp_path / name)
        cases.append((tmp_path / name, message))
    for path, message in cases:
        with pytest.raises(CheckpointError, match=message) as info:
            load_checkpoint(path)
        assert str(path) in str(info.value)
        with pytest.raises(CheckpointError, match=re.escape(str(path))):  # the evaluation's entry point
            GapAgent.from_checkpoint(path)


def test_resume_from_junk_is_a_checkpoint_error(tmp_path: Path) -> None:
    trainer = _run(tmp_path, 5)
    (tmp_path / "checkpoints" / "last.pt").write_bytes(b"\x80\x02junk")
    with pytest.raises(CheckpointError, match=r"last\.pt is not a readable checkpoint"):
        Trainer(trainer.config, trainer.data, out_dir=tmp_path).resume()
    broken = {**trainer.state(), "data": {"size": 300}}  # malformed, not a KeyError
    with pytest.raises(CheckpointError, match="malformed"):
        trainer.load_state(broken)


def test_config_rejects_no_steps_and_a_nan_prior() -> None:
    with pytest.raises(ValueError, match=r"TrainConfig\.steps: invalid value 0"):
        TrainConfig(steps=0)
    net = NetworkConfig(gap_dim=6, planner_prior=float("nan"))  # NetworkConfig lets it through
    with pytest.raises(ValueError, match=r"TrainConfig\.network\.planner_prior: invalid value nan"):
        TrainConfig(network=net)


def test_huber_loss_grad_clip_and_config_validation() -> None:
    data = _batch(64)
    cfg = TrainConfig(steps=20, loss="huber", grad_clip=0.5, log_every=5)
    result = Trainer(cfg, data).train(progress=False)
    assert result.step == 20 and result.final_loss == result.final_loss  # not NaN
    with pytest.raises(ValueError, match="loss"):
        TrainConfig(loss="l1")
    with pytest.raises(ValueError, match="tau"):
        TrainConfig(tau=2.0)
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()


def test_agents_pick_masked_in_actions(tmp_path: Path) -> None:
    for mode, agent_cls in (("options", OptionsAgent), ("highlevel", HighLevelAgent)):
        data = random_transitions(64, max_vehicles=4, max_gaps=5, mode=mode, seed=1)
        cfg = with_mode(TrainConfig(steps=5, log_every=5, checkpoint_every=5), mode)
        ckpt = Trainer(cfg, data, out_dir=tmp_path / mode).train(progress=False).checkpoint
        assert ckpt is not None
        agent = GapAgent.from_checkpoint(ckpt)
        assert agent.network_mode == mode
        agent_cls.from_checkpoint(ckpt)
        other = HighLevelAgent if agent_cls is OptionsAgent else OptionsAgent
        with pytest.raises(ValueError, match="needs"):
            other.from_checkpoint(ckpt)
        for i in range(20):
            obs = {k: v[i].numpy() for k, v in data.obs._asdict().items()}
            a = agent.act(obs)
            assert obs["action_mask"][a]
        obs["action_mask"] = obs["action_mask"] * 0
        with pytest.raises(NoProposalError):
            agent.act(obs)


def test_data_change_penalty_reads_one_recorded_value(tmp_path: Path) -> None:
    from rlselect.dataset import DatasetError, write_metadata
    from rlselect.trainer import data_change_penalty

    for name, p in (("a", -0.01), ("b", -0.01), ("c", -0.05)):
        (tmp_path / name).mkdir()
        write_metadata(tmp_path / name, {"mode": "options", "env": {"change_penalty": p}})
    assert data_change_penalty([tmp_path / "a", tmp_path / "b"]) == -0.01
    with pytest.raises(DatasetError, match="change_penalty"):
        data_change_penalty([tmp_path / "a", tmp_path / "c"])


def test_recorded_discount_is_read_once_for_all_datasets(tmp_path: Path) -> None:
    from rlselect.dataset import DatasetError, write_metadata
    from rlselect.trainer import data_discount

    for name, g in (("a", 0.99), ("b", 0.99), ("c", 0.9)):
        (tmp_path / name).mkdir()
        write_metadata(tmp_path / name, {"mode": "options", "env": {"gamma": g}})
    assert data_discount([tmp_path / "a", tmp_path / "b"]) == 0.99
    with pytest.raises(DatasetError, match=r"--rediscount needs one recorded env\.gamma"):
        data_discount([tmp_path / "a", tmp_path / "c"])


def test_rediscount_is_exact_for_equal_interval_rewards() -> None:
    from rlselect.trainer import option_discount_sum, rediscount_options

    k = torch.tensor([1.0, 2.0, 4.0, 7.0])
    r = torch.tensor([0.8, 0.5, 0.9, 0.7])  # the same reward in every interval of the option
    stored = r * torch.tensor([sum(0.99**i for i in range(int(n))) for n in k])
    data = _batch(4)._replace(reward=stored, duration=k)
    out = rediscount_options(data, 0.99, 0.9)
    expected = r * torch.tensor([sum(0.9**i for i in range(int(n))) for n in k])
    torch.testing.assert_close(out.reward, expected)
    assert out.reward[0] == data.reward[0]  # a one-interval option keeps its reward
    torch.testing.assert_close(option_discount_sum(k, 1.0), k)
    assert rediscount_options(data, 0.99, 0.99) is data


def test_trainer_trains_on_rediscounted_rewards() -> None:
    from rlselect.trainer import rediscount_options

    data = _batch(32)
    trainer = Trainer(TrainConfig(gamma=0.9, data_gamma=0.99), data)
    torch.testing.assert_close(trainer.data.reward, rediscount_options(data, 0.99, 0.9).reward)
    assert torch.equal(Trainer(TrainConfig(gamma=0.9), data).data.reward, data.reward)
    with pytest.raises(ValueError, match="data_gamma"):
        TrainConfig(data_gamma=1.5)
    hl = random_transitions(16, max_vehicles=3, mode="highlevel", seed=3)._replace(duration=torch.ones(16))
    hl_trainer = Trainer(TrainConfig(gamma=0.9, data_gamma=0.99, network=NetworkConfig(mode="highlevel")), hl)
    assert torch.equal(hl_trainer.data.reward, hl.reward)  # one-interval steps: nothing to re-discount


def test_trainer_leaves_the_global_random_state_alone() -> None:
    import random

    import numpy as np

    random.seed(1)
    np.random.seed(1)  # noqa: NPY002 - the global state is what is checked
    torch.manual_seed(1)
    before = (random.random(), np.random.random(), torch.rand(1).item())  # noqa: NPY002
    random.seed(1)
    np.random.seed(1)  # noqa: NPY002
    torch.manual_seed(1)
    data = random_transitions(200, max_vehicles=5, max_gaps=4, seed=2)
    first = Trainer(TrainConfig(steps=5, seed=3), data)
    first.train(progress=False)
    after = (random.random(), np.random.random(), torch.rand(1).item())  # noqa: NPY002
    assert after == before
    # ... and the seed alone still fixes the initial weights.
    second = Trainer(TrainConfig(steps=5, seed=3), data)
    third = Trainer(TrainConfig(steps=5, seed=4), data)
    w2, w3 = (next(t.online.parameters()) for t in (second, third))
    assert not torch.equal(w2, w3)
    assert torch.equal(w2, next(Trainer(TrainConfig(seed=3), data).online.parameters()))


def test_data_value_offset_is_the_mean_interval_reward_over_one_minus_gamma() -> None:
    from rlselect.trainer import data_value_offset, option_discount_sum, parse_value_offset

    k = torch.tensor([1.0, 3.0, 5.0, 2.0])
    data = _batch(4)._replace(reward=0.8 * option_discount_sum(k, 0.99), duration=k)  # 0.8 per interval
    assert data_value_offset(data, 0.99, 0.99) == pytest.approx(80.0)
    assert data_value_offset(data, 0.99, 0.95) == pytest.approx(16.0)  # the scale under another gamma
    assert parse_value_offset("auto", data, 0.99, 0.99) == pytest.approx(80.0)
    assert parse_value_offset("12.5", data, 0.99, 0.99) == 12.5
    for bad in ("high", "inf"):
        with pytest.raises(ValueError, match="--value-offset"):
            parse_value_offset(bad, data, 0.99, 0.99)
    with pytest.raises(ValueError, match="gamma < 1"):
        data_value_offset(data, 0.99, 1.0)
    labels = data._replace(terminal=torch.ones(4, dtype=torch.bool))  # rollout labels: no future
    assert data_value_offset(labels, 0.99, 0.99) == pytest.approx(float(labels.reward.mean()))


# ----------------------------------------------------------------------------- the commit order


def _write_dataset(root: Path, chunks: Sequence[tuple[int, int]], seed: int) -> None:
    """A dataset whose manifest lists ``chunks``, (episode index, content) pairs, in that order
    (commit order); content ``c`` is ``3 + c`` random rows drawn from ``(seed, c)``."""
    import numpy as np

    from rlselect.dataset import (
        OBS_DTYPES,
        OBS_KEYS,
        Manifest,
        chunk_schema,
        commit_chunk,
        write_chunk,
        write_manifest,
        write_metadata,
    )

    manifest = Manifest()
    for episode, content in chunks:
        rows = random_transitions(3 + content, max_vehicles=5, max_gaps=4, seed=1000 * seed + content)
        arrays = {
            f"{prefix}/{key}": tensor.numpy().astype(OBS_DTYPES[key])
            for prefix, obs in (("obs", rows.obs), ("next_obs", rows.next_obs))
            for key, tensor in zip(OBS_KEYS, obs, strict=True)
        }
        arrays |= {"action": rows.action.numpy(), "reward": rows.reward.numpy(),
                   "duration": rows.duration.numpy(), "terminal": rows.terminal.numpy(),
                   "truncated": np.zeros(rows.size, dtype=bool)}  # fmt: skip
        manifest = commit_chunk(manifest, write_chunk(root, episode, content, arrays), chunk_schema(arrays))
    write_manifest(root, manifest)
    write_metadata(root, {"mode": "options"})


def test_a_checkpoint_of_the_commit_ordered_rows_resumes_bit_exactly(tmp_path: Path) -> None:
    """Before the episode-order loader, chunks were read in commit order, and checkpoints hold the
    fingerprint of those rows: resuming one continues on them, bit-exactly, with a note."""
    from rlselect.dataset import load_tensors

    commit = (2, 0, 3, 1)  # the order parallel workers committed episodes 0..3 in
    roots, before = [tmp_path / "a", tmp_path / "b"], [tmp_path / "a_old", tmp_path / "b_old"]
    for seed, (root, old_root) in enumerate(zip(roots, before, strict=True)):
        _write_dataset(root, [(e, e) for e in commit], seed)
        _write_dataset(old_root, list(enumerate(commit)), seed)  # episode order = that commit order
    data = load_tensors(roots)  # episode order
    old = load_tensors(before)  # the rows the loader gave before the episode order
    assert not torch.equal(data.reward, old.reward)
    order = commit_order(roots)
    assert torch.equal(data.index(order).reward, old.reward)
    for a, b in zip(data.index(order).obs, old.obs, strict=True):
        assert torch.equal(a, b)

    n = 40
    cfg = TrainConfig(steps=2 * n, lr=1e-3, tau=0.05, log_every=7, checkpoint_every=25, seed=11)
    straight = Trainer(cfg, old)
    straight.train(progress=False)
    run = tmp_path / "run"
    Trainer(cfg, old, out_dir=run).train(steps=n, progress=False)  # the old run, stopped at n

    def build(rows: TransitionTensors) -> Trainer:
        return Trainer(cfg, rows, out_dir=run)

    with pytest.raises(CheckpointError, match="other data"):  # what broke
        build(data).resume()
    trainer, resumed, note = resume_trainer(build(data), build, data, roots)
    assert resumed and trainer.step == n
    assert note is not None and "commit order" in note and str(run / "checkpoints" / "last.pt") in note
    trainer.train(progress=False)
    for mine, theirs in ((trainer.online, straight.online), (trainer.target, straight.target)):
        for a, b in zip(mine.state_dict().values(), theirs.state_dict().values(), strict=True):
            assert torch.equal(a, b)
    s_opt, r_opt = straight.optimizer.state_dict()["state"], trainer.optimizer.state_dict()["state"]
    for key in s_opt:
        assert torch.equal(s_opt[key]["exp_avg"], r_opt[key]["exp_avg"])
    # resumed again (its checkpoints keep the commit order's fingerprint), and to more steps
    more = replace(cfg, steps=2 * n + 5)
    again = resume_trainer(
        Trainer(more, data, out_dir=run), lambda r: Trainer(more, r, out_dir=run), data, roots
    )
    assert again.resumed and again.note is not None and again.trainer.step == 2 * n
    # other rows are still refused; a checkpoint of the episode order resumes without a note
    other = data._replace(reward=data.reward + 1.0)
    with pytest.raises(CheckpointError, match="other data"):
        resume_trainer(build(other), build, other, roots)
    fresh = tmp_path / "fresh"
    Trainer(cfg, data, out_dir=fresh).train(steps=n, progress=False)
    plain = resume_trainer(Trainer(cfg, data, out_dir=fresh), build, data, roots)
    assert plain.resumed and plain.note is None and plain.trainer.step == n
    bare = resume_trainer(Trainer(cfg, data), build, data, roots)  # no out_dir: nothing to resume
    assert not bare.resumed and bare.note is None and bare.trainer.step == 0
