"""Transition datasets: chunked ``.npz`` files, a JSON manifest with checksums, a verifying reader.

Layout of a dataset directory::

    DIR/manifest.json      chunk list: file, episode index and seed, transition count, bytes, sha256
    DIR/metadata.json      config, seeds and package versions that produced the data
    DIR/chunks/ep_<index>.npz   one finished episode per chunk

A chunk holds, for its ``T`` transitions (row ``i`` = decision ``i`` of the episode; with
branched collection, ``CollectConfig.branch_actions`` > 0, a decision's counterfactual rows
come first, all with the same ``obs``, and its behaviour row last):

=====================  ==================  =======  ============================================
key                    shape               dtype    content
=====================  ==================  =======  ============================================
``obs/ego``            (T, 3)              float32  ego static features
``obs/vehicles``       (T, V, 3)           float32  surrounding vehicles, zero padded
``obs/vehicles_mask``  (T, V)              int8     1 for a real vehicle
``obs/gaps``           (T, G, 5)           float32  gap features, zero padded
``obs/action_mask``    (T, A)              int8     1 for a proposed action (A = G, or 3)
``next_obs/<key>``     as above                     the observation the option ended in
``action``             (T,)                int64    index of the chosen gap / high-level action
``reward``             (T,)                float32  reward of the option (discounted inside it)
``duration``           (T,)                float32  option length k [decision intervals]
``terminal``           (T,)                bool     the episode ended (a collision), no bootstrap
``truncated``          (T,)                bool     cut by the time limit, road end or goal (bootstrapped)
=====================  ==================  =======  ============================================

This module needs no torch (collection workers import it); :func:`to_tensors` imports torch
when called. Every file is written atomically (temporary file in the same directory, ``fsync``,
``os.replace``, directory ``fsync``), so a crash leaves either the old or the new file,
never a torn one. Files are read with ``np.load(..., allow_pickle=False)``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from rlselect.batch import ObsTensors, TransitionTensors

OBS_KEYS: tuple[str, ...] = ("ego", "vehicles", "vehicles_mask", "gaps", "action_mask")
"""Keys of an observation dictionary (docs/architecture.md)."""

OBS_DTYPES: Mapping[str, type[np.generic]] = MappingProxyType(
    {
        "ego": np.float32,
        "vehicles": np.float32,
        "vehicles_mask": np.int8,
        "gaps": np.float32,
        "action_mask": np.int8,
    }
)
SCALAR_DTYPES: Mapping[str, type[np.generic]] = MappingProxyType(
    {
        "action": np.int64,
        "reward": np.float32,
        "duration": np.float32,
        "terminal": np.bool_,
        "truncated": np.bool_,
    }
)
CHUNK_KEYS: tuple[str, ...] = (
    *(f"obs/{k}" for k in OBS_KEYS),
    *(f"next_obs/{k}" for k in OBS_KEYS),
    *SCALAR_DTYPES,
)
MANIFEST_NAME = "manifest.json"
METADATA_NAME = "metadata.json"
CHUNK_DIR = "chunks"
FORMAT_NAME = "aql-map-transitions"
FORMAT_VERSION = 1


# ----------------------------------------------------------------------------- errors


class DatasetError(RuntimeError):
    """Base class of every dataset problem."""


class ManifestError(DatasetError):
    """The manifest is missing, unreadable or inconsistent."""


class ChunkError(DatasetError):
    """A chunk is missing, truncated or corrupt; ``chunk`` names its file."""

    def __init__(self, chunk: str, reason: str) -> None:
        super().__init__(f"chunk {chunk!r}: {reason}")
        self.chunk = chunk
        self.reason = reason


class MissingChunkError(ChunkError):
    """A chunk listed in the manifest does not exist."""


class TruncatedChunkError(ChunkError):
    """A chunk is shorter (or longer) than the manifest says."""


class CorruptChunkError(ChunkError):
    """A chunk's checksum or content does not match the manifest."""


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class ChunkRecord:
    """One committed chunk (one episode) as listed in the manifest."""

    file: str
    """Path relative to the dataset directory."""
    episode: int
    """Episode index within the collection run."""
    seed: int
    """Seed the episode was generated from."""
    count: int
    """Number of transitions."""
    bytes: int
    """File size [bytes]."""
    sha256: str
    """Hex digest of the file."""
    vehicles_used: int = -1
    """1 + the last vehicle slot any of its observations uses (-1: unknown)."""
    gaps_used: int = -1
    """1 + the last gap slot any of its observations uses or proposes (-1: unknown)."""


@dataclass(frozen=True, slots=True)
class FailedEpisode:
    """An episode given up after repeated failures."""

    episode: int
    seed: int
    attempts: int
    reason: str


