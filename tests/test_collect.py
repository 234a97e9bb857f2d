"""Collection in process (``workers=0``) with a test double env: resume, the prefix rule,
failures, policies, branches, rollout labels.

``fake_highway_env`` (tests/) stands in for ``sim/Highway-v0``; the real-SUMO runs are marked
``sumo``. Collection on Ray (actors, crashes, a killed driver, a 2-node cluster):
``tests/test_collect_ray.py``.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rlselect.collect import (
    CollectConfig,
    CollectError,
    EpisodeTask,
    MixedGreedyOptionPolicy,
    PersistentRandomPolicy,
    RandomOptionPolicy,
    RolloutReturn,
    ScenarioResetEnv,
    apply_overrides,
    branch_choices,
    branching_env,
    collect,
    episode_task,
    prefix_end,
    reset_options,
    rollout_returns,
    run_episode,
)
from rlselect.dataset import (
    ChunkRecord,
    Manifest,
    load_transitions,
    read_chunk,
    read_manifest,
    read_metadata,
    verify_dataset,
    write_manifest,
    write_metadata,
)
from sim.scenarios import steady_traffic

FAKE = "fake_highway_env:make_env"


def _config(out: Path, n: int, **kw: Any) -> CollectConfig:
    return CollectConfig(out=str(out), transitions=n, workers=0, env_factory=FAKE, **kw)


def _single_episode(config: CollectConfig, index: int, tmp: Path) -> dict[str, np.ndarray]:
    """The chunk arrays of episode ``index`` run alone in this process."""
    from fake_highway_env import make_env

    record, _ = run_episode(make_env(config.mode, config.env_overrides), episode_task(config, index),
                            config, tmp)  # fmt: skip
    return read_chunk(tmp, record)


def test_collects_verifiable_chunks_with_metadata(tmp_path: Path) -> None:
    config = _config(tmp_path / "ds", 40)
    result = collect(config, progress=False)
    assert result.transitions >= 40 and result.worker_restarts == 0 and result.failed == 0
    manifest = verify_dataset(tmp_path / "ds")
    assert manifest.total == result.transitions
    assert len(set(manifest.episodes)) == len(manifest.chunks)
    meta = read_metadata(tmp_path / "ds")
    assert meta["mode"] == "options" and meta["collect"]["seed"] == 0
    assert meta["env"]["fake"] is True and "numpy" in meta["versions"]
    data = load_transitions(tmp_path / "ds")
    assert data.size == manifest.total
    assert data.obs.action_mask[np.arange(data.size), data.action].all()  # only proposed gaps
    assert set(np.unique(data.duration)) <= {1.0, 2.0, 3.0}
    # each episode is reproducible from its seed alone
    first = manifest.chunks[0]
    alone = _single_episode(config, first.episode, tmp_path / "alone")
    for key, value in read_chunk(tmp_path / "ds", first).items():
        np.testing.assert_array_equal(value, alone[key])


def test_resume_skips_committed_episodes(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    collect(_config(root, 20), progress=False)
    before = {c.episode: c for c in read_manifest(root).chunks}
    mtimes = {c.file: (root / c.file).stat().st_mtime_ns for c in before.values()}
    result = collect(_config(root, 60), progress=False)
    after = read_manifest(root)
    assert result.transitions >= 60 and result.new_transitions == result.transitions - sum(
        c.count for c in before.values()
    )
    for episode, record in before.items():
        assert next(c for c in after.chunks if c.episode == episode) == record
        assert (root / record.file).stat().st_mtime_ns == mtimes[record.file]
    with pytest.raises(CollectError, match="seed"):
        collect(_config(root, 80, seed=1), progress=False)


@given(
    counts=st.lists(st.integers(0, 5), min_size=1, max_size=12),
    target=st.integers(1, 20),
    order_seed=st.integers(0, 2**16),
)
def test_prefix_end_does_not_depend_on_the_commit_order(
    counts: list[int], target: int, order_seed: int
) -> None:
    """Commit the episodes in any order, stop as soon as the prefix is complete: the kept
    episodes are always 0..K-1 with K the smallest prefix holding ``target`` transitions."""
    total = np.cumsum(counts)
    if total[-1] < target:
        return
    expected = int(np.argmax(total >= target)) + 1
    order = np.random.default_rng(order_seed).permutation(len(counts))
    manifest = Manifest()
    for episode in order:
        record = ChunkRecord(f"chunks/ep_{episode}.npz", int(episode), 0, counts[episode], 0, "")
        manifest = replace(manifest, chunks=(*manifest.chunks, record))
        end = prefix_end(manifest, target)
        if end is not None:
            break
    assert end == expected
    kept = {c.episode for c in manifest.chunks if c.episode < end}
    assert kept == set(range(expected))


def test_a_smaller_target_keeps_what_earlier_runs_committed(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    big = collect(_config(root, 40), progress=False)
    again = collect(_config(root, 10), progress=False)
    assert again.dropped == 0 and again.new_transitions == 0
    assert read_manifest(root).total == big.transitions


def test_failing_episode_is_retried_then_recorded(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    base = _config(root, 30)
    bad = episode_task(base, 1)
    result = collect(_config(root, 30, env_overrides={"raise_episode_seed": bad.seed}, max_attempts=2),
                     progress=False)  # fmt: skip
    manifest = read_manifest(root)
    assert result.failed == 1 and 1 not in manifest.episodes
    assert manifest.failed[0].episode == 1 and "fake simulator failure" in manifest.failed[0].reason
    assert result.transitions >= 30


def test_unimportable_factory_is_a_clear_error(tmp_path: Path) -> None:
    """Checked in the driver, before any simulator starts or the dataset directory is made."""
    for spec, message in (("nope_mod:make", "cannot be imported"), ("rlselect.collect:COLLECT_MODES",
                          "is a tuple, not a function")):  # fmt: skip
        config = CollectConfig(out=str(tmp_path / "ds"), transitions=5, workers=1, env_factory=spec)
        with pytest.raises(CollectError, match=message):
            collect(config, progress=False)
        assert not (tmp_path / "ds").exists()


def test_sumo_env_overrides_are_checked_before_anything_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the default SUMO factory the overrides are checked against ``HighwayConfig`` in the
    driver: no simulator (no SUMO, no Ray), no dataset directory."""
    import rlselect.collect as collect_module

    def no_simulator(*args: Any, **kw: Any) -> Any:
        raise AssertionError("a simulator was started")

    monkeypatch.setattr(collect_module, "make_pool", no_simulator)
    root = tmp_path / "ds"
    for overrides, message in (
        ({"bogus_key": 3}, "'bogus_key': HighwayConfig has no such field"),
        ({"traffic.nope": 1}, "'traffic.nope': TrafficConfig has no such field"),
        ({"mode.x": 1}, "HighwayConfig.mode is a str"),
        ({"episode_duration": -1}, "episode_duration: must be > 0"),
    ):
        config = CollectConfig(out=str(root), transitions=5, workers=1, env_overrides=overrides)
        with pytest.raises(CollectError, match=message):
            collect(config, progress=False)
        assert not root.exists()


