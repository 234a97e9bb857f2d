"""The dataset directory of a collection: its lock, the episode-prefix rule, what is committed.

The driver alone writes the manifest (``rlselect.dataset``): a chunk exists once the manifest
lists it. A dataset ends at :func:`prefix_end`, the episode prefix that first holds the
target, so the same command gives the same episodes whatever the timing of the simulators;
what is committed past it is surplus (:func:`drop_surplus`). One collection at a time writes a
directory (:func:`directory_lock`).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from rlselect.collect_config import CollectConfig, CollectError, settings_conflict
from rlselect.dataset_errors import DatasetError, ManifestError
from rlselect.dataset_format import CHUNK_DIR, MANIFEST_NAME, METADATA_NAME, Manifest
from rlselect.dataset_manifest import SEGMENT_DIR, read_manifest, write_manifest
from rlselect.dataset_metadata import package_versions, read_metadata, write_metadata

LOCK_NAME = ".lock"
LOCK_TRIES = 10


def lock_file_handle(root: Path) -> IO[str] | None:
    """``root/.lock`` opened and locked (``flock``, exclusive), or None if the file was
    unlinked or replaced before it was locked (try again); :class:`CollectError` if another
    collection holds it."""
    path = root / LOCK_NAME
    root.mkdir(parents=True, exist_ok=True)
    try:
        handle = open(path, "a")  # noqa: SIM115 (closed below or by directory_lock)
    except FileNotFoundError:  # root removed in between by a failed collection
        return None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        now = os.stat(path)
    except BlockingIOError as exc:
        handle.close()
        raise CollectError(f"{root} is being written by another collection") from exc
    except FileNotFoundError:
        handle.close()
        return None
    opened = os.fstat(handle.fileno())
    if (now.st_dev, now.st_ino) != (opened.st_dev, opened.st_ino):
        handle.close()
        return None
    return handle


@contextlib.contextmanager
def directory_lock(root: Path) -> Iterator[None]:
    """Hold ``root/.lock`` for writing. The file is never unlinked while a dataset may use it
    (:func:`remove_empty_dataset` removes it only with a folder it created, under the lock);
    a collector that locked the file just before that finds it unlinked and tries again, so
    two collectors never hold locks on two different files of one directory."""
    for _ in range(LOCK_TRIES):
        handle = lock_file_handle(root)
        if handle is not None:
            break
    else:
        raise CollectError(f"{root / LOCK_NAME} keeps being replaced; is another collection removing it?")
    try:
        yield
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


STOPPING_KEY = "stopping"
STOPPING_RULE = "episode-prefix"
"""``metadata.json``'s ``"stopping": "episode-prefix"``: the dataset was made under the
episode-prefix rule (:func:`prefix_end`); written when a dataset is created (or adopted,
:func:`open_dataset`). A dataset whose metadata lacks it was collected before the rule."""
EPISODE_END_KEY = "episode_end"
"""``metadata.json``'s ``"episode_end": K``: the largest episode prefix end a completed call
reached (every committed episode lies below it); episodes below it are never dropped."""


def follows_prefix_rule(metadata: Mapping[str, Any]) -> bool:
    """The dataset of ``metadata`` carries the episode-prefix marker (:data:`STOPPING_RULE`)."""
    return metadata.get(STOPPING_KEY) == STOPPING_RULE


def recorded_end(metadata: Mapping[str, Any]) -> int:
    """The recorded episode end (:data:`EPISODE_END_KEY`; 0 where none is recorded)."""
    value = metadata.get(EPISODE_END_KEY)
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else 0


def collected_before_rule(metadata: Mapping[str, Any]) -> bool:
    """A dataset collected before the episode-prefix rule: metadata without the marker."""
    return bool(metadata) and not follows_prefix_rule(metadata)


def surplus_bound(metadata: Mapping[str, Any], end: int) -> int:
    """Committed episodes at or past this index are surplus: max(``end``, recorded end)."""
    return max(end, recorded_end(metadata))


def holds_as_is(metadata: Mapping[str, Any], manifest: Manifest, target: int) -> bool:
    """The dataset needs no episode and no write for ``target``: a pre-rule dataset holding
    ``target`` transitions (:func:`kept_as_collected`), or a marked one holding its episode
    prefix with nothing committed past ``max(K, recorded end)`` (an interrupted call may have
    left such episodes; they are dropped under the lock)."""
    if collected_before_rule(metadata):
        return manifest.total >= target
    if not metadata:
        return False
    end = prefix_end(manifest, target)
    if end is None:
        return False
    bound = surplus_bound(metadata, end)
    return all(c.episode < bound for c in manifest.chunks)


def kept_as_collected(root: Path, manifest: Manifest, target: int) -> bool:
    """The dataset at ``root`` (with manifest ``manifest``) was collected before the
    episode-prefix rule (its ``metadata.json`` exists but lacks ``"stopping":
    "episode-prefix"``) and holds ``target`` transitions (``manifest.total >=
    target``). ``rlselect.collect.collect`` keeps such a dataset exactly as it is, hole below
    its end or not (e.g. episode 2484 without 2483): completing it would change the data under the models
    trained on it. Raises :class:`rlselect.dataset.MetadataError` if the metadata is unreadable.

    A dataset created under the rule carries the marker, so one whose collection was
    interrupted after its total passed the target, with an episode below K still running, is
    completed, not kept."""
    return collected_before_rule(read_metadata(Path(root))) and manifest.total >= target


def read_dataset(config: CollectConfig, root: Path) -> tuple[Manifest, dict[str, Any]]:
    """The dataset's manifest and metadata (empty ones if absent), reading only; refuse an
    incompatible resume (:func:`settings_conflict`)."""
    metadata = read_metadata(root)
    try:
        manifest = read_manifest(root)
    except ManifestError:
        if (root / MANIFEST_NAME).exists():
            raise
        manifest = Manifest()
    if metadata:
        conflict = settings_conflict(config, metadata)
        if conflict is not None:
            raise CollectError(conflict)
    return manifest, metadata


def open_dataset(
    config: CollectConfig, root: Path, manifest: Manifest, metadata: Mapping[str, Any]
) -> dict[str, Any]:
    """Make the dataset ready for writing (the lock held); returns its metadata.

    A new dataset gets its metadata with the episode-prefix marker (:data:`STOPPING_RULE`). A
    pre-rule dataset extended to a larger target is adopted: the marker, and as recorded end
    1 + its last episode, so that none of its episodes is ever dropped and an interrupted
    extension is completed like any marked dataset. Then stale temporary chunks are removed
    and the manifest is (re)written."""
    if not metadata:
        metadata = {
            "mode": config.mode,
            STOPPING_KEY: STOPPING_RULE,
            "collect": config.identity(),
            "seeds": {
                "run_seed": config.seed,
                "episode_seed": "SeedSequence([run_seed, index]).generate_state(1)[0] & 0x7FFFFFFF",
                "n_vehicles": "default_rng(episode_seed).integers(min_vehicles, max_vehicles+1)",
                "scene": "u = default_rng(episode_seed).random() drawn after n_vehicles, only if "
                "steady_fraction + boxed_fraction + tactical_fraction > 0: steady if u < "
                "steady_fraction, boxed if u < steady_fraction + boxed_fraction, tactical if u < "
                "steady_fraction + boxed_fraction + tactical_fraction (the scene: "
                "sim.tactical_split.sample('train', 1, episode_seed))",
                "policy": "default_rng([episode_seed, 1])",
            },
            "versions": package_versions(),
            "env": None,
            "created_unix": time.time(),
        }
        write_metadata(root, metadata)
    elif not follows_prefix_rule(metadata):
        metadata = {**metadata, STOPPING_KEY: STOPPING_RULE}
        if manifest.chunks:
            metadata[EPISODE_END_KEY] = max(recorded_end(metadata), 1 + max(manifest.episodes))
        write_metadata(root, metadata)
    remove_temp_files(root)
    write_manifest(root, manifest)
    return dict(metadata)


def remove_temp_files(root: Path) -> None:
    """Delete temporary chunk files left by killed simulators (none of this collection may be
    running)."""
    for stale in (root / CHUNK_DIR).glob(".*.tmp"):
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()


def remove_unlisted_chunks(root: Path, manifest: Manifest) -> int:
    """Delete the chunk files (``chunks/ep_*.npz``) that ``manifest`` does not list: written by
    a simulator stopped before the driver committed them, or left by a crash between a
    manifest write and a file removal (:func:`drop_surplus`). None of this collection's
    simulators may be running. Returns the number of files removed."""
    listed = {Path(c.file).name for c in manifest.chunks}
    removed = 0
    for path in (root / CHUNK_DIR).glob("ep_*.npz"):
        if path.name not in listed:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed += 1
    return removed


def prefix_end(manifest: Manifest, target: int, running: Iterable[int] = ()) -> int | None:
    """The dataset's episode count K for a target of ``target`` transitions, or None.

    K is the smallest index such that every episode below K is committed or given up, and
    the committed ones hold at least ``target`` transitions. Which episodes parallel simulators
    finish first depends on timing; this prefix does not, so a collection that stops at it
    (and drops what is committed past it, :func:`drop_surplus`) holds the same episodes on
    every run of the same command. Episodes in ``running`` count as done with no
    transitions: if K exists then, it exists once they are done, and no new episode is needed.
    """
    counts = {c.episode: c.count for c in manifest.chunks}
    given_up = {f.episode for f in manifest.failed} | set(running)
    total, index = 0, 0
    while total < target:
        if index in counts:
            total += counts[index]
        elif index not in given_up:
            return None
        index += 1
    return index


def drop_surplus(root: Path, manifest: Manifest, bound: int) -> Manifest:
    """Remove every committed episode at index >= ``bound``: manifest first, then files.

    ``rlselect.collect.collect`` passes ``max(prefix_end, recorded end)``: an episode past it is surplus
    whether this call or an interrupted earlier one committed it, and the episodes of an
    earlier completed call (all below the recorded end) stay. A crash in between leaves
    unlisted chunk files, never a listed chunk without its file; a later, larger collection
    recomputes those episodes from their seeds.
    """
    surplus = [c for c in manifest.chunks if c.episode >= bound]
    if not surplus:
        return manifest
    kept = replace(manifest, chunks=tuple(c for c in manifest.chunks if c.episode < bound))
    write_manifest(root, kept)
    for record in surplus:
        with contextlib.suppress(FileNotFoundError):
            (root / record.file).unlink()
    return kept


def remove_empty_dataset(root: Path, remove_dir: bool) -> None:
    """Delete a dataset this call created if it holds no episode (committed or failed): its
    manifest, metadata and empty folders; the lock file (still held) stays, so that every
    collector locks the same file. Only with ``remove_dir`` (``root`` was made by this call)
    and nothing else left in it are the lock file and ``root`` removed too; a collector that
    locked that file meanwhile finds it unlinked and tries again (:func:`directory_lock`)."""
    try:
        manifest = read_manifest(root)
    except DatasetError:
        return
    if manifest.chunks or manifest.failed:
        return
    for name in (MANIFEST_NAME, METADATA_NAME):
        with contextlib.suppress(FileNotFoundError):
            (root / name).unlink()
    for folder in (root / CHUNK_DIR, root / SEGMENT_DIR):
        with contextlib.suppress(OSError):  # not empty: someone else's files stay
            folder.rmdir()
    if remove_dir and [p.name for p in root.iterdir()] == [LOCK_NAME]:
        with contextlib.suppress(OSError):
            (root / LOCK_NAME).unlink()
            root.rmdir()


class PrefixCache:
    """:func:`prefix_end` and the total of a collection's manifest, recomputed only when the
    manifest object changes (it is immutable and replaced on every commit and failure) or,
    for :meth:`enough`, the set of running episodes does (each computation walks every chunk)."""

    __slots__ = ("_end", "_enough", "_manifest", "_running", "_total", "target")

    def __init__(self, target: int) -> None:
        self.target = target
        self._manifest: Manifest | None = None
        self._end: int | None = None
        self._total = 0
        self._running: frozenset[int] | None = None
        self._enough: int | None = None

    def _sync(self, manifest: Manifest) -> None:
        if manifest is not self._manifest:
            self._manifest = manifest
            self._end = prefix_end(manifest, self.target)
            self._total = manifest.total
            self._running = None

    def end(self, manifest: Manifest) -> int | None:
        """``prefix_end(manifest, target)``."""
        self._sync(manifest)
        return self._end

    def total(self, manifest: Manifest) -> int:
        """``manifest.total``."""
        self._sync(manifest)
        return self._total

    def enough(self, manifest: Manifest, running: frozenset[int]) -> int | None:
        """``prefix_end(manifest, target, running)``."""
        self._sync(manifest)
        if running != self._running:
            self._running = running
            self._enough = self._end if self._end is not None else prefix_end(manifest, self.target, running)
        return self._enough