@dataclass(frozen=True, slots=True)
class Manifest:
    """The dataset's table of contents."""

    chunks: tuple[ChunkRecord, ...] = ()
    failed: tuple[FailedEpisode, ...] = ()
    schema: Mapping[str, tuple[list[int], str]] | None = None
    """Per key: (per-transition shape, dtype name); fixed by the first chunk."""

    @property
    def total(self) -> int:
        """Number of committed transitions."""
        return sum(c.count for c in self.chunks)

    @property
    def episodes(self) -> frozenset[int]:
        """Indices of the committed episodes."""
        return frozenset(c.episode for c in self.chunks)

    @property
    def in_episode_order(self) -> tuple[ChunkRecord, ...]:
        """The committed records sorted by episode index: the order the loader reads in.

        The manifest lists records in commit order, which parallel workers make depend on
        timing; reading in episode order makes the loaded rows, and so a seeded training run,
        a function of the dataset's content alone.
        """
        return tuple(sorted(self.chunks, key=lambda c: c.episode))

    def header_json(self) -> dict[str, Any]:
        """Everything but the chunk list, JSON-serialisable."""
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "total": self.total,
            "schema": None if self.schema is None else dict(self.schema),
            "failed": [
                {"episode": f.episode, "seed": f.seed, "attempts": f.attempts, "reason": f.reason}
                for f in self.failed
            ],
        }

    def to_json(self) -> dict[str, Any]:
        """JSON-serialisable form (all chunks inline)."""
        return {
            **self.header_json(),
            "chunks": [
                {
                    "file": c.file,
                    "episode": c.episode,
                    "seed": c.seed,
                    "count": c.count,
                    "bytes": c.bytes,
                    "sha256": c.sha256,
                    "vehicles_used": c.vehicles_used,
                    "gaps_used": c.gaps_used,
                }
                for c in self.chunks
            ],
        }

    @staticmethod
    def from_json(data: Mapping[str, Any]) -> Manifest:
        """Parse; raises :class:`ManifestError` on a wrong format."""
        if data.get("format") != FORMAT_NAME or data.get("version") != FORMAT_VERSION:
            raise ManifestError(
                f"not an {FORMAT_NAME} v{FORMAT_VERSION} manifest: "
                f"format={data.get('format')!r} version={data.get('version')!r}"
            )
        try:
            chunks = tuple(
                ChunkRecord(
                    file=str(c["file"]),
                    episode=int(c["episode"]),
                    seed=int(c["seed"]),
                    count=int(c["count"]),
                    bytes=int(c["bytes"]),
                    sha256=str(c["sha256"]),
                    vehicles_used=int(c.get("vehicles_used", -1)),
                    gaps_used=int(c.get("gaps_used", -1)),
                )
                for c in data["chunks"]
            )
            failed = tuple(
                FailedEpisode(int(f["episode"]), int(f["seed"]), int(f["attempts"]), str(f["reason"]))
                for f in data.get("failed", [])
            )
            raw_schema = data.get("schema")
            schema = (
                None
                if raw_schema is None
                else {str(k): (list(map(int, v[0])), str(v[1])) for k, v in raw_schema.items()}
            )
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise ManifestError(f"malformed manifest: {exc!r}") from exc
        return Manifest(chunks=chunks, failed=failed, schema=schema)


# ----------------------------------------------------------------------------- atomic io


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):  # not supported on every filesystem
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[Any]:
    """Open a temporary binary file next to ``path``; on success fsync it and rename onto ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched. The file
    gets mode 0o644, as a plain ``open`` would under the usual umask (``mkstemp`` creates 0o600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    _fsync_dir(path.parent)


def atomic_write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON atomically."""
    with atomic_write(path) as handle:
        handle.write(json.dumps(data, indent=1, sort_keys=False).encode("utf-8"))


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- episodes -> chunks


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
        """The chunk arrays (module docstring). ``template`` gives the shapes when empty."""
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


# ----------------------------------------------------------------------------- manifest io


def read_manifest(root: Path) -> Manifest:
    """Read ``root/manifest.json`` and its sealed segments (checksummed).

    Raises :class:`ManifestError` if absent, malformed or a segment is missing / corrupt.
    """
    path = Path(root) / MANIFEST_NAME
    try:
        data = json.loads(path.read_text("utf-8"))
    except FileNotFoundError as exc:
        raise ManifestError(f"no manifest at {path}") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"unreadable manifest {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ManifestError(f"unreadable manifest {path}: a JSON {type(data).__name__}, not an object")
    sealed: list[Any] = []
    segments = data.get("segments", [])
    if not isinstance(segments, list) or not all(
        isinstance(g, dict) and "file" in g and "sha256" in g for g in segments
    ):
        raise ManifestError(f"malformed manifest {path}: 'segments' is not a list of file records")
    for segment in segments:
        seg_path = Path(root) / str(segment["file"])
        try:
            raw = seg_path.read_bytes()
        except OSError as exc:
            raise ManifestError(f"manifest segment {segment['file']!r} unreadable: {exc}") from exc
        if hashlib.sha256(raw).hexdigest() != segment["sha256"]:
            raise ManifestError(f"manifest segment {segment['file']!r} fails its sha256")
        try:
            records = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ManifestError(f"manifest segment {segment['file']!r} unreadable: {exc}") from exc
        if not isinstance(records, list):
            raise ManifestError(f"manifest segment {segment['file']!r} is not a JSON list")
        sealed.extend(records)
    if sealed:
        chunks = data.get("chunks", [])
        if not isinstance(chunks, list):
            raise ManifestError(f"malformed manifest {path}: 'chunks' is not a list")
        data = {**data, "chunks": sealed + chunks}
    return Manifest.from_json(data)