def test_env_that_cannot_start_is_a_start_up_error_not_a_failed_episode(tmp_path: Path) -> None:
    config = _config(tmp_path / "ds", 5, env_overrides={"fail_init": True})
    with pytest.raises(
        CollectError, match=r"start-up: the env factory .* raised RuntimeError: fake simulator"
    ) as info:
        collect(config, progress=False)
    assert "dying" not in str(info.value)  # the simulator did not die; the reason is the exception
    assert not (tmp_path / "ds").exists()  # no episode was blamed, no empty dataset is left behind
    existing = tmp_path / "mine"
    existing.mkdir()
    with pytest.raises(CollectError, match="start-up"):
        collect(replace(config, out=str(existing)), progress=False)
    # The user's folder stays, emptied but for the lock file: a lock file is never unlinked
    # while another collector may be opening it (it would lock a new file and both would run).
    assert existing.is_dir() and [p.name for p in existing.iterdir()] == [".lock"]


def test_a_complete_dataset_starts_no_simulator(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A dataset that holds its episode prefix is checked and returned: no Ray, no simulator."""
    import rlselect.collect as collect_module

    root = tmp_path / "ds"
    first = collect(_config(root, 20), progress=False)
    before = read_manifest(root)

    def no_simulator(*args: Any, **kw: Any) -> Any:
        raise AssertionError("a simulator was started")

    monkeypatch.setattr(collect_module, "make_pool", no_simulator)
    again = collect(_config(root, 20), progress=False)
    assert again.new_transitions == 0 and again.worker_restarts == 0
    assert (again.transitions, again.episodes) == (first.transitions, first.episodes)
    assert read_manifest(root) == before
    smaller = collect(_config(root, 5), progress=False)  # a smaller target is held as well
    assert smaller.new_transitions == 0 and smaller.transitions == first.transitions
    with pytest.raises(CollectError, match="seed"):  # the identity is still checked
        collect(_config(root, 20, seed=1), progress=False)
    with pytest.raises(AssertionError, match="a simulator was started"):  # a larger target needs simulators
        collect(_config(root, first.transitions + 50), progress=False)


def _no_simulator(monkeypatch: pytest.MonkeyPatch) -> None:
    import rlselect.collect as collect_module

    def no_simulator(*args: Any, **kw: Any) -> Any:
        raise AssertionError("a simulator was started")

    monkeypatch.setattr(collect_module, "make_pool", no_simulator)


def _files(root: Path) -> dict[str, int]:
    """Every file under ``root`` with its mtime [ns]."""
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def _edit_metadata(root: Path, *remove: str) -> None:
    meta = read_metadata(root)
    for key in remove:
        meta.pop(key, None)
    write_metadata(root, meta)


def _keep_only(root: Path, keep: Any) -> Manifest:
    """The dataset with the episodes not in ``keep`` never committed (records and files gone)."""
    manifest = read_manifest(root)
    for record in manifest.chunks:
        if record.episode not in keep:
            (root / record.file).unlink()
    manifest = replace(manifest, chunks=tuple(c for c in manifest.chunks if c.episode in keep))
    write_manifest(root, manifest)
    return manifest


def test_a_dataset_collected_before_the_prefix_rule_is_kept_as_it_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Like a high-level dataset made before the rule (episode 2484 but not 2483): no marker, a
    hole below the prefix end, the target held. Rerunning its command adds nothing, starts no
    simulator and writes nothing (the API and the CLI); its settings are still checked."""
    import argparse

    from rlselect.collect import add_arguments, run

    root = tmp_path / "ds"
    collect(_config(root, 60), progress=False)
    _edit_metadata(root, "stopping", "episode_end")  # as written before the rule
    manifest = _keep_only(root, read_manifest(root).episodes - {1})
    target = manifest.total
    assert prefix_end(manifest, target) is None
    before = _files(root)
    _no_simulator(monkeypatch)
    result = collect(_config(root, target), progress=False)
    assert (result.new_transitions, result.transitions, result.dropped) == (0, target, 0)
    assert read_manifest(root) == manifest and _files(root) == before
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--out", str(root), "--transitions", str(target), "--env-factory", FAKE,
                              "--no-progress"])  # fmt: skip
    assert run(args) == 0 and json.loads(capsys.readouterr().out)["new_transitions"] == 0
    assert _files(root) == before
    with pytest.raises(CollectError, match="seed"):
        collect(_config(root, target, seed=1), progress=False)
    from rlselect.collect import kept_as_collected

    assert kept_as_collected(root, manifest, target)
    assert not kept_as_collected(root, manifest, target + 1)  # a larger target extends it


