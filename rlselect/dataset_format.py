"""What a transition dataset is on disk: array keys and dtypes, file names, manifest records.

The layout and the chunk arrays are described in :mod:`rlselect.dataset`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from rlselect.dataset_errors import ManifestError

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
