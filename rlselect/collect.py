"""Resumable, crash-tolerant collection of transition datasets on Ray (paper "Training data").

The driver (the process running :func:`collect`) hands episode tasks (:func:`episode_task`:
an episode's content depends on its index alone) to simulators, one Ray actor each
(``rlselect.simulators``): embedded, ``ray.init`` on this machine with ``--workers N`` CPUs;
``--address`` (or ``RAY_ADDRESS``) runs the same command on an existing cluster;
``--workers 0`` runs the episodes in this process without Ray (``rlselect.execution``). A
simulator writes each finished episode as its own atomic chunk; the driver alone writes the
manifest, after each committed chunk, and the manifest decides what exists. So

* a crash of a simulator (SIGKILL, segfault in SUMO, a hang past ``--stall-timeout``) loses
  only its running episode: Ray restarts the actor, the driver redoes the episode from its
  seed (an episode that fails ``max_attempts`` times is recorded as failed and skipped);
* a killed driver loses nothing committed: a new run of the same command on the same
  directory resumes, committed episodes are skipped, missing indices are done first;
* the dataset ends at the episode prefix that first holds the target
  (``rlselect.collection_store.prefix_end``), so the same command gives byte-identical
  chunks with 0, 1, 2 or N simulators, interrupted and resumed or not.

Before it creates a dataset or starts a simulator, :func:`collect` checks in the driver what
it can (:func:`check_environment`), and a dataset that needs nothing (it holds its episode
prefix, or it was collected before the prefix rule and holds its target,
:func:`kept_as_collected`) is returned without starting Ray or writing. The module's pieces:
``collect_config`` (config, tasks), ``behaviour`` (policies), ``environments`` (env
factories), ``episodes`` (one episode), ``collection_store`` (lock, prefix rule, surplus),
``simulators`` (actors); their public names are re-exported here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from rlselect.behaviour import (
    BehaviourPolicy,
    MixedGreedyOptionPolicy,
    PersistentRandomPolicy,
    RandomOptionPolicy,
    make_policy,
)
from rlselect.collect_config import (
    CLI_FLAGS,
    COLLECT_MODES,
    DEFAULT_ENV_FACTORY,
    MODE_ALIASES,
    CollectConfig,
    CollectConfigError,
    CollectError,
    EpisodeTask,
    config_from_json,
    episode_task,
    reset_options,
    settings_conflict,
    settings_difference,
    upgrade_identity,
)
from rlselect.collection_store import (
    EPISODE_END_KEY,
    LOCK_NAME,
    STOPPING_KEY,
    STOPPING_RULE,
    PrefixCache,
    directory_lock,
    drop_surplus,
    follows_prefix_rule,
    holds_as_is,
    kept_as_collected,
    open_dataset,
    prefix_end,
    read_dataset,
    recorded_end,
    remove_empty_dataset,
    remove_temp_files,
    remove_unlisted_chunks,
    surplus_bound,
)
from rlselect.dataset_errors import DatasetError
from rlselect.dataset_format import METADATA_NAME, FailedEpisode, Manifest
from rlselect.dataset_manifest import ManifestWriter, commit_chunk
from rlselect.dataset_metadata import read_metadata, write_metadata
from rlselect.environments import (
    EnvFactory,
    EnvLike,
    ScenarioResetEnv,
    apply_overrides,
    check_environment,
    describe_env,
    load_factory,
    make_sumo_env,
    sumo_env_config,
)
from rlselect.episodes import (
    BranchingEnv,
    RolloutReturn,
    branch_choices,
    branching_env,
    rollout_returns,
    run_episode,
)
from rlselect.execution import Execution, add_execution_arguments, ray_session
from rlselect.simulators import EpisodeOutcome, InProcessPool, RayPool, SimulatorDied, SimulatorPool
from rlselect.usage import UsageError, check_output_dir

WAIT_S = 0.25
"""The driver's loop wakes at least this often to refresh the progress bar [s]."""


