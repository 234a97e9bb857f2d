"""Parsing and checking of an experiment config: :func:`load_config` / :func:`config_from_dict`
make an :class:`rlselect.pipeline_settings.ExperimentConfig`, refusing (``ValueError`` naming the
key) anything a stage would refuse later.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from types import UnionType
from typing import Any, Union, get_args, get_origin, get_type_hints

from rlselect.agent_kinds import AGENT_KINDS
from rlselect.eval_checks import is_finite_number, is_int
from rlselect.pipeline_jobs import (
    TrainJob,
    collect_config,
    collect_env_config,
    eval_plan,
    gap_dim_of,
    noise_plan,
    noisy_collect_config,
    train_config,
)
from rlselect.pipeline_settings import (
    DATASET_MODES,
    CollectStage,
    EvalStage,
    ExperimentConfig,
    NoiseStage,
    TrainStage,
    noise_agents,
)

REQUIRED_SECTIONS: tuple[str, ...] = ("collect", "train", "evaluate")
"""Sections a config must have: ``{}`` would otherwise start the paper-scale defaults (hours)."""
OPTIONAL_SECTIONS: tuple[str, ...] = ("noise",)
"""Sections a config may have (absent or null: that stage does not run)."""


def _fits(hint: Any, value: Any) -> bool:
    """Whether a JSON value fits a stage field's annotation (int: not bool; float: finite, an int too)."""
    origin = get_origin(hint)
    if origin is Union or origin is UnionType:
        return any(_fits(h, value) for h in get_args(hint))
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return is_int(value)
    if hint is float:
        return is_finite_number(value)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        (item, *_rest) = get_args(hint)
        return isinstance(value, list | tuple) and all(_fits(item, v) for v in value)
    if origin is Mapping or origin is dict:
        return isinstance(value, Mapping) and all(isinstance(k, str) for k in value)
    raise TypeError(f"config check: no rule for the annotation {hint!r}")  # a new field type


def _describe(hint: Any) -> str:
    origin = get_origin(hint)
    if origin is Union or origin is UnionType:
        return " or ".join(_describe(h) for h in get_args(hint))
    if origin is tuple:
        return f"a list of {_describe(get_args(hint)[0]).removeprefix('an ').removeprefix('a ')}s"
    if origin is Mapping or origin is dict:
        return "an object"
    names = {type(None): "null", bool: "true or false", int: "an integer", float: "a finite number"}
    return names.get(hint, "a string" if hint is str else str(hint))


def _shown(value: Any) -> str:
    """``repr(value)``, an integer of more than 20 digits by its length (10**400 is valid JSON)."""
    if is_int(value) and abs(value) >= 10**20:
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


