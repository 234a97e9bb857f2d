"""What a collection is: its config, its errors, its episode tasks, and resume compatibility.

One episode is one unit of work, identified by its index in the run and the seed derived from
``(run seed, index)`` (:func:`episode_task`); the seed fixes the scene (number of surrounding
vehicles, drawn uniformly from ``[min_vehicles, max_vehicles]``, and their placement) and the
behaviour policy's random choices, so an episode's content depends on its index alone.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from rlselect.usage import InvalidSettingError

COLLECT_MODES: tuple[str, ...] = ("options", "highlevel")
MODE_ALIASES: Mapping[str, str] = MappingProxyType({"high_level": "highlevel", "high-level": "highlevel"})
DEFAULT_ENV_FACTORY = "rlselect.collect:make_sumo_env"
"""The SUMO highway (stored in every dataset's identity under this name)."""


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


@dataclass(frozen=True, slots=True)
class CollectConfig:
    """A collection run."""

    out: str
    """Dataset directory (on a cluster: a path every node sees, the simulators write chunks)."""
    transitions: int
    """Stop once at least this many transitions are committed."""
    workers: int = 2
    """Simulators that run at once, one Ray actor each; 0 runs the episodes in this process
    without Ray (tests, debugging)."""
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
    ``docs/learner.md``)."""
    boxed_fraction: float = 0.0
    """Probability of a steady scene in the "boxed" layout: the ego in an outer lane, the lane
    beside it blocked (:func:`sim.scenarios.steady_traffic` with ``boxed=True``);
    ``steady_fraction + boxed_fraction <= 1``."""
    steady_episode_duration: float | None = None
    """Time limit of the steady and boxed scenes [s] (``None``: the environment's
    ``episode_duration``, as for random traffic)."""
    tactical_fraction: float = 0.0
    """Probability of a scene of the tactical family's *training* part
    (:func:`sim.tactical_split.sample`, drawn from the episode seed; run with the pattern's own
    time limit); the held-out part never enters a dataset (:func:`episode_task` and the env
    adapter both call :func:`sim.tactical_split.assert_not_held_out`);
    ``steady_fraction + boxed_fraction + tactical_fraction <= 1``."""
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
    whose reward is that discounted return (:func:`rlselect.episodes.rollout_returns`; the
    behaviour policy's own transitions are not stored; a decision with fewer than two
    proposals, or whose rollouts reach the episode's end, is skipped). 0: off [s]. An
    extension (``docs/learner.md``); options mode only, not with ``branch_actions``."""
    max_episode_transitions: int | None = None
    """Cut an episode after this many decisions (its last transition is marked truncated)."""
    max_attempts: int = 3
    """Tries per episode (crashes and exceptions) before it is recorded as failed."""
    stall_timeout_s: float = 300.0
    """A busy simulator silent for this long (no decision finished) is killed and its episode
    redone, e.g. a hung SUMO [s] (with workers only)."""
    env_factory: str = DEFAULT_ENV_FACTORY
    """``"module:function"`` building the environment (``rlselect.environments.EnvFactory``)."""
    env_overrides: Mapping[str, Any] = field(default_factory=dict)
    """Environment config values by (dotted) field name, e.g. ``{"episode_duration": 30}``."""
    address: str | None = None
    """Ray cluster to run the simulators on (``host:port``); None: ``RAY_ADDRESS``, else an
    embedded local Ray with ``workers`` CPUs (``rlselect.execution``)."""

    def __post_init__(self) -> None:
        mode = MODE_ALIASES.get(self.mode, self.mode)
        object.__setattr__(self, "mode", mode)
        rh, ba, gf = self.rollout_horizon, self.branch_actions, self.greedy_fraction
        # (ok, requirement with a {field} per setting involved, the settings involved)
        checks: tuple[tuple[bool, str, tuple[str, ...]], ...] = (
            (self.transitions > 0, "{transitions} must be >= 1", ("transitions",)),
            (self.workers >= 0, "{workers} must be >= 0", ("workers",)),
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
                0.0 <= self.tactical_fraction <= 1.0,
                "{tactical_fraction} must be in [0, 1]",
                ("tactical_fraction",),
            ),
            (
                self.tactical_fraction <= 1.0 - self.steady_fraction - self.boxed_fraction + 1e-12,
                "{steady_fraction} + {boxed_fraction} + {tactical_fraction} must be <= 1",
                ("steady_fraction", "boxed_fraction", "tactical_fraction"),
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
            (
                self.address is None or (isinstance(self.address, str) and bool(self.address.strip())),
                "{address} must be a non-empty string",
                ("address",),
            ),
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
        for key in ("out", "transitions", "workers", "max_attempts", "stall_timeout_s", "address"):
            data.pop(key)
        return data


def config_from_json(text: str) -> CollectConfig:
    """Inverse of ``json.dumps(config.to_dict())``."""
    data = json.loads(text)
    return CollectConfig(**data)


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
    (:func:`sim.scenarios.steady_traffic` of ``seed``, ``n_vehicles`` unused), or "tactical"
    (the training-part scene named :attr:`tactical`)."""
    episode_duration: float | None = None
    """The scene's own time limit [s] (``None``: the environment's)."""
    tactical: str | None = None
    """Name of the tactical scene (``scene == "tactical"`` only; :func:`sim.tactical.parse_name`)."""


def episode_task(config: CollectConfig, index: int) -> EpisodeTask:
    """The task of episode ``index``: its seed from ``(config.seed, index)``, then its scene."""
    state = np.random.SeedSequence([config.seed, index]).generate_state(1, np.uint32)
    seed = int(state[0]) & 0x7FFFFFFF  # < 2**31: a valid SUMO seed
    rng = np.random.default_rng(seed)
    n_vehicles = int(rng.integers(config.min_vehicles, config.max_vehicles + 1))
    # Drawn after n_vehicles, and only when enabled: datasets without steady scenes keep their tasks.
    scene = "random"
    steady, boxed, tactical = config.steady_fraction, config.boxed_fraction, config.tactical_fraction
    if steady + boxed + tactical > 0.0:
        u = float(rng.random())
        if u < steady:
            scene = "steady"
        elif u < steady + boxed:
            scene = "boxed"
        elif u < steady + boxed + tactical:
            scene = "tactical"
    if scene == "tactical":
        return tactical_task(index, seed, n_vehicles)
    duration = None if scene == "random" else config.steady_episode_duration
    return EpisodeTask(index=index, seed=seed, n_vehicles=n_vehicles, scene=scene, episode_duration=duration)


def tactical_task(index: int, seed: int, n_vehicles: int) -> EpisodeTask:
    """The task of a tactical episode: one scene of the family's training part drawn from
    ``seed`` (:func:`sim.tactical_split.sample`), checked against the held-out part.

    Raises:
        sim.tactical_split.HeldOutSceneError: if the scene is held out (never, by the sampler).
    """
    from sim.tactical_split import assert_not_held_out, sample

    (scene,) = sample("train", 1, seed)
    assert_not_held_out([scene])
    return EpisodeTask(
        index=index,
        seed=seed,
        n_vehicles=n_vehicles,
        scene="tactical",
        episode_duration=scene.scenario.episode_duration,
        tactical=scene.name,
    )


def reset_options(task: EpisodeTask) -> dict[str, Any]:
    """``env.reset`` options of an episode: the number of surrounding vehicles, or the
    steady-traffic scene (with its time limit, when it has its own)."""
    if task.scene == "random":
        return {"n_vehicles": task.n_vehicles}
    if task.scene == "tactical":
        return {"scene": "tactical", "tactical": task.tactical}
    options: dict[str, Any] = {"scene": task.scene}
    if task.episode_duration is not None:
        options["episode_duration"] = task.episode_duration
    return options


def upgrade_identity(stored: Mapping[str, Any]) -> dict[str, Any]:
    """A stored collect identity in today's field names: an identity with ``steady_boxed=True``
    and ``steady_fraction=F`` (the first boxed datasets) draws the same tasks as
    ``boxed_fraction=F``."""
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