@dataclass(frozen=True, slots=True)
class CollectResult:
    """Outcome of :func:`collect`."""

    transitions: int
    """Committed transitions in the dataset (all runs)."""
    episodes: int
    """Committed episodes in the dataset."""
    new_transitions: int
    """Transitions committed by this call (and kept)."""
    failed: int
    """Episodes given up."""
    worker_restarts: int
    """Simulators that died in this call (Ray restarted them)."""
    wall_s: float
    """Wall time of this call [s]."""
    startup_s: float = 0.0
    """Wall time until every simulator had built its environment: Ray's start, the actors'
    imports and environments [s]."""
    dropped: int = 0
    """Committed episodes past the dataset's end, ``max(prefix_end, recorded end)``, removed:
    this call's, or an interrupted earlier call's (:func:`drop_surplus`)."""
    episodes_by_node: Mapping[str, int] = field(default_factory=dict)
    """Episodes this call committed, by the Ray node id of the simulator that ran them ("" in
    process). Not stored in the dataset: chunks do not depend on where they were made."""

    @property
    def transitions_per_s(self) -> float:
        """Throughput of this call [transitions/s]."""
        return self.new_transitions / self.wall_s if self.wall_s > 0 else 0.0


def collect(config: CollectConfig, progress: bool = True) -> CollectResult:
    """Collect episodes 0, 1, ... until they hold ``config.transitions`` transitions.

    Resumes a dataset in ``config.out`` if there is one. The dataset ends at
    :func:`prefix_end`: the same command gives the same episodes whatever the number and the
    timing of its simulators, interrupted and resumed or not. A dataset that needs nothing (it
    holds its episode prefix and nothing past it, or it was collected before the prefix rule
    and holds the target, :func:`kept_as_collected`) is only checked against ``config`` (its
    identity, :meth:`CollectConfig.identity`) and returned: no Ray, no simulator, no write.
    :func:`check_environment` runs first, so a wrong factory or override creates nothing.
    """
    root = Path(config.out)
    try:
        check_output_dir(root, "CollectConfig.out")
    except UsageError as exc:
        raise CollectError(str(exc)) from None
    check_environment(config)
    t0 = time.perf_counter()
    manifest, metadata = read_dataset(config, root)
    if holds_as_is(metadata, manifest, config.transitions):  # read-only: no lock, no write
        return _held(manifest, t0)
    existed = root.exists()
    with directory_lock(root):
        fresh = not (root / METADATA_NAME).exists()
        try:
            return _collect_locked(config, root, progress, t0)
        except BaseException:
            if fresh:  # e.g. simulators that cannot start: leave no empty dataset behind
                remove_empty_dataset(root, remove_dir=not existed)
            raise


def _held(manifest: Manifest, t0: float) -> CollectResult:
    """The result of a call that found its dataset needing nothing."""
    return CollectResult(
        transitions=manifest.total,
        episodes=len(manifest.chunks),
        new_transitions=0,
        failed=len(manifest.failed),
        worker_restarts=0,
        wall_s=time.perf_counter() - t0,
    )


def _note(text: str) -> None:
    """A diagnostic line for the user, on stderr with the progress bar (stdout holds only the
    command's JSON summary or its one-line error)."""
    tqdm.write(text, file=sys.stderr)


def _startup_failure(config: CollectConfig, fatal: str) -> str:
    """Why simulators keep failing at start-up: the factory's exception, else how they died."""
    last = fatal.strip().splitlines()[-1] if fatal.strip() else "?"
    if "Traceback" in fatal:
        return f"workers keep failing at start-up: the env factory {config.env_factory!r} raised {last}"
    return (
        f"workers keep dying at start-up ({last}); can the env factory "
        f"{config.env_factory!r} build an env in a fresh process?"
    )


def make_pool(
    config: CollectConfig, ray: Any, on_progress: Callable[[int], None] | None = None
) -> SimulatorPool:
    """The simulators of ``config``: :class:`InProcessPool` without Ray (``ray`` None), else
    ``config.workers`` Ray actors (:class:`RayPool`)."""
    if ray is None:
        return InProcessPool(config, on_progress=on_progress)
    return RayPool(ray, config, config.workers, config.stall_timeout_s)


