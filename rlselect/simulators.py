"""The simulators of a collection: one :class:`EpisodeRunner` per simulator, on Ray or in process.

An :class:`EpisodeRunner` holds one environment (one SUMO) and runs episode tasks
(:func:`rlselect.episodes.run_episode`): it writes each finished episode as its own atomic
chunk and returns an :class:`EpisodeOutcome`; it never touches the manifest (the driver alone
commits). Two pools drive runners for the driver's loop (``rlselect.collect``):

* :class:`RayPool` (``--workers N``): one Ray actor per simulator, created with
  ``max_restarts=-1`` and ``max_task_retries=0``. A simulator that dies (SIGKILL, a segfault in
  SUMO, a kill for silence) is restarted by Ray; its running task fails with
  ``RayActorError`` and the driver decides what to do with the episode (redo it, or record
  it as failed after ``max_attempts``), so an episode that crashes its simulator every time
  cannot loop forever, which Ray's own task retries (``max_task_retries=-1``) would do.
  Actors use two concurrency groups of one thread each: ``episode`` (start, run) and
  ``monitor`` (:meth:`EpisodeRunner.progress`), so the driver sees a hung simulator while the
  environment stays on one thread.
* :class:`InProcessPool` (``--workers 0``): one runner in the driver's process, no Ray (tests,
  debugging, profiling); a crash of the simulator is a crash of the driver.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rlselect.collect_config import CollectConfig, EpisodeTask, config_from_json
from rlselect.dataset_format import ChunkRecord
from rlselect.environments import EnvLike, describe_env, load_factory
from rlselect.episodes import run_episode

POLL_PERIOD_S = 0.25
"""The driver asks a busy simulator for its progress at most this often [s]."""
STOP_WAIT_S = 30.0
"""How long :meth:`RayPool.close` waits for killed simulators to be gone [s]."""


@dataclass(frozen=True, slots=True)
class EpisodeOutcome:
    """What a simulator returns for a task (or for its start, ``index`` -1)."""

    index: int
    """The task's episode index (-1: the simulator's start)."""
    record: ChunkRecord | None = None
    """The written chunk, if the episode finished."""
    schema: dict[str, Any] | None = None
    """The chunk's schema (``rlselect.dataset.chunk_schema``)."""
    env_description: Any = None
    """JSON description of the environment's config (:func:`describe_env`)."""
    error: str = ""
    """Traceback of an exception the episode raised (the episode's failure)."""
    fatal: str = ""
    """Traceback of a failure to build the environment (the simulator's, not the episode's)."""
    node_id: str = ""
    """Ray node the simulator ran on ("" in process)."""
    pid: int = 0
    """Process id of the simulator."""


@dataclass(frozen=True, slots=True)
class Progress:
    """A running simulator's state (:meth:`EpisodeRunner.progress`)."""

    index: int
    """The running task's episode index (-1: idle)."""
    transitions: int
    """Transitions of the running episode so far."""
    idle_s: float
    """Time since the running episode last finished a decision (or started) [s]."""


