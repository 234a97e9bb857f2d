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


The jobs live in their own modules, and every public name is re-exported here:
:mod:`rlselect.dataset_format` (keys, dtypes, file names, manifest records),
:mod:`rlselect.dataset_errors`, :mod:`rlselect.atomic_files` (crash-safe writes, checksums),
:mod:`rlselect.dataset_chunks` (episode buffer, chunk write / read),
:mod:`rlselect.dataset_manifest` (manifest read / write / commit),
:mod:`rlselect.dataset_metadata` (``metadata.json``, the discount check) and
:mod:`rlselect.dataset_loader` (arrays, joined datasets, tensors). This module adds
:func:`verify_dataset` and the ``python -m rlselect verify`` command.

This module needs no torch (collection workers import it); :func:`to_tensors` imports torch
when called. Every file is written atomically (temporary file in the same directory, ``fsync``,
``os.replace``, directory ``fsync``), so a crash leaves either the old or the new file,
never a torn one. Files are read with ``np.load(..., allow_pickle=False)``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rlselect.atomic_files import atomic_write as atomic_write
from rlselect.atomic_files import atomic_write_json as atomic_write_json
from rlselect.atomic_files import sha256_file as sha256_file
from rlselect.dataset_chunks import EpisodeBuffer as EpisodeBuffer
from rlselect.dataset_chunks import chunk_name as chunk_name
from rlselect.dataset_chunks import chunk_schema as chunk_schema
from rlselect.dataset_chunks import read_chunk as read_chunk
from rlselect.dataset_chunks import used_extents as used_extents
from rlselect.dataset_chunks import write_chunk as write_chunk
from rlselect.dataset_errors import ChunkError as ChunkError
from rlselect.dataset_errors import CorruptChunkError as CorruptChunkError
from rlselect.dataset_errors import DatasetError as DatasetError
from rlselect.dataset_errors import DatasetMismatchError as DatasetMismatchError
from rlselect.dataset_errors import DiscountMismatchError as DiscountMismatchError
from rlselect.dataset_errors import ManifestError as ManifestError
from rlselect.dataset_errors import MetadataError as MetadataError
from rlselect.dataset_errors import MissingChunkError as MissingChunkError
from rlselect.dataset_errors import TruncatedChunkError as TruncatedChunkError
from rlselect.dataset_format import CHUNK_DIR as CHUNK_DIR
from rlselect.dataset_format import CHUNK_KEYS as CHUNK_KEYS
from rlselect.dataset_format import FORMAT_NAME as FORMAT_NAME
from rlselect.dataset_format import FORMAT_VERSION as FORMAT_VERSION
from rlselect.dataset_format import MANIFEST_NAME as MANIFEST_NAME
from rlselect.dataset_format import METADATA_NAME as METADATA_NAME
from rlselect.dataset_format import OBS_DTYPES as OBS_DTYPES
from rlselect.dataset_format import OBS_KEYS as OBS_KEYS
from rlselect.dataset_format import SCALAR_DTYPES as SCALAR_DTYPES
from rlselect.dataset_format import ChunkRecord as ChunkRecord
from rlselect.dataset_format import FailedEpisode as FailedEpisode
from rlselect.dataset_format import Manifest as Manifest
from rlselect.dataset_loader import ObsArrays as ObsArrays
from rlselect.dataset_loader import TransitionArrays as TransitionArrays
from rlselect.dataset_loader import concatenate_transitions as concatenate_transitions
from rlselect.dataset_loader import load_tensors as load_tensors
from rlselect.dataset_loader import load_transitions as load_transitions
from rlselect.dataset_loader import obs_to_tensors as obs_to_tensors
from rlselect.dataset_loader import to_tensors as to_tensors
from rlselect.dataset_manifest import SEGMENT_DIR as SEGMENT_DIR
from rlselect.dataset_manifest import SEGMENT_SIZE as SEGMENT_SIZE
from rlselect.dataset_manifest import ManifestWriter as ManifestWriter
from rlselect.dataset_manifest import commit_chunk as commit_chunk
from rlselect.dataset_manifest import read_manifest as read_manifest
from rlselect.dataset_manifest import write_manifest as write_manifest
from rlselect.dataset_metadata import check_discount as check_discount
from rlselect.dataset_metadata import package_versions as package_versions
from rlselect.dataset_metadata import read_metadata as read_metadata
from rlselect.dataset_metadata import recorded_env as recorded_env
from rlselect.dataset_metadata import write_metadata as write_metadata

if TYPE_CHECKING:
    from rlselect.batch import ObsTensors as ObsTensors
    from rlselect.batch import TransitionTensors as TransitionTensors


def verify_dataset(root: Path) -> Manifest:
    """Check every chunk of the dataset (size, sha256, readability); returns the manifest.

    Raises the first :class:`ChunkError` found, naming the chunk.
    """
    manifest = read_manifest(root)
    for record in manifest.chunks:
        read_chunk(root, record, verify=True)
    return manifest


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
