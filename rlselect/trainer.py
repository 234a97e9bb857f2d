"""Fixed-batch AQL-MAP training (paper Algorithm 1) with double-Q targets and options discounting.

For a mini-batch of transitions ``(s, a, r, s', k, terminal)``::

    a*  = argmax_{g in proposals(s')} Q(s', g; theta)          (online network chooses)
    y   = r + gamma**k * (1 - done) * Q'(s', a*; theta')         (target network evaluates)
    L   = mean_i (Q(s_i, a_i; theta) - y_i)**2                   (MSE, as the paper; Huber optional)
    theta' <- tau * theta + (1 - tau) * theta'                   (soft update every step)

``done`` is ``terminal`` or "s' proposes no action at all" (then there is no max to bootstrap
from). A non-terminal transition whose s' proposes nothing is a time-limit cut in the middle of
an option (the ego mid-manoeuvre, nothing reachable): its future is unknown, not zero, so by
default such *dead-end truncations* are left out of the mini-batches
(``TrainConfig.drop_dead_end_truncations``; ``docs/learner.md``). The whole dataset lives in
memory as tensors; mini-batch indices come from a seeded ``torch.Generator``, so a run is
reproducible and a resumed run continues bit-exactly (optimizer, target network and the
sampler's state are checkpointed). The initial weights come from the seed inside
``torch.random.fork_rng``: a Trainer leaves the caller's global random states alone. The
targets live in :mod:`rlselect.targets`, which also has the
greedy-evaluation alternative (``TrainConfig.target_policy="greedy"``, an extension).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tqdm import tqdm

from gapplanner.records import GAP_FEATURE_NAMES
from rlselect.batch import TransitionTensors
from rlselect.dataset import atomic_write, atomic_write_json
from rlselect.network import PLANNED_SPEED_COLUMN, NetworkConfig, QNetwork, build_network
from rlselect.targets import TARGET_POLICIES, bellman_targets

ASSOCIATION_COLUMN = GAP_FEATURE_NAMES.index("association")
"""Gap feature column of the association flag (1: not the previously chosen gap)."""

LOSSES: tuple[str, ...] = ("mse", "huber")
CHECKPOINT_FORMAT = "aql-map-checkpoint-v1"
LOG_COLUMNS: tuple[str, ...] = (
    "step",
    "loss",
    "q_mean",
    "q_max",
    "target_mean",
    "grad_norm",
    "wall_s",
)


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
    ``gamma`` (:func:`rediscount_options`, ``train --rediscount``); high-level steps last one
    interval, so their rewards stay as they are. None: the data's discount is ``gamma``
    (checked when loading)."""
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


class StepStats(NamedTuple):
    """Scalars of one gradient step (0-dim tensors, detached)."""

    loss: torch.Tensor
    q_mean: torch.Tensor
    """Mean of Q(s, a) over the batch."""
    q_max: torch.Tensor
    """Max of Q(s, a) over the batch."""
    target_mean: torch.Tensor
    grad_norm: torch.Tensor
    """Global L2 norm of the gradient before clipping."""


@dataclass(frozen=True, slots=True)
class TrainResult:
    """Outcome of :meth:`Trainer.train`."""

    step: int
    """Gradient steps done in total (including resumed ones)."""
    wall_s: float
    """Wall time of this call [s]."""
    steps_per_s: float
    """Gradient steps per second of this call."""
    final_loss: float
    checkpoint: Path | None


class CheckpointError(RuntimeError):
    """A checkpoint does not fit the run it should resume."""


def dead_end_truncations(data: TransitionTensors) -> torch.Tensor:
    """Mask (N,) of non-terminal transitions whose s' proposes no action (nothing to bootstrap)."""
    return ~data.terminal & ~data.next_obs.action_mask.any(dim=-1)


