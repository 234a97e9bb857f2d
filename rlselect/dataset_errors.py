"""Errors of the transition datasets (:mod:`rlselect.dataset`): each names what is wrong."""

from __future__ import annotations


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


class MetadataError(DatasetError):
    """``metadata.json`` is unreadable or not a JSON object."""


class DiscountMismatchError(DatasetError):
    """The trainer's gamma differs from the gamma the environment discounted the options with."""


class DatasetMismatchError(DatasetError):
    """Datasets that cannot be trained on together (other mode or other feature widths)."""
