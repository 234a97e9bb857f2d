"""The training hyper-parameters: :class:`TrainConfig` (defaults: the paper's Table I) and its checks."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from rlselect.network import PLANNED_SPEED_COLUMN, NetworkConfig
from rlselect.targets import TARGET_POLICIES

LOSSES: tuple[str, ...] = ("mse", "huber")


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Training hyper-parameters; defaults are the paper's Table I."""

    steps: int = 75_000
    """Total gradient steps."""
    batch_size: int = 64
    gamma: float = 0.99
    """Discount per decision interval; an option of k intervals is discounted by gamma**k."""
    lr: float = 1e-4
    """Adam learning rate."""
    tau: float = 1e-4
    """Soft target update rate, applied after every gradient step."""
    loss: str = "mse"
    """"mse" (paper) or "huber"."""
    huber_delta: float = 1.0
    grad_clip: float | None = None
    """Clip the gradient's global L2 norm to this value (None: no clipping, as the paper)."""
    seed: int = 0
    log_every: int = 100
    """Steps between log rows (CSV, TensorBoard)."""
    checkpoint_every: int = 5_000
    """Steps between checkpoints (one is always written at the end)."""
    num_threads: int | None = 1
    """torch intra-op threads (None: leave torch's default). 1 is fastest for these tiny layers."""
    drop_dead_end_truncations: bool = True
    """Leave out non-terminal transitions whose s' proposes no action: y = r would value their
    (unknown) future at 0, an error of ~1/(1-gamma) that dominates an MSE loss."""
    change_penalty_shift: float = 0.0
    """Options only, an extension: added to the reward of every transition whose chosen gap has
    the association flag 1 (a change of gap), i.e. the data's action-change penalty p_ac
    becomes p_ac + shift (``train --change-penalty``). 0 keeps the data's rewards."""
    data_gamma: float | None = None
    """An extension: the discount the environment applied *inside* the options (``env.gamma``
    of the data). When it differs from ``gamma``, every option's reward is re-discounted to
    ``gamma`` (:func:`rlselect.train_data.rediscount_options`, ``train --rediscount``);
    high-level steps last one interval, so their rewards stay as they are. None: the data's
    discount is ``gamma`` (checked when loading)."""
    target_policy: str = "max"
    """Whose value s' is bootstrapped with: "max" (the paper, double-Q) or "greedy" (an extension:
    fitted evaluation of the greedy agent, needs the planned-speed gap feature;
    :mod:`rlselect.targets`)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        checks = {
            "steps": self.steps >= 1,
            "batch_size": self.batch_size > 0,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "lr": self.lr > 0,
            "tau": 0.0 <= self.tau <= 1.0,
            "loss": self.loss in LOSSES,
            "huber_delta": self.huber_delta > 0,
            "grad_clip": self.grad_clip is None or self.grad_clip > 0,
            "log_every": self.log_every > 0,
            "checkpoint_every": self.checkpoint_every > 0,
            "num_threads": self.num_threads is None or self.num_threads > 0,
            "change_penalty_shift": math.isfinite(self.change_penalty_shift)
            and (self.change_penalty_shift == 0.0 or self.network.mode == "options"),
            "data_gamma": self.data_gamma is None or 0.0 <= self.data_gamma <= 1.0,
            "target_policy": self.target_policy == "max"
            or (
                self.target_policy in TARGET_POLICIES
                and self.network.mode == "options"
                and self.network.gap_dim > PLANNED_SPEED_COLUMN
            ),
            # NetworkConfig lets nan through (nan < 0 is False): a nan prior is silently off
            "network.planner_prior": math.isfinite(self.network.planner_prior),
        }
        for name, ok in checks.items():
            if not ok:
                value = self.network.planner_prior if name == "network.planner_prior" else getattr(self, name)
                raise ValueError(f"TrainConfig.{name}: invalid value {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON / checkpoint friendly form."""
        data = asdict(self)
        data["network"] = self.network.to_dict()
        return data

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`."""
        values = dict(data)
        values["network"] = NetworkConfig.from_dict(values.get("network", {}))
        return TrainConfig(**values)


def with_mode(config: TrainConfig, mode: str) -> TrainConfig:
    """``config`` with its network switched to ``mode``."""
    return replace(config, network=replace(config.network, mode=mode))