def shift_change_penalty(data: TransitionTensors, shift: float) -> TransitionTensors:
    """``data`` with ``shift`` added to the reward of every gap change (chosen gap's association
    flag 1): retargets the action-change penalty p_ac of the paper's reward (Sec. "Reward
    function") without collecting again. The first decision of an episode has no previous gap;
    all its proposals carry the flag, so the shift moves their q alike and no ranking."""
    if shift == 0.0:
        return data
    rows = torch.arange(data.size)
    changed = data.obs.gaps[rows, data.action, ASSOCIATION_COLUMN] > 0.5  # (N,)
    return data._replace(reward=data.reward + shift * changed.to(data.reward.dtype))


def option_discount_sum(duration: torch.Tensor, gamma: float) -> torch.Tensor:
    """``S_k = sum_{i<k} gamma^i`` per option of k intervals, same shape as ``duration``."""
    if gamma == 1.0:
        return duration.clone()
    return (1.0 - torch.pow(torch.full_like(duration, gamma), duration)) / (1.0 - gamma)


def data_value_offset(data: TransitionTensors, data_gamma: float, gamma: float) -> float:
    """The value scale of ``data`` under discount ``gamma``: ``mean r / (1 - gamma)`` [reward].

    ``mean r`` is the reward per decision interval, ``sum R / sum S_k(data_gamma)`` over the
    transitions (each option's stored reward R is discounted with ``data_gamma`` inside,
    :func:`option_discount_sum`). It is the value of a state whose future earns the data's mean
    reward forever: a starting point for ``NetworkConfig.value_offset``, not a target. Data of
    terminal transitions only (rollout labels, ``collect --rollout-horizon``) has no future:
    its scale is the mean label, ``mean R``.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"data_value_offset: needs gamma < 1, got {gamma}")
    if data.size == 0:
        raise ValueError("data_value_offset: the dataset is empty")
    if bool(data.terminal.all()):
        return float(data.reward.to(torch.float64).mean())
    k = data.duration.to(torch.float64)
    per_interval = data.reward.to(torch.float64).sum() / option_discount_sum(k, data_gamma).sum()
    return float(per_interval) / (1.0 - gamma)


def rediscount_options(data: TransitionTensors, from_gamma: float, to_gamma: float) -> TransitionTensors:
    """``data`` with each option's reward ``R = sum_{i<k} from^i r_i`` re-discounted to ``to_gamma``.

    The per-interval rewards r_i are not stored, so ``R' = R * S_k(to) / S_k(from)``
    (:func:`option_discount_sum`): exact for one-interval options (most of them) and for equal
    r_i; otherwise an approximation whose error is ``sum_i (to^i - from^i * S_k(to) / S_k(from))
    * (r_i - mean r)``, small since the speed changes little within an option. The
    action-change penalty, paid in the first interval only, is rescaled with the rest (an
    error of |p_ac| * (1 - S_k(to) / S_k(from)) < 0.01).
    """
    if from_gamma == to_gamma:
        return data
    k = data.duration.to(torch.float64)  # float64: a one-interval option keeps its reward exactly
    scale = option_discount_sum(k, to_gamma) / option_discount_sum(k, from_gamma)
    return data._replace(reward=data.reward * scale.to(data.reward.dtype))


def usable_indices(data: TransitionTensors, drop_dead_ends: bool = True) -> torch.Tensor:
    """Indices (U,) of the transitions to train on: all, or all but the dead-end truncations.

    Raises ``ValueError`` when nothing is left.
    """
    keep = ~dead_end_truncations(data) if drop_dead_ends else torch.ones(data.size, dtype=torch.bool)
    index = torch.nonzero(keep).squeeze(1)
    if index.numel() == 0:
        raise ValueError("Trainer: every transition is a dead-end truncation, nothing to train on")
    return index


def _rng_state(sampler: torch.Generator) -> dict[str, Any]:
    """The mini-batch sampler's state (the only random stream training draws from)."""
    return {"sampler": sampler.get_state()}