def _build(cls: Any, data: Any, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected an object of settings, got {data!r}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known: {sorted(known)}")
    hints = get_type_hints(cls)
    values = dict(data)
    for name, value in values.items():
        if cls is ExperimentConfig and name in REQUIRED_SECTIONS + OPTIONAL_SECTIONS:
            continue  # a stage, built (and checked) by config_from_dict
        if not _fits(hints[name], value):
            key = name if cls is ExperimentConfig else f"{where}.{name}"
            raise ValueError(f"{key}: expected {_describe(hints[name])}, got {_shown(value)}")
        if isinstance(value, list):
            values[name] = tuple(value)
    return cls(**values)


def _check_name(name: str) -> None:
    if not name or name in (".", "..") or Path(name).name != name or "\\" in name or "\0" in name:
        raise ValueError(f"name: {name!r} is not a plain directory name (the default output is runs/<name>)")


def _in_unit(value: float) -> bool:
    return 0.0 <= value <= 1.0


def _collect_keys(cfg: ExperimentConfig, mode: str) -> dict[str, str]:
    """The config key of each :class:`rlselect.collect.CollectConfig` field of the ``mode``
    dataset (for ``rlselect.usage.describe_invalid``): ``collect.<field>``, ``collect.env`` for
    the overrides, ``collect.options_transitions`` for the options dataset's target when set."""
    keys = {f.name: f"collect.{f.name}" for f in fields(CollectStage)}
    keys.update(env_overrides="collect.env", workers="workers")
    if mode == "options" and cfg.collect.options_transitions is not None:
        keys["transitions"] = "collect.options_transitions"
    return keys


def _check_collect(cfg: ExperimentConfig) -> None:
    """``ValueError`` for collection settings the datasets' own :class:`rlselect.collect.
    CollectConfig` checks refuse (worded with the config's keys, ``collect.<field>``) or an
    environment ``collect.env`` cannot build."""
    from rlselect.collect import CollectConfigError, CollectError
    from rlselect.usage import describe_invalid

    for mode in DATASET_MODES:  # options first: a setting both share is named by its check
        try:
            collect_config(cfg, Path("OUT"), mode)
        except CollectConfigError as exc:
            keys = _collect_keys(cfg, mode)
            raise ValueError(describe_invalid("CollectConfig", exc.requirement, exc.values, keys)) from exc
        except CollectError as exc:
            raise ValueError(f"collect ({mode} dataset): {exc}") from exc
        try:
            collect_env_config(cfg, mode)
        except (ValueError, CollectError) as exc:  # HighwayConfigError, CollectError (apply_overrides)
            raise ValueError(f"collect.env: {exc}") from exc
        except (TypeError, AttributeError) as exc:  # a value sim.config does not type-check ({"traffic": 1})
            raise ValueError(f"collect.env: {dict(cfg.collect.env)} cannot be applied: {exc}") from exc


def _check_train(cfg: ExperimentConfig) -> None:
    s = cfg.train
    for key, value in (("models", s.models), ("steps", s.steps), ("checkpoint_every", s.checkpoint_every)):
        if value < 1:
            raise ValueError(f"train.{key} must be >= 1, got {value!r}")
    for key, tau in (("tau", s.tau), ("highlevel_tau", s.highlevel_tau)):
        if tau is not None and not _in_unit(tau):
            raise ValueError(f"train.{key} must be in [0, 1], got {tau!r}")
    for mode in DATASET_MODES:  # the TrainConfig / NetworkConfig checks of every model
        job = TrainJob(mode, s.seed, "", "", s)
        offset = s.options_value_offset
        constant = float(offset) if mode == "options" and not isinstance(offset, str) else 0.0
        try:
            train_config(job, gap_dim_of(cfg, mode), constant)
        except ValueError as exc:
            raise ValueError(f"train ({mode} agent): {exc}") from exc


def eval_label(name: str) -> str:
    """The config key of :class:`rlselect.evaluate.EvalPlan` field ``name`` (for messages)."""
    return "evaluate." + {"env_overrides": "env"}.get(name, name)


def config_from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Parse and check a config mapping: ``ValueError`` naming the key for an unknown key, a
    missing section (:data:`REQUIRED_SECTIONS`; ``noise`` is optional), a value of the wrong type (the stage
    dataclasses' annotations) or range, ``collect.env`` / ``evaluate.env`` overrides that
    ``sim.HighwayConfig`` rejects, unknown critical scenarios, and anything the stages'
    ``CollectConfig`` / ``TrainConfig`` would refuse, and noise settings the noise runs cannot use
    (:func:`_check_noise`), before any stage runs."""
    if not isinstance(data, Mapping):
        raise ValueError(f"expected a JSON object with the sections {list(REQUIRED_SECTIONS)}")
    values = dict(data)
    values.pop("comment", None)
    values.pop("_doc", None)
    known = {f.name for f in fields(ExperimentConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"config: unknown keys {unknown}; known: {sorted(known)}")
    parts: dict[str, Any] = {}
    for key, cls in (("collect", CollectStage), ("train", TrainStage), ("evaluate", EvalStage)):
        if key in values:
            parts[key] = _build(cls, values.pop(key), key)
    noise = values.pop("noise", None)
    if noise is not None:
        parts["noise"] = _build(NoiseStage, noise, "noise")
    missing = [k for k in REQUIRED_SECTIONS if k not in parts]
    if missing:
        raise ValueError(
            f"config: missing sections {missing}; a config needs {list(REQUIRED_SECTIONS)} (each may be "
            "{} for the paper-scale defaults; rlselect/configs/demo.json is a small example)"
        )
    cfg: ExperimentConfig = _build(ExperimentConfig, {**values, **parts}, "config")
    _check_name(cfg.name)
    unknown = [a for a in cfg.evaluate.agents if a not in AGENT_KINDS]
    if unknown or not cfg.evaluate.agents:
        what = f"unknown agents {unknown}" if unknown else "no agent"
        raise ValueError(f"evaluate.agents: {what}; known: {list(AGENT_KINDS)}")
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers!r}")
    _check_collect(cfg)
    env_gamma = float(collect_env_config(cfg, "options").gamma)
    if env_gamma != cfg.train.gamma:
        raise ValueError(
            f"train.gamma = {cfg.train.gamma} but the options are collected with collect.env.gamma = "
            f"{env_gamma}: the environment discounts the rewards inside an option with it, set both"
        )
    _check_options_training(cfg)
    _check_train(cfg)
    from rlselect.eval_checks import check_plan

    _check_tactical(cfg.evaluate)
    check_plan(eval_plan(cfg, {}), label=eval_label, checkpoints=False)  # PlanError: a ValueError
    _check_noise(cfg)
    return cfg


def _check_tactical(e: EvalStage) -> None:
    """``ValueError`` naming the ``evaluate.tactical_*`` setting out of range."""
    for key, value in (
        ("tactical_train", e.tactical_train),
        ("tactical_held_out", e.tactical_held_out),
        ("tactical_seed", e.tactical_seed),
    ):
        if value < 0:
            raise ValueError(f"evaluate.{key} must be >= 0, got {value!r}")
    if not _in_unit(e.tactical_control_fraction):
        raise ValueError(
            f"evaluate.tactical_control_fraction must be in [0, 1], got {e.tactical_control_fraction!r}"
        )


def noise_label(name: str) -> str:
    """The config key of :class:`rlselect.evaluate.EvalPlan` field ``name`` in a noise run's plan:
    ``noise.<name>`` for the settings the noise section sets, else :func:`eval_label`."""
    return f"noise.{name}" if name in ("scenarios_per_n", "tactical_held_out") else eval_label(name)


def _check_noise(cfg: ExperimentConfig) -> None:
    """``ValueError`` naming the ``noise.<key>`` that the noise runs, the noisy dataset or its
    models cannot use (unknown or repeated levels or agents, agents ``evaluate`` leaves out,
    counts out of range, a noisy dataset ``CollectConfig`` refuses)."""
    noise = cfg.noise
    if noise is None:
        return
    from rlselect.collect import CollectConfigError, CollectError
    from rlselect.eval_checks import check_plan
    from rlselect.eval_noise import NOISE_LEVELS
    from rlselect.usage import describe_invalid

    known = list(NOISE_LEVELS)
    unknown = [level for level in noise.levels if level not in NOISE_LEVELS]
    if unknown or not noise.levels:
        raise ValueError(
            f"noise.levels: {f'unknown levels {unknown}' if unknown else 'no level'}; known: {known}"
        )
    if len(set(noise.levels)) < len(noise.levels):
        raise ValueError(f"noise.levels: a level given more than once in {list(noise.levels)}")
    if noise.train_level is not None and noise.train_level not in NOISE_LEVELS:
        raise ValueError(f"noise.train_level: unknown level {noise.train_level!r}; known: {known} or null")
    agents = noise_agents(cfg)
    outside = [a for a in agents if a not in cfg.evaluate.agents]
    if outside or not agents:
        what = f"{outside} not among evaluate.agents {list(cfg.evaluate.agents)}" if outside else "no agent"
        raise ValueError(f"noise.agents: {what} (the noise runs reuse the evaluated agents' models)")
    if len(set(agents)) < len(agents):
        raise ValueError(f"noise.agents: an agent given more than once in {list(agents)}")
    if noise.models < 1:
        raise ValueError(f"noise.models must be >= 1, got {noise.models!r}")
    if noise.models > cfg.train.models:
        raise ValueError(
            f"noise.models must be <= train.models ({cfg.train.models}): the noise runs evaluate the first "
            f"models of each learned agent, got {noise.models!r}"
        )
    if noise.scenarios_per_n < 1:
        raise ValueError(f"noise.scenarios_per_n must be >= 1, got {noise.scenarios_per_n!r}")
    if noise.tactical_held_out < 0:
        raise ValueError(f"noise.tactical_held_out must be >= 0, got {noise.tactical_held_out!r}")
    if noise.transitions is not None and noise.transitions < 1:
        raise ValueError(f"noise.transitions must be >= 1, got {noise.transitions!r}")
    check_plan(noise_plan(cfg, agents, {}, {}), label=noise_label, checkpoints=False)
    if noise.train_level is None:
        return
    try:
        noisy_collect_config(cfg, Path("OUT"))
    except CollectConfigError as exc:
        keys = _collect_keys(cfg, "options")
        if noise.transitions is not None:
            keys["transitions"] = "noise.transitions"
        raise ValueError(describe_invalid("CollectConfig", exc.requirement, exc.values, keys)) from exc
    except CollectError as exc:
        raise ValueError(f"noise (the noisy options dataset): {exc}") from exc


def _check_options_training(cfg: ExperimentConfig) -> None:
    """``ValueError`` for an options target policy or value offset the run cannot use."""
    from rlselect.targets import TARGET_POLICIES

    s = cfg.train
    if s.options_target_policy not in TARGET_POLICIES:
        raise ValueError(
            f"train.options_target_policy: expected one of {TARGET_POLICIES}, got {s.options_target_policy!r}"
        )
    if s.options_target_policy == "greedy":
        for stage, env in (("collect", cfg.collect.env), ("evaluate", cfg.evaluate.env)):
            if env.get("gap_speed_feature") is not True:
                raise ValueError(
                    "train.options_target_policy = 'greedy' reads greedy's gap from the planned-speed "
                    f"feature: set {stage}.env.gap_speed_feature = true"
                )
    if s.options_paper_gap_features and (
        s.options_target_policy == "greedy" or cfg.evaluate.env.get("gap_speed_feature") is True
    ):
        raise ValueError(
            "train.options_paper_gap_features drops the planned-speed feature: it needs "
            "train.options_target_policy = 'max' and no evaluate.env.gap_speed_feature"
        )
    offset = s.options_value_offset
    if isinstance(offset, str):
        if offset != "auto":
            raise ValueError(f"train.options_value_offset: expected a number or 'auto', got {offset!r}")
    elif not is_finite_number(offset):
        raise ValueError(f"train.options_value_offset: expected a finite number or 'auto', got {offset!r}")


def load_config(path: str | Path) -> ExperimentConfig:
    """An :class:`ExperimentConfig` from a JSON file (``_doc`` / ``comment`` keys are ignored)."""
    return config_from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
