"""The dataset manifest on disk: reading it (with its sealed segments), writing it, committing chunks."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rlselect.atomic_files import atomic_write
from rlselect.dataset_errors import DatasetError, ManifestError
from rlselect.dataset_format import MANIFEST_NAME, ChunkRecord, Manifest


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
