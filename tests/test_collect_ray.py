"""Collection on Ray: simulators on two nodes, a killed simulator, a hung one, a killed driver.

One simulated 2-node cluster (``ray.cluster_utils.Cluster``, one CPU per node) serves the
module; the killed-driver test also runs the command as a subprocess on an embedded local Ray
with 2 workers. Every dataset is compared byte for byte with the same command run in process
(``workers=0``): chunk sha256s, the manifest's records in episode order, the metadata but for
its creation time.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from rlselect.collect import CollectConfig, CollectError, collect, episode_task
from rlselect.collection_store import directory_lock, prefix_end
from rlselect.dataset import DatasetError, read_manifest, read_metadata, sha256_file, verify_dataset

FAKE = "fake_highway_env:make_env"
TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A head and a worker node of one CPU each, with this process as the driver."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    nodes.add_node(num_cpus=1)
    nodes.wait_for_nodes()
    ray.init(address=nodes.address, log_to_driver=False, logging_level="ERROR")
    try:
        yield nodes
    finally:
        ray.shutdown()
        nodes.shutdown()


def _config(out: Path, n: int, workers: int = 2, **kw: Any) -> CollectConfig:
    return CollectConfig(out=str(out), transitions=n, workers=workers, env_factory=FAKE, **kw)


def _content(root: Path) -> dict[str, Any]:
    """What a dataset holds, independent of timing: every chunk's sha256 (by file, recomputed),
    the manifest's records and failures in episode order, the metadata without its creation
    time, and the files present."""
    manifest = verify_dataset(root)
    metadata = read_metadata(root)
    metadata.pop("created_unix")
    return {
        "chunks": {c.file: sha256_file(root / c.file) for c in manifest.chunks},
        "records": manifest.in_episode_order,
        "failed": sorted(manifest.failed, key=lambda f: f.episode),
        "metadata": metadata,
        "files": sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()),
    }


def _assert_clean(root: Path) -> None:
    """No temporary or unlisted chunk file, and no collection holds the lock."""
    listed = {Path(c.file).name for c in read_manifest(root).chunks}
    assert {p.name for p in (root / "chunks").iterdir()} == listed
    with directory_lock(root):
        pass


def test_two_simulators_on_two_nodes_give_the_in_process_dataset(cluster: Any, tmp_path: Path) -> None:
    config = _config(tmp_path / "ray", 60, env_overrides={"step_sleep_s": 0.05})  # both start in time
    result = collect(config, progress=False)
    alone = collect(replace(config, out=str(tmp_path / "alone"), workers=0), progress=False)
    assert len(result.episodes_by_node) == 2 and all(n > 0 for n in result.episodes_by_node.values())
    assert sum(result.episodes_by_node.values()) == result.episodes + result.dropped
    assert (result.transitions, result.episodes, result.worker_restarts) == (
        alone.transitions,
        alone.episodes,
        0,
    )
    assert _content(tmp_path / "ray") == _content(tmp_path / "alone")
    _assert_clean(tmp_path / "ray")


def test_same_command_same_dataset_whatever_the_simulators_timing(cluster: Any, tmp_path: Path) -> None:
    """Episode 1 is slow, so the second simulator commits 2, 3, ... before it and may cross the
    target without it (if it started in time); the dataset still ends at the episode prefix,
    and the surplus files go."""
    base = _config(tmp_path / "two", 12)
    slow = {"slow_episode_seed": episode_task(base, 1).seed, "slow_episode_sleep_s": 0.5}
    two = collect(replace(base, env_overrides=slow), progress=False)
    one = collect(replace(base, out=str(tmp_path / "one"), workers=0, env_overrides=slow), progress=False)
    assert two.transitions == one.transitions and two.episodes == one.episodes
    assert _content(tmp_path / "two") == _content(tmp_path / "one")
    _assert_clean(tmp_path / "two")


def test_a_killed_simulator_is_restarted_and_its_episode_redone(cluster: Any, tmp_path: Path) -> None:
    """The simulator of episode 3 SIGKILLs its own process at its second decision (as a SUMO
    segfault would): Ray restarts the actor, the driver redoes the episode, and the dataset
    equals an uninterrupted one."""
    root, flag = tmp_path / "ds", tmp_path / "killed"
    victim = episode_task(_config(root, 50), 3)
    overrides = {"kill_episode_seed": victim.seed, "kill_flag": str(flag), "step_sleep_s": 0.01}
    result = collect(_config(root, 50, env_overrides=overrides), progress=False)
    assert flag.exists() and int(flag.read_text()) != os.getpid()  # a simulator process died
    assert result.worker_restarts == 1 and result.failed == 0
    # The same command in process: the flag exists, so no simulator kills itself there.
    alone = collect(_config(tmp_path / "alone", 50, env_overrides=overrides, workers=0), progress=False)
    assert result.transitions == alone.transitions
    assert _content(root) == _content(tmp_path / "alone")
    _assert_clean(root)


def test_a_hung_simulator_is_killed_and_its_episode_redone(cluster: Any, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    victim = episode_task(_config(root, 60), 2)
    overrides = {"hang_episode_seed": victim.seed, "hang_flag": str(tmp_path / "hung"), "step_sleep_s": 0.01}
    result = collect(_config(root, 60, env_overrides=overrides, stall_timeout_s=1.5), progress=False)
    assert (tmp_path / "hung").exists()
    assert result.worker_restarts == 1 and result.failed == 0
    collect(_config(tmp_path / "alone", 60, env_overrides=overrides, workers=0), progress=False)
    assert _content(root) == _content(tmp_path / "alone")
    _assert_clean(root)


def test_an_env_that_cannot_start_stops_the_collection_on_ray(cluster: Any, tmp_path: Path) -> None:
    with pytest.raises(
        CollectError, match=r"start-up: the env factory .* raised RuntimeError: fake simulator"
    ):
        collect(_config(tmp_path / "ds", 5, env_overrides={"fail_init": True}), progress=False)
    assert not (tmp_path / "ds").exists()


def test_a_killed_driver_resumes_to_the_uninterrupted_dataset(
    cluster: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``python -m rlselect collect --workers 2`` (an embedded local Ray) is SIGKILLed after
    some chunks are committed; the same command run again (here on the cluster) completes the
    dataset, equal to the command run in process without an interruption."""
    from rlselect.collect import add_arguments, run

    root = tmp_path / "ds"
    args = ["--out", str(root), "--transitions", "120", "--env-factory", FAKE, "--env", "step_sleep_s=0.03",
            "--no-progress"]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(REPO), env.get("PYTHONPATH", "")])
    driver = subprocess.Popen(
        [sys.executable, "-m", "rlselect", "collect", *args, "--workers", "2"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its Ray processes share its process group
    )
    try:
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and driver.poll() is None:
            try:
                if len(read_manifest(root).chunks) >= 4:
                    break
            except DatasetError:  # not yet created
                pass
            time.sleep(0.05)
        assert driver.poll() is None, "the collection ended before it could be killed"
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGKILL)  # the embedded Ray it started
    interrupted = read_manifest(root)
    assert len(interrupted.chunks) >= 4 and prefix_end(interrupted, 120) is None
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    capsys.readouterr()
    assert run(parser.parse_args([*args, "--workers", "2"])) == 0
    alone = tmp_path / "alone"
    assert run(parser.parse_args([*args, "--workers", "0", "--out", str(alone)])) == 0
    assert _content(root) == _content(alone)
    _assert_clean(root)