class _Collection:
    """The driver's state during one locked call: the manifest, retries, the progress bar."""

    def __init__(
        self, config: CollectConfig, root: Path, manifest: Manifest, progress: bool, t0: float
    ) -> None:
        self.config, self.root, self.manifest, self.t0 = config, root, manifest, t0
        self.writer = ManifestWriter(root)
        self.start_total = manifest.total
        self.earlier = manifest.episodes
        self.skip = set(self.earlier)  # failed episodes of earlier runs are tried again
        self.prefix = PrefixCache(config.transitions)
        self.attempts: dict[int, int] = {}
        self.failures_in_a_row = 0
        self.max_failures_in_a_row = max(10, 3 * max(config.workers, 1) * config.max_attempts)
        self.seen_errors: set[str] = set()
        self.retry: deque[EpisodeTask] = deque()
        self.next_index = 0
        self.restarts = 0
        self.by_node: dict[str, int] = {}
        self.env_described = read_metadata(root).get("env") is not None
        self.bar = tqdm(total=config.transitions, initial=min(self.start_total, config.transitions),
                        disable=not progress, unit="tr", desc=f"collect {config.mode}")  # fmt: skip

    def next_task(self) -> EpisodeTask:
        """A lost episode first, else the next index not yet committed."""
        if self.retry:
            return self.retry.popleft()
        while self.next_index in self.skip:
            self.next_index += 1
        task = episode_task(self.config, self.next_index)
        self.next_index += 1
        return task

    def _count_failure(self, reason: str) -> None:
        self.failures_in_a_row += 1
        if self.failures_in_a_row > self.max_failures_in_a_row:
            raise CollectError(
                f"{self.failures_in_a_row} episodes failed in a row, giving up; last: {reason[-2000:]}"
            )

    def give_up_or_retry(self, task: EpisodeTask, reason: str) -> None:
        """Put a lost episode back, or record it as failed after ``max_attempts``."""
        self._count_failure(reason)
        self.attempts[task.index] = self.attempts.get(task.index, 0) + 1
        if self.attempts[task.index] >= self.config.max_attempts:
            failed = FailedEpisode(task.index, task.seed, self.attempts[task.index], reason[-2000:])
            self.manifest = replace(self.manifest, failed=(*self.manifest.failed, failed))
            self.writer.write(self.manifest)
            self.skip.add(task.index)
            _note(f"episode {task.index} (seed {task.seed}) failed {failed.attempts}x, skipped")
        else:
            self.retry.appendleft(task)

    def fatal(self, text: str) -> None:
        """A simulator could not build its environment: shown once, counted; too many in a row
        stop the collection with the factory's exception."""
        if text not in self.seen_errors:
            self.seen_errors.add(text)
            _note(f"a simulator cannot build its environment:\n{text}")
        self.failures_in_a_row += 1
        if self.failures_in_a_row > self.max_failures_in_a_row:
            raise CollectError(_startup_failure(self.config, text))

    def finish(self, task: EpisodeTask, result: EpisodeOutcome | SimulatorDied) -> None:
        """Commit a finished episode, or deal with its failure."""
        if isinstance(result, SimulatorDied):
            self.restarts += 1
            _note(f"{result.reason} in episode {task.index} (seed {task.seed}); redoing it")
            self.give_up_or_retry(task, result.reason)
        elif result.fatal:
            self.retry.appendleft(task)  # not the episode's failure
            self.fatal(result.fatal)
        elif result.error or result.record is None or result.schema is None:
            text = result.error or "no chunk returned"
            if text not in self.seen_errors:  # the whole traceback once, then one line per repeat
                self.seen_errors.add(text)
                _note(f"episode {task.index} (seed {task.seed}) raised:\n{text}")
            else:
                _note(f"episode {task.index} (seed {task.seed}) raised {text.strip().splitlines()[-1]}")
            self.give_up_or_retry(task, text)
        else:
            self.manifest = commit_chunk(self.manifest, result.record, result.schema)
            self.writer.write(self.manifest)
            if not self.env_described and result.env_description is not None:
                write_metadata(self.root, {**read_metadata(self.root), "env": result.env_description})
                self.env_described = True
            self.by_node[result.node_id] = self.by_node.get(result.node_id, 0) + 1
            self.failures_in_a_row = 0

    def show(self, running: Mapping[int, int]) -> None:
        """Refresh the progress bar: committed plus running transitions."""
        total = self.prefix.total(self.manifest)
        self.bar.n = min(total + sum(running.values()), self.config.transitions)
        elapsed = time.perf_counter() - self.t0
        rate = (total - self.start_total) / max(elapsed, 1e-9)
        self.bar.set_postfix(tr_s=f"{rate:.1f}", eps=len(self.manifest.chunks), restarts=self.restarts,
                             refresh=False)  # fmt: skip
        self.bar.refresh()


