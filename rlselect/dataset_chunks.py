"""Dataset chunks: one episode's transitions as arrays, written to and read back from ``.npz``.

The chunk arrays are described in :mod:`rlselect.dataset`. Files are read with
``np.load(..., allow_pickle=False)``.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlselect.atomic_files import atomic_write, sha256_file
from rlselect.dataset_errors import CorruptChunkError, DatasetError, MissingChunkError, TruncatedChunkError
from rlselect.dataset_format import CHUNK_DIR, CHUNK_KEYS, OBS_DTYPES, OBS_KEYS, SCALAR_DTYPES, ChunkRecord


class EpisodeBuffer:
    """Accumulates the transitions of one episode and turns them into chunk arrays."""

    def __init__(self) -> None:
        self._obs: list[Mapping[str, Any]] = []
        self._next_obs: list[Mapping[str, Any]] = []
        self._scalars: dict[str, list[Any]] = {k: [] for k in SCALAR_DTYPES}

    def __len__(self) -> int:
        return len(self._obs)

    def add(
        self,
        obs: Mapping[str, Any],
        action: int,
        reward: float,
        next_obs: Mapping[str, Any],
        duration: float,
        terminal: bool,
        truncated: bool = False,
    ) -> None:
        """Append one transition; ``duration`` is the option length k [decision intervals]."""
        self._obs.append(obs)
        self._next_obs.append(next_obs)
        for key, value in (
            ("action", int(action)),
            ("reward", float(reward)),
            ("duration", float(duration)),
            ("terminal", bool(terminal)),
            ("truncated", bool(truncated)),
        ):
            self._scalars[key].append(value)

    def arrays(self, template: Mapping[str, Any] | None = None) -> dict[str, NDArray[Any]]:
        """The chunk arrays (table in :mod:`rlselect.dataset`). ``template`` gives the shapes when empty."""
        out: dict[str, NDArray[Any]] = {}
        for prefix, rows in (("obs", self._obs), ("next_obs", self._next_obs)):
            for key in OBS_KEYS:
                dtype = OBS_DTYPES[key]
                if rows:
                    out[f"{prefix}/{key}"] = np.stack([np.asarray(r[key], dtype=dtype) for r in rows])
                else:
                    shape = () if template is None else np.shape(template[key])
                    out[f"{prefix}/{key}"] = np.zeros((0, *shape), dtype=dtype)
        for key, dtype in SCALAR_DTYPES.items():
            out[key] = np.array(self._scalars[key], dtype=dtype)
        return out


def chunk_name(episode: int) -> str:
    """Relative file name of the chunk of episode ``episode``."""
    return f"{CHUNK_DIR}/ep_{episode:07d}.npz"


def write_chunk(root: Path, episode: int, seed: int, arrays: Mapping[str, NDArray[Any]]) -> ChunkRecord:
    """Write one episode's arrays atomically as a compressed ``.npz``; returns its record.

    Safe to call from a worker process: it touches only its own chunk file.
    """
    missing = set(CHUNK_KEYS) - set(arrays)
    if missing:
        raise DatasetError(f"episode {episode}: chunk arrays lack {sorted(missing)}")
    counts = {len(arrays[k]) for k in CHUNK_KEYS}
    if len(counts) != 1:
        raise DatasetError(f"episode {episode}: arrays disagree on the transition count {counts}")
    rel = chunk_name(episode)
    path = Path(root) / rel
    with atomic_write(path) as handle:
        np.savez_compressed(handle, allow_pickle=False, **{k: arrays[k] for k in CHUNK_KEYS})
    vehicles_used, gaps_used = used_extents(arrays)
    return ChunkRecord(
        file=rel,
        episode=int(episode),
        seed=int(seed),
        count=counts.pop(),
        bytes=path.stat().st_size,
        sha256=sha256_file(path),
        vehicles_used=vehicles_used,
        gaps_used=gaps_used,
    )


def used_extents(arrays: Mapping[str, NDArray[Any]]) -> tuple[int, int]:
    """(vehicle slots, gap slots) that the transitions use: 1 + the last slot that holds a real
    vehicle, and 1 + the last slot that holds a gap with non-zero features or (when the action
    mask has one entry per gap) a proposal or a chosen action."""
    vehicles = _used_extent([arrays["obs/vehicles_mask"], arrays["next_obs/vehicles_mask"]])
    gap_masks = [np.any(arrays[f"{p}/gaps"] != 0, axis=-1) for p in ("obs", "next_obs")]
    if arrays["obs/action_mask"].shape[1:] == arrays["obs/gaps"].shape[1:2]:  # options-shaped
        gap_masks += [arrays["obs/action_mask"], arrays["next_obs/action_mask"]]
        actions = arrays["action"]
        gap_masks.append(np.zeros((1, 1), bool) if not actions.size else
                         np.arange(int(actions.max()) + 1)[None, :] >= 0)  # fmt: skip
    return vehicles, _used_extent(gap_masks)


def chunk_schema(arrays: Mapping[str, NDArray[Any]]) -> dict[str, tuple[list[int], str]]:
    """Per key: (per-transition shape, dtype name)."""
    return {k: (list(arrays[k].shape[1:]), arrays[k].dtype.name) for k in CHUNK_KEYS}


def _used_extent(masks: list[NDArray[Any]]) -> int:
    """1 + the last padded index that is set in any of the (N, K) masks (0 if none)."""
    extent = 0
    for mask in masks:
        if mask.size:
            cols = np.flatnonzero(mask.any(axis=0))
            if cols.size:
                extent = max(extent, int(cols[-1]) + 1)
    return extent


def read_chunk(root: Path, record: ChunkRecord, verify: bool = True) -> dict[str, NDArray[Any]]:
    """Load one chunk's arrays, checking size, sha256 (if ``verify``), keys and counts.

    Raises :class:`MissingChunkError`, :class:`TruncatedChunkError` or
    :class:`CorruptChunkError` naming the chunk.
    """
    path = Path(root) / record.file
    if not path.is_file():
        raise MissingChunkError(record.file, "file does not exist")
    size = path.stat().st_size
    if size != record.bytes:
        raise TruncatedChunkError(record.file, f"{size} bytes on disk, manifest says {record.bytes}")
    if verify:
        digest = sha256_file(path)
        if digest != record.sha256:
            raise CorruptChunkError(record.file, f"sha256 {digest} != manifest {record.sha256}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise CorruptChunkError(record.file, f"unreadable npz: {exc!r}") from exc
    missing = set(CHUNK_KEYS) - set(arrays)
    if missing:
        raise CorruptChunkError(record.file, f"missing arrays {sorted(missing)}")
    bad = {k: len(arrays[k]) for k in CHUNK_KEYS if len(arrays[k]) != record.count}
    if bad:
        raise CorruptChunkError(record.file, f"counts {bad} != manifest count {record.count}")
    return arrays