def test_an_interrupted_new_dataset_past_its_target_is_completed_not_kept(tmp_path: Path) -> None:
    """A marked dataset whose collection stopped (Ctrl-C, crash) after its total passed the
    target while an episode below K still ran: the rerun fills the hole and ends at the
    prefix, as an uninterrupted collection does."""
    root = tmp_path / "ds"
    collect(_config(root, 60), progress=False)
    _edit_metadata(root, "episode_end")  # no call completed
    manifest = _keep_only(root, read_manifest(root).episodes - {1})
    target = manifest.total - max(manifest.chunks, key=lambda c: c.episode).count  # the last is surplus
    assert prefix_end(manifest, target) is None
    from rlselect.collect import kept_as_collected

    assert not kept_as_collected(root, manifest, target)  # marked: completed, not kept
    result = collect(_config(root, target), progress=False)
    after = verify_dataset(root)
    end = prefix_end(after, target)
    assert end is not None and after.episodes == frozenset(range(end)) and result.dropped >= 1
    clean = collect(replace(_config(tmp_path / "clean", target), workers=0), progress=False)
    assert read_manifest(tmp_path / "clean").episodes == after.episodes
    assert clean.transitions == result.transitions


def test_an_interrupted_then_resumed_collection_equals_an_uninterrupted_one(tmp_path: Path) -> None:
    """The interrupted call committed episodes 0, 2 and 3 while 1 ran; the target needs only
    0 and 1. The resumed call drops 2 and 3 although an earlier call committed them."""
    root = tmp_path / "ds"
    collect(replace(_config(root, 40), workers=0), progress=False)
    counts = {c.episode: c.count for c in read_manifest(root).chunks}
    _edit_metadata(root, "episode_end")
    _keep_only(root, {0, 2, 3})
    target = counts[0] + counts[1]
    resumed = collect(_config(root, target), progress=False)
    clean = collect(replace(_config(tmp_path / "clean", target), workers=0), progress=False)
    assert resumed.dropped == 2 and resumed.new_transitions == counts[1]
    assert verify_dataset(root).episodes == read_manifest(tmp_path / "clean").episodes == {0, 1}
    assert resumed.transitions == clean.transitions == target
    assert read_metadata(root)["episode_end"] == read_metadata(tmp_path / "clean")["episode_end"] == 2
    a, b = load_transitions(root), load_transitions(tmp_path / "clean")
    columns = [(*d.obs, *d.next_obs, d.action, d.reward, d.duration, d.terminal) for d in (a, b)]
    for x, y in zip(*columns, strict=True):
        np.testing.assert_array_equal(x, y)
    assert {p.name for p in (root / "chunks").iterdir()} == {
        Path(c.file).name for c in read_manifest(root).chunks
    }