def _run(pool: SimulatorPool, state: _Collection) -> float:
    """Hand out tasks and commit results until the prefix is complete; returns the time at
    which every simulator had started once [s, ``time.perf_counter``]."""
    assigned: dict[int, EpisodeTask] = {}
    started: set[int] = set()
    all_started = 0.0
    while state.prefix.end(state.manifest) is None:
        for slot in pool.idle():
            if not state.retry:  # no new episode once the prefix is sure with the running ones
                running = frozenset(t.index for t in assigned.values())
                if state.prefix.enough(state.manifest, running) is not None:
                    break
            assigned[slot] = state.next_task()
            pool.submit(slot, assigned[slot])
        for slot, result in pool.wait(WAIT_S):
            if result.index >= 0:
                state.finish(assigned.pop(slot), result)
            elif isinstance(result, EpisodeOutcome) and result.fatal:
                pool.restart(slot)
                state.fatal(result.fatal)
            else:
                started.add(slot)
                if len(started) == pool.size and not all_started:
                    all_started = time.perf_counter()
        state.show(pool.running())
    return all_started


def _collect_locked(config: CollectConfig, root: Path, progress: bool, t0: float) -> CollectResult:
    manifest, metadata = read_dataset(config, root)  # again, under the lock
    if holds_as_is(metadata, manifest, config.transitions):
        return _held(manifest, t0)
    metadata = open_dataset(config, root, manifest, metadata)
    state = _Collection(config, root, manifest, progress, t0)
    startup_s = 0.0
    try:
        if state.prefix.end(state.manifest) is None:  # else only surplus of an interrupted call to drop
            with ray_session(Execution(config.workers, config.address)) as ray:
                pool = make_pool(config, ray, on_progress=lambda n: state.show({-1: n}))
                try:
                    startup_s = max(_run(pool, state) - t0, 0.0)
                finally:
                    pool.close()  # busy simulators are killed, possibly while writing a chunk
    finally:
        state.bar.close()
        remove_temp_files(root)
        remove_unlisted_chunks(root, state.manifest)
    manifest = state.manifest
    end = state.prefix.end(manifest)
    assert end is not None  # the loop ends only there
    bound = surplus_bound(metadata, end)
    before = len(manifest.chunks)
    manifest = drop_surplus(root, manifest, bound)
    remove_unlisted_chunks(root, manifest)
    meta = read_metadata(root)  # the env description may have been added meanwhile
    if meta.get(EPISODE_END_KEY) != bound:
        write_metadata(root, {**meta, EPISODE_END_KEY: bound})
    return CollectResult(
        transitions=manifest.total,
        episodes=len(manifest.chunks),
        new_transitions=sum(c.count for c in manifest.chunks if c.episode not in state.earlier),
        failed=len(manifest.failed),
        worker_restarts=state.restarts,
        wall_s=time.perf_counter() - t0,
        startup_s=startup_s,
        dropped=before - len(manifest.chunks),
        episodes_by_node=dict(state.by_node),
    )


# ----------------------------------------------------------------------------- CLI


