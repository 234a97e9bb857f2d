"""DeepSets Q-networks of AQL-MAP (paper Table I, Fig. "AQL-MAP network architecture").

``phi`` embeds every surrounding vehicle, a masked sum pools the embeddings (permutation
invariant, padding invariant), ``rho`` maps the pooled vector to the dynamic state
representation. The options network's Q-head scores each proposed gap from
``concat(rho, ego, gap)`` -- all gaps of a batch in one broadcast pass; the high-level
network's head maps ``concat(rho, ego)`` to the three actions (keep, left, right).
Masked actions get ``-inf`` so they never win a max / argmax.

``NetworkConfig.dueling`` (an extension, off by default; ``docs/learner.md``) splits the
options network's q into a state value and a per-gap advantage centred over the proposals
(Wang et al. 2016, "Dueling network architectures"):
``q(s, g) = V(s) + A(s, g) - mean_{g' proposed in s} A(s, g')``.

``NetworkConfig.planner_prior`` (an extension, off by default) adds a fixed, model-based
prior to every gap's q: the reward of driving the gap's planned trajectory for ``w`` decision
intervals, ``Phi(s, g) = w * min(1, v_g / v_des)`` with ``v_g`` the planned mean speed (the
sixth gap feature, ``sim.HighwayConfig.gap_speed_feature``). The network then learns the
residual ``Q - Phi``; the Bellman targets and the optimum are unchanged, only the starting
point and the function class move (a known offset, as in potential-based advice).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from rlselect.batch import ObsTensors

MODES: tuple[str, ...] = ("options", "highlevel")
PLANNED_SPEED_COLUMN = 5
"""Gap feature column of the planned mean speed, ``(v_g - v_ego) / v_des`` (sim's 6th feature)."""
EGO_SPEED_COLUMN = 0
"""Ego feature column of the speed, ``v_ego / v_des``."""

__all__ = [
    "MODES",
    "PLANNED_SPEED_COLUMN",
    "DeepSetEncoder",
    "GapQNetwork",
    "HighLevelQNetwork",
    "NetworkConfig",
    "ObsTensors",
    "QNetwork",
    "build_network",
    "greedy_actions",
    "mlp",
]


@dataclass(frozen=True, slots=True)
class NetworkConfig:
    """Layer sizes; defaults are the paper's Table I."""

    mode: str = "options"
    """"options" (one q per proposed gap) or "highlevel" (keep / left / right)."""
    vehicle_dim: int = 3
    """Features per surrounding vehicle."""
    ego_dim: int = 3
    """Ego static features."""
    gap_dim: int = 5
    """Features per gap."""
    phi_hidden: int = 20
    phi_out: int = 80
    rho_hidden: int = 80
    rho_out: int = 20
    head_hidden: tuple[int, ...] = (100, 100)
    """FC1 / FC2 of the Q-head."""
    n_highlevel_actions: int = 3
    dueling: bool = False
    """Options network only: q = V(s) + A(s, g) - mean of A over the proposed gaps (extension)."""
    planner_prior: float = 0.0
    """Options network only: weight w [decision intervals] of the prior w * min(1, v_g / v_des)
    added to q (extension; needs gap_dim >= 6, the planned-speed feature). 0: off (paper)."""
    value_offset: float = 0.0
    """Constant [reward units] added to every q of both networks (an extension): the layers learn
    ``q - value_offset``, so they need not grow to the value scale ~ mean reward / (1 - gamma)
    first (``rlselect.trainer.data_value_offset``). 0: off (paper)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"NetworkConfig.mode: {self.mode!r} is not one of {MODES}")
        sizes = (
            *(self.vehicle_dim, self.ego_dim, self.gap_dim, self.phi_hidden, self.phi_out),
            *(self.rho_hidden, self.rho_out, *self.head_hidden, self.n_highlevel_actions),
        )
        if any(int(s) <= 0 for s in sizes):
            raise ValueError(f"NetworkConfig: every size must be positive, got {self}")
        if self.dueling and self.mode != "options":
            raise ValueError("NetworkConfig.dueling: only the options network has a dueling variant")
        if not math.isfinite(self.value_offset):
            raise ValueError(f"NetworkConfig.value_offset: must be finite, got {self.value_offset}")
        if self.planner_prior < 0:
            raise ValueError(f"NetworkConfig.planner_prior: must be >= 0, got {self.planner_prior}")
        if self.planner_prior > 0 and (self.mode != "options" or self.gap_dim <= PLANNED_SPEED_COLUMN):
            raise ValueError(
                "NetworkConfig.planner_prior: needs the options network with the planned-speed gap "
                f"feature (gap_dim >= {PLANNED_SPEED_COLUMN + 1}), got mode {self.mode!r}, "
                f"gap_dim {self.gap_dim}"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON / checkpoint friendly form."""
        data = asdict(self)
        data["head_hidden"] = list(self.head_hidden)
        return data

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> NetworkConfig:
        """Inverse of :meth:`to_dict`."""
        values = dict(data)
        values["head_hidden"] = tuple(int(v) for v in values.get("head_hidden", (100, 100)))
        return NetworkConfig(**values)


def mlp(sizes: tuple[int, ...], final_relu: bool) -> nn.Sequential:
    """Linear layers ``sizes[0] -> ... -> sizes[-1]`` with ReLU between (and after, if asked)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class DeepSetEncoder(nn.Module):
    """``rho(sum_j mask_j * phi(vehicle_j))``: (B, V, vehicle_dim), (B, V) -> (B, rho_out)."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.phi = mlp((config.vehicle_dim, config.phi_hidden, config.phi_out), final_relu=True)
        self.rho = mlp((config.phi_out, config.rho_hidden, config.rho_out), final_relu=True)

    def forward(self, vehicles: torch.Tensor, vehicles_mask: torch.Tensor) -> torch.Tensor:
        # phi runs on the real vehicles only (packed), their embeddings are summed per row:
        # padding costs no compute and cannot leak into the sum.
        rows = vehicles_mask.nonzero()[:, 0]  # (n_real,) batch index of each real vehicle
        embedded = self.phi(vehicles[vehicles_mask])  # (n_real, phi_out)
        pooled = embedded.new_zeros((vehicles.shape[0], embedded.shape[-1]))
        pooled = pooled.index_add(0, rows, embedded)  # (B, phi_out)
        result: torch.Tensor = self.rho(pooled)
        return result


class GapQNetwork(nn.Module):
    """Options network: q for every gap, (B, G), masked gaps ``-inf``."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DeepSetEncoder(config)
        width = config.rho_out + config.ego_dim + config.gap_dim
        self.head = mlp((width, *config.head_hidden, 1), final_relu=False)
        self.value: nn.Sequential | None = None
        """Dueling only: V(s) from ``concat(rho, ego)``, same hidden sizes as the head."""
        if config.dueling:
            self.value = mlp((config.rho_out + config.ego_dim, *config.head_hidden, 1), final_relu=False)

    def state_features(self, obs: ObsTensors) -> torch.Tensor:
        """``concat(rho(sum phi(vehicles)), ego)``, (B, rho_out + ego_dim)."""
        return torch.cat((self.encoder(obs.vehicles, obs.vehicles_mask), obs.ego), dim=-1)

    def forward(self, obs: ObsTensors) -> torch.Tensor:
        """q of every gap, (B, G); the head runs on the proposed gaps only, the rest is -inf."""
        state = self.state_features(obs)  # (B, S)
        n_gaps = obs.gaps.shape[1]
        pairs = torch.cat((state.unsqueeze(1).expand(-1, n_gaps, -1), obs.gaps), dim=-1)
        q_valid = self.head(pairs[obs.action_mask]).squeeze(-1)  # (n_proposed,)
        if self.value is not None:
            q = self._dueling(state, obs.action_mask, q_valid)
        else:
            q = torch.full(obs.action_mask.shape, float("-inf"), dtype=q_valid.dtype)
            q = q.masked_scatter(obs.action_mask, q_valid)
        if self.config.planner_prior > 0:
            q = q + self.prior(obs)  # -inf stays -inf where not proposed
        return q + self.config.value_offset

    def prior(self, obs: ObsTensors) -> torch.Tensor:
        """The planner prior ``w * min(1, v_g / v_des)`` of every gap, (B, G); 0 when off."""
        w = self.config.planner_prior
        if w <= 0:
            return torch.zeros(obs.action_mask.shape, dtype=obs.gaps.dtype)
        speed = obs.gaps[..., PLANNED_SPEED_COLUMN] + obs.ego[:, EGO_SPEED_COLUMN : EGO_SPEED_COLUMN + 1]
        return w * speed.clamp(max=1.0)

    def _dueling(self, state: torch.Tensor, mask: torch.Tensor, adv_valid: torch.Tensor) -> torch.Tensor:
        """``V(s) + A(s, g) - mean_proposed A``, (B, G), -inf where not proposed."""
        assert self.value is not None
        adv = torch.zeros(mask.shape, dtype=adv_valid.dtype).masked_scatter(mask, adv_valid)
        count = mask.sum(dim=-1, keepdim=True).clamp(min=1)
        centred = adv - adv.sum(dim=-1, keepdim=True) / count  # (B, G)
        q = self.value(state) + centred
        return q.masked_fill(~mask, float("-inf"))

    def q_of(self, obs: ObsTensors, actions: torch.Tensor) -> torch.Tensor:
        """q of one gap per row, (B,), for ``actions`` (B,) int64 (proposed gaps).

        Equals ``forward(obs).gather(1, actions[:, None])[:, 0]``; without dueling it runs the
        head B times only (the dueling mean needs every proposal).
        """
        if self.value is not None:
            return self.forward(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        state = self.state_features(obs)
        rows = torch.arange(obs.gaps.shape[0])
        q: torch.Tensor = self.head(torch.cat((state, obs.gaps[rows, actions]), dim=-1)).squeeze(-1)
        if self.config.planner_prior > 0:
            q = q + self.prior(obs)[rows, actions]
        return q + self.config.value_offset


class HighLevelQNetwork(nn.Module):
    """High-level DeepSet DQN: q for (keep, left, right), (B, 3), impossible actions ``-inf``."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DeepSetEncoder(config)
        width = config.rho_out + config.ego_dim
        self.head = mlp((width, *config.head_hidden, config.n_highlevel_actions), final_relu=False)

    def _raw(self, obs: ObsTensors) -> torch.Tensor:
        dyn = self.encoder(obs.vehicles, obs.vehicles_mask)
        q: torch.Tensor = self.head(torch.cat((dyn, obs.ego), dim=-1))
        return q + self.config.value_offset

    def forward(self, obs: ObsTensors) -> torch.Tensor:
        """q of (keep, left, right), (B, 3); masked actions -inf."""
        return self._raw(obs).masked_fill(~obs.action_mask, float("-inf"))

    def q_of(self, obs: ObsTensors, actions: torch.Tensor) -> torch.Tensor:
        """q of one action per row, (B,)."""
        return self._raw(obs).gather(1, actions.unsqueeze(1)).squeeze(1)


QNetwork = GapQNetwork | HighLevelQNetwork


def build_network(config: NetworkConfig) -> QNetwork:
    """The network for ``config.mode``."""
    if config.mode == "options":
        return GapQNetwork(config)
    return HighLevelQNetwork(config)


def greedy_actions(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Argmax over masked q (B, A) -> (actions (B,) int64, valid (B,) bool).

    ``valid`` is False for rows where every action is masked (their action is 0).
    """
    valid = torch.isfinite(q).any(dim=-1)
    return q.argmax(dim=-1), valid
