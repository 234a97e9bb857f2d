"""Chunked npz datasets: round trip, manifest, atomic writes, corruption detection, trimming."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from rlselect.dataset import (
    CHUNK_KEYS,
    ChunkError,
    CorruptChunkError,
    DatasetError,
    EpisodeBuffer,
    Manifest,
    ManifestError,
    MissingChunkError,
    TruncatedChunkError,
    atomic_write,
    chunk_schema,
    commit_chunk,
    load_tensors,
    load_transitions,
    read_chunk,
    read_manifest,
    verify_dataset,
    write_chunk,
    write_manifest,
    write_metadata,
)

V, G = 6, 5


def _obs(rng: np.random.Generator, n_veh: int, n_gaps: int) -> dict[str, np.ndarray]:
    vehicles = np.zeros((V, 3), np.float32)
    vehicles[:n_veh] = rng.uniform(-1, 1, (n_veh, 3))
    gaps = np.zeros((G, 5), np.float32)
    gaps[:n_gaps] = rng.uniform(-1, 1, (n_gaps, 5))
    return {
        "ego": rng.uniform(0, 1, 3).astype(np.float32),
        "vehicles": vehicles,
        "vehicles_mask": (np.arange(V) < n_veh).astype(np.int8),
        "gaps": gaps,
        "action_mask": (np.arange(G) < n_gaps).astype(np.int8),
    }


def _episode(seed: int, length: int, max_veh: int = 4, max_gaps: int = 3) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    buf = EpisodeBuffer()
    obs = _obs(rng, int(rng.integers(0, max_veh + 1)), int(rng.integers(1, max_gaps + 1)))
    for t in range(length):
        nxt = _obs(rng, int(rng.integers(0, max_veh + 1)), int(rng.integers(1, max_gaps + 1)))
        action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        buf.add(obs, action, float(rng.uniform()), nxt, int(rng.integers(1, 4)), t == length - 1)
        obs = nxt
    return buf.arrays(template=obs)


def _dataset(root: Path, lengths: tuple[int, ...] = (5, 3, 7)) -> Manifest:
    manifest = Manifest()
    for i, n in enumerate(lengths):
        arrays = _episode(100 + i, n)
        record = write_chunk(root, i, 100 + i, arrays)
        manifest = commit_chunk(manifest, record, chunk_schema(arrays))
        write_manifest(root, manifest)
    write_metadata(root, {"mode": "options"})
    return manifest


def test_round_trip_keeps_every_array(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path)
    assert manifest.total == 15
    assert read_manifest(tmp_path) == manifest
    data = load_transitions(tmp_path, trim=False)
    assert data.size == 15
    first = _episode(100, 5)
    np.testing.assert_array_equal(data.obs.vehicles[:5], first["obs/vehicles"])
    np.testing.assert_array_equal(data.next_obs.gaps[:5], first["next_obs/gaps"])
    np.testing.assert_array_equal(data.action[:5], first["action"])
    np.testing.assert_array_equal(data.duration[:5], first["duration"])
    assert data.terminal.sum() == 3  # one per episode
    assert not list(tmp_path.rglob("*.tmp"))  # no temporary files left behind


def test_rows_follow_episode_order_whatever_the_commit_order(tmp_path: Path) -> None:
    """Parallel workers commit episodes in an order that depends on timing; the loaded rows
    (and so a seeded training run's batches) must not."""
    lengths = (5, 3, 7, 2)
    arrays = {i: _episode(100 + i, n) for i, n in enumerate(lengths)}
    loaded = []
    for name, order in (("ordered", (0, 1, 2, 3)), ("scrambled", (2, 0, 3, 1))):
        root = tmp_path / name
        manifest = Manifest()
        for i in order:
            record = write_chunk(root, i, 100 + i, arrays[i])
            manifest = commit_chunk(manifest, record, chunk_schema(arrays[i]))
        write_manifest(root, manifest)
        write_metadata(root, {"mode": "options"})
        assert [c.episode for c in read_manifest(root).chunks] == list(order)  # commit order kept
        loaded.append(load_transitions(root))
    ordered, scrambled = loaded
    for a, b in zip(ordered.obs, scrambled.obs, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ordered.action, scrambled.action)
    np.testing.assert_array_equal(ordered.reward, scrambled.reward)
    np.testing.assert_array_equal(ordered.obs.ego[5:8], arrays[1]["obs/ego"])  # episode 1 second


def test_trim_cuts_padding_only(tmp_path: Path) -> None:
    _dataset(tmp_path)
    full = load_transitions(tmp_path, trim=False)
    trimmed = load_transitions(tmp_path, trim=True)
    assert trimmed.obs.vehicles.shape[1] <= 4 < V
    assert trimmed.obs.gaps.shape[1] <= 3 < G
    assert trimmed.obs.action_mask.shape == trimmed.obs.gaps.shape[:2]
    k = trimmed.obs.vehicles.shape[1]
    np.testing.assert_array_equal(full.obs.vehicles[:, :k], trimmed.obs.vehicles)
    assert not full.obs.vehicles_mask[:, k:].any()
    tensors = load_tensors(tmp_path)
    assert tensors.obs.vehicles_mask.dtype == torch.bool
    assert tensors.action.dtype == torch.int64
    assert tensors.size == 15


def test_corrupted_chunk_is_detected_and_named(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path)
    victim = tmp_path / manifest.chunks[1].file
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # same size, one flipped byte
    victim.write_bytes(bytes(raw))
    with pytest.raises(CorruptChunkError) as err:
        verify_dataset(tmp_path)
    assert err.value.chunk == manifest.chunks[1].file
    assert manifest.chunks[1].file in str(err.value)
    with pytest.raises(ChunkError, match="ep_0000001"):
        load_transitions(tmp_path)


def test_truncated_and_missing_chunks_are_named(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path)
    victim = tmp_path / manifest.chunks[2].file
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(TruncatedChunkError) as err:
        verify_dataset(tmp_path)
    assert err.value.chunk == manifest.chunks[2].file
    victim.unlink()
    with pytest.raises(MissingChunkError, match="ep_0000002"):
        load_transitions(tmp_path)


def test_chunk_with_wrong_content_but_matching_checksum_is_refused(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path)
    record = manifest.chunks[0]
    # a well-formed npz with the right checksum in the manifest but a missing array
    arrays = _episode(100, 5)
    arrays.pop("reward")
    path = tmp_path / record.file
    with atomic_write(path) as handle:
        np.savez(handle, **arrays)
    from rlselect.dataset import sha256_file

    bad = record.__class__(
        record.file, record.episode, record.seed, record.count, path.stat().st_size, sha256_file(path)
    )
    with pytest.raises(CorruptChunkError, match="missing arrays"):
        read_chunk(tmp_path, bad)


def test_pickled_object_arrays_are_refused(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path, (2,))
    record = manifest.chunks[0]
    arrays = _episode(100, 2)
    arrays["reward"] = np.array([{"evil": 1}, None], dtype=object)
    path = tmp_path / record.file
    with atomic_write(path) as handle:
        np.savez(handle, **arrays)
    from rlselect.dataset import sha256_file

    bad = record.__class__(record.file, 0, 0, 2, path.stat().st_size, sha256_file(path))
    with pytest.raises(CorruptChunkError, match="unreadable"):
        read_chunk(tmp_path, bad)


def test_manifest_and_metadata_that_are_not_objects(tmp_path: Path) -> None:
    from rlselect.dataset import MetadataError, read_metadata

    for content in ("[1, 2]", '"text"', "3", "null"):
        (tmp_path / "manifest.json").write_text(content)
        with pytest.raises(ManifestError, match="not an object"):
            read_manifest(tmp_path)
        with pytest.raises(ManifestError, match="not an object"):
            verify_dataset(tmp_path)
    for bad in ({"segments": [3]}, {"segments": "x"}, {"chunks": [1]}, {"chunks": [{"file": "f"}]},
                {"schema": [1]}):  # fmt: skip
        (tmp_path / "manifest.json").write_text(json.dumps({**Manifest().to_json(), **bad}))
        with pytest.raises(ManifestError, match="malformed"):
            read_manifest(tmp_path)
    (tmp_path / "metadata.json").write_text("[]")
    with pytest.raises(MetadataError, match="not an object"):
        read_metadata(tmp_path)
    (tmp_path / "metadata.json").write_text("{half")
    with pytest.raises(MetadataError, match="unreadable"):
        read_metadata(tmp_path)


def test_a_dataset_without_env_description_loads_to_a_clear_error(tmp_path: Path) -> None:
    """What a collection that committed nothing leaves: ``"env": null``, no chunks."""
    from rlselect.dataset import check_discount

    write_manifest(tmp_path, Manifest())
    write_metadata(tmp_path, {"mode": "options", "env": None})
    check_discount(tmp_path, 0.99)  # nothing recorded, nothing to refuse
    with pytest.raises(ManifestError, match="has no committed transitions"):
        load_tensors(tmp_path, gamma=0.99)


def test_load_tensors_refuses_a_repeated_dataset_and_another_mode(tmp_path: Path) -> None:
    from rlselect.dataset import DatasetMismatchError

    root = tmp_path / "a"
    _dataset(root)
    write_metadata(root, {"mode": "options"})
    assert load_tensors([root]).size == 15
    for second in (root, tmp_path / "." / "a", tmp_path / "b" / ".." / "a"):
        with pytest.raises(DatasetMismatchError, match="given twice"):
            load_tensors([root, second])
    with pytest.raises(DatasetMismatchError, match="holds options data, the requested mode is highlevel"):
        load_tensors(root, mode="highlevel")


def test_manifest_errors(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="no manifest"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ManifestError, match="unreadable"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(ManifestError, match="not an"):
        read_manifest(tmp_path)


def test_schema_mismatch_and_inconsistent_arrays_are_refused(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path, (2,))
    arrays = _episode(5, 2)
    arrays = {k: v for k, v in arrays.items()}
    arrays["obs/vehicles"] = np.zeros((2, V + 1, 3), np.float32)
    with pytest.raises(DatasetError, match="schema"):
        commit_chunk(manifest, write_chunk(tmp_path, 9, 9, arrays), chunk_schema(arrays))
    arrays = _episode(5, 2)
    arrays["action"] = arrays["action"][:1]
    with pytest.raises(DatasetError, match="count"):
        write_chunk(tmp_path, 10, 10, arrays)


def test_atomic_write_leaves_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_write(target) as handle:
        handle.write(b"new, half written")
        raise RuntimeError("crash while writing")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def test_atomic_write_gives_a_file_others_can_read(tmp_path: Path) -> None:
    target = tmp_path / "result.json"
    with atomic_write(target) as handle:
        handle.write(b"{}")
    assert target.stat().st_mode & 0o777 == 0o644


def test_recommit_replaces_episode_and_empty_episode(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path, (2, 2))
    arrays = _episode(7, 4)
    manifest = commit_chunk(manifest, write_chunk(tmp_path, 1, 7, arrays), chunk_schema(arrays))
    assert [c.count for c in manifest.chunks] == [2, 4]
    empty = EpisodeBuffer().arrays(template=_obs(np.random.default_rng(0), 1, 1))
    assert set(empty) == set(CHUNK_KEYS) and empty["obs/vehicles"].shape == (0, V, 3)
    manifest = commit_chunk(manifest, write_chunk(tmp_path, 2, 8, empty), chunk_schema(empty))
    write_manifest(tmp_path, manifest)
    assert load_transitions(tmp_path).size == 6


def test_trim_from_manifest_equals_trim_after_loading(tmp_path: Path) -> None:
    manifest = _dataset(tmp_path)
    assert all(c.vehicles_used >= 0 and c.gaps_used >= 0 for c in manifest.chunks)
    fast = load_transitions(tmp_path)
    # an older manifest without the per-chunk extents: measured after loading, same result
    legacy = Manifest(
        chunks=tuple(
            c.__class__(c.file, c.episode, c.seed, c.count, c.bytes, c.sha256) for c in manifest.chunks
        ),
        schema=manifest.schema,
    )
    write_manifest(tmp_path, legacy)
    slow = load_transitions(tmp_path)
    for a, b in zip(fast.obs + fast.next_obs, slow.obs + slow.next_obs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_highlevel_keeps_its_action_mask_and_gap_features(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    buf = EpisodeBuffer()
    for _ in range(4):
        obs, nxt = _obs(rng, 2, 4), _obs(rng, 3, 2)
        obs["action_mask"] = nxt["action_mask"] = np.array([1, 0, 1], np.int8)
        buf.add(obs, 2, 1.0, nxt, 1, False)
    arrays = buf.arrays()
    manifest = commit_chunk(Manifest(), write_chunk(tmp_path, 0, 0, arrays), chunk_schema(arrays))
    write_manifest(tmp_path, manifest)
    data = load_transitions(tmp_path, mode="highlevel")
    assert data.obs.action_mask.shape == (4, 3)
    assert data.obs.gaps.shape == (4, 4, 5)  # the four gaps with features are kept
    np.testing.assert_array_equal(data.obs.gaps, arrays["obs/gaps"][:, :4])


def test_manifest_segments_round_trip_and_are_checked(tmp_path: Path) -> None:
    from rlselect.dataset import SEGMENT_DIR, ManifestWriter

    writer = ManifestWriter(tmp_path, segment_size=3)
    manifest = Manifest()
    for i in range(7):
        arrays = _episode(200 + i, 2)
        manifest = commit_chunk(manifest, write_chunk(tmp_path, i, 200 + i, arrays), chunk_schema(arrays))
        writer.write(manifest)
    segments = sorted((tmp_path / SEGMENT_DIR).glob("seg_*.json"))
    assert len(segments) == 2  # 2 sealed segments of 3 records, 1 record in the open tail
    assert len(json.loads((tmp_path / "manifest.json").read_text())["chunks"]) == 1
    assert read_manifest(tmp_path) == manifest
    assert load_transitions(tmp_path).size == 14
    # redoing an episode of a sealed segment seals a new file and drops the stale one
    arrays = _episode(999, 3)
    manifest = commit_chunk(manifest, write_chunk(tmp_path, 1, 999, arrays), chunk_schema(arrays))
    writer.write(manifest)
    assert read_manifest(tmp_path) == manifest
    after = sorted((tmp_path / SEGMENT_DIR).glob("seg_*.json"))
    assert len(after) == 2 and after[1] == segments[1] and after[0] != segments[0]
    # a fresh writer (a resumed run) reproduces the same files
    ManifestWriter(tmp_path, segment_size=3).write(manifest)
    assert sorted((tmp_path / SEGMENT_DIR).glob("seg_*.json")) == after
    after[1].write_text(after[1].read_text().replace('"count": 2', '"count": 5', 1))
    with pytest.raises(ManifestError, match="sha256"):
        read_manifest(tmp_path)


def test_several_datasets_are_joined_with_the_widest_padding(tmp_path: Path) -> None:
    from rlselect.dataset import DatasetMismatchError, concatenate_transitions

    _dataset(tmp_path / "a", lengths=(5, 3))
    manifest = Manifest()  # a second dataset that uses more vehicles and gaps
    for i, n in enumerate((4, 6)):
        rng_seed = 200 + i
        arrays = _episode(rng_seed, n, max_veh=V, max_gaps=G)
        record = write_chunk(tmp_path / "b", i, rng_seed, arrays)
        manifest = commit_chunk(manifest, record, chunk_schema(arrays))
        write_manifest(tmp_path / "b", manifest)
    write_metadata(tmp_path / "b", {"mode": "options"})
    a, b = load_transitions(tmp_path / "a"), load_transitions(tmp_path / "b")
    assert a.obs.gaps.shape[1] < b.obs.gaps.shape[1]  # trimmed to different widths
    joined = concatenate_transitions([a, b])
    assert joined.size == a.size + b.size
    assert joined.obs.gaps.shape[1:] == b.obs.gaps.shape[1:]
    assert joined.obs.action_mask.shape == joined.obs.gaps.shape[:2]
    k = a.obs.gaps.shape[1]
    np.testing.assert_array_equal(joined.obs.gaps[: a.size, :k], a.obs.gaps)
    assert not joined.obs.action_mask[: a.size, k:].any()  # padding stays masked out
    assert not joined.next_obs.vehicles_mask[: a.size, a.next_obs.vehicles.shape[1] :].any()
    np.testing.assert_array_equal(joined.action[a.size :], b.action)
    np.testing.assert_array_equal(joined.obs.vehicles[a.size :], b.obs.vehicles)
    tensors = load_tensors([tmp_path / "a", tmp_path / "b"])
    assert tensors.size == joined.size and tensors.obs.gaps.shape == joined.obs.gaps.shape
    wider = a._replace(obs=a.obs._replace(gaps=np.zeros((*a.obs.gaps.shape[:2], 6), np.float32)))
    with pytest.raises(DatasetMismatchError, match="gaps"):
        concatenate_transitions([wider, b])
    write_metadata(tmp_path / "b", {"mode": "highlevel"})
    with pytest.raises(DatasetMismatchError, match="modes"):
        load_tensors([tmp_path / "a", tmp_path / "b"])
