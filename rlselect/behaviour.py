"""Behaviour policies of data collection (paper "Training data").

The options agent's data uses :class:`RandomOptionPolicy` (uniform over the proposed gaps at
every decision; the paper's policy) or, with ``greedy_fraction`` > 0,
:class:`MixedGreedyOptionPolicy` (an extension: each decision follows the greedy agent with
that probability, else the uniform draw); the high-level agent's data uses
:class:`PersistentRandomPolicy`, which keeps the previous action with probability
``persistence`` (if it is still possible) and otherwise draws uniformly among the possible
actions, so that complete 3 s lane changes appear in the data. Each policy draws from its own
stream of the episode seed (:func:`make_policy`), so an episode is reproducible from its seed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from rlselect.collect_config import CollectConfig, CollectError

NDArrayInt = np.ndarray[Any, np.dtype[np.intp]]


def valid_actions(obs: Mapping[str, Any]) -> NDArrayInt:
    """Indices of the proposed actions, ``(n,)``: where ``obs["action_mask"]`` is non-zero."""
    return np.flatnonzero(np.asarray(obs["action_mask"]) != 0)


class BehaviourPolicy(Protocol):
    """A data-collection policy: observation and the environment's ``info`` in, action out."""

    def reset(self) -> None:
        """Start of an episode."""
        ...

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        """An action with ``obs["action_mask"][action] == 1`` (0 if nothing is proposed)."""
        ...


class RandomOptionPolicy:
    """Uniform over the proposed actions (0 if nothing is proposed)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def reset(self) -> None:
        """Start of an episode (no state)."""

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = valid_actions(obs)
        return int(self.rng.choice(valid)) if valid.size else 0


class MixedGreedyOptionPolicy:
    """With probability ``greedy_fraction`` the greedy agent's gap (the fastest planned
    trajectory, :class:`rlselect.agents.GreedyAgent`), otherwise uniform over the proposals.

    Needs ``info["proposals"]`` (the options environment's info). Each decision first draws
    u ~ U(0, 1) from the episode's policy stream, so the episode stays reproducible from its
    seed; u < ``greedy_fraction`` takes the greedy gap.
    """

    def __init__(self, rng: np.random.Generator, greedy_fraction: float) -> None:
        from rlselect.agents import GreedyAgent

        self.rng = rng
        self.greedy_fraction = float(greedy_fraction)
        self._greedy = GreedyAgent()

    def reset(self) -> None:
        """Start of an episode (no state)."""

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = valid_actions(obs)
        if not valid.size:
            return 0
        if self.rng.random() < self.greedy_fraction:
            if info is None:
                raise CollectError("MixedGreedyOptionPolicy needs the environment's info (proposals)")
            return self._greedy.act(obs, info)
        return int(self.rng.choice(valid))


class PersistentRandomPolicy:
    """Keeps the previous action with probability ``persistence`` if it is still possible,
    otherwise uniform over the possible actions (0 if none)."""

    def __init__(self, rng: np.random.Generator, persistence: float) -> None:
        self.rng = rng
        self.persistence = persistence
        self.previous: int | None = None

    def reset(self) -> None:
        """Forget the previous action."""
        self.previous = None

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = valid_actions(obs)
        keep = self.rng.random() < self.persistence
        if self.previous is not None and keep and self.previous in valid:
            return self.previous
        self.previous = int(self.rng.choice(valid)) if valid.size else 0
        return self.previous


def make_policy(config: CollectConfig, seed: int) -> BehaviourPolicy:
    """The behaviour policy of ``config.mode`` with its own stream from the episode seed."""
    rng = np.random.default_rng([seed, 1])
    if config.mode == "highlevel":
        return PersistentRandomPolicy(rng, config.persistence)
    if config.greedy_fraction > 0.0:
        return MixedGreedyOptionPolicy(rng, config.greedy_fraction)
    return RandomOptionPolicy(rng)
