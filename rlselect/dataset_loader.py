"""Loading datasets for training: chunks into preallocated arrays, several datasets joined, tensors.

This module needs no torch at import; :func:`to_tensors` imports torch when called.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from rlselect.dataset_chunks import read_chunk, used_extents
from rlselect.dataset_errors import CorruptChunkError, DatasetMismatchError, ManifestError
from rlselect.dataset_format import CHUNK_KEYS
from rlselect.dataset_manifest import read_manifest
from rlselect.dataset_metadata import check_discount, read_metadata

if TYPE_CHECKING:
    from rlselect.batch import ObsTensors, TransitionTensors


class ObsArrays(NamedTuple):
    """A batch of observations as numpy arrays (shapes: :mod:`rlselect.dataset`, leading N)."""

    ego: NDArray[np.float32]
    vehicles: NDArray[np.float32]
    vehicles_mask: NDArray[np.int8]
    gaps: NDArray[np.float32]
    action_mask: NDArray[np.int8]


class TransitionArrays(NamedTuple):
    """A whole dataset in memory as numpy arrays with leading dimension N."""

    obs: ObsArrays
    action: NDArray[np.int64]
    reward: NDArray[np.float32]
    next_obs: ObsArrays
    duration: NDArray[np.float32]
    terminal: NDArray[np.bool_]

    @property
    def size(self) -> int:
        """Number of transitions."""
        return int(self.action.shape[0])


def load_transitions(
    root: Path, verify: bool = True, trim: bool = True, mode: str | None = None
) -> TransitionArrays:
    """Load every committed chunk, in episode order, into preallocated arrays (no
    intermediate concatenation).

    With ``trim`` the vehicle and gap padding is cut to the largest index any transition
    uses; the networks are invariant to padding, so this changes no q-value, only memory and
    speed. ``mode`` ("options" | "highlevel", default: ``metadata.json``'s) decides whether the
    action mask follows the gaps (options) or keeps its (3,) shape (high-level).
    """
    root = Path(root)
    if mode is None:
        mode = str(read_metadata(root).get("mode", "options"))
    if mode not in ("options", "highlevel"):
        raise ManifestError(f"unknown dataset mode {mode!r}")
    manifest = read_manifest(root)
    if manifest.schema is None or not manifest.chunks:
        raise ManifestError(f"dataset {root} has no committed transitions")
    schema = manifest.schema
    n = manifest.total
    full_v = schema["obs/vehicles"][0][0]
    full_g = schema["obs/gaps"][0][0]
    highlevel = mode == "highlevel"
    known = all(c.vehicles_used >= 0 and c.gaps_used >= 0 for c in manifest.chunks)
    v_keep, g_keep = full_v, full_g
    if trim and known:  # trimmed sizes from the manifest: allocate only what is kept
        v_keep = max(1, *(c.vehicles_used for c in manifest.chunks))
        g_keep = max(1, *(c.gaps_used for c in manifest.chunks))

    def kept_shape(key: str) -> list[int]:
        shape = list(schema[key][0])
        name = key.split("/")[-1]
        if name in ("vehicles", "vehicles_mask"):
            shape[0] = v_keep
        elif name == "gaps" or (name == "action_mask" and not highlevel):
            shape[0] = g_keep
        return shape

    out: dict[str, NDArray[Any]] = {
        k: np.zeros((n, *kept_shape(k)), dtype=np.dtype(schema[k][1])) for k in CHUNK_KEYS
    }
    row = 0
    for record in manifest.in_episode_order:
        arrays = read_chunk(root, record, verify=verify)
        for k in CHUNK_KEYS:
            if list(arrays[k].shape[1:]) != schema[k][0]:
                raise CorruptChunkError(
                    record.file, f"{k} has shape {arrays[k].shape[1:]}, schema {schema[k][0]}"
                )
            width = out[k].shape[1] if out[k].ndim > 1 else None
            out[k][row : row + record.count] = arrays[k] if width is None else arrays[k][:, :width]
        row += record.count
    if trim and not known:  # older manifests: measure on the loaded arrays
        v_used, g_used = used_extents(out)
        v_keep, g_keep = max(1, v_used), max(1, g_used)

    def obs(prefix: str) -> ObsArrays:
        a_keep = schema["obs/action_mask"][0][0] if highlevel else g_keep
        return ObsArrays(
            ego=out[f"{prefix}/ego"],
            vehicles=np.ascontiguousarray(out[f"{prefix}/vehicles"][:, :v_keep]),
            vehicles_mask=np.ascontiguousarray(out[f"{prefix}/vehicles_mask"][:, :v_keep]),
            gaps=np.ascontiguousarray(out[f"{prefix}/gaps"][:, :g_keep]),
            action_mask=np.ascontiguousarray(out[f"{prefix}/action_mask"][:, :a_keep]),
        )

    return TransitionArrays(
        obs=obs("obs"),
        action=out["action"],
        reward=out["reward"],
        next_obs=obs("next_obs"),
        duration=out["duration"],
        terminal=out["terminal"],
    )


def obs_to_tensors(obs: ObsArrays) -> ObsTensors:
    """Numpy observation batch -> tensors (float32 features, bool masks)."""
    import torch

    from rlselect.batch import ObsTensors

    return ObsTensors(
        ego=torch.from_numpy(np.asarray(obs.ego, dtype=np.float32)),
        vehicles=torch.from_numpy(np.asarray(obs.vehicles, dtype=np.float32)),
        vehicles_mask=torch.from_numpy(np.asarray(obs.vehicles_mask) != 0),
        gaps=torch.from_numpy(np.asarray(obs.gaps, dtype=np.float32)),
        action_mask=torch.from_numpy(np.asarray(obs.action_mask) != 0),
    )


def to_tensors(data: TransitionArrays) -> TransitionTensors:
    """Numpy dataset -> tensors (shares memory where the dtype already fits)."""
    import torch

    from rlselect.batch import TransitionTensors

    return TransitionTensors(
        obs=obs_to_tensors(data.obs),
        action=torch.from_numpy(np.asarray(data.action, dtype=np.int64)),
        reward=torch.from_numpy(np.asarray(data.reward, dtype=np.float32)),
        next_obs=obs_to_tensors(data.next_obs),
        duration=torch.from_numpy(np.asarray(data.duration, dtype=np.float32)),
        terminal=torch.from_numpy(np.asarray(data.terminal, dtype=np.bool_)),
    )


def _pad_columns(a: NDArray[Any], width: int) -> NDArray[Any]:
    """``a`` (N, K, ...) zero-padded along axis 1 to ``width``."""
    if a.shape[1] == width:
        return a
    pad = [(0, 0)] * a.ndim
    pad[1] = (0, width - a.shape[1])
    return np.pad(a, pad)


def concatenate_transitions(parts: Sequence[TransitionArrays]) -> TransitionArrays:
    """Several datasets as one, rows in order.

    The vehicle and gap padding is widened to the widest part with zeros (masked out, so no
    q-value changes). Raises :class:`DatasetMismatchError` if the feature widths differ (e.g. a
    5- and a 6-feature gap set) or the action masks cannot be aligned.
    """
    if not parts:
        raise DatasetMismatchError("no datasets to concatenate")
    if len(parts) == 1:
        return parts[0]

    def join(field: str) -> ObsArrays:
        obs = [getattr(p, field) for p in parts]
        out: dict[str, NDArray[Any]] = {}
        for name in ObsArrays._fields:
            arrays = [getattr(o, name) for o in obs]
            tails = {a.shape[2:] for a in arrays}
            if len(tails) > 1:
                raise DatasetMismatchError(f"{field}.{name}: feature shapes differ, {sorted(tails)}")
            width = max(a.shape[1] for a in arrays) if arrays[0].ndim > 1 else 0
            out[name] = np.concatenate([_pad_columns(a, width) if width else a for a in arrays])
        return ObsArrays(**out)

    widths = {p.obs.action_mask.shape[1] == p.obs.gaps.shape[1] for p in parts}
    if len(widths) > 1:
        raise DatasetMismatchError("an options and a high-level dataset cannot be concatenated")
    return TransitionArrays(
        obs=join("obs"),
        action=np.concatenate([p.action for p in parts]),
        reward=np.concatenate([p.reward for p in parts]),
        next_obs=join("next_obs"),
        duration=np.concatenate([p.duration for p in parts]),
        terminal=np.concatenate([p.terminal for p in parts]),
    )


def load_tensors(
    root: Path | Sequence[Path],
    verify: bool = True,
    trim: bool = True,
    mode: str | None = None,
    gamma: float | None = None,
) -> TransitionTensors:
    """:func:`load_transitions` followed by :func:`to_tensors`; with ``gamma`` given, first
    :func:`check_discount`.

    ``root`` may be several dataset directories of one mode: they are loaded in order and
    joined with :func:`concatenate_transitions`.
    """
    roots = [Path(root)] if isinstance(root, str | Path) else [Path(r) for r in root]
    seen: dict[Path, Path] = {}
    for r in roots:
        first = seen.setdefault(r.resolve(), r)
        if first is not r:
            same = "" if str(first) == str(r) else f" (as {str(first)!r} and {str(r)!r})"
            raise DatasetMismatchError(f"dataset {str(r)!r} is given twice{same}: its rows would count twice")
    recorded = {r: read_metadata(r).get("mode") for r in roots}
    modes = {str(m or "options") for m in recorded.values()}
    if mode is None and len(modes) > 1:
        raise DatasetMismatchError(f"datasets of different modes {sorted(modes)}: {[str(r) for r in roots]}")
    for r, m in recorded.items():
        if mode is not None and m is not None and str(m) != mode:
            raise DatasetMismatchError(f"dataset {r} holds {m} data, the requested mode is {mode}")
    parts = []
    for r in roots:
        if gamma is not None:
            check_discount(r, gamma)
        parts.append(load_transitions(r, verify=verify, trim=trim, mode=mode))
    return to_tensors(concatenate_transitions(parts))