def _record_json(record: ChunkRecord) -> str:
    return json.dumps(
        {
            "file": record.file,
            "episode": record.episode,
            "seed": record.seed,
            "count": record.count,
            "bytes": record.bytes,
            "sha256": record.sha256,
            "vehicles_used": record.vehicles_used,
            "gaps_used": record.gaps_used,
        }
    )


SEGMENT_DIR = "manifest.d"
SEGMENT_SIZE = 1000
"""Chunk records per sealed manifest segment."""


class ManifestWriter:
    """Writes manifests atomically at a cost that does not grow with the dataset.

    The chunk list is stored as immutable, content-addressed segment files of
    :data:`SEGMENT_SIZE` records (``manifest.d/seg_<k>_<sha>.json``, listed with their sha256 in
    ``manifest.json``) plus an open tail kept in ``manifest.json`` itself. A commit rewrites
    only ``manifest.json`` (header + < SEGMENT_SIZE records); a full tail is first sealed into a
    new segment file. A crash at any point leaves a manifest that references complete files.
    """

    def __init__(self, root: Path, segment_size: int = SEGMENT_SIZE) -> None:
        self.root = Path(root)
        self.segment_size = segment_size
        self._cache: dict[ChunkRecord, str] = {}
        self._segments: list[tuple[tuple[ChunkRecord, ...], dict[str, Any]]] = []

    def _line(self, record: ChunkRecord) -> str:
        text = self._cache.get(record)
        if text is None:
            text = self._cache[record] = _record_json(record)
        return text

    def _seal(self, k: int, records: tuple[ChunkRecord, ...]) -> dict[str, Any]:
        body = ("[\n" + ",\n".join(self._line(r) for r in records) + "\n]\n").encode("utf-8")
        digest = hashlib.sha256(body).hexdigest()
        rel = f"{SEGMENT_DIR}/seg_{k:05d}_{digest[:16]}.json"
        if not (self.root / rel).exists():
            with atomic_write(self.root / rel) as handle:
                handle.write(body)
        return {"file": rel, "chunks": len(records), "sha256": digest}

    def write(self, manifest: Manifest) -> None:
        """Replace the manifest atomically by ``manifest``."""
        chunks = manifest.chunks
        n_sealed = (len(chunks) // self.segment_size) * self.segment_size
        segments: list[tuple[tuple[ChunkRecord, ...], dict[str, Any]]] = []
        for k, start in enumerate(range(0, n_sealed, self.segment_size)):
            records = chunks[start : start + self.segment_size]
            if k < len(self._segments) and self._segments[k][0] == records:
                segments.append(self._segments[k])
            else:
                segments.append((records, self._seal(k, records)))
        self._segments = segments
        header = manifest.header_json()
        header["segments"] = [entry for _, entry in segments]
        tail = [self._line(r) for r in chunks[n_sealed:]]
        body = json.dumps(header)[:-1] + ', "chunks": [\n' + ",\n".join(tail) + "\n]}\n"
        with atomic_write(self.root / MANIFEST_NAME) as handle:
            handle.write(body.encode("utf-8"))
        self._remove_stale_segments({entry["file"] for _, entry in segments})

    def _remove_stale_segments(self, keep: set[str]) -> None:
        directory = self.root / SEGMENT_DIR
        if not directory.is_dir():
            return
        for path in directory.glob("seg_*.json"):
            if f"{SEGMENT_DIR}/{path.name}" not in keep:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()


def write_manifest(root: Path, manifest: Manifest) -> None:
    """Write the manifest atomically (use one :class:`ManifestWriter` for repeated commits)."""
    ManifestWriter(root).write(manifest)


def commit_chunk(manifest: Manifest, record: ChunkRecord, schema: Mapping[str, Any]) -> Manifest:
    """Manifest with ``record`` appended (or replacing the record of the same episode in place).

    Raises :class:`DatasetError` if the chunk's schema differs from the dataset's.
    """
    schema = {k: (list(v[0]), str(v[1])) for k, v in schema.items()}
    if manifest.schema is not None and dict(manifest.schema) != schema:
        raise DatasetError(
            f"chunk {record.file!r} has schema {schema}, the dataset has {dict(manifest.schema)}"
        )
    old = [i for i, c in enumerate(manifest.chunks) if c.episode == record.episode]
    if old:  # a redone episode replaces its record in place
        i = old[0]
        chunks = (*manifest.chunks[:i], record, *manifest.chunks[i + 1 :])
    else:  # commit order (the loader reads in episode order)
        chunks = (*manifest.chunks, record)
    failed = manifest.failed
    if any(f.episode == record.episode for f in failed):
        failed = tuple(f for f in failed if f.episode != record.episode)
    return Manifest(chunks=chunks, failed=failed, schema=schema)


def write_metadata(root: Path, metadata: Mapping[str, Any]) -> None:
    """Write ``metadata.json`` atomically (config, seeds, versions)."""
    atomic_write_json(Path(root) / METADATA_NAME, dict(metadata))


class MetadataError(DatasetError):
    """``metadata.json`` is unreadable or not a JSON object."""


def read_metadata(root: Path) -> dict[str, Any]:
    """Read ``metadata.json`` (empty dict if absent); :class:`MetadataError` if unreadable."""
    path = Path(root) / METADATA_NAME
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MetadataError(f"unreadable {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise MetadataError(f"unreadable {path}: a JSON {type(data).__name__}, not an object")
    return data


def recorded_env(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The environment description of a dataset's metadata (``env``; empty when the data has
    none yet, e.g. a collection that committed no episode, or when it is not an object)."""
    env = metadata.get("env")
    return dict(env) if isinstance(env, Mapping) else {}


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape the data (absent ones as ``"not installed"``)."""
    import platform
    from importlib import metadata as importlib_metadata

    versions = {"python": platform.python_version()}
    for name in ("aql-map", "numpy", "torch", "gymnasium", "eclipse-sumo", "libsumo", "osqp"):
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


# ----------------------------------------------------------------------------- reading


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


def verify_dataset(root: Path) -> Manifest:
    """Check every chunk of the dataset (size, sha256, readability); returns the manifest.

    Raises the first :class:`ChunkError` found, naming the chunk.
    """
    manifest = read_manifest(root)
    for record in manifest.chunks:
        read_chunk(root, record, verify=True)
    return manifest


class ObsArrays(NamedTuple):
    """A batch of observations as numpy arrays (shapes: module docstring, leading N)."""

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


def _used_extent(masks: list[NDArray[Any]]) -> int:
    """1 + the last padded index that is set in any of the (N, K) masks (0 if none)."""
    extent = 0
    for mask in masks:
        if mask.size:
            cols = np.flatnonzero(mask.any(axis=0))
            if cols.size:
                extent = max(extent, int(cols[-1]) + 1)
    return extent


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


class DiscountMismatchError(DatasetError):
    """The trainer's gamma differs from the gamma the environment discounted the options with."""


def check_discount(root: Path, gamma: float) -> None:
    """Refuse to train with ``gamma`` on data whose option rewards used another discount.

    The environment discounts the reward *inside* an option with its own gamma
    (``metadata.json``: ``env.gamma``); the trainer discounts the next state with gamma^k.
    Both must be the same number, or the targets mix two discount factors.
    """
    env_gamma = recorded_env(read_metadata(Path(root))).get("gamma")
    if env_gamma is not None and not math.isclose(float(env_gamma), gamma, rel_tol=0.0, abs_tol=1e-12):
        raise DiscountMismatchError(
            f"{root}: the data was collected with gamma = {env_gamma} (env.gamma in {METADATA_NAME}), "
            f"training asks for gamma = {gamma}"
        )


class DatasetMismatchError(DatasetError):
    """Datasets that cannot be trained on together (other mode or other feature widths)."""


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


def __getattr__(name: str) -> Any:
    """Lazy re-export of the tensor batches (keeps this module importable without torch)."""
    if name in ("ObsTensors", "TransitionTensors"):
        from rlselect import batch

        return getattr(batch, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect verify``."""
    parser.add_argument("data", help="dataset directory")


def run(args: argparse.Namespace) -> int:
    """Verify every chunk of a dataset; prints a JSON summary, exit code 1 naming a bad chunk."""
    try:
        manifest = verify_dataset(Path(args.data))
    except DatasetError as exc:
        print(json.dumps({"ok": False, "error": type(exc).__name__, "message": str(exc),
                          "chunk": getattr(exc, "chunk", None)}))  # fmt: skip
        return 1
    print(json.dumps({"ok": True, "transitions": manifest.total, "chunks": len(manifest.chunks),
                      "failed_episodes": len(manifest.failed)}))  # fmt: skip
    return 0