def _node_id() -> str:
    """The Ray node this process runs on, "" without Ray."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return ""
    node: str = ray.get_runtime_context().get_node_id()
    return node


class EpisodeRunner:
    """One simulator: builds its environment on first use, runs episode tasks.

    The env factory ``"module:function"`` must import in the Ray worker as it does in the driver:
    an installed package, or a module on ``PYTHONPATH``, which local Ray workers inherit from the
    driver's environment (on a cluster: set on every node, or Ray's ``runtime_env``).
    """

    def __init__(self, config_json: str, root: str) -> None:
        self.config = config_from_json(config_json)
        self.root = Path(root)
        self.env: EnvLike | None = None
        self._index = -1
        self._transitions = 0
        self._last_step = time.monotonic()

    def _outcome(self, index: int, **fields: Any) -> EpisodeOutcome:
        return EpisodeOutcome(index=index, node_id=_node_id(), pid=os.getpid(), **fields)

    def _build(self) -> str:
        """Build the environment if there is none; the traceback of a failure, else ""."""
        if self.env is None:
            try:
                factory = load_factory(self.config.env_factory)
                self.env = factory(self.config.mode, self.config.env_overrides)
            except Exception:
                return traceback.format_exc(limit=20)
        return ""

    def start(self) -> EpisodeOutcome:
        """Build the environment now (a broken env is a start-up failure, not an episode's)."""
        return self._outcome(-1, fatal=self._build())

    def run(self, task: EpisodeTask, on_progress: Callable[[int], None] | None = None) -> EpisodeOutcome:
        """Run one episode and write its chunk. An exception closes the environment (the next
        task builds a new one) and is returned as the outcome's ``error``."""
        fatal = self._build()
        if fatal:
            return self._outcome(task.index, fatal=fatal)
        assert self.env is not None
        self._index, self._transitions, self._last_step = task.index, 0, time.monotonic()

        def progress(n: int) -> None:
            self._transitions, self._last_step = n, time.monotonic()
            if on_progress is not None:
                on_progress(n)

        try:
            record, schema = run_episode(self.env, task, self.config, self.root, progress)
            return self._outcome(
                task.index, record=record, schema=schema, env_description=describe_env(self.env)
            )
        except Exception:
            self.close()
            return self._outcome(task.index, error=traceback.format_exc(limit=20))
        finally:
            self._index = -1

    def progress(self) -> Progress:
        """The running episode's index and transitions, and how long its last decision is ago."""
        return Progress(self._index, self._transitions, time.monotonic() - self._last_step)

    def close(self) -> None:
        """Close the environment (ends its SUMO)."""
        if self.env is not None:
            with contextlib.suppress(Exception):
                self.env.close()
        self.env = None


@dataclass(frozen=True, slots=True)
class SimulatorDied:
    """A simulator died while it ran a task (Ray restarts it)."""

    index: int
    """The task's episode index."""
    reason: str
    """Why, in words."""


Finished = EpisodeOutcome | SimulatorDied
"""What a pool's ``wait`` reports for a slot: a task's outcome or its simulator's death, or
a (re)start's outcome (``index`` -1)."""


class SimulatorPool(Protocol):
    """What the driver's loop needs of its simulators (:class:`RayPool`, :class:`InProcessPool`).

    Every simulator starts (builds its environment) on its own; :meth:`wait` reports each start
    as an :class:`EpisodeOutcome` with ``index`` -1, and a slot takes tasks once it started.
    """

    @property
    def size(self) -> int:
        """Number of simulators (slots)."""
        ...

    def restart(self, slot: int) -> None:
        """Try to start slot ``slot`` again (after a start that reported ``fatal``)."""
        ...

    def idle(self) -> list[int]:
        """The started slots without a task."""
        ...

    def running(self) -> dict[int, int]:
        """Transitions of each running episode so far, by episode index."""
        ...

    def submit(self, slot: int, task: EpisodeTask) -> None:
        """Give ``task`` to the idle slot ``slot``."""
        ...

    def wait(self, timeout_s: float) -> list[tuple[int, Finished]]:
        """The starts and tasks that finished within about ``timeout_s`` [s], by slot."""
        ...

    def close(self) -> None:
        """Stop every simulator; none writes into the dataset afterwards."""
        ...


@dataclass(slots=True)
class _Slot:
    actor: Any
    started: bool = False
    start_ref: Any = None
    task: EpisodeTask | None = None
    run_ref: Any = None
    poll_ref: Any = None
    polled_at: float = 0.0
    last_heard: float = 0.0
    """``time.monotonic()`` of the running episode's last decision, as last reported."""
    transitions: int = 0
    kill_reason: str = ""
    pid: int = 0


@dataclass(slots=True)
class RayPool:
    """``size`` simulators as Ray actors (see the module docstring).

    A slot takes tasks only after its actor answered :meth:`EpisodeRunner.start`; the start is
    sent with ``max_task_retries=-1``, so after a death it waits for Ray's restart of the actor
    (a task sent to a restarting actor would fail at once without running, and count against
    its episode).
    """

    ray: Any
    """The ``ray`` module (initialised)."""
    config: CollectConfig
    size: int
    stall_timeout_s: float
    slots: list[_Slot] = field(default_factory=list)

    def __post_init__(self) -> None:
        remote = self.ray.remote(
            num_cpus=1,
            max_restarts=-1,
            max_task_retries=0,
            concurrency_groups={"episode": 1, "monitor": 1},
        )(EpisodeRunner)
        args = (_config_json(self.config), self.config.out)
        self.slots = [
            _Slot(actor=remote.options(scheduling_strategy="SPREAD").remote(*args)) for _ in range(self.size)
        ]
        for slot in range(self.size):
            self.restart(slot)

    def restart(self, slot: int) -> None:
        """Send slot ``slot``'s actor a start (retried by Ray until the actor is alive)."""
        s = self.slots[slot]
        s.started = False
        s.start_ref = s.actor.start.options(concurrency_group="episode", max_task_retries=-1).remote()

    def idle(self) -> list[int]:
        """The started slots without a task."""
        return [i for i, s in enumerate(self.slots) if s.started and s.task is None]

    def running(self) -> dict[int, int]:
        """Transitions of each running episode so far, by episode index."""
        return {s.task.index: s.transitions for s in self.slots if s.task is not None}

    def submit(self, slot: int, task: EpisodeTask) -> None:
        """Give ``task`` to slot ``slot`` (idle)."""
        s = self.slots[slot]
        s.task, s.transitions, s.kill_reason = task, 0, ""
        s.last_heard = s.polled_at = time.monotonic()
        s.run_ref = s.actor.run.options(concurrency_group="episode").remote(task)

    def wait(self, timeout_s: float) -> list[tuple[int, Finished]]:
        """Wait up to ``timeout_s`` for starts and tasks to finish. Meanwhile polls the busy
        simulators' progress and kills one silent for ``stall_timeout_s``."""
        self._poll()
        refs = [r for s in self.slots for r in (s.start_ref, s.run_ref, s.poll_ref) if r is not None]
        if not refs:
            return []
        ready, _ = self.ray.wait(refs, num_returns=1, timeout=timeout_s)
        if ready:
            ready, _ = self.ray.wait(refs, num_returns=len(refs), timeout=0)
        done = set(ready)
        finished: list[tuple[int, Finished]] = []
        for i, s in enumerate(self.slots):
            if s.poll_ref is not None and s.poll_ref in done:
                self._progress(s)
            if s.start_ref is not None and s.start_ref in done:
                finished.append((i, self._started(s)))
            if s.run_ref is not None and s.run_ref in done:
                finished.append((i, self._finish(i)))
        self._kill_stalled()
        return finished

    def _poll(self) -> None:
        now = time.monotonic()
        for s in self.slots:
            if s.task is not None and s.poll_ref is None and now - s.polled_at >= POLL_PERIOD_S:
                s.poll_ref, s.polled_at = s.actor.progress.options(concurrency_group="monitor").remote(), now

    def _progress(self, s: _Slot) -> None:
        ref, s.poll_ref = s.poll_ref, None
        try:
            progress: Progress = self.ray.get(ref)
        except self.ray.exceptions.RayError:
            return  # the run's own reference reports a death
        if s.task is not None and progress.index == s.task.index:
            s.transitions = progress.transitions
            s.last_heard = max(s.last_heard, time.monotonic() - progress.idle_s)

    def _started(self, s: _Slot) -> EpisodeOutcome:
        ref, s.start_ref = s.start_ref, None
        try:
            outcome: EpisodeOutcome = self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:
            return EpisodeOutcome(index=-1, fatal=f"the simulator died at start-up: {_first_line(exc)}")
        s.started, s.pid = not outcome.fatal, outcome.pid
        return outcome

    def _finish(self, slot: int) -> Finished:
        s = self.slots[slot]
        ref, task = s.run_ref, s.task
        assert task is not None
        s.run_ref, s.task, s.transitions = None, None, 0
        try:
            outcome: EpisodeOutcome = self.ray.get(ref)
        except self.ray.exceptions.RayActorError as exc:
            self.restart(slot)
            return SimulatorDied(
                task.index, s.kill_reason or f"simulator {s.pid or '?'} died ({_first_line(exc)})"
            )
        except self.ray.exceptions.RayError as exc:  # e.g. a result that cannot be deserialised
            return EpisodeOutcome(index=task.index, error=str(exc))
        return outcome

    def _kill_stalled(self) -> None:
        now = time.monotonic()
        for s in self.slots:
            silent = s.task is not None and not s.kill_reason and now - s.last_heard > self.stall_timeout_s
            if silent:
                s.kill_reason = f"simulator {s.pid or '?'} silent for {self.stall_timeout_s} s: killed"
                self.ray.kill(s.actor, no_restart=False)

    def close(self) -> None:
        """Kill every simulator (the running episodes are not needed) and wait until their
        tasks have failed, so that none writes into the dataset afterwards."""
        pending = [r for s in self.slots for r in (s.start_ref, s.run_ref) if r is not None]
        for s in self.slots:
            with contextlib.suppress(Exception):
                self.ray.kill(s.actor, no_restart=True)
        if pending:
            with contextlib.suppress(Exception):
                self.ray.wait(pending, num_returns=len(pending), timeout=STOP_WAIT_S)
        for s in self.slots:
            s.task = s.run_ref = s.poll_ref = s.start_ref = None


@dataclass(slots=True)
class InProcessPool:
    """One simulator in the driver's process (``--workers 0``); :meth:`wait` runs the start or
    the task."""

    config: CollectConfig
    on_progress: Callable[[int], None] | None = None
    """Called with the running episode's transitions after every decision."""
    runner: EpisodeRunner | None = None
    started: bool = False
    task: EpisodeTask | None = None
    size: int = 1

    def __post_init__(self) -> None:
        self.runner = EpisodeRunner(_config_json(self.config), self.config.out)

    def restart(self, slot: int) -> None:
        """Start again at the next :meth:`wait`."""
        self.started = False

    def idle(self) -> list[int]:
        """``[0]`` when started and without a task, else ``[]``."""
        return [0] if self.started and self.task is None else []

    def running(self) -> dict[int, int]:
        """Nothing runs between calls of :meth:`wait`."""
        return {}

    def submit(self, slot: int, task: EpisodeTask) -> None:
        """Keep ``task`` for the next :meth:`wait`."""
        self.task = task

    def wait(self, timeout_s: float) -> list[tuple[int, Finished]]:
        """Build the environment if not started, else run the kept task to its end
        (``timeout_s`` is not used)."""
        assert self.runner is not None
        if not self.started:
            outcome = self.runner.start()
            self.started = not outcome.fatal
            return [(0, outcome)]
        if self.task is None:
            return []
        task, self.task = self.task, None
        return [(0, self.runner.run(task, self.on_progress))]

    def close(self) -> None:
        """Close the environment."""
        if self.runner is not None:
            self.runner.close()


def _config_json(config: CollectConfig) -> str:
    return json.dumps(config.to_dict())


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
