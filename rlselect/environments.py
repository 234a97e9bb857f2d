"""The environments collection runs: env factories, config overrides, the SUMO highway adapter.

It imports ``sim`` only inside :func:`make_sumo_env`, :func:`sumo_env_config` and
:meth:`ScenarioResetEnv.reset`, so importing it starts no simulator. :func:`check_environment`
is what the driver checks before it creates a dataset or starts a simulator.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import fields, is_dataclass, replace
from typing import Any, Protocol, SupportsFloat

from rlselect.collect_config import CollectConfig, CollectError


class EnvLike(Protocol):
    """What collection needs of an environment (a gymnasium env satisfies it)."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]: ...

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]: ...

    def close(self) -> None: ...


EnvFactory = Callable[[str, Mapping[str, Any]], EnvLike]
"""``factory(mode, env_overrides) -> env``; ``mode`` is "options" or "highlevel"."""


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
    """What the driver can check before it creates a dataset or starts a simulator, without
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
    ``sim.scenarios.steady_traffic(s, boxed=..., episode_duration=T)``, and
    ``options={"scene": "tactical", "tactical": name}`` the tactical scene of that name, refused
    (:class:`sim.tactical_split.HeldOutSceneError`) when it belongs to the held-out part.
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
        if scene is not None and scene not in ("steady", "boxed", "tactical"):
            raise CollectError(f"reset option scene must be 'steady', 'boxed' or 'tactical', got {scene!r}")
        if scene == "tactical":
            options = {"scenario": tactical_scenario(options.get("tactical"))}
        elif scene is not None and seed is not None:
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


def tactical_scenario(name: Any) -> Any:
    """The ``sim.scenarios.Scenario`` of the tactical scene ``name``, after the held-out guard.

    Raises:
        CollectError: when ``name`` is not a tactical scene name.
        sim.tactical_split.HeldOutSceneError: when the scene belongs to the held-out part.
    """
    from sim.tactical import generate, parse_name
    from sim.tactical_patterns import TacticalParamsError
    from sim.tactical_split import assert_not_held_out

    try:
        parsed = parse_name(name) if isinstance(name, str) else None
    except TacticalParamsError as exc:
        raise CollectError(f"reset option tactical: {exc}") from exc
    if parsed is None:
        raise CollectError(f"reset option tactical must name a tactical scene, got {name!r}")
    scenario = generate(*parsed)
    assert_not_held_out([scenario])
    return scenario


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