def _parse_override(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env expects KEY=VALUE, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect collect``."""
    parser.add_argument("--out", required=True, help="dataset directory (created / resumed)")
    parser.add_argument("--transitions", type=int, required=True, help="target transition count")
    add_execution_arguments(parser)
    parser.add_argument("--mode", default="options", choices=[*COLLECT_MODES, *MODE_ALIASES])
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--min-vehicles", type=int, default=0)
    parser.add_argument("--max-vehicles", type=int, default=70)
    parser.add_argument("--persistence", type=float, default=0.8, help="high-level: P(keep previous action)")
    parser.add_argument("--steady-fraction", type=float, default=0.0,
                        help="P(open steady-traffic scene) per episode (default 0: none)")  # fmt: skip
    parser.add_argument("--boxed-fraction", type=float, default=0.0,
                        help="P(steady scene in the boxed layout) per episode (default 0: none)")  # fmt: skip
    parser.add_argument("--tactical-fraction", type=float, default=0.0,
                        help="P(tactical scene, training part) per episode (default 0: none)")  # fmt: skip
    parser.add_argument("--steady-episode-duration", type=float, default=None, metavar="SECONDS",
                        help="time limit of steady and boxed scenes (default: the env's)")  # fmt: skip
    parser.add_argument("--greedy-fraction", type=float, default=0.0,
                        help="options: P(greedy gap) per decision, else uniform (0: the paper)")  # fmt: skip
    parser.add_argument("--branch-actions", type=int, default=0,
                        help="also try up to K other proposals per decision (default 0)")  # fmt: skip
    parser.add_argument("--rollout-horizon", type=float, default=0.0, metavar="H",
                        help="label every proposal with its H-s rollout return (default 0: off)")  # fmt: skip
    parser.add_argument("--max-episode-transitions", type=int, default=None)
    parser.add_argument("--max-attempts", type=int, default=3)
    parser.add_argument("--stall-timeout", type=float, default=300.0,
                        help="kill a busy simulator silent for this many seconds (default 300)")  # fmt: skip
    parser.add_argument("--env-factory", default=DEFAULT_ENV_FACTORY, help="module:function")
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        type=_parse_override,
        metavar="KEY=VALUE",
        help="environment config override, JSON value, dotted keys (repeatable)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``collect`` from parsed arguments; prints a JSON summary (the only stdout line: what
    Ray prints meanwhile, e.g. a raylet's note on a dead simulator, goes to stderr)."""
    try:
        config = config_from_args(args)
        check_output_dir(config.out)
        with contextlib.redirect_stdout(sys.stderr):
            result = collect(config, progress=not args.no_progress)
    except CollectConfigError as exc:
        print(f"collect: error: {exc.command_line_message()}")
        return 2
    except (CollectError, DatasetError, UsageError) as exc:
        print(f"collect: error: {exc}")
        return 2
    summary = asdict(result)
    summary["transitions_per_s"] = result.transitions_per_s
    print(json.dumps(summary))
    return 0


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """The :class:`CollectConfig` of ``collect``'s parsed arguments."""
    return CollectConfig(
        out=str(args.out),
        transitions=args.transitions,
        workers=args.workers,
        mode=args.mode,
        seed=args.seed,
        min_vehicles=args.min_vehicles,
        max_vehicles=args.max_vehicles,
        persistence=args.persistence,
        steady_fraction=args.steady_fraction,
        boxed_fraction=args.boxed_fraction,
        steady_episode_duration=args.steady_episode_duration,
        tactical_fraction=args.tactical_fraction,
        greedy_fraction=args.greedy_fraction,
        branch_actions=args.branch_actions,
        rollout_horizon=args.rollout_horizon,
        max_episode_transitions=args.max_episode_transitions,
        max_attempts=args.max_attempts,
        stall_timeout_s=args.stall_timeout,
        env_factory=args.env_factory,
        env_overrides=dict(args.env),
        address=args.address,
    )


__all__ = [
    "CLI_FLAGS",
    "COLLECT_MODES",
    "DEFAULT_ENV_FACTORY",
    "EPISODE_END_KEY",
    "LOCK_NAME",
    "MODE_ALIASES",
    "STOPPING_KEY",
    "STOPPING_RULE",
    "BehaviourPolicy",
    "BranchingEnv",
    "CollectConfig",
    "CollectConfigError",
    "CollectError",
    "CollectResult",
    "EnvFactory",
    "EnvLike",
    "EpisodeTask",
    "MixedGreedyOptionPolicy",
    "PersistentRandomPolicy",
    "RandomOptionPolicy",
    "RolloutReturn",
    "ScenarioResetEnv",
    "add_arguments",
    "apply_overrides",
    "branch_choices",
    "branching_env",
    "check_environment",
    "collect",
    "config_from_args",
    "config_from_json",
    "describe_env",
    "drop_surplus",
    "episode_task",
    "follows_prefix_rule",
    "kept_as_collected",
    "load_factory",
    "make_policy",
    "make_pool",
    "make_sumo_env",
    "prefix_end",
    "recorded_end",
    "reset_options",
    "rollout_returns",
    "run",
    "run_episode",
    "settings_conflict",
    "settings_difference",
    "sumo_env_config",
    "upgrade_identity",
]
