"""Parallel, resumable, crash-tolerant collection of transition datasets (paper "Training data").

One episode is one unit of work, identified by its index in the run and the seed derived
from ``(run seed, index)``; the seed fixes the scene (number of surrounding vehicles, drawn
uniformly from ``[min_vehicles, max_vehicles]``, and their placement) and the behaviour
policy's random choices. Worker processes (``spawn`` context, one simulator each) run
episodes and write each finished one as its own atomic chunk; the parent alone writes the
manifest, after each committed chunk. So

* a crash (SIGKILL, segfault in SUMO, exception) loses at most the running episodes; the
  parent starts a new worker and redoes the lost episode from its seed (an episode that
  fails ``max_attempts`` times is recorded as failed and skipped);
* a new run on the same directory resumes: committed episodes are skipped, missing indices
  are done first.

Behaviour policies: the options agent's data uses :class:`RandomOptionPolicy` (uniform over
the proposed gaps at every decision; the paper's policy) or, with ``greedy_fraction`` > 0,
:class:`MixedGreedyOptionPolicy` (an extension: each decision follows the greedy agent with
that probability, else the uniform draw); the high-level agent's data uses
:class:`PersistentRandomPolicy`, which keeps the previous action with probability
``persistence`` (if it is still possible) and otherwise draws uniformly among the possible
actions, so that complete 3 s lane changes appear in the data.

It imports ``sim`` only inside :func:`make_sumo_env` and :func:`check_environment` (as
``rlselect.evaluate`` does inside its functions), so importing this module starts no simulator.
Before it creates a dataset or starts a worker, :func:`collect` checks in the parent what it can
(:func:`check_environment`: the factory imports, the SUMO overrides are valid), and a dataset
that needs nothing (it holds its episode prefix, or it was collected before the prefix rule and
holds its target, :func:`kept_as_collected`) is returned without starting any worker or writing.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import importlib
import json
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any, Protocol, SupportsFloat

import numpy as np
from tqdm import tqdm

from rlselect.dataset import (
    CHUNK_DIR,
    MANIFEST_NAME,
    METADATA_NAME,
    SEGMENT_DIR,
    ChunkRecord,
    DatasetError,
    EpisodeBuffer,
    FailedEpisode,
    Manifest,
    ManifestError,
    ManifestWriter,
    commit_chunk,
    package_versions,
    read_manifest,
    read_metadata,
    write_chunk,
    write_manifest,
    write_metadata,
)
from rlselect.usage import InvalidSettingError, UsageError, check_output_dir

COLLECT_MODES: tuple[str, ...] = ("options", "highlevel")
MODE_ALIASES: Mapping[str, str] = MappingProxyType({"high_level": "highlevel", "high-level": "highlevel"})
DEFAULT_ENV_FACTORY = "rlselect.collect:make_sumo_env"
PROGRESS_PERIOD_S = 0.25
"""Workers report their running episode's transition count at most this often [s]."""


class CollectError(RuntimeError):
    """The collection cannot run (bad config, directory in use, incompatible resume)."""


CLI_FLAGS: Mapping[str, str] = MappingProxyType(
    {"stall_timeout_s": "--stall-timeout", "env_overrides": "--env"}
)
"""``collect``'s flags whose name is not the :class:`CollectConfig` field's with dashes."""


class CollectConfigError(InvalidSettingError, CollectError):
    """An invalid :class:`CollectConfig` setting or combination of settings, worded with
    ``collect``'s flags by :meth:`command_line_message`."""

    owner = "CollectConfig"
    flags = CLI_FLAGS