def _set_rng_state(state: Mapping[str, Any], sampler: torch.Generator) -> None:
    """Restore the sampler (checkpoints written before it was the only stream also hold the
    global torch / numpy / python states; they are ignored)."""
    sampler.set_state(state["sampler"])


def data_fingerprint(data: TransitionTensors, order: torch.Tensor | None = None) -> str:
    """A cheap sha256 over the dataset's scalar arrays (detects resuming on other data).

    With ``order`` (int64 row indices), the fingerprint of ``data.index(order)``, computed
    without copying the observations."""
    digest = hashlib.sha256()
    for tensor in (data.action, data.reward, data.duration, data.terminal):
        rows = tensor if order is None else tensor.index_select(0, order)
        digest.update(rows.contiguous().numpy().tobytes())
    digest.update(str([tuple(t.shape) for t in (*data.obs, *data.next_obs)]).encode())
    return digest.hexdigest()


CHECKPOINT_KEYS: tuple[str, ...] = ("format", "step", "config", "model", "target", "optimizer", "rng", "data")
"""The keys of every checkpoint :meth:`Trainer.state` writes."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint with ``torch.load(..., weights_only=True)`` and check it.

    Raises:
        CheckpointError: ``path`` does not exist, is a directory, is not a readable torch file
            (garbage, truncated), is not an ``aql-map-checkpoint-v1`` dict, lacks one of
            :data:`CHECKPOINT_KEYS`, or its training config does not parse.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory, not a checkpoint file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a garbage file: UnpicklingError, KeyError, RuntimeError, EOFError, ...
        raise CheckpointError(f"{path} is not a readable checkpoint ({_first_line(exc)})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an {CHECKPOINT_FORMAT} checkpoint")
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: the checkpoint lacks {', '.join(missing)}")
    if not isinstance(ckpt["model"], Mapping) or not isinstance(ckpt["config"], Mapping):
        raise CheckpointError(f"{path}: the checkpoint's model or config is not a mapping")
    try:
        TrainConfig.from_dict(ckpt["config"])
    except (TypeError, ValueError, AttributeError) as exc:
        reason = _first_line(exc)
        raise CheckpointError(f"{path}: the checkpoint's training config is invalid ({reason})") from exc
    return ckpt


class Trainer:
    """Fixed-batch double-DQN trainer over an in-memory dataset.

    ``out_dir`` (optional) receives ``config.json``, ``train_log.csv``, ``tb/`` (TensorBoard)
    and ``checkpoints/{last,step_XXXXXXX}.pt``.
    """

    def __init__(self, config: TrainConfig, data: TransitionTensors, out_dir: Path | None = None) -> None:
        if data.size == 0:
            raise ValueError("Trainer: the dataset is empty")
        self.config = config
        shifted = shift_change_penalty(data, config.change_penalty_shift)
        from_gamma = config.gamma if config.data_gamma is None else config.data_gamma
        self.data = rediscount_options(shifted, from_gamma, config.gamma)
        """The training rows: ``data`` with the retargeted change penalty and discount (if any)."""
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.step = 0
        if config.num_threads is not None:
            torch.set_num_threads(config.num_threads)
        # The initial weights come from the seed without touching the caller's global RNGs.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online: QNetwork = build_network(config.network)
            self.target: QNetwork = build_network(config.network)
        self.sampler = torch.Generator().manual_seed(config.seed)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.lr, fused=True)
        self._online_params = list(self.online.parameters())
        self._online_tensors: list[torch.Tensor] = list(self._online_params)
        self._target_tensors: list[torch.Tensor] = list(self.target.parameters())
        self._fingerprint = data_fingerprint(data)  # of the stored data, before the shift
        self.sample_index = usable_indices(data, config.drop_dead_end_truncations)
        """Indices (U,) the mini-batches are drawn from."""
        a_dim = data.obs.action_mask.shape[1]
        if config.network.mode == "highlevel" and a_dim != config.network.n_highlevel_actions:
            raise ValueError(f"Trainer: high-level data has an action mask of width {a_dim}")
        g_dim = data.obs.gaps.shape[-1]
        if config.network.mode == "options" and g_dim != config.network.gap_dim:
            raise ValueError(
                f"Trainer: the data has {g_dim} features per gap, NetworkConfig.gap_dim is "
                f"{config.network.gap_dim}"
            )

    # ------------------------------------------------------------------ one step

    def sample(self) -> TransitionTensors:
        """A mini-batch of ``batch_size`` transitions drawn uniformly with replacement.

        Drawn among :attr:`sample_index`; when nothing is left out this is every transition.
        """
        pick = torch.randint(
            0, self.sample_index.numel(), (self.config.batch_size,), generator=self.sampler, dtype=torch.int64
        )
        return self.data.index(self.sample_index[pick])

    def targets(self, batch: TransitionTensors) -> torch.Tensor:
        """Bellman targets y (B,) of ``batch`` under ``config.target_policy`` (no gradient)."""
        cfg = self.config
        return bellman_targets(cfg.target_policy, self.online, self.target, batch, cfg.gamma)

    def train_step(self, batch: TransitionTensors) -> StepStats:
        """One gradient step on ``batch`` plus the soft target update."""
        cfg = self.config
        y = self.targets(batch)
        q = self.online.q_of(batch.obs, batch.action)  # (B,)
        if cfg.loss == "mse":
            loss = torch.nn.functional.mse_loss(q, y)
        else:
            loss = torch.nn.functional.huber_loss(q, y, delta=cfg.huber_delta)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self._online_params if p.grad is not None]
        if cfg.grad_clip is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(self._online_params, cfg.grad_clip)
        else:
            grad_norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_tensors, self._online_tensors, cfg.tau)
        self.step += 1
        qd = q.detach()
        return StepStats(loss.detach(), qd.mean(), qd.max(), y.mean(), grad_norm.detach())

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> dict[str, Any]:
        """Everything needed to continue bit-exactly (tensors, lists, ints, strings only)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "step": self.step,
            "config": self.config.to_dict(),
            "model": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": _rng_state(self.sampler),
            "data": {"size": self.data.size, "fingerprint": self._fingerprint},
        }

    def save_checkpoint(self, path: Path) -> Path:
        """Write :meth:`state` atomically to ``path``."""
        path = Path(path)
        with atomic_write(path) as handle:
            torch.save(self.state(), handle)
        return path

    def load_state(self, ckpt: Mapping[str, Any]) -> None:
        """Restore a checkpoint's weights, optimizer, step and RNG states.

        The network config and dataset must match; other hyper-parameters come from
        ``self.config`` (so a run can be extended to more steps).
        """
        try:
            saved = TrainConfig.from_dict(ckpt["config"])
            data = ckpt["data"]
            size, fingerprint = int(data["size"]), str(data["fingerprint"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"checkpoint is malformed ({_first_line(exc)})") from exc
        if saved.network != self.config.network:
            raise CheckpointError(f"checkpoint network {saved.network} differs from {self.config.network}")
        if size != self.data.size or fingerprint != self._fingerprint:
            raise CheckpointError(
                f"checkpoint was trained on other data ({size} transitions, "
                f"fingerprint {fingerprint[:12]}), this dataset has {self.data.size} "
                f"({self._fingerprint[:12]})"
            )
        try:
            self.online.load_state_dict(ckpt["model"])
            self.target.load_state_dict(ckpt["target"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
            _set_rng_state(ckpt["rng"], self.sampler)
            self.step = int(ckpt["step"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint state cannot be restored ({_first_line(exc)})") from exc

    # ------------------------------------------------------------------ loop

    @property
    def checkpoint_dir(self) -> Path | None:
        """``out_dir/checkpoints`` (None without ``out_dir``)."""
        return None if self.out_dir is None else self.out_dir / "checkpoints"

    def resume(self, path: Path | None = None) -> bool:
        """Load ``path`` or, if None, ``out_dir/checkpoints/last.pt`` when it exists.

        Returns True if a checkpoint was loaded.
        """
        if path is None:
            if self.checkpoint_dir is None or not (self.checkpoint_dir / "last.pt").exists():
                return False
            path = self.checkpoint_dir / "last.pt"
        self.load_state(load_checkpoint(path))
        return True

    def _prepare_logs(self) -> None:
        assert self.out_dir is not None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.out_dir / "config.json", self.config.to_dict())
        log = self.out_dir / "train_log.csv"
        rows: list[list[str]] = []
        if log.exists():  # keep only rows the resumed checkpoint has already covered
            with open(log, newline="") as handle:
                reader = csv.reader(handle)
                next(reader, None)
                rows = [r for r in reader if r and int(r[0]) <= self.step]
        with atomic_write(log) as handle:
            text = ",".join(LOG_COLUMNS) + "\n" + "".join(",".join(r) + "\n" for r in rows)
            handle.write(text.encode())

    def train(self, steps: int | None = None, progress: bool = True) -> TrainResult:
        """Run until ``steps`` (default ``config.steps``) total gradient steps are done."""
        cfg = self.config
        total = cfg.steps if steps is None else steps
        writer = None
        log_handle = None
        if self.out_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._prepare_logs()
            writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=self.step + 1)
            log_handle = open(self.out_dir / "train_log.csv", "a", newline="")  # noqa: SIM115
        start_step, t0 = self.step, time.perf_counter()
        self.online.train()
        loss_sum = torch.zeros(())
        n_in_window = 0
        last_loss = math.nan
        bar = tqdm(total=total, initial=self.step, disable=not progress, unit="step", smoothing=0.1)
        try:
            while self.step < total:
                stats = self.train_step(self.sample())
                loss_sum += stats.loss
                n_in_window += 1
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == total:
                    last_loss = float(loss_sum) / n_in_window
                    row = {
                        "step": self.step,
                        "loss": last_loss,
                        "q_mean": float(stats.q_mean),
                        "q_max": float(stats.q_max),
                        "target_mean": float(stats.target_mean),
                        "grad_norm": float(stats.grad_norm),
                        "wall_s": time.perf_counter() - t0,
                    }
                    loss_sum.zero_()
                    n_in_window = 0
                    bar.set_postfix(loss=f"{last_loss:.4g}", q=f"{row['q_mean']:.3g}")
                    if log_handle is not None and writer is not None:
                        log_handle.write(",".join(f"{row[c]:.6g}" for c in LOG_COLUMNS) + "\n")
                        log_handle.flush()
                        for key in LOG_COLUMNS[1:-1]:
                            writer.add_scalar(f"train/{key}", row[key], self.step)
                if self.checkpoint_dir is not None and (
                    self.step % cfg.checkpoint_every == 0 or self.step == total
                ):
                    self.save_checkpoint(self.checkpoint_dir / f"step_{self.step:07d}.pt")
                    self.save_checkpoint(self.checkpoint_dir / "last.pt")
        finally:
            bar.close()
            if writer is not None:
                writer.close()
            if log_handle is not None:
                log_handle.close()
        wall = time.perf_counter() - t0
        done = self.step - start_step
        ckpt = None if self.checkpoint_dir is None else self.checkpoint_dir / "last.pt"
        if ckpt is not None and self.out_dir is not None:
            atomic_write_json(
                self.out_dir / "result.json",
                {
                    "step": self.step,
                    "wall_s": wall,
                    "steps_per_s": done / wall if wall else 0.0,
                    "transitions": self.data.size,
                    "trained_on": int(self.sample_index.numel()),
                },
            )
        return TrainResult(
            step=self.step,
            wall_s=wall,
            steps_per_s=done / wall if wall > 0 else 0.0,
            final_loss=last_loss,
            checkpoint=ckpt if ckpt is not None and ckpt.exists() else None,
        )


def commit_order(roots: Sequence[Path]) -> torch.Tensor:
    """Row indices (int64) that put the rows of ``rlselect.dataset.load_tensors(roots)`` into
    the manifests' commit order: ``data.index(commit_order(roots))`` are the rows as the loader
    read them before the episode-order loader (chunk after chunk as the manifest lists them, an order that
    parallel workers make depend on timing).

    The loader reads each dataset's chunks in ``Manifest.in_episode_order``, a chunk's rows
    one block, and joins several datasets in the given order; this reads only the manifests.
    """
    from rlselect.dataset import read_manifest

    pieces: list[torch.Tensor] = []
    offset = 0
    for root in roots:
        manifest = read_manifest(Path(root))
        starts: dict[Any, list[int]] = {}  # record -> first loaded row (a list: equal records)
        for record in manifest.in_episode_order:
            starts.setdefault(record, []).append(offset)
            offset += record.count
        for record in manifest.chunks:
            start = starts[record].pop(0)
            pieces.append(torch.arange(start, start + record.count, dtype=torch.int64))
    return torch.cat(pieces) if pieces else torch.zeros(0, dtype=torch.int64)


class Resumed(NamedTuple):
    """What :func:`resume_trainer` did."""

    trainer: Trainer
    resumed: bool
    """A checkpoint was loaded."""
    note: str | None
    """One line when the trainer continues on the rows in commit order (else None)."""


def resume_trainer(
    trainer: Trainer,
    build: Callable[[TransitionTensors], Trainer],
    data: TransitionTensors,
    roots: Sequence[Path],
) -> Resumed:
    """``trainer`` (``build(data)``, ``data`` loaded from the datasets ``roots``) resumed from
    its ``out_dir/checkpoints/last.pt``, if that exists.

    A checkpoint trained before the episode-order loader holds the fingerprint of the rows in the manifests'
    commit order (the loader's order then), not of ``data`` (episode order). When the stored
    fingerprint differs from ``data``'s but equals the commit-ordered rows'
    (:func:`commit_order`), the trainer is rebuilt with ``build`` on those rows: the run
    continues bit-exactly, and ``note`` says so. ``build(rows)`` must make the Trainer on
    ``rows`` as given (what depends on the rows, e.g. an ``auto`` value offset, is computed
    from them again). Otherwise :meth:`Trainer.load_state`'s checks and ``CheckpointError``.
    """
    last = None if trainer.checkpoint_dir is None else trainer.checkpoint_dir / "last.pt"
    if last is None or not last.exists():
        return Resumed(trainer, False, None)
    ckpt = load_checkpoint(last)
    stored = ckpt["data"] if isinstance(ckpt["data"], Mapping) else {}  # load_state names a bad one
    fingerprint, note = stored.get("fingerprint"), None
    other = isinstance(fingerprint, str) and fingerprint != trainer._fingerprint
    if other and stored.get("size") == data.size:
        order = commit_order(roots)
        if order.numel() == data.size and data_fingerprint(data, order) == fingerprint:
            trainer = build(data.index(order))
            note = (
                f"{last} was trained on the rows in the manifests' commit order (the loader's "
                "order before the episode-order loader): this run continues on that order, bit-exactly"
            )
    trainer.load_state(ckpt)
    return Resumed(trainer, True, note)


def with_mode(config: TrainConfig, mode: str) -> TrainConfig:
    """``config`` with its network switched to ``mode``."""
    return replace(config, network=replace(config.network, mode=mode))


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect train``."""
    d = TrainConfig()
    parser.add_argument("--data", required=True, nargs="+",
                        help="dataset directory (from `collect`); several of one mode join")  # fmt: skip
    parser.add_argument("--out", required=True, help="run directory (logs, checkpoints)")
    parser.add_argument("--mode", choices=["options", "highlevel"], default=None,
                        help="network variant (default: the dataset's mode)")  # fmt: skip
    parser.add_argument("--steps", type=int, default=d.steps)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--gamma", type=float, default=d.gamma)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--tau", type=float, default=d.tau)
    parser.add_argument("--loss", choices=LOSSES, default=d.loss)
    parser.add_argument("--huber-delta", type=float, default=d.huber_delta)
    parser.add_argument("--grad-clip", type=float, default=None)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--log-every", type=int, default=d.log_every)
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    parser.add_argument("--threads", type=int, default=d.num_threads, help="torch threads")
    parser.add_argument("--fc", type=int, nargs="+", default=list(d.network.head_hidden),
                        help="Q-head hidden sizes (Table I: 100 100)")  # fmt: skip
    parser.add_argument("--phi", type=int, nargs=2, default=[d.network.phi_hidden, d.network.phi_out],
                        metavar=("HIDDEN", "OUT"))  # fmt: skip
    parser.add_argument("--rho", type=int, nargs=2, default=[d.network.rho_hidden, d.network.rho_out],
                        metavar=("HIDDEN", "OUT"))  # fmt: skip
    parser.add_argument("--dueling", action="store_true",
                        help="options network: q = V(s) + A(s, g) - mean A (extension)")  # fmt: skip
    parser.add_argument("--planner-prior", type=float, default=d.network.planner_prior, metavar="W",
                        help="add W * min(1, v_g / v_des) to q (needs the speed feature)")  # fmt: skip
    parser.add_argument("--value-offset", default="0", metavar="V",
                        help="add V to every q, or 'auto': mean reward / (1 - gamma) of the data, "
                        "the mean label of rollout labels (extension; 0 = paper)")  # fmt: skip
    parser.add_argument("--change-penalty", type=float, default=None, metavar="P",
                        help="options: train with action-change penalty P (extension)")  # fmt: skip
    parser.add_argument("--rediscount", action="store_true",
                        help="re-discount the option rewards to --gamma (extension)")  # fmt: skip
    parser.add_argument("--target-policy", choices=TARGET_POLICIES, default=d.target_policy,
                        help="bootstrap with max q (paper) or evaluate the greedy agent (extension, "
                        "needs the speed feature)")  # fmt: skip
    parser.add_argument("--paper-gap-features", action="store_true",
                        help="train on the paper's 5 gap features (drop a planned-speed column)")  # fmt: skip
    parser.add_argument("--keep-dead-end-truncations", action="store_true",
                        help="also train on time-limit cuts whose s' proposes nothing (y = r)")  # fmt: skip
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoints/last.pt if it exists")  # fmt: skip
    parser.add_argument("--no-verify", action="store_true", help="skip the chunk checksums")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def recorded_env_setting(roots: Sequence[Path], key: str, flag: str) -> float:
    """The environment setting ``env.<key>`` the datasets were collected with (``metadata.json``).

    Raises :class:`rlselect.dataset.DatasetError`, naming the CLI ``flag`` that needs it, if it
    is not recorded or the datasets differ.
    """
    from rlselect.dataset import DatasetError, read_metadata, recorded_env

    values: set[Any] = {recorded_env(read_metadata(r)).get(key) for r in roots}
    if None in values or len(values) != 1:
        raise DatasetError(f"{flag} needs one recorded env.{key}, the data has {values}")
    return float(values.pop())


def data_change_penalty(roots: Sequence[Path]) -> float:
    """The action-change penalty p_ac the datasets were collected with."""
    return recorded_env_setting(roots, "change_penalty", "--change-penalty")


def data_discount(roots: Sequence[Path]) -> float:
    """The discount ``env.gamma`` inside the datasets' options."""
    return recorded_env_setting(roots, "gamma", "--rediscount")


def parse_value_offset(text: str, data: TransitionTensors, data_gamma: float, gamma: float) -> float:
    """``--value-offset``: a number, or "auto" (:func:`data_value_offset`); ``ValueError`` otherwise."""
    if text == "auto":
        return data_value_offset(data, data_gamma, gamma)
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--value-offset: expected a number or 'auto', got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"--value-offset: must be finite, got {text!r}")
    return value


def paper_gap_features(data: TransitionTensors) -> TransitionTensors:
    """``data`` with only the paper's 5 gap features (``gapplanner.GAP_FEATURE_NAMES``): the
    planned-speed column of ``HighwayConfig.gap_speed_feature`` data, if any, dropped from
    ``obs`` and ``next_obs``; evaluate such a model without the feature."""
    n = len(GAP_FEATURE_NAMES)
    return data._replace(
        obs=data.obs._replace(gaps=data.obs.gaps[..., :n].contiguous()),
        next_obs=data.next_obs._replace(gaps=data.next_obs.gaps[..., :n].contiguous()),
    )


def run(args: argparse.Namespace) -> int:
    """Run ``train`` from parsed arguments; prints a JSON summary."""
    from rlselect.dataset import DatasetError, load_tensors, read_metadata
    from rlselect.usage import check_output_dir

    roots = [Path(d) for d in args.data]
    try:
        check_output_dir(args.out)
        check_gamma = None if args.rediscount else args.gamma
        data = load_tensors(roots, verify=not args.no_verify, mode=args.mode, gamma=check_gamma)
        if args.paper_gap_features:
            data = paper_gap_features(data)
        mode = args.mode or str(read_metadata(roots[0]).get("mode", "options"))  # one mode, checked
        shift = 0.0 if args.change_penalty is None else args.change_penalty - data_change_penalty(roots)
        data_gamma = data_discount(roots) if args.rediscount else None
    except (DatasetError, ValueError) as exc:
        print(f"train: error: {exc}")
        return 2

    def build(rows: TransitionTensors) -> Trainer:
        offset = parse_value_offset(
            args.value_offset, rows, args.gamma if data_gamma is None else data_gamma, args.gamma
        )
        network = NetworkConfig(
            mode=mode,
            gap_dim=int(rows.obs.gaps.shape[-1]),  # 5 (paper) or 6 (HighwayConfig.gap_speed_feature)
            phi_hidden=args.phi[0],
            phi_out=args.phi[1],
            rho_hidden=args.rho[0],
            rho_out=args.rho[1],
            head_hidden=tuple(args.fc),
            dueling=bool(args.dueling),
            planner_prior=float(args.planner_prior),
            value_offset=offset,
        )
        config = TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            gamma=args.gamma,
            lr=args.lr,
            tau=args.tau,
            loss=args.loss,
            huber_delta=args.huber_delta,
            grad_clip=args.grad_clip,
            seed=args.seed,
            log_every=args.log_every,
            checkpoint_every=args.checkpoint_every,
            num_threads=args.threads,
            drop_dead_end_truncations=not args.keep_dead_end_truncations,
            change_penalty_shift=shift,
            data_gamma=data_gamma,
            target_policy=args.target_policy,
            network=network,
        )
        return Trainer(config, rows, out_dir=Path(args.out))

    try:
        trainer = build(data)
    except ValueError as exc:  # a bad size, value offset or an extension the data cannot feed
        print(f"train: error: {exc}")
        return 2
    last = trainer.checkpoint_dir / "last.pt" if trainer.checkpoint_dir else None
    if last is not None and last.exists() and not args.resume:
        print(f"train: error: {last} exists; pass --resume to continue or use another --out")
        return 2
    resumed = False
    if args.resume:
        try:
            trainer, resumed, note = resume_trainer(trainer, build, data, roots)
        except (CheckpointError, DatasetError, ValueError) as exc:
            print(f"train: error: {exc}")
            return 2
        if note is not None:
            print(f"train: note: {note}")
    result = trainer.train(progress=not args.no_progress)
    summary = asdict(result)
    summary["checkpoint"] = None if result.checkpoint is None else str(result.checkpoint)
    summary["resumed"] = resumed
    summary["transitions"] = data.size
    print(json.dumps(summary))
    return 0
