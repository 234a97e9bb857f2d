"""What the trainer trains on: transforms of the loaded rows (``TransitionTensors``) and the
facts of their datasets it needs (dead-end truncations, the change penalty and discount they were
collected with, their value scale, a fingerprint, the manifests' commit order).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from gapplanner.records import GAP_FEATURE_NAMES
from rlselect.batch import TransitionTensors

ASSOCIATION_COLUMN = GAP_FEATURE_NAMES.index("association")
"""Gap feature column of the association flag (1: not the previously chosen gap)."""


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


def recorded_env_setting(roots: Sequence[Path], key: str, flag: str) -> float:
    """The environment setting ``env.<key>`` the datasets were collected with (``metadata.json``).

    Raises :class:`rlselect.dataset.DatasetError`, naming the CLI ``flag`` that needs it, if it
    is not recorded or the datasets differ.
    """
    from rlselect.dataset_errors import DatasetError
    from rlselect.dataset_metadata import read_metadata, recorded_env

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


def commit_order(roots: Sequence[Path]) -> torch.Tensor:
    """Row indices (int64) that put the rows of ``rlselect.dataset.load_tensors(roots)`` into
    the manifests' commit order: ``data.index(commit_order(roots))`` are the rows as the loader
    read them before the episode-order loader (chunk after chunk as the manifest lists them, an order that
    parallel workers make depend on timing).

    The loader reads each dataset's chunks in ``Manifest.in_episode_order``, a chunk's rows
    one block, and joins several datasets in the given order; this reads only the manifests.
    """
    from rlselect.dataset_manifest import read_manifest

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
