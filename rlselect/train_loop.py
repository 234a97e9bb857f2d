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

import csv
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tqdm import tqdm

from rlselect.atomic_files import atomic_write, atomic_write_json
from rlselect.batch import TransitionTensors
from rlselect.network import QNetwork, build_network
from rlselect.targets import bellman_targets
from rlselect.train_checkpoint import CHECKPOINT_FORMAT, CheckpointError, first_line, load_checkpoint
from rlselect.train_config import TrainConfig
from rlselect.train_data import (
    commit_order,
    data_fingerprint,
    rediscount_options,
    shift_change_penalty,
    usable_indices,
)

LOG_COLUMNS: tuple[str, ...] = (
    "step",
    "loss",
    "q_mean",
    "q_max",
    "target_mean",
    "grad_norm",
    "wall_s",
)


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


def _rng_state(sampler: torch.Generator) -> dict[str, Any]:
    """The mini-batch sampler's state (the only random stream training draws from)."""
    return {"sampler": sampler.get_state()}


def _set_rng_state(state: Mapping[str, Any], sampler: torch.Generator) -> None:
    """Restore the sampler (checkpoints written before it was the only stream also hold the
    global torch / numpy / python states; they are ignored)."""
    sampler.set_state(state["sampler"])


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
            raise CheckpointError(f"checkpoint is malformed ({first_line(exc)})") from exc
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
            raise CheckpointError(f"checkpoint state cannot be restored ({first_line(exc)})") from exc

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
