"""Tensor batches shared by the dataset loader, the networks and the trainer."""

from __future__ import annotations

from typing import NamedTuple

import torch


class ObsTensors(NamedTuple):
    """A batch of observations (docs/architecture.md) as tensors, leading batch dimension B.

    ``ego`` float32 (B, 3); ``vehicles`` float32 (B, V, 3); ``vehicles_mask`` bool (B, V);
    ``gaps`` float32 (B, G, 5); ``action_mask`` bool (B, G) for options, (B, 3) high-level.
    """

    ego: torch.Tensor
    vehicles: torch.Tensor
    vehicles_mask: torch.Tensor
    gaps: torch.Tensor
    action_mask: torch.Tensor


class TransitionTensors(NamedTuple):
    """A dataset (or a sampled mini-batch) as torch tensors with leading dimension N (or B).

    ``action`` int64 (N,), ``reward`` float32 (N,), ``duration`` float32 (N,) [intervals],
    ``terminal`` bool (N,).
    """

    obs: ObsTensors
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: ObsTensors
    duration: torch.Tensor
    terminal: torch.Tensor

    @property
    def size(self) -> int:
        """Number of transitions."""
        return int(self.action.shape[0])

    def index(self, idx: torch.Tensor) -> TransitionTensors:  # type: ignore[override]
        """Rows ``idx`` (int64, (B,)) of every tensor."""
        return TransitionTensors(
            obs=ObsTensors(*(t.index_select(0, idx) for t in self.obs)),
            action=self.action.index_select(0, idx),
            reward=self.reward.index_select(0, idx),
            next_obs=ObsTensors(*(t.index_select(0, idx) for t in self.next_obs)),
            duration=self.duration.index_select(0, idx),
            terminal=self.terminal.index_select(0, idx),
        )
