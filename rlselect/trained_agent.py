"""Trained agents (paper Algorithm 2): score the proposals with the learned Q, take the argmax."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

import numpy as np
import torch
from numpy.typing import NDArray

from rlselect.network import NetworkConfig, ObsTensors, QNetwork, build_network, greedy_actions
from rlselect.train_checkpoint import load_checkpoint
from rlselect.train_config import TrainConfig


class NoProposalError(ValueError):
    """The observation proposes no action (its ``action_mask`` is all zero)."""


def read_checkpoint(path: Path) -> tuple[dict[str, Any], TrainConfig]:
    """A trainer checkpoint and its :class:`TrainConfig`; :class:`CheckpointError` (one line,
    naming ``path``) when ``path`` is missing, a directory, or any file that is not one
    (:func:`rlselect.train_checkpoint.load_checkpoint` makes every check)."""
    ckpt = load_checkpoint(Path(path))
    return ckpt, TrainConfig.from_dict(ckpt["config"])


def checkpoint_network(path: Path) -> NetworkConfig:
    """The network config of the trainer checkpoint ``path`` (:func:`read_checkpoint`)."""
    return read_checkpoint(path)[1].network


def obs_batch(obs: Mapping[str, Any]) -> ObsTensors:
    """One observation dict (docs/architecture.md) -> an ObsTensors batch of size 1."""

    def arr(key: str, dtype: type[np.generic]) -> torch.Tensor:
        return torch.from_numpy(np.asarray(obs[key], dtype=dtype)).unsqueeze(0)

    return ObsTensors(
        ego=arr("ego", np.float32),
        vehicles=arr("vehicles", np.float32),
        vehicles_mask=arr("vehicles_mask", np.float32) != 0,
        gaps=arr("gaps", np.float32),
        action_mask=arr("action_mask", np.float32) != 0,
    )


class GapAgent:
    """Greedy policy of a trained Q-network (Algorithm 2), no exploration.

    Serves both networks: the options network (q over the proposed gaps, shape (max_gaps,))
    and the high-level one (q over keep / left / right, shape (3,)); the checkpoint says which.
    """

    mode: str = ""
    """If set, the only network mode this class accepts."""

    def __init__(self, network: QNetwork) -> None:
        if self.mode and network.config.mode != self.mode:
            raise ValueError(
                f"{type(self).__name__} needs a {self.mode!r} network, got {network.config.mode!r}"
            )
        self.network = network.eval()

    @property
    def network_mode(self) -> str:
        """ "options" or "highlevel"."""
        return self.network.config.mode

    @classmethod
    def from_checkpoint(cls, path: Path) -> Self:
        """Load the online network of a trainer checkpoint (``weights_only=True``);
        :class:`CheckpointError` for a file that is not one (:func:`read_checkpoint`)."""
        ckpt, train_config = read_checkpoint(Path(path))
        network = build_network(train_config.network)
        network.load_state_dict(ckpt["model"])
        return cls(network)

    def q_values(self, obs: Mapping[str, Any]) -> NDArray[np.float32]:
        """q of every action, (A,) float32; actions masked out by ``action_mask`` are ``-inf``."""
        with torch.inference_mode():
            q = self.network(obs_batch(obs))[0]
        return q.numpy().astype(np.float32)

    def act(self, obs: Mapping[str, Any]) -> int:
        """Index of the proposed action with the highest q.

        Raises :class:`NoProposalError` if nothing is proposed.
        """
        with torch.inference_mode():
            actions, valid = greedy_actions(self.network(obs_batch(obs)))
        if not bool(valid[0]):
            raise NoProposalError("the observation's action_mask proposes no action")
        return int(actions[0])

    def __call__(self, obs: Mapping[str, Any]) -> int:
        return self.act(obs)


class HighLevelAgent(GapAgent):
    """High-level agent: picks keep (0) / left (1) / right (2) among the possible ones."""

    mode = "highlevel"


class OptionsAgent(GapAgent):
    """Options agent only: refuses a high-level checkpoint."""

    mode = "options"