class EnvLike(Protocol):
    """What collection needs of an environment (a gymnasium env satisfies it)."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]: ...

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]: ...

    def close(self) -> None: ...


EnvFactory = Callable[[str, Mapping[str, Any]], EnvLike]
"""``factory(mode, env_overrides) -> env``; ``mode`` is "options" or "highlevel"."""


@dataclass(frozen=True, slots=True)
class CollectConfig:
    """A collection run."""

    out: str
    """Dataset directory."""
    transitions: int
    """Stop once at least this many transitions are committed."""
    workers: int = 2
    """Worker processes (one simulator each)."""
    mode: str = "options"
    """"options" (random option policy) or "highlevel" (persistent pseudo-random policy)."""
    seed: int = 0
    """Run seed; episode ``i`` uses the seed derived from ``(seed, i)``."""
    min_vehicles: int = 0
    max_vehicles: int = 70
    """Surrounding vehicles per episode, uniform in ``[min_vehicles, max_vehicles]``."""
    persistence: float = 0.8
    """High-level policy: probability of keeping the previous action when it is possible."""
    steady_fraction: float = 0.0
    """Probability that an episode's scene is an open steady-traffic scene
    (:func:`sim.scenarios.steady_traffic`: few slow vehicles that never change lanes, the kind
    of the critical scenarios) instead of random traffic (0: the paper's data; an extension,
    session 11, ``docs/learner.md``)."""
    boxed_fraction: float = 0.0
    """Probability of a steady scene in the "boxed" layout: the ego in an outer lane, the lane
    beside it blocked (:func:`sim.scenarios.steady_traffic` with ``boxed=True``);
    ``steady_fraction + boxed_fraction <= 1``."""
    steady_episode_duration: float | None = None
    """Time limit of the steady and boxed scenes [s] (``None``: the environment's
    ``episode_duration``, as for random traffic)."""
    greedy_fraction: float = 0.0
    """Options policy: probability that a decision takes the greedy agent's gap instead of a
    uniform draw (0: the paper's random policy; an extension, ``docs/learner.md``)."""
    branch_actions: int = 0
    """Counterfactual branches: at every decision, also try up to this many other proposed
    actions (drawn uniformly without replacement) from a snapshot of the simulation and store
    their transitions before the behaviour policy's own (0: off, the paper's data; an
    extension, ``docs/learner.md``). Needs an environment with ``snapshot``/``restore``."""
    rollout_horizon: float = 0.0
    """Rollout labels: at every decision, try every proposed action from a snapshot, follow it
    and then the greedy agent for this many seconds, and store each as a terminal transition
    whose reward is that discounted return (:func:`rollout_returns`; the behaviour policy's
    own transitions are not stored; a decision with fewer than two proposals, or whose
    rollouts reach the episode's end, is skipped). 0: off [s]. An extension (session 10,
    ``docs/learner.md``); options mode only, not with ``branch_actions``."""
    max_episode_transitions: int | None = None
    """Cut an episode after this many decisions (its last transition is marked truncated)."""
    max_attempts: int = 3
    """Tries per episode (crashes and exceptions) before it is recorded as failed."""
    stall_timeout_s: float = 300.0
    """A busy worker silent for this long (no progress report) is killed and its episode
    redone, e.g. a hung simulator [s]."""
    env_factory: str = DEFAULT_ENV_FACTORY
    """``"module:function"`` building the environment (see :data:`EnvFactory`)."""
    env_overrides: Mapping[str, Any] = field(default_factory=dict)
    """Environment config values by (dotted) field name, e.g. ``{"episode_duration": 30}``."""

    def __post_init__(self) -> None:
        mode = MODE_ALIASES.get(self.mode, self.mode)
        object.__setattr__(self, "mode", mode)
        rh, ba, gf = self.rollout_horizon, self.branch_actions, self.greedy_fraction
        # (ok, requirement with a {field} per setting involved, the settings involved)
        checks: tuple[tuple[bool, str, tuple[str, ...]], ...] = (
            (self.transitions > 0, "{transitions} must be >= 1", ("transitions",)),
            (self.workers > 0, "{workers} must be >= 1", ("workers",)),
            (mode in COLLECT_MODES, "{mode} must be " + " or ".join(COLLECT_MODES), ("mode",)),
            (self.seed >= 0, "{seed} must be >= 0", ("seed",)),
            (self.min_vehicles >= 0, "{min_vehicles} must be >= 0", ("min_vehicles",)),
            (
                self.min_vehicles <= self.max_vehicles,
                "{min_vehicles} must be <= {max_vehicles}",
                ("min_vehicles", "max_vehicles"),
            ),
            (0.0 <= self.persistence <= 1.0, "{persistence} must be in [0, 1]", ("persistence",)),
            (0.0 <= self.steady_fraction <= 1.0, "{steady_fraction} must be in [0, 1]", ("steady_fraction",)),
            (0.0 <= self.boxed_fraction <= 1.0, "{boxed_fraction} must be in [0, 1]", ("boxed_fraction",)),
            (
                self.boxed_fraction <= 1.0 - self.steady_fraction,
                "{boxed_fraction} + {steady_fraction} must be <= 1",
                ("boxed_fraction", "steady_fraction"),
            ),
            (
                self.steady_episode_duration is None or self.steady_episode_duration > 0,
                "{steady_episode_duration} must be > 0",
                ("steady_episode_duration",),
            ),
            (0.0 <= gf <= 1.0, "{greedy_fraction} must be in [0, 1]", ("greedy_fraction",)),
            (
                gf == 0.0 or mode == "options",
                "{greedy_fraction} > 0 needs {mode} options",
                ("greedy_fraction", "mode"),
            ),
            (ba >= 0, "{branch_actions} must be >= 0", ("branch_actions",)),
            (rh >= 0.0, "{rollout_horizon} must be >= 0", ("rollout_horizon",)),
            (
                rh == 0.0 or mode == "options",
                "{rollout_horizon} > 0 needs {mode} options",
                ("rollout_horizon", "mode"),
            ),
            (
                rh == 0.0 or ba == 0,
                "{rollout_horizon} > 0 excludes {branch_actions} > 0",
                ("rollout_horizon", "branch_actions"),
            ),
            (
                self.max_episode_transitions is None or self.max_episode_transitions > 0,
                "{max_episode_transitions} must be >= 1",
                ("max_episode_transitions",),
            ),
            (self.max_attempts > 0, "{max_attempts} must be >= 1", ("max_attempts",)),
            (self.stall_timeout_s > 0, "{stall_timeout_s} must be > 0", ("stall_timeout_s",)),
            (":" in self.env_factory, "{env_factory} must be 'module:function'", ("env_factory",)),
        )
        for ok, requirement, names in checks:
            if not ok:
                raise CollectConfigError(requirement, {n: getattr(self, n) for n in names})

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        data = asdict(self)
        data["env_overrides"] = dict(self.env_overrides)
        return data

    def identity(self) -> dict[str, Any]:
        """The fields that determine the data (a resume must not change them)."""
        data = self.to_dict()
        for key in ("out", "transitions", "workers", "max_attempts", "stall_timeout_s"):
            data.pop(key)
        return data


@dataclass(frozen=True, slots=True)
class EpisodeTask:
    """One unit of work."""

    index: int
    """Episode index within the run."""
    seed: int
    """Scene and policy seed, derived from (run seed, index)."""
    n_vehicles: int
    """Surrounding vehicles of the scene (random traffic)."""
    scene: str = "random"
    """"random" (``n_vehicles`` random vehicles), "steady" or "boxed"
    (:func:`sim.scenarios.steady_traffic` of ``seed``, ``n_vehicles`` unused)."""
    episode_duration: float | None = None
    """The scene's own time limit [s] (``None``: the environment's)."""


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
    """Workers replaced after a crash in this call."""
    wall_s: float
    """Wall time of this call [s]."""
    startup_s: float = 0.0
    """Wall time until every first-generation worker was ready: interpreter start, imports and
    building its environment [s]."""
    dropped: int = 0
    """Committed episodes past the dataset's end, ``max(prefix_end, recorded end)``, removed:
    this call's, or an interrupted earlier call's (:func:`drop_surplus`)."""

    @property
    def transitions_per_s(self) -> float:
        """Throughput of this call [transitions/s]."""
        return self.new_transitions / self.wall_s if self.wall_s > 0 else 0.0


def episode_task(config: CollectConfig, index: int) -> EpisodeTask:
    """The task of episode ``index``: its seed from ``(config.seed, index)``, then its scene."""
    state = np.random.SeedSequence([config.seed, index]).generate_state(1, np.uint32)
    seed = int(state[0]) & 0x7FFFFFFF  # < 2**31: a valid SUMO seed
    rng = np.random.default_rng(seed)
    n_vehicles = int(rng.integers(config.min_vehicles, config.max_vehicles + 1))
    # Drawn after n_vehicles, and only when enabled: datasets without steady scenes keep their tasks.
    scene = "random"
    if config.steady_fraction + config.boxed_fraction > 0.0:
        u = float(rng.random())
        if u < config.steady_fraction:
            scene = "steady"
        elif u < config.steady_fraction + config.boxed_fraction:
            scene = "boxed"
    duration = None if scene == "random" else config.steady_episode_duration
    return EpisodeTask(index=index, seed=seed, n_vehicles=n_vehicles, scene=scene, episode_duration=duration)


# ----------------------------------------------------------------------------- policies


NDArrayInt = np.ndarray[Any, np.dtype[np.intp]]


def _valid_actions(obs: Mapping[str, Any]) -> NDArrayInt:
    return np.flatnonzero(np.asarray(obs["action_mask"]) != 0)


class BehaviourPolicy(Protocol):
    """A data-collection policy: observation and the environment's ``info`` in, action out."""

    def reset(self) -> None:
        """Start of an episode."""
        ...

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        """An action with ``obs["action_mask"][action] == 1`` (0 if nothing is proposed)."""
        ...


class RandomOptionPolicy:
    """Uniform over the proposed actions (0 if nothing is proposed)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def reset(self) -> None:
        """Start of an episode (no state)."""

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = _valid_actions(obs)
        return int(self.rng.choice(valid)) if valid.size else 0


class MixedGreedyOptionPolicy:
    """With probability ``greedy_fraction`` the greedy agent's gap (the fastest planned
    trajectory, :class:`rlselect.agents.GreedyAgent`), otherwise uniform over the proposals.

    Needs ``info["proposals"]`` (the options environment's info). Each decision first draws
    u ~ U(0, 1) from the episode's policy stream, so the episode stays reproducible from its
    seed; u < ``greedy_fraction`` takes the greedy gap.
    """

    def __init__(self, rng: np.random.Generator, greedy_fraction: float) -> None:
        from rlselect.agents import GreedyAgent

        self.rng = rng
        self.greedy_fraction = float(greedy_fraction)
        self._greedy = GreedyAgent()

    def reset(self) -> None:
        """Start of an episode (no state)."""

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = _valid_actions(obs)
        if not valid.size:
            return 0
        if self.rng.random() < self.greedy_fraction:
            if info is None:
                raise CollectError("MixedGreedyOptionPolicy needs the environment's info (proposals)")
            return self._greedy.act(obs, info)
        return int(self.rng.choice(valid))


class PersistentRandomPolicy:
    """Keeps the previous action with probability ``persistence`` if it is still possible,
    otherwise uniform over the possible actions (0 if none)."""

    def __init__(self, rng: np.random.Generator, persistence: float) -> None:
        self.rng = rng
        self.persistence = persistence
        self.previous: int | None = None

    def reset(self) -> None:
        """Forget the previous action."""
        self.previous = None

    def __call__(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        valid = _valid_actions(obs)
        keep = self.rng.random() < self.persistence
        if self.previous is not None and keep and self.previous in valid:
            return self.previous
        self.previous = int(self.rng.choice(valid)) if valid.size else 0
        return self.previous


def make_policy(config: CollectConfig, seed: int) -> BehaviourPolicy:
    """The behaviour policy of ``config.mode`` with its own stream from the episode seed."""
    rng = np.random.default_rng([seed, 1])
    if config.mode == "highlevel":
        return PersistentRandomPolicy(rng, config.persistence)
    if config.greedy_fraction > 0.0:
        return MixedGreedyOptionPolicy(rng, config.greedy_fraction)
    return RandomOptionPolicy(rng)


# ----------------------------------------------------------------------------- environments


def load_factory(spec: str) -> EnvFactory:
    """Import ``"module:function"``; :class:`CollectError` if it is missing or not callable."""
    module_name, _, attr = spec.partition(":")
    try:
        factory: EnvFactory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, ValueError) as exc:  # ValueError: an empty module name
        raise CollectError(f"env factory {spec!r} cannot be imported: {exc}") from exc
    if not callable(factory):
        raise CollectError(f"env factory {spec!r} is a {type(factory).__name__}, not a function")
    return factory


def check_environment(config: CollectConfig) -> None:
    """What the parent can check before it creates a dataset or starts a worker, without
    building an environment: the env factory imports and is callable, and, with the default
    SUMO factory (:func:`make_sumo_env`), the env overrides name fields of
    :class:`sim.config.HighwayConfig` and give them valid values (no simulator is started).

    Raises:
        CollectError: naming the factory or the override.
    """
    factory = load_factory(config.env_factory)
    if factory is not make_sumo_env:
        return  # another factory's overrides are its own business
    try:
        sumo_env_config(config.mode, config.env_overrides)
    except (TypeError, ValueError, AttributeError) as exc:  # sim.errors.HighwayConfigError is a ValueError
        overrides = ", ".join(f"{k}={v!r}" for k, v in config.env_overrides.items())
        raise CollectError(f"env overrides {overrides}: {exc}") from exc


def apply_overrides(config: Any, overrides: Mapping[str, Any], _prefix: str = "") -> Any:
    """Frozen dataclass ``config`` with dotted-name overrides applied (``"traffic.speed_std"``)."""
    nested: dict[str, dict[str, Any]] = {}
    direct: dict[str, Any] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[key] = value
    names = {f.name for f in fields(config)}
    for key in (*direct, *nested):
        if key not in names:
            raise CollectError(f"env override {_prefix + key!r}: {type(config).__name__} has no such field")
    for head, sub in nested.items():
        section = getattr(config, head)
        if not (is_dataclass(section) and not isinstance(section, type)):
            raise CollectError(
                f"env override {_prefix + head}.{next(iter(sub))}: {type(config).__name__}.{head} "
                f"is a {type(section).__name__}, not a section with fields"
            )
        direct[head] = apply_overrides(section, sub, f"{_prefix}{head}.")
    for key, value in direct.items():
        current = getattr(config, key)
        if isinstance(current, tuple) and isinstance(value, list):
            direct[key] = tuple(value)
    return replace(config, **direct)


def _jsonable(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    return repr(value)


class ScenarioResetEnv:
    """Adapts ``sim/Highway-v0`` to collection's reset contract.

    ``reset(seed=s, options={"n_vehicles": n})`` becomes
    ``reset(seed=s, options={"scenario": sim.scenarios.random(n, s)})``, and
    ``options={"scene": "steady" | "boxed"[, "episode_duration": T]}`` becomes
    ``sim.scenarios.steady_traffic(s, boxed=..., episode_duration=T)``.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.unwrapped = getattr(env, "unwrapped", env)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start the random scene of ``seed`` with ``options["n_vehicles"]`` vehicles, or its
        steady-traffic scene with ``options["scene"]``."""
        from sim import scenarios

        options = dict(options or {})
        scene = options.get("scene")
        if scene is not None and scene not in ("steady", "boxed"):
            raise CollectError(f"reset option scene must be 'steady' or 'boxed', got {scene!r}")
        if scene is not None and seed is not None:
            n_lanes = int(self.unwrapped.config.n_lanes)
            duration = options.get("episode_duration")
            scenario = scenarios.steady_traffic(
                int(seed), n_lanes=n_lanes, boxed=scene == "boxed", episode_duration=duration
            )
            options = {"scenario": scenario}
        elif "n_vehicles" in options and seed is not None:
            options = {"scenario": scenarios.random(int(options.pop("n_vehicles")), int(seed))}
        result: tuple[Any, dict[str, Any]] = self.env.reset(seed=seed, options=options)
        return result

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """One decision of the wrapped env."""
        result: tuple[Any, SupportsFloat, bool, bool, dict[str, Any]] = self.env.step(action)
        return result

    def close(self) -> None:
        """Close the wrapped env (ends its SUMO)."""
        self.env.close()


def make_sumo_env(mode: str, overrides: Mapping[str, Any]) -> EnvLike:
    """The SUMO highway through gymnasium: ``gymnasium.make("sim/Highway-v0", config=...)``."""
    import gymnasium

    import sim  # noqa: F401  (registers sim/Highway-v0)

    return ScenarioResetEnv(gymnasium.make("sim/Highway-v0", config=sumo_env_config(mode, overrides)))


def sumo_env_config(mode: str, overrides: Mapping[str, Any]) -> Any:
    """The ``sim.config.HighwayConfig`` a dataset of ``mode`` ("options" | "highlevel") is
    collected with: the mode's defaults with ``overrides`` applied (:func:`apply_overrides`).
    Starts no simulator."""
    from sim.config import HighwayConfig

    config = HighwayConfig(mode="high_level" if mode == "highlevel" else "options")
    return apply_overrides(config, overrides)


def describe_env(env: Any) -> Any:
    """JSON description of an env's config (``env.unwrapped.config``), if it has one."""
    config = getattr(getattr(env, "unwrapped", env), "config", None)
    return None if config is None else _jsonable(config)


def reset_options(task: EpisodeTask) -> dict[str, Any]:
    """``env.reset`` options of an episode: the number of surrounding vehicles, or the
    steady-traffic scene (with its time limit, when it has its own)."""
    if task.scene == "random":
        return {"n_vehicles": task.n_vehicles}
    options: dict[str, Any] = {"scene": task.scene}
    if task.episode_duration is not None:
        options["episode_duration"] = task.episode_duration
    return options


# ----------------------------------------------------------------------------- one episode


def _copy_obs(obs: Mapping[str, Any]) -> dict[str, Any]:
    return {k: np.array(v, copy=True) for k, v in obs.items()}


class BranchingEnv(Protocol):
    """An environment that can save a decision state and go back to it
    (:class:`sim.env.HighwayEnv`)."""

    @property
    def can_snapshot(self) -> bool:
        """Whether a snapshot can be taken now."""
        ...

    def snapshot(self) -> Any:
        """Save the current decision state."""
        ...

    def restore(self, snapshot: Any) -> Any:
        """Go back to ``snapshot``; returns its observation."""
        ...


def branching_env(env: EnvLike) -> BranchingEnv:
    """The snapshot-capable environment under ``env`` (its ``unwrapped``, else itself).

    Raises:
        CollectError: it has no ``snapshot``/``restore``.
    """
    inner: Any = getattr(env, "unwrapped", env)
    if not all(hasattr(inner, name) for name in ("can_snapshot", "snapshot", "restore")):
        raise CollectError(
            f"branch_actions > 0 needs an environment with can_snapshot/snapshot/restore; "
            f"{type(inner).__name__} has none"
        )
    branching: BranchingEnv = inner
    return branching


def branch_choices(obs: Mapping[str, Any], action: int, limit: int, rng: np.random.Generator) -> list[int]:
    """Up to ``limit`` proposed actions other than ``action``, uniformly without replacement
    (in increasing order)."""
    others = [int(a) for a in _valid_actions(obs) if int(a) != int(action)]
    if len(others) <= limit:
        return others
    return sorted(int(a) for a in rng.choice(others, size=limit, replace=False))


@dataclass(frozen=True, slots=True)
class RolloutReturn:
    """The outcome of one rollout of :func:`rollout_returns`."""

    value: float
    """Discounted return G [reward units]."""
    seconds: float
    """Simulated time the rollout covered [s] (``horizon`` or more, less if the episode ended)."""
    episode_ended: bool
    """The episode ended (terminated or truncated) within the rollout."""


class ContinuationPolicy(Protocol):
    """What drives a rollout after its first option (e.g. :class:`rlselect.agents.GreedyAgent`)."""

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> int:
        """The action at a decision."""
        ...


def rollout_returns(
    env: EnvLike,
    obs: Mapping[str, Any],
    info: Mapping[str, Any],
    actions: Sequence[int],
    horizon: float,
    continuation: ContinuationPolicy,
    gamma: float | None = None,
) -> dict[int, RolloutReturn]:
    """Return of each of ``actions`` over ``horizon`` seconds, from a snapshot of the decision.

    Each action's rollout restores the snapshot, steps the action, then lets ``continuation``
    choose until ``horizon`` [s] of 1-s intervals have passed or the episode ends:
    ``G(a) = sum_t gamma^t r_t`` over the rollout's intervals t = 0, 1, ... (the options
    discounting of paper Eq. 5, carried across the options of the rollout). ``gamma``: the
    environment's discount when ``None``. The environment is left restored at the decision
    (``obs`` and ``info`` are that decision's observation and info). A restore restarts SUMO
    from the saved state (:meth:`sim.env.HighwayEnv.restore`), so a rollout is one sample of
    the traffic's future, not a replay. Returns ``{action: RolloutReturn}``.

    Raises:
        CollectError: the environment cannot snapshot (:func:`branching_env`) or ``horizon`` <= 0.
    """
    if not horizon > 0.0:
        raise CollectError(f"rollout horizon must be > 0 s, got {horizon!r}")
    brancher = branching_env(env)
    if gamma is None:
        gamma = _env_gamma(brancher)
    snapshot = brancher.snapshot()
    returns: dict[int, RolloutReturn] = {}
    for action in actions:
        brancher.restore(snapshot)
        a = int(action)
        total, elapsed, ended = 0.0, 0.0, False
        while True:
            step_obs, reward, terminated, truncated, step_info = env.step(a)
            total += gamma**elapsed * float(reward)
            elapsed += float(step_info.get("duration", 1.0))
            ended = bool(terminated or truncated)
            if ended or elapsed >= horizon - 1e-9:
                break
            a = continuation.act(step_obs, step_info)
        returns[int(action)] = RolloutReturn(total, elapsed, ended)
    brancher.restore(snapshot)
    return returns


def _env_gamma(env: Any) -> float:
    """The discount of ``env.config`` (a config object or a mapping with ``gamma``)."""
    config = getattr(env, "config", None)
    gamma = config.get("gamma") if isinstance(config, Mapping) else getattr(config, "gamma", None)
    if gamma is None:
        raise CollectError(f"{type(env).__name__} has no config.gamma: pass the rollout's gamma")
    return float(gamma)


class _RolloutLabeller:
    """Stores the rollout labels of a decision (``CollectConfig.rollout_horizon``)."""

    def __init__(self, env: EnvLike, horizon: float) -> None:
        from rlselect.agents import GreedyAgent

        self.env, self.horizon = env, horizon
        self.brancher = branching_env(env)
        self.continuation = GreedyAgent()

    def label(self, obs: Mapping[str, Any], info: Mapping[str, Any], buffer: EpisodeBuffer) -> None:
        """One terminal transition per proposed action, reward = its rollout return; nothing
        when fewer than two gaps are proposed (no choice to learn) or a rollout reached the
        episode's end."""
        actions = [int(a) for a in _valid_actions(obs)]
        if len(actions) < 2 or not self.brancher.can_snapshot:
            return
        returns = rollout_returns(self.env, obs, info, actions, self.horizon, self.continuation)
        if any(r.episode_ended for r in returns.values()):
            return
        for action, r in returns.items():
            buffer.add(obs, action, r.value, obs, r.seconds, True, False)


def run_episode(
    env: EnvLike,
    task: EpisodeTask,
    config: CollectConfig,
    root: Path,
    progress: Callable[[int], None] | None = None,
) -> tuple[ChunkRecord, dict[str, Any]]:
    """Drive one episode with the behaviour policy and write it as an atomic chunk.

    ``progress(n)`` is called with the running transition count. Returns the chunk record
    and its schema.
    """
    from rlselect.dataset import chunk_schema

    policy = make_policy(config, task.seed)
    policy.reset()
    brancher = branching_env(env) if config.branch_actions > 0 else None
    branch_rng = np.random.default_rng([task.seed, 2])
    labeller = _RolloutLabeller(env, config.rollout_horizon) if config.rollout_horizon > 0 else None
    obs, info = env.reset(seed=task.seed, options=reset_options(task))
    obs = _copy_obs(obs)
    buffer = EpisodeBuffer()
    decisions = 0
    while True:
        action = policy(obs, info)
        decisions += 1
        capped = config.max_episode_transitions is not None and decisions >= config.max_episode_transitions
        if labeller is not None:
            labeller.label(obs, info, buffer)
        others = [] if brancher is None else branch_choices(obs, action, config.branch_actions, branch_rng)
        if brancher is not None and others and brancher.can_snapshot:
            # Every action of this decision, the behaviour action last, starts from the restored
            # snapshot, so all of them meet the same sample of the traffic.
            snapshot = brancher.snapshot()
            for other in others:
                brancher.restore(snapshot)
                b_obs, b_reward, b_term, b_trunc, b_info = env.step(other)
                buffer.add(obs, other, float(b_reward), _copy_obs(b_obs), float(b_info.get("duration", 1.0)),
                           bool(b_term), bool(b_trunc) or capped)  # fmt: skip
            brancher.restore(snapshot)
        next_obs, reward, terminated, truncated, info = env.step(action)
        next_obs = _copy_obs(next_obs)
        duration = float(info.get("duration", 1.0))
        if labeller is None:
            buffer.add(obs, action, float(reward), next_obs, duration, bool(terminated),
                       bool(truncated) or capped)  # fmt: skip
        if progress is not None:
            progress(len(buffer))
        if terminated or truncated or capped:
            break
        obs = next_obs
    arrays = buffer.arrays(template=obs)
    record = write_chunk(root, task.index, task.seed, arrays)
    return record, chunk_schema(arrays)


# ----------------------------------------------------------------------------- workers


def _record_to_dict(record: ChunkRecord) -> dict[str, Any]:
    return asdict(record)


def worker_main(conn: Connection, config_json: str, root: str) -> None:
    """Worker process: receive tasks, run episodes, report results, until ``None`` arrives.

    Messages to the parent: ``("ready", -1)`` once the environment is built (or
    ``("fatal", -1, traceback)`` if it cannot be, then the worker exits), ``("progress", index, n)``,
    ``("done", index, record, schema, env_description)``, ``("error", index, traceback)``.
    After an exception the environment is closed and rebuilt for the next task.
    """
    config = config_from_json(config_json)
    env: EnvLike | None = None
    try:
        try:  # build the environment up front: a broken env is a start-up failure
            factory = load_factory(config.env_factory)
            env = factory(config.mode, config.env_overrides)
        except Exception:
            conn.send(("fatal", -1, traceback.format_exc(limit=20)))
            return
        conn.send(("ready", -1))
        while True:
            message = conn.recv()
            if message is None:
                break
            task = EpisodeTask(**message)
            last = [0.0]

            def progress(n: int, task: EpisodeTask = task, last: list[float] = last) -> None:
                now = time.monotonic()
                if now - last[0] >= PROGRESS_PERIOD_S:
                    last[0] = now
                    conn.send(("progress", task.index, n))

            try:
                if env is None:
                    env = factory(config.mode, config.env_overrides)
                record, schema = run_episode(env, task, config, Path(root), progress)
                conn.send(("done", task.index, _record_to_dict(record), schema, describe_env(env)))
            except Exception:
                conn.send(("error", task.index, traceback.format_exc(limit=20)))
                if env is not None:
                    with contextlib.suppress(Exception):
                        env.close()
                env = None
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()


def config_from_json(text: str) -> CollectConfig:
    """Inverse of ``json.dumps(config.to_dict())``."""
    data = json.loads(text)
    return CollectConfig(**data)


class _PrefixCache:
    """:func:`prefix_end` and the total of the parent loop's manifest, recomputed only when the
    manifest object changes (it is immutable and replaced on every commit and failure) or,
    for :meth:`enough`, the set of running episodes does: the loop wakes on every progress
    report, and each computation walks every chunk."""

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


@dataclass(slots=True)
class _Worker:
    process: multiprocessing.process.BaseProcess
    conn: Connection
    task: EpisodeTask | None = None
    ready: bool = False
    """The worker has started up (imported its env factory) and takes tasks."""
    running: int = 0
    """Transitions of the running episode reported so far."""
    last_heard: float = 0.0
    """``time.monotonic()`` of the last message or task assignment."""
    fatal: str = ""
    """Traceback of a failed start-up, if any."""


def _start_worker(ctx: Any, config: CollectConfig) -> _Worker:
    parent, child = ctx.Pipe(duplex=True)
    process = ctx.Process(
        target=worker_main, args=(child, json.dumps(config.to_dict()), config.out), daemon=True
    )
    process.start()
    child.close()
    return _Worker(process=process, conn=parent)


LOCK_NAME = ".lock"
_LOCK_TRIES = 10


def _lock_file(root: Path) -> IO[str] | None:
    """``root/.lock`` opened and locked (``flock``, exclusive), or None if the file was
    unlinked or replaced before it was locked (try again); :class:`CollectError` if another
    collection holds it."""
    path = root / LOCK_NAME
    root.mkdir(parents=True, exist_ok=True)
    try:
        handle = open(path, "a")  # noqa: SIM115 (closed below or by _directory_lock)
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
def _directory_lock(root: Path) -> Iterator[None]:
    """Hold ``root/.lock`` for writing. The file is never unlinked while a dataset may use it
    (:func:`_remove_empty_dataset` removes it only with a folder it created, under the lock);
    a collector that locked the file just before that finds it unlinked and tries again, so
    two collectors never hold locks on two different files of one directory."""
    for _ in range(_LOCK_TRIES):
        handle = _lock_file(root)
        if handle is not None:
            break
    else:
        raise CollectError(f"{root / LOCK_NAME} keeps being replaced; is another collection removing it?")
    try:
        yield
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


def upgrade_identity(stored: Mapping[str, Any]) -> dict[str, Any]:
    """A stored collect identity in today's field names: session 11's ``steady_boxed=True``
    with ``steady_fraction=F`` draws the same tasks as ``boxed_fraction=F``."""
    data = dict(stored)
    if data.pop("steady_boxed", False):
        data["boxed_fraction"], data["steady_fraction"] = data.get("steady_fraction", 0.0), 0.0
    return data


def settings_conflict(config: CollectConfig, metadata: Mapping[str, Any]) -> str | None:
    """Why the dataset described by ``metadata`` cannot be resumed by ``config``, or None.

    A setting added after a dataset was created counts as its default there.
    """
    defaults = CollectConfig(out=config.out, transitions=1).identity()
    old = {**defaults, **upgrade_identity(metadata.get("collect", {}))}
    return settings_difference(f"{config.out} was collected", old, config.identity())


def settings_difference(what: str, old: Mapping[str, Any], new: Mapping[str, Any]) -> str | None:
    """``"<what> with other settings (keys): {old values} vs {new values}"``, or None if equal."""
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if not diff:
        return None
    return (
        f"{what} with other settings ({', '.join(diff)}): "
        f"{ {k: old.get(k) for k in diff} } vs { {k: new.get(k) for k in diff} }"
    )


STOPPING_KEY = "stopping"
STOPPING_RULE = "episode-prefix"
"""``metadata.json``'s ``"stopping": "episode-prefix"``: the dataset was made under the
episode-prefix rule (:func:`prefix_end`); written when a dataset is created (or adopted,
:func:`_open_dataset`). A dataset whose metadata lacks it was collected before the rule."""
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


def _pre_rule(metadata: Mapping[str, Any]) -> bool:
    """A dataset collected before the episode-prefix rule: metadata without the marker."""
    return bool(metadata) and not follows_prefix_rule(metadata)


def _surplus_bound(metadata: Mapping[str, Any], end: int) -> int:
    """Committed episodes at or past this index are surplus: max(``end``, recorded end)."""
    return max(end, recorded_end(metadata))


def _holds_as_is(metadata: Mapping[str, Any], manifest: Manifest, target: int) -> bool:
    """The dataset needs no episode and no write for ``target``: a pre-rule dataset holding
    ``target`` transitions (:func:`kept_as_collected`), or a marked one holding its episode
    prefix with nothing committed past ``max(K, recorded end)`` (an interrupted call may have
    left such episodes; they are dropped under the lock)."""
    if _pre_rule(metadata):
        return manifest.total >= target
    if not metadata:
        return False
    end = prefix_end(manifest, target)
    if end is None:
        return False
    bound = _surplus_bound(metadata, end)
    return all(c.episode < bound for c in manifest.chunks)


def kept_as_collected(root: Path, manifest: Manifest, target: int) -> bool:
    """The dataset at ``root`` (with manifest ``manifest``) was collected before the
    episode-prefix rule (session 15: its ``metadata.json`` exists but lacks
    ``"stopping": "episode-prefix"``) and holds ``target`` transitions (``manifest.total >=
    target``). :func:`collect` keeps such a dataset exactly as it is, hole below its end or not
    (e.g. episode 2484 without 2483): completing it would change the data under the models
    trained on it. Raises :class:`rlselect.dataset.MetadataError` if the metadata is unreadable.

    A dataset created under the rule carries the marker, so one whose collection was
    interrupted after its total passed the target, with an episode below K still running, is
    completed, not kept."""
    return _pre_rule(read_metadata(Path(root))) and manifest.total >= target


def _read_dataset(config: CollectConfig, root: Path) -> tuple[Manifest, dict[str, Any]]:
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


def _open_dataset(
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
                "steady_fraction + boxed_fraction > 0: steady if u < steady_fraction, boxed if "
                "u < steady_fraction + boxed_fraction",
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
    _remove_temp_files(root)
    write_manifest(root, manifest)
    return dict(metadata)


def _remove_temp_files(root: Path) -> None:
    """Delete temporary chunk files left by killed or terminated workers (none may be running)."""
    for stale in (root / CHUNK_DIR).glob(".*.tmp"):
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()


def prefix_end(manifest: Manifest, target: int, running: Iterable[int] = ()) -> int | None:
    """The dataset's episode count K for a target of ``target`` transitions, or None.

    K is the smallest index such that every episode below K is committed or given up, and
    the committed ones hold at least ``target`` transitions. Which episodes parallel workers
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

    :func:`collect` passes ``max(prefix_end, recorded end)``: an episode past it is surplus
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


def collect(config: CollectConfig, progress: bool = True) -> CollectResult:
    """Collect episodes 0, 1, ... until they hold ``config.transitions`` transitions.

    Resumes a dataset in ``config.out`` if there is one. The dataset ends at
    :func:`prefix_end`: the same command gives the same episodes whatever the timing of its
    workers, interrupted and resumed or not. A dataset that needs nothing (it holds its
    episode prefix and nothing past it, or it was collected before the prefix rule and holds
    the target, :func:`kept_as_collected`) is only checked against ``config`` (its identity,
    :meth:`CollectConfig.identity`) and returned: no worker starts, nothing is written.
    :func:`check_environment` runs first, so a wrong factory or override creates nothing.
    """
    root = Path(config.out)
    try:
        check_output_dir(root, "CollectConfig.out")
    except UsageError as exc:
        raise CollectError(str(exc)) from None
    check_environment(config)
    t0 = time.perf_counter()
    manifest, metadata = _read_dataset(config, root)
    if _holds_as_is(metadata, manifest, config.transitions):  # read-only: no lock, no write
        return _held(manifest, t0)
    existed = root.exists()
    with _directory_lock(root):
        fresh = not (root / METADATA_NAME).exists()
        try:
            return _collect_locked(config, root, progress, t0)
        except BaseException:
            if fresh:  # e.g. workers that cannot start: leave no empty dataset behind
                _remove_empty_dataset(root, remove_dir=not existed)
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


def _remove_empty_dataset(root: Path, remove_dir: bool) -> None:
    """Delete a dataset this call created if it holds no episode (committed or failed): its
    manifest, metadata and empty folders; the lock file (still held) stays, so that every
    collector locks the same file. Only with ``remove_dir`` (``root`` was made by this call)
    and nothing else left in it are the lock file and ``root`` removed too; a collector that
    locked that file meanwhile finds it unlinked and tries again (:func:`_directory_lock`)."""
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


def _note(text: str) -> None:
    """A diagnostic line for the user, on stderr with the progress bar (stdout holds only the
    command's JSON summary or its one-line error)."""
    tqdm.write(text, file=sys.stderr)


def _exit_reason(code: int | None) -> str:
    """A worker's exit code in words."""
    if code is None:
        return "no exit code"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _startup_failure(config: CollectConfig, fatal: str, code: int | None) -> str:
    """Why workers keep failing at start-up: the factory's exception, else how they died."""
    if fatal.strip():
        last = fatal.strip().splitlines()[-1]
        return f"workers keep failing at start-up: the env factory {config.env_factory!r} raised {last}"
    return (
        f"workers keep dying at start-up ({_exit_reason(code)}); can the env factory "
        f"{config.env_factory!r} build an env in a fresh process?"
    )


def _collect_locked(config: CollectConfig, root: Path, progress: bool, t0: float) -> CollectResult:
    manifest, metadata = _read_dataset(config, root)  # again, under the lock
    if _holds_as_is(metadata, manifest, config.transitions):
        return _held(manifest, t0)
    metadata = _open_dataset(config, root, manifest, metadata)
    writer = ManifestWriter(root)
    start_total = manifest.total
    earlier = manifest.episodes
    skip = set(earlier)  # failed episodes of earlier runs are tried again
    prefix = _PrefixCache(config.transitions)
    attempts: dict[int, int] = {}
    failures_in_a_row = 0
    seen_errors: set[str] = set()
    max_failures_in_a_row = max(10, 3 * config.workers * config.max_attempts)
    retry: deque[EpisodeTask] = deque()
    next_index = 0
    restarts = 0
    startup_s: float | None = None
    env_described = read_metadata(root).get("env") is not None

    def next_task() -> EpisodeTask:
        nonlocal next_index
        if retry:
            return retry.popleft()
        while next_index in skip:
            next_index += 1
        task = episode_task(config, next_index)
        next_index += 1
        return task

    ctx = multiprocessing.get_context("spawn")
    workers: list[_Worker] = []
    bar = tqdm(
        total=config.transitions,
        initial=min(start_total, config.transitions),
        disable=not progress,
        unit="tr",
        desc=f"collect {config.mode}",
    )

    def give_up_or_retry(task: EpisodeTask, reason: str) -> None:
        nonlocal manifest, failures_in_a_row
        failures_in_a_row += 1
        if failures_in_a_row > max_failures_in_a_row:
            raise CollectError(
                f"{failures_in_a_row} episodes failed in a row, giving up; last: {reason[-2000:]}"
            )
        attempts[task.index] = attempts.get(task.index, 0) + 1
        if attempts[task.index] >= config.max_attempts:
            failed = FailedEpisode(task.index, task.seed, attempts[task.index], reason[-2000:])
            manifest = replace(manifest, failed=(*manifest.failed, failed))
            writer.write(manifest)
            skip.add(task.index)
            _note(f"episode {task.index} (seed {task.seed}) failed {failed.attempts}x, skipped")
        else:
            retry.appendleft(task)

    def handle(worker: _Worker, message: tuple[Any, ...]) -> None:
        nonlocal manifest, env_described, failures_in_a_row, startup_s
        kind, index = message[0], message[1]
        worker.last_heard = time.monotonic()
        if kind == "ready":
            worker.ready = True
            if startup_s is None and all(w.ready for w in workers):
                startup_s = time.perf_counter() - t0
            return
        if kind == "fatal":
            worker.fatal = str(message[2])
            if worker.fatal not in seen_errors:
                seen_errors.add(worker.fatal)
                _note(f"worker {worker.process.pid} cannot build its environment:\n{worker.fatal}")
            return
        if worker.task is None or worker.task.index != index:
            return
        if kind == "progress":
            worker.running = int(message[2])
        elif kind == "done":
            record = ChunkRecord(**message[2])
            manifest = commit_chunk(manifest, record, message[3])
            writer.write(manifest)
            if not env_described and message[4] is not None:
                meta = read_metadata(root)
                meta["env"] = message[4]
                write_metadata(root, meta)
                env_described = True
            worker.task, worker.running = None, 0
            failures_in_a_row = 0
        elif kind == "error":
            task = worker.task
            worker.task, worker.running = None, 0
            text = str(message[2])
            last_line = text.strip().splitlines()[-1] if text.strip() else "?"
            if text not in seen_errors:  # the whole traceback once, then one line per repeat
                seen_errors.add(text)
                _note(f"episode {task.index} (seed {task.seed}) raised:\n{text}")
            else:
                _note(f"episode {task.index} (seed {task.seed}) raised {last_line}")
            give_up_or_retry(task, text)

    def drain(worker: _Worker) -> bool:
        """Handle every pending message; False if the pipe is closed."""
        try:
            while worker.conn.poll():
                handle(worker, worker.conn.recv())
        except (EOFError, OSError):
            return False
        return True

    try:
        if prefix.end(manifest) is None:  # else only surplus of an interrupted call to drop
            workers = [_start_worker(ctx, config) for _ in range(config.workers)]
        while prefix.end(manifest) is None:
            for worker in workers:
                if not (worker.ready and worker.task is None and worker.process.is_alive()):
                    continue
                if not retry:  # no new episode once the prefix is sure with the running ones
                    running = frozenset(w.task.index for w in workers if w.task is not None)
                    if prefix.enough(manifest, running) is not None:
                        continue
                worker.task = next_task()
                worker.last_heard = time.monotonic()
                with contextlib.suppress(BrokenPipeError, OSError):  # found dead below
                    worker.conn.send(asdict(worker.task))
            waitables: list[Any] = [w.conn for w in workers]
            waitables += [w.process.sentinel for w in workers]
            multiprocessing.connection.wait(waitables, timeout=0.5)
            for i, worker in enumerate(workers):
                alive = drain(worker) and worker.process.is_alive()
                stalled = (
                    alive
                    and worker.task is not None
                    and time.monotonic() - worker.last_heard > config.stall_timeout_s
                )
                if stalled:
                    _note(f"worker {worker.process.pid} silent for {config.stall_timeout_s} s: killed")
                    worker.process.kill()
                    alive = False
                if alive:
                    continue
                worker.process.join(timeout=1.0)
                if worker.process.is_alive():  # pipe broken but still running: end it
                    worker.process.kill()
                    worker.process.join(timeout=5.0)
                drain(worker)
                code = worker.process.exitcode
                if not worker.ready:
                    failures_in_a_row += 1
                    if failures_in_a_row > max_failures_in_a_row:
                        raise CollectError(_startup_failure(config, worker.fatal, code))
                if worker.task is not None:
                    task = worker.task
                    _note(
                        f"worker {worker.process.pid} died ({_exit_reason(code)}) in episode "
                        f"{task.index} (seed {task.seed}); redoing it"
                    )
                    give_up_or_retry(task, f"worker died ({_exit_reason(code)})")
                worker.conn.close()
                workers[i] = _start_worker(ctx, config)
                restarts += 1
            total = prefix.total(manifest)
            bar.n = min(total + sum(w.running for w in workers if w.task is not None), config.transitions)
            elapsed = time.perf_counter() - t0
            bar.set_postfix(
                tr_s=f"{(total - start_total) / max(elapsed, 1e-9):.1f}",
                eps=len(manifest.chunks),
                restarts=restarts,
                refresh=False,
            )
            bar.refresh()
    finally:
        bar.close()
        _stop_workers(workers)  # busy ones are terminated, possibly while writing a chunk
        _remove_temp_files(root)
    end = prefix.end(manifest)
    assert end is not None  # the loop ends only there
    bound = _surplus_bound(metadata, end)
    before = len(manifest.chunks)
    manifest = drop_surplus(root, manifest, bound)
    meta = read_metadata(root)  # the env description may have been added meanwhile
    if meta.get(EPISODE_END_KEY) != bound:
        write_metadata(root, {**meta, EPISODE_END_KEY: bound})
    return CollectResult(
        transitions=manifest.total,
        episodes=len(manifest.chunks),
        new_transitions=sum(c.count for c in manifest.chunks if c.episode not in earlier),
        failed=len(manifest.failed),
        worker_restarts=restarts,
        wall_s=time.perf_counter() - t0,
        startup_s=startup_s or 0.0,
        dropped=before - len(manifest.chunks),
    )


def _stop_workers(workers: Sequence[_Worker]) -> None:
    """Ask idle workers to exit, terminate busy ones (their episodes are not needed)."""
    for worker in workers:
        if worker.process.is_alive():
            if worker.task is None:
                with contextlib.suppress(BrokenPipeError, OSError):
                    worker.conn.send(None)
            else:
                worker.process.terminate()
    for worker in workers:
        worker.process.join(timeout=10.0)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join(timeout=5.0)
        worker.conn.close()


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
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--mode", default="options", choices=[*COLLECT_MODES, *MODE_ALIASES])
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--min-vehicles", type=int, default=0)
    parser.add_argument("--max-vehicles", type=int, default=70)
    parser.add_argument("--persistence", type=float, default=0.8, help="high-level: P(keep previous action)")
    parser.add_argument("--steady-fraction", type=float, default=0.0,
                        help="P(open steady-traffic scene) per episode (default 0: none)")  # fmt: skip
    parser.add_argument("--boxed-fraction", type=float, default=0.0,
                        help="P(steady scene in the boxed layout) per episode (default 0: none)")  # fmt: skip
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
                        help="kill a busy worker silent for this many seconds (default 300)")  # fmt: skip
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
    """Run ``collect`` from parsed arguments; prints a JSON summary."""
    try:
        config = config_from_args(args)
        check_output_dir(config.out)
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
        greedy_fraction=args.greedy_fraction,
        branch_actions=args.branch_actions,
        rollout_horizon=args.rollout_horizon,
        max_episode_transitions=args.max_episode_transitions,
        max_attempts=args.max_attempts,
        stall_timeout_s=args.stall_timeout,
        env_factory=args.env_factory,
        env_overrides=dict(args.env),
    )


__all__ = [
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
    "add_arguments",
    "branch_choices",
    "branching_env",
    "check_environment",
    "collect",
    "config_from_args",
    "drop_surplus",
    "episode_task",
    "follows_prefix_rule",
    "kept_as_collected",
    "make_policy",
    "make_sumo_env",
    "prefix_end",
    "recorded_end",
    "rollout_returns",
    "run",
    "run_episode",
    "worker_main",
]
