"""Trainer checkpoints on disk: their format, :class:`CheckpointError` and :func:`load_checkpoint`
(``torch.load(..., weights_only=True)`` and every check); :meth:`rlselect.train_loop.Trainer.state`
writes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from rlselect.train_config import TrainConfig

CHECKPOINT_FORMAT = "aql-map-checkpoint-v1"
CHECKPOINT_KEYS: tuple[str, ...] = ("format", "step", "config", "model", "target", "optimizer", "rng", "data")
"""The keys of every checkpoint :meth:`Trainer.state` writes."""


class CheckpointError(RuntimeError):
    """A checkpoint does not fit the run it should resume."""


def first_line(exc: BaseException) -> str:
    """``"Type: first line of the message"`` of ``exc`` (for one-line errors)."""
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
        raise CheckpointError(f"{path} is not a readable checkpoint ({first_line(exc)})") from exc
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
        reason = first_line(exc)
        raise CheckpointError(f"{path}: the checkpoint's training config is invalid ({reason})") from exc
    return ckpt