def test_surplus_an_interrupted_call_left_past_a_complete_prefix_is_dropped_without_a_simulator(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Stopped after its prefix was complete but before it dropped its surplus (Ctrl-C while
    the simulators are stopped): the rerun drops it, records the end and starts no simulator."""
    root = tmp_path / "ds"
    collect(replace(_config(root, 40), workers=0), progress=False)
    counts = {c.episode: c.count for c in read_manifest(root).chunks}
    _edit_metadata(root, "episode_end")
    target = counts[0] + counts[1]
    _no_simulator(monkeypatch)
    again = collect(_config(root, target), progress=False)
    assert again.dropped == len(counts) - 2 and again.new_transitions == 0
    assert verify_dataset(root).episodes == {0, 1} and read_metadata(root)["episode_end"] == 2
    assert {p.name for p in (root / "chunks").iterdir()} == {"ep_0000000.npz", "ep_0000001.npz"}


def test_a_smaller_target_after_a_completed_larger_one_drops_nothing(tmp_path: Path) -> None:
    """The end a completed call reached is recorded (the maximum over calls); episodes below
    it stay even when a smaller target has to fill a hole (here episode 0, removed by hand)."""
    root = tmp_path / "ds"
    collect(_config(root, 40), progress=False)
    end = read_metadata(root)["episode_end"]
    assert end == prefix_end(read_manifest(root), 40) and read_manifest(root).episodes == frozenset(
        range(end)
    )
    _keep_only(root, frozenset(range(1, end)))
    again = collect(_config(root, 10), progress=False)
    assert again.dropped == 0 and read_manifest(root).episodes == frozenset(range(end))
    assert read_metadata(root)["episode_end"] == end
    bigger = collect(_config(root, 80), progress=False)
    assert read_metadata(root)["episode_end"] == prefix_end(read_manifest(root), 80) == bigger.episodes


def test_a_complete_dataset_is_only_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No lock file truncated, no manifest rewritten, no temp file removed: a complete dataset on
    read-only storage is returned (as root, where chmod does not stop writes, no mtime changes)."""
    import os

    root = tmp_path / "ds"
    first = collect(_config(root, 20), progress=False)
    before = _files(root)
    _no_simulator(monkeypatch)
    paths = [root, *root.rglob("*")]
    modes = {p: p.stat().st_mode for p in paths}
    read_only = os.geteuid() != 0
    try:
        if read_only:
            for p in paths:
                p.chmod(0o555 if p.is_dir() else 0o444)
        again = collect(_config(root, 20), progress=False)
    finally:
        for p, mode in modes.items():
            p.chmod(mode)
    assert (again.transitions, again.episodes, again.new_transitions) == (
        first.transitions,
        first.episodes,
        0,
    )
    assert _files(root) == before


def test_removing_an_empty_dataset_keeps_its_lock_file(tmp_path: Path) -> None:
    """The lock file is not unlinked while held: a second collector locks the same file (and is
    refused) instead of creating a new one and running beside the first."""
    from rlselect.collection_store import directory_lock, remove_empty_dataset

    root = tmp_path / "ds"
    root.mkdir()
    with directory_lock(root):
        write_manifest(root, Manifest())
        write_metadata(root, {"mode": "options"})
        inode = (root / ".lock").stat().st_ino
        remove_empty_dataset(root, remove_dir=False)
        assert [p.name for p in root.iterdir()] == [".lock"] and (root / ".lock").stat().st_ino == inode
        with pytest.raises(CollectError, match="being written by another collection"), directory_lock(root):
            pass


def test_a_lock_taken_on_an_unlinked_lock_file_is_taken_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A collector that opened ``.lock`` just before a failed collection removed the folder it
    created (lock file included) locks the file now at that path, not the unlinked one."""
    import builtins

    import rlselect.collection_store as store_module
    from rlselect.collection_store import directory_lock

    root = tmp_path / "ds"
    root.mkdir()
    (root / ".lock").touch()
    stale = open(root / ".lock", "a")  # noqa: SIM115 (opened before the removal)
    (root / ".lock").unlink()
    (root / ".lock").touch()  # the path now names another file
    opened: list[Any] = []

    def fake_open(path: Any, *args: Any, **kw: Any) -> Any:
        opened.append(path)
        return stale if len(opened) == 1 else builtins.open(path, *args, **kw)

    monkeypatch.setattr(store_module, "open", fake_open, raising=False)
    with directory_lock(root):
        assert len(opened) == 2 and stale.closed
        monkeypatch.undo()
        with pytest.raises(CollectError, match="another collection"), directory_lock(root):
            pass


def test_the_parent_loop_recomputes_the_prefix_only_when_something_changed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every decision is a progress report that refreshes the driver's bar; prefix_end (a walk
    over every chunk) runs on commits and task assignments, not on every refresh."""
    import rlselect.collection_store as store_module

    calls = [0]
    real = store_module.prefix_end

    def counted(*args: Any, **kw: Any) -> Any:
        calls[0] += 1
        return real(*args, **kw)

    monkeypatch.setattr(store_module, "prefix_end", counted)
    config = _config(tmp_path / "ds", 40)
    result = collect(config, progress=True)
    started = result.episodes + result.dropped + 1  # at most this many assignments
    assert calls[0] <= 2 * started + 3, (calls[0], started)


def test_episode_tasks_are_deterministic_and_cover_the_vehicle_range() -> None:
    config = CollectConfig(out="x", transitions=1, seed=7)
    tasks = [episode_task(config, i) for i in range(400)]
    assert tasks[5] == episode_task(config, 5)
    assert len({t.seed for t in tasks}) == 400
    counts = [t.n_vehicles for t in tasks]
    assert min(counts) == 0 and max(counts) == 70
    other = CollectConfig(out="x", transitions=1, seed=8)
    assert episode_task(other, 5).seed != tasks[5].seed


def test_policies_only_choose_proposed_actions() -> None:
    rng = np.random.default_rng(0)
    policy = RandomOptionPolicy(rng)
    mask = np.array([0, 1, 0, 1, 1, 0], np.int8)
    picks = {policy({"action_mask": mask}) for _ in range(200)}
    assert picks == {1, 3, 4}
    sticky = PersistentRandomPolicy(np.random.default_rng(1), persistence=0.9)
    full = np.array([1, 1, 1], np.int8)
    seq = [sticky({"action_mask": full}) for _ in range(400)]
    changes = sum(a != b for a, b in itertools.pairwise(seq))
    assert changes < 0.15 * len(seq)  # keeps its action most of the time
    assert sticky({"action_mask": np.array([1, 0, 0], np.int8)}) == 0  # impossible -> redrawn
    uniform = PersistentRandomPolicy(np.random.default_rng(1), persistence=0.0)
    seq = [uniform({"action_mask": full}) for _ in range(300)]
    assert sum(a != b for a, b in itertools.pairwise(seq)) > 0.5 * len(seq)


def _greedy_scene() -> tuple[dict[str, np.ndarray], dict[str, Any], int]:
    """Four gaps, gap 2 masked out; gap 3 has the fastest planned trajectory."""
    from types import SimpleNamespace

    speeds = (20.0, 22.0, 40.0, 27.0)
    plans = [SimpleNamespace(reachable=True, trajectory=SimpleNamespace(speed=np.full(5, v))) for v in speeds]
    gaps = np.zeros((4, 5), np.float32)
    gaps[:, 4] = 1.0  # no gap is the previous one
    obs = {"action_mask": np.array([1, 1, 0, 1], np.int8), "gaps": gaps}
    return obs, {"proposals": plans}, 3


def test_mixed_greedy_policy_mixes_the_greedy_gap_with_uniform_draws() -> None:
    obs, info, fastest = _greedy_scene()
    always = MixedGreedyOptionPolicy(np.random.default_rng(0), greedy_fraction=1.0)
    assert {always(obs, info) for _ in range(50)} == {fastest}
    never = MixedGreedyOptionPolicy(np.random.default_rng(5), greedy_fraction=0.0)
    assert {never(obs, info) for _ in range(300)} == {0, 1, 3}  # masked-in only, all drawn
    half = MixedGreedyOptionPolicy(np.random.default_rng(2), greedy_fraction=0.5)
    picks = np.array([half(obs, info) for _ in range(3000)])
    # P(fastest) = 0.5 + 0.5 / 3 with three proposals
    assert abs(np.mean(picks == fastest) - (0.5 + 0.5 / 3)) < 0.04 and 2 not in picks
    assert half({"action_mask": np.zeros(4, np.int8), "gaps": obs["gaps"]}, info) == 0
    greedy_only = MixedGreedyOptionPolicy(np.random.default_rng(0), greedy_fraction=1.0)
    with pytest.raises(CollectError, match="info"):
        greedy_only(obs, None)


def test_greedy_fraction_is_validated_and_older_datasets_resume(tmp_path: Path) -> None:

    with pytest.raises(CollectError, match="greedy_fraction"):
        CollectConfig(out="x", transitions=1, greedy_fraction=1.5)
    with pytest.raises(CollectError, match="greedy_fraction"):
        CollectConfig(out="x", transitions=1, mode="highlevel", greedy_fraction=0.5)
    root = tmp_path / "ds"
    collect(_config(root, 10), progress=False)
    meta_path = root / "metadata.json"
    meta = json.loads(meta_path.read_text())
    del meta["collect"]["greedy_fraction"]  # as written before the setting existed
    meta_path.write_text(json.dumps(meta))
    assert collect(_config(root, 25), progress=False).transitions >= 25
    with pytest.raises(CollectError, match="greedy_fraction"):
        collect(_config(root, 40, greedy_fraction=0.5), progress=False)


def test_steady_fraction_draws_steady_scenes_and_leaves_other_datasets_unchanged() -> None:
    def tasks(n: int, **kw: Any) -> list[EpisodeTask]:
        return [episode_task(CollectConfig(out="x", transitions=1, seed=3, **kw), i) for i in range(n)]

    plain, mixed = tasks(300), tasks(300, steady_fraction=0.25)
    assert {t.scene for t in plain} == {"random"}
    assert [(t.seed, t.n_vehicles) for t in mixed] == [(t.seed, t.n_vehicles) for t in plain]
    assert 0.15 < np.mean([t.scene == "steady" for t in mixed]) < 0.35
    assert {t.scene for t in tasks(20, steady_fraction=1.0)} == {"steady"}
    boxed = tasks(300, boxed_fraction=0.25)
    assert [t.scene == "boxed" for t in boxed] == [t.scene == "steady" for t in mixed]
    steady = next(t for t in mixed if t.scene == "steady")
    assert reset_options(steady) == {"scene": "steady"}
    assert reset_options(plain[0]) == {"n_vehicles": plain[0].n_vehicles}
    with pytest.raises(CollectError, match="steady_fraction"):
        CollectConfig(out="x", transitions=1, steady_fraction=-0.1)
    with pytest.raises(CollectError, match="boxed_fraction"):
        CollectConfig(out="x", transitions=1, steady_fraction=0.7, boxed_fraction=0.4)
    with pytest.raises(CollectError, match="steady_episode_duration"):
        CollectConfig(out="x", transitions=1, steady_episode_duration=0.0)


def test_one_dataset_mixes_random_open_and_boxed_scenes_with_their_own_time_limit() -> None:
    def tasks(**kw: Any) -> list[EpisodeTask]:
        return [episode_task(CollectConfig(out="x", transitions=1, seed=3, **kw), i) for i in range(400)]

    open_only, both = tasks(steady_fraction=0.2), tasks(steady_fraction=0.2, boxed_fraction=0.4,
                                                        steady_episode_duration=40.0)  # fmt: skip
    # The open scenes stay where they were; the boxed ones take the next 40 % of the draw.
    assert [t.scene == "steady" for t in both] == [t.scene == "steady" for t in open_only]
    assert 0.3 < np.mean([t.scene == "boxed" for t in both]) < 0.5
    assert {t.episode_duration for t in both if t.scene != "random"} == {40.0}
    assert {t.episode_duration for t in both if t.scene == "random"} == {None}
    boxed = next(t for t in both if t.scene == "boxed")
    assert reset_options(boxed) == {"scene": "boxed", "episode_duration": 40.0}

    class Recorder:
        unwrapped = type("U", (), {"config": type("C", (), {"n_lanes": 3})()})()

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            self.options = options
            return {}, {}

    env = Recorder()
    ScenarioResetEnv(env).reset(seed=boxed.seed, options=reset_options(boxed))
    scenario = env.options["scenario"]  # type: ignore[index]
    assert scenario == steady_traffic(boxed.seed, boxed=True, episode_duration=40.0)
    assert scenario.episode_duration == 40.0 and scenario.name == f"boxed_s{boxed.seed}"


def test_a_steady_boxed_dataset_resumes_under_the_new_field_names(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    collect(_config(root, 20, boxed_fraction=1.0), progress=False)
    meta_path = root / "metadata.json"
    meta = json.loads(meta_path.read_text())
    # What the first boxed datasets stored: steady_boxed with the fraction under steady_fraction.
    legacy = {
        k: v for k, v in meta["collect"].items() if k not in ("boxed_fraction", "steady_episode_duration")
    }
    meta["collect"] = {**legacy, "steady_fraction": 1.0, "steady_boxed": True}
    meta_path.write_text(json.dumps(meta))
    assert collect(_config(root, 40, boxed_fraction=1.0), progress=False).transitions >= 40
    with pytest.raises(CollectError, match="boxed_fraction"):
        collect(_config(root, 60, steady_fraction=1.0), progress=False)
    with pytest.raises(CollectError, match="scene must be 'steady', 'boxed' or 'tactical'"):
        ScenarioResetEnv(object()).reset(seed=1, options={"scene": "cubic"})


def test_config_validation_and_overrides() -> None:
    with pytest.raises(CollectError, match="mode"):
        CollectConfig(out="x", transitions=1, mode="fly")
    assert CollectConfig(out="x", transitions=1, mode="high_level").mode == "highlevel"
    from dataclasses import dataclass, field

    @dataclass(frozen=True)
    class Inner:
        a: float = 1.0

    @dataclass(frozen=True)
    class Outer:
        x: int = 1
        inner: Inner = field(default_factory=Inner)

    out = apply_overrides(Outer(), {"x": 3, "inner.a": 2.5})
    assert out == Outer(3, Inner(2.5))
    with pytest.raises(CollectError, match="no such field"):
        apply_overrides(Outer(), {"y": 1})


@given(
    mask=st.lists(st.booleans(), min_size=1, max_size=16).filter(any),
    limit=st.integers(0, 16),
    seed=st.integers(0, 2**16),
)
def test_branch_choices_are_other_proposed_actions_without_repeats(
    mask: list[bool], limit: int, seed: int
) -> None:
    obs = {"action_mask": np.array(mask, np.int8)}
    valid = [i for i, m in enumerate(mask) if m]
    action = valid[seed % len(valid)]
    chosen = branch_choices(obs, action, limit, np.random.default_rng(seed))
    assert chosen == sorted(set(chosen))
    assert action not in chosen and set(chosen) <= set(valid)
    assert len(chosen) == min(limit, len(valid) - 1)


def test_branched_episode_stores_every_tried_action_before_the_behaviour_one(tmp_path: Path) -> None:
    from fake_highway_env import make_env

    config = _config(tmp_path, 10, branch_actions=2)
    env = make_env("options", {})
    record, _ = run_episode(env, episode_task(config, 3), config, tmp_path)
    arrays = read_chunk(tmp_path, record)
    plain = _single_episode(_config(tmp_path / "plain", 10), 3, tmp_path / "plain_run")
    # Rows sharing one observation are one decision: its branches, then the behaviour action.
    groups = [
        list(g)
        for _, g in itertools.groupby(range(record.count), key=lambda i: arrays["obs/gaps"][i].tobytes())
    ]
    assert len(groups) == len(plain["action"]) and sum(map(len, groups)) == record.count
    for rows, behaviour in zip(groups, plain["action"], strict=True):
        actions = [int(arrays["action"][i]) for i in rows]
        n_valid = int(arrays["obs/action_mask"][rows[0]].sum())
        assert len(rows) == min(3, n_valid) and len(set(actions)) == len(actions)
        assert actions[-1] == behaviour  # the behaviour policy's stream is untouched
        assert all(arrays["obs/action_mask"][rows[0]][a] for a in actions)
    # Each branch starts from the restored snapshot: one restore per stored action of a
    # decision with branches.
    assert env.restores == sum(len(rows) for rows in groups if len(rows) > 1)
    assert record.count > len(plain["action"])


def test_branching_needs_an_env_with_snapshots(tmp_path: Path) -> None:
    class NoSnapshots:
        pass

    with pytest.raises(CollectError, match="snapshot"):
        branching_env(NoSnapshots())  # type: ignore[arg-type]
    with pytest.raises(CollectError, match="branch_actions"):
        CollectConfig(out="x", transitions=1, branch_actions=-1)
    result = collect(_config(tmp_path / "ds", 30, branch_actions=3), progress=False)
    assert result.transitions >= 30 and verify_dataset(tmp_path / "ds").total == result.transitions
    assert read_metadata(tmp_path / "ds")["collect"]["branch_actions"] == 3


class _FirstAction:
    """Continuation policy of the rollout tests: the lowest proposed action."""

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> int:
        return int(np.flatnonzero(obs["action_mask"])[0])


def test_rollout_returns_are_discounted_sums_from_the_snapshot() -> None:
    from fake_highway_env import make_env

    env = make_env("options", {})
    obs, info = env.reset(seed=4, options={"n_vehicles": 3})
    actions = [int(a) for a in np.flatnonzero(obs["action_mask"])]
    returns = rollout_returns(env, obs, info, actions, horizon=4.0, continuation=_FirstAction())
    assert sorted(returns) == actions and env.restores == len(actions) + 1
    np.testing.assert_array_equal(env._last["gaps"], obs["gaps"])  # left at the decision
    # The same rollout by hand: restore, step, then the continuation, gamma^elapsed per step.
    snapshot = env.snapshot()
    for action, result in returns.items():
        env.restore(snapshot)
        total, elapsed, a, ended = 0.0, 0.0, action, False
        while not ended and elapsed < 4.0:
            step_obs, reward, terminated, truncated, step_info = env.step(a)
            total += 0.99**elapsed * reward  # the fake env's config gamma
            elapsed += step_info["duration"]
            ended = terminated or truncated
            a = _FirstAction().act(step_obs, step_info)
        assert result == RolloutReturn(pytest.approx(total), elapsed, ended)
        assert result.seconds >= 4.0 or result.episode_ended
    with pytest.raises(CollectError, match="horizon"):
        rollout_returns(env, obs, info, actions, horizon=0.0, continuation=_FirstAction())


def test_rollout_labelled_episode_stores_one_terminal_label_per_proposal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fake_highway_env import make_env

    # The fake env plans no gaps, so the greedy continuation takes the lowest proposal.
    monkeypatch.setattr(
        "rlselect.agents.GreedyAgent.act", lambda _self, obs, info: int(np.flatnonzero(obs["action_mask"])[0])
    )
    config = _config(tmp_path, 10, rollout_horizon=2.0)
    record, _ = run_episode(make_env("options", {}), episode_task(config, 5), config, tmp_path)
    arrays = read_chunk(tmp_path, record)
    assert record.count > 0 and arrays["terminal"].all() and not arrays["truncated"].any()
    groups = [
        list(g)
        for _, g in itertools.groupby(range(record.count), key=lambda i: arrays["obs/gaps"][i].tobytes())
    ]
    for rows in groups:  # every proposal of a labelled decision, once, in increasing order
        proposed = np.flatnonzero(arrays["obs/action_mask"][rows[0]])
        assert proposed.size >= 2 and [int(arrays["action"][i]) for i in rows] == list(proposed)
    assert (arrays["duration"] >= 2.0).all()  # a stored label covers the whole horizon
    for bad in ({"mode": "highlevel"}, {"branch_actions": 2}, {"rollout_horizon": -1.0}):
        with pytest.raises(CollectError, match="rollout_horizon"):
            CollectConfig(out="x", transitions=1, **{"rollout_horizon": 5.0, **bad})


@pytest.mark.sumo
def test_real_sumo_collect_then_train(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    gymnasium = pytest.importorskip("gymnasium")
    pytest.importorskip("sim")
    assert "sim/Highway-v0" in gymnasium.registry
    from rlselect.dataset import load_tensors
    from rlselect.trainer import TrainConfig, Trainer

    root = tmp_path / "ds"
    config = CollectConfig(out=str(root), transitions=40, workers=2, max_vehicles=30,
                           max_episode_transitions=12, env_overrides={"episode_duration": 20.0})  # fmt: skip
    result = collect(config, progress=False)
    assert result.transitions >= 40 and result.worker_restarts == 0
    manifest = verify_dataset(root)
    assert manifest.schema is not None and manifest.schema["obs/ego"][0] == [3]
    assert read_metadata(root)["env"]["episode_duration"] == 20.0
    data = load_tensors(root)
    assert (data.duration >= 1).all()
    trainer = Trainer(
        TrainConfig(steps=20, log_every=10, checkpoint_every=20), data, out_dir=tmp_path / "run"
    )
    assert trainer.train(progress=False).checkpoint is not None


def _real_sumo_episode(
    libsumo: Any, config: CollectConfig, tmp: Path, task: EpisodeTask | None = None
) -> tuple[Any, dict[str, np.ndarray]]:
    """One episode of ``config`` in a real SUMO (default: seed 11, 40 vehicles): its record and arrays."""
    from rlselect.collect import make_sumo_env

    if libsumo.simulation.isLoaded():  # a test elsewhere left its simulation open
        libsumo.close()
    env = make_sumo_env("options", config.env_overrides)
    try:
        record, _ = run_episode(env, task or EpisodeTask(index=0, seed=11, n_vehicles=40), config, tmp)
    finally:
        env.close()
    return record, read_chunk(tmp, record)


@pytest.mark.sumo
def test_real_sumo_branched_episode(tmp_path: Path) -> None:
    libsumo = pytest.importorskip("libsumo")

    config = CollectConfig(out=str(tmp_path), transitions=1, branch_actions=15, max_episode_transitions=4,
                           env_overrides={"episode_duration": 10.0})  # fmt: skip
    record, arrays = _real_sumo_episode(libsumo, config, tmp_path)
    rows_by_obs = itertools.groupby(range(record.count), key=lambda i: arrays["obs/gaps"][i].tobytes())
    groups = [list(rows) for _, rows in rows_by_obs]
    assert len(groups) <= 4 and record.count > len(groups)
    for rows in groups:  # every proposal of a decision was tried, each once
        assert sorted(int(arrays["action"][i]) for i in rows) == list(
            np.flatnonzero(arrays["obs/action_mask"][rows[0]])
        )


@pytest.mark.sumo
@pytest.mark.parametrize("scene", ["random", "steady", "boxed"])
def test_real_sumo_rollout_labels(tmp_path: Path, scene: str) -> None:
    libsumo = pytest.importorskip("libsumo")

    random_scene = scene == "random"
    config = CollectConfig(out=str(tmp_path), transitions=1, rollout_horizon=3.0, max_episode_transitions=3,
                           steady_fraction=0.0 if random_scene else 1.0,
                           env_overrides={"episode_duration": 12.0})  # fmt: skip
    task = EpisodeTask(
        index=0, seed=11 if random_scene else 5, n_vehicles=40 if random_scene else 0, scene=scene
    )
    record, arrays = _real_sumo_episode(libsumo, config, tmp_path, task)
    assert record.count >= 2 and arrays["terminal"].all()
    # A 3-s return of rewards <= 1 (the penalty is <= 0) over >= 3 intervals.
    assert (arrays["duration"] >= 3.0).all() and (arrays["reward"] <= arrays["duration"]).all()
    assert (arrays["reward"] > 0.0).all()
    if not random_scene:  # the scene's vehicles (2-8; boxed: 3-9), not 40 random ones, are around the ego
        assert 2 <= int(arrays["obs/vehicles_mask"][0].sum()) <= 9


def test_the_cli_runs_in_process_with_workers_0_and_takes_an_address(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--workers 0`` collects in this process (no Ray); ``--address`` reaches the config; a
    negative worker count or an empty address is a one-line error."""
    import argparse

    import rlselect.collect as collect_module
    from rlselect.collect import add_arguments, config_from_args, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--out", str(tmp_path / "ds"), "--transitions", "15", "--env-factory", FAKE, "--no-progress"]
    assert run(parser.parse_args([*base, "--workers", "0"])) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["transitions"] >= 15 and summary["episodes_by_node"] == {"": summary["episodes"]}
    assert verify_dataset(tmp_path / "ds").total == summary["transitions"]
    config = config_from_args(parser.parse_args([*base, "--address", "head:6379"]))
    assert (config.address, config.workers) == ("head:6379", 2)
    assert "address" not in config.identity()  # where it ran does not shape the data
    mistakes = ((["--workers", "-1"], "--workers must be >= 0"), (["--address", " "], "--address"))
    for flags, message in mistakes:
        assert run(parser.parse_args([*base, *flags])) == 2
        assert capsys.readouterr().out.startswith(f"collect: error: {message}")
    assert "ray" not in collect_module.__dict__  # Ray is imported only where workers run


def test_a_simulator_reports_its_outcomes_and_progress_without_raising(tmp_path: Path) -> None:
    """``EpisodeRunner`` (one Ray actor's object, here in process): a start, a finished episode
    (its chunk equals the episode run alone), an episode that raises (returned as ``error``, the
    env rebuilt for the next task), an env that cannot be built (``fatal``), its progress."""
    import json as json_module

    from rlselect.simulators import EpisodeRunner

    bad = episode_task(_config(tmp_path, 1), 1)
    config = _config(tmp_path / "ds", 10, env_overrides={"raise_episode_seed": bad.seed})
    runner = EpisodeRunner(json_module.dumps(config.to_dict()), str(tmp_path / "ds"))
    assert runner.start().fatal == "" and runner.progress().index == -1
    seen: list[int] = []
    done = runner.run(episode_task(config, 0), seen.append)
    assert done.record is not None and done.error == "" and seen == list(range(1, done.record.count + 1))
    alone = _single_episode(config, 0, tmp_path / "alone")
    for key, value in read_chunk(tmp_path / "ds", done.record).items():
        np.testing.assert_array_equal(value, alone[key])
    failed = runner.run(bad)
    assert failed.record is None and "fake simulator failure" in failed.error and runner.env is None
    assert runner.run(episode_task(config, 2)).record is not None  # a new env for the next task
    broken = _config(tmp_path / "ds", 10, env_overrides={"fail_init": True})
    cannot = EpisodeRunner(json_module.dumps(broken.to_dict()), str(tmp_path / "ds")).run(bad)
    assert cannot.record is None and "fake simulator cannot start" in cannot.fatal
