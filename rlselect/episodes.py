"""One episode of collection: the behaviour policy's transitions, counterfactual branches,
rollout labels, written as one atomic chunk (paper "Training data"; extensions in
``docs/learner.md``).

:func:`run_episode` is all a simulator (a Ray actor or the driver itself, ``--workers 0``) does
with a task: its chunk depends on the task's seed alone, never on which process ran it or when.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rlselect.behaviour import make_policy, valid_actions
from rlselect.collect_config import CollectConfig, CollectError, EpisodeTask, reset_options
from rlselect.dataset_chunks import EpisodeBuffer, chunk_schema, write_chunk
from rlselect.dataset_format import ChunkRecord
from rlselect.environments import EnvLike


def _copy_obs(obs: Mapping[str, Any]) -> dict[str, Any]:
    return {k: np.array(v, copy=True) for k, v in obs.items()}


class BranchingEnv(Protocol):
    """An environment that can save a decision state and go back to it
    (:class:`sim.env.HighwayEnv`)."""

    @property
    def can_snapshot(self) -> bool:
        """Whether a snapshot can be taken now."""
        ...

    def snapshot(self) -> Any:
        """Save the current decision state."""
        ...

    def restore(self, snapshot: Any) -> Any:
        """Go back to ``snapshot``; returns its observation."""
        ...


def branching_env(env: EnvLike) -> BranchingEnv:
    """The snapshot-capable environment under ``env`` (its ``unwrapped``, else itself).

    Raises:
        CollectError: it has no ``snapshot``/``restore``.
    """
    inner: Any = getattr(env, "unwrapped", env)
    if not all(hasattr(inner, name) for name in ("can_snapshot", "snapshot", "restore")):
        raise CollectError(
            f"branch_actions > 0 needs an environment with can_snapshot/snapshot/restore; "
            f"{type(inner).__name__} has none"
        )
    branching: BranchingEnv = inner
    return branching


def branch_choices(obs: Mapping[str, Any], action: int, limit: int, rng: np.random.Generator) -> list[int]:
    """Up to ``limit`` proposed actions other than ``action``, uniformly without replacement
    (in increasing order)."""
    others = [int(a) for a in valid_actions(obs) if int(a) != int(action)]
    if len(others) <= limit:
        return others
    return sorted(int(a) for a in rng.choice(others, size=limit, replace=False))


@dataclass(frozen=True, slots=True)
class RolloutReturn:
    """The outcome of one rollout of :func:`rollout_returns`."""

    value: float
    """Discounted return G [reward units]."""
    seconds: float
    """Simulated time the rollout covered [s] (``horizon`` or more, less if the episode ended)."""
    episode_ended: bool
    """The episode ended (terminated or truncated) within the rollout."""


class ContinuationPolicy(Protocol):
    """What drives a rollout after its first option (e.g. :class:`rlselect.agents.GreedyAgent`)."""

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> int:
        """The action at a decision."""
        ...


def rollout_returns(
    env: EnvLike,
    obs: Mapping[str, Any],
    info: Mapping[str, Any],
    actions: Sequence[int],
    horizon: float,
    continuation: ContinuationPolicy,
    gamma: float | None = None,
) -> dict[int, RolloutReturn]:
    """Return of each of ``actions`` over ``horizon`` seconds, from a snapshot of the decision.

    Each action's rollout restores the snapshot, steps the action, then lets ``continuation``
    choose until ``horizon`` [s] of 1-s intervals have passed or the episode ends:
    ``G(a) = sum_t gamma^t r_t`` over the rollout's intervals t = 0, 1, ... (the options
    discounting of paper Eq. 5, carried across the options of the rollout). ``gamma``: the
    environment's discount when ``None``. The environment is left restored at the decision
    (``obs`` and ``info`` are that decision's observation and info). A restore restarts SUMO
    from the saved state (:meth:`sim.env.HighwayEnv.restore`), so a rollout is one sample of
    the traffic's future, not a replay. Returns ``{action: RolloutReturn}``.

    Raises:
        CollectError: the environment cannot snapshot (:func:`branching_env`) or ``horizon`` <= 0.
    """
    if not horizon > 0.0:
        raise CollectError(f"rollout horizon must be > 0 s, got {horizon!r}")
    brancher = branching_env(env)
    if gamma is None:
        gamma = _env_gamma(brancher)
    snapshot = brancher.snapshot()
    returns: dict[int, RolloutReturn] = {}
    for action in actions:
        brancher.restore(snapshot)
        a = int(action)
        total, elapsed, ended = 0.0, 0.0, False
        while True:
            step_obs, reward, terminated, truncated, step_info = env.step(a)
            total += gamma**elapsed * float(reward)
            elapsed += float(step_info.get("duration", 1.0))
            ended = bool(terminated or truncated)
            if ended or elapsed >= horizon - 1e-9:
                break
            a = continuation.act(step_obs, step_info)
        returns[int(action)] = RolloutReturn(total, elapsed, ended)
    brancher.restore(snapshot)
    return returns


def _env_gamma(env: Any) -> float:
    """The discount of ``env.config`` (a config object or a mapping with ``gamma``)."""
    config = getattr(env, "config", None)
    gamma = config.get("gamma") if isinstance(config, Mapping) else getattr(config, "gamma", None)
    if gamma is None:
        raise CollectError(f"{type(env).__name__} has no config.gamma: pass the rollout's gamma")
    return float(gamma)


class _RolloutLabeller:
    """Stores the rollout labels of a decision (``CollectConfig.rollout_horizon``)."""

    def __init__(self, env: EnvLike, horizon: float) -> None:
        from rlselect.agents import GreedyAgent

        self.env, self.horizon = env, horizon
        self.brancher = branching_env(env)
        self.continuation = GreedyAgent()

    def label(self, obs: Mapping[str, Any], info: Mapping[str, Any], buffer: EpisodeBuffer) -> None:
        """One terminal transition per proposed action, reward = its rollout return; nothing
        when fewer than two gaps are proposed (no choice to learn) or a rollout reached the
        episode's end."""
        actions = [int(a) for a in valid_actions(obs)]
        if len(actions) < 2 or not self.brancher.can_snapshot:
            return
        returns = rollout_returns(self.env, obs, info, actions, self.horizon, self.continuation)
        if any(r.episode_ended for r in returns.values()):
            return
        for action, r in returns.items():
            buffer.add(obs, action, r.value, obs, r.seconds, True, False)


def run_episode(
    env: EnvLike,
    task: EpisodeTask,
    config: CollectConfig,
    root: Path,
    progress: Callable[[int], None] | None = None,
) -> tuple[ChunkRecord, dict[str, Any]]:
    """Drive one episode with the behaviour policy and write it as an atomic chunk.

    ``progress(n)`` is called with the running transition count. Returns the chunk record
    and its schema.
    """
    policy = make_policy(config, task.seed)
    policy.reset()
    brancher = branching_env(env) if config.branch_actions > 0 else None
    branch_rng = np.random.default_rng([task.seed, 2])
    labeller = _RolloutLabeller(env, config.rollout_horizon) if config.rollout_horizon > 0 else None
    obs, info = env.reset(seed=task.seed, options=reset_options(task))
    obs = _copy_obs(obs)
    buffer = EpisodeBuffer()
    decisions = 0
    while True:
        action = policy(obs, info)
        decisions += 1
        capped = config.max_episode_transitions is not None and decisions >= config.max_episode_transitions
        if labeller is not None:
            labeller.label(obs, info, buffer)
        others = [] if brancher is None else branch_choices(obs, action, config.branch_actions, branch_rng)
        if brancher is not None and others and brancher.can_snapshot:
            # Every action of this decision, the behaviour action last, starts from the restored
            # snapshot, so all of them meet the same sample of the traffic.
            snapshot = brancher.snapshot()
            for other in others:
                brancher.restore(snapshot)
                b_obs, b_reward, b_term, b_trunc, b_info = env.step(other)
                buffer.add(obs, other, float(b_reward), _copy_obs(b_obs), float(b_info.get("duration", 1.0)),
                           bool(b_term), bool(b_trunc) or capped)  # fmt: skip
            brancher.restore(snapshot)
        next_obs, reward, terminated, truncated, info = env.step(action)
        next_obs = _copy_obs(next_obs)
        duration = float(info.get("duration", 1.0))
        if labeller is None:
            buffer.add(obs, action, float(reward), next_obs, duration, bool(terminated),
                       bool(truncated) or capped)  # fmt: skip
        if progress is not None:
            progress(len(buffer))
        if terminated or truncated or capped:
            break
        obs = next_obs
    arrays = buffer.arrays(template=obs)
    record = write_chunk(root, task.index, task.seed, arrays)
    return record, chunk_schema(arrays)
