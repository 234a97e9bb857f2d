"""The whole experiment in one command: collect, train, evaluate, plot, report.

``python -m rlselect demo --out runs/demo`` (= ``make demo``) runs the small configuration
``rlselect/configs/demo.json`` (a few thousand transitions per dataset, two models per
learned agent, a reduced suite with both critical scenarios; minutes on 2 cores).
``python -m rlselect reproduce --config rlselect/configs/paper.json`` runs the paper-scale
experiment (5e5 transitions per dataset, 10 models x 75K steps per learned agent, the full
80 + 2 scenario suite); ``rlselect/configs/paper-huber-500k.json`` is the headline run of
docs/results.md and ``rlselect/configs/rollout-labels.json`` its extension.

Every stage resumes: collection continues its dataset, a model whose ``result.json``
reports the full step count is not retrained (an interrupted one, or one trained to fewer
steps than ``train.steps``, continues from its last checkpoint), evaluation skips stored
units. Layout of ``OUT``::

    OUT/config.json                      the configuration used
    OUT/data/{options,highlevel}/        the two datasets (rlselect.dataset format)
    OUT/train/{options,highlevel}/seed_<k>/   trainer runs, checkpoints/last.pt
    OUT/eval/                            units/, episodes.csv, speed_by_n.csv, critical.csv,
                                         summary.json, speed_vs_density.png, critical.png
    OUT/report.md                        the report (tables, figures, run facts)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import UnionType
from typing import Any, Union, get_args, get_origin, get_type_hints

from rlselect.agent_kinds import AGENT_KINDS, AGENT_LABELS
from rlselect.eval_checks import is_finite_number, is_int

LEARNED: tuple[str, ...] = ("highlevel", "options")
"""The learned agents; also the dataset / network modes (rlselect.network.MODES)."""
CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass(frozen=True, slots=True)
class CollectStage:
    """Data collection (paper, "Training data details"), the same for both datasets."""

    transitions: int = 500_000
    """Target transitions per dataset (the paper: ~5e5)."""
    options_transitions: int | None = None
    """Target of the options dataset alone (None: ``transitions``); rollout labels cost
    ``rollout_horizon`` seconds of simulation each, so such a dataset is smaller."""
    min_vehicles: int = 0
    max_vehicles: int = 70
    """Surrounding vehicles per episode, uniform in [min, max] (the paper: 0 to 70)."""
    persistence: float = 0.8
    """High-level policy: probability of repeating the previous action."""
    seed: int = 1
    """Run seed of the options dataset; the high-level dataset uses seed + 1."""
    branch_actions: int = 0
    """Options dataset: other proposals tried per decision from a snapshot (0: the paper's
    data; ``rlselect.collect.CollectConfig.branch_actions``). The high-level data is never
    branched."""
    greedy_fraction: float = 0.0
    """Options dataset: probability that a decision takes the greedy agent's gap (0: the paper's
    random policy; ``rlselect.collect.CollectConfig.greedy_fraction``). The high-level data
    keeps its own policy."""
    rollout_horizon: float = 0.0
    """Options dataset: label every proposal with its return over this many seconds of "the
    gap, then greedy" (0: off, the paper's data; ``rlselect.collect.CollectConfig.
    rollout_horizon``) [s]. The high-level data keeps its transitions."""
    steady_fraction: float = 0.0
    """Both datasets: probability of a steady-traffic scene per episode (0: the paper's random
    traffic; ``rlselect.collect.CollectConfig.steady_fraction``)."""
    boxed_fraction: float = 0.0
    """Both datasets: probability of a steady scene in the "boxed" layout per episode
    (``rlselect.collect.CollectConfig.boxed_fraction``)."""
    steady_episode_duration: float | None = None
    """Time limit of the steady and boxed scenes [s] (``None``: ``env.episode_duration``;
    ``rlselect.collect.CollectConfig.steady_episode_duration``)."""
    env: Mapping[str, Any] = field(default_factory=dict)
    """sim.HighwayConfig overrides during collection (dotted keys)."""

    def target(self, mode: str) -> int:
        """Target transitions of the ``mode`` dataset."""
        if mode == "options" and self.options_transitions is not None:
            return self.options_transitions
        return self.transitions


@dataclass(frozen=True, slots=True)
class TrainStage:
    """Training of every learned agent; defaults are Table I's final values."""

    models: int = 10
    """Models per learned agent, trained with seeds seed, seed + 1, ..."""
    steps: int = 75_000
    batch_size: int = 64
    gamma: float = 0.99
    lr: float = 1e-4
    tau: float = 1e-4
    highlevel_tau: float | None = None
    """tau of the high-level agent (None: ``tau``); validation (docs/results.md) chose 1e-3 / 1e-4."""
    loss: str = "mse"
    """"mse" or "huber" (``rlselect.trainer.LOSSES``); the paper names none."""
    huber_delta: float = 1.0
    phi_hidden: int = 20
    phi_out: int = 80
    rho_hidden: int = 80
    rho_out: int = 20
    fc: int = 100
    """FC1 / FC2 width of the Q-head."""
    seed: int = 0
    checkpoint_every: int = 5_000
    options_target_policy: str = "max"
    """Bootstrap of the options agent: "max" (the paper) or "greedy" (evaluate the greedy agent,
    an extension that needs ``gap_speed_feature`` in ``collect.env`` and ``evaluate.env``;
    ``rlselect.targets``). The high-level agent always uses "max"."""
    options_value_offset: float | str = 0.0
    """Constant added to the options agent's q, or "auto": its data's mean reward per interval
    over 1 - gamma (``rlselect.trainer.data_value_offset``); 0: the paper."""
    options_paper_gap_features: bool = False
    """Train the options agent on the paper's 5 gap features only: the planned-speed column of
    ``collect.env.gap_speed_feature`` data is dropped (``rlselect.trainer.paper_gap_features``);
    evaluate it without the feature."""


@dataclass(frozen=True, slots=True)
class EvalStage:
    """Evaluation (paper, "Evaluation setup")."""

    agents: tuple[str, ...] = tuple(AGENT_KINDS)
    n_values: tuple[int, ...] = (10, 20, 30, 40, 50, 60, 70, 80)
    scenarios_per_n: int = 10
    random_runs: int = 10
    critical: tuple[str, ...] = ("critical_boxed_in", "critical_brake_to_merge")
    episode_seconds: float = 60.0
    env: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ExperimentConfig:
    """A complete experiment (see ``rlselect/configs/*.json``)."""

    name: str = "experiment"
    workers: int = 2
    """Worker processes of every stage (collection, training, evaluation)."""
    collect: CollectStage = field(default_factory=CollectStage)
    train: TrainStage = field(default_factory=TrainStage)
    evaluate: EvalStage = field(default_factory=EvalStage)

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (the format :func:`load_config` reads)."""
        d = asdict(self)
        d["collect"]["env"] = dict(self.collect.env)
        d["evaluate"]["env"] = dict(self.evaluate.env)
        return d


REQUIRED_SECTIONS: tuple[str, ...] = ("collect", "train", "evaluate")
"""Sections a config must have: ``{}`` would otherwise start the paper-scale defaults (hours)."""


class ResumeError(ValueError):
    """``OUT`` holds data or models made with other settings than the config's (a resume would
    reuse them): refused before anything runs or is written."""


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
        if cls is ExperimentConfig and name in REQUIRED_SECTIONS:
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


def collect_env_config(cfg: ExperimentConfig, mode: str) -> Any:
    """The ``sim.HighwayConfig`` that collects the ``mode`` dataset (as ``collect.make_sumo_env``)."""
    from rlselect.collect import sumo_env_config

    return sumo_env_config(mode, dict(cfg.collect.env))


def gap_dim_of(cfg: ExperimentConfig, mode: str) -> int:
    """Features per gap of the ``mode`` network: 6 with ``collect.env.gap_speed_feature`` (5 for
    the options agent with ``train.options_paper_gap_features``), else 5."""
    from gapplanner.records import GAP_FEATURE_NAMES

    paper = len(GAP_FEATURE_NAMES)
    if mode == "options" and cfg.train.options_paper_gap_features:
        return paper
    return paper + 1 if collect_env_config(cfg, mode).gap_speed_feature else paper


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
            _train_config(job, gap_dim_of(cfg, mode), constant)
        except ValueError as exc:
            raise ValueError(f"train ({mode} agent): {exc}") from exc


def eval_label(name: str) -> str:
    """The config key of :class:`rlselect.evaluate.EvalPlan` field ``name`` (for messages)."""
    return "evaluate." + {"env_overrides": "env"}.get(name, name)


def config_from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Parse and check a config mapping: ``ValueError`` naming the key for an unknown key, a
    missing section (:data:`REQUIRED_SECTIONS`), a value of the wrong type (the stage
    dataclasses' annotations) or range, ``collect.env`` / ``evaluate.env`` overrides that
    ``sim.HighwayConfig`` rejects, unknown critical scenarios, and anything the stages'
    ``CollectConfig`` / ``TrainConfig`` would refuse, before any stage runs."""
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

    check_plan(eval_plan(cfg, {}), label=eval_label, checkpoints=False)  # PlanError: a ValueError
    return cfg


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


# ----------------------------------------------------------------------------- stages


DATASET_MODES: tuple[str, ...] = ("options", "highlevel")
"""The two datasets, in collection order; dataset i is collected with seed ``collect.seed + i``."""


def learned_agents(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The learned agents that ``cfg`` evaluates: the datasets and models the pipeline builds."""
    return tuple(m for m in DATASET_MODES if m in cfg.evaluate.agents)


def collect_config(cfg: ExperimentConfig, out: Path, mode: str) -> Any:
    """The :class:`rlselect.collect.CollectConfig` of the ``mode`` dataset under ``out/data``."""
    from rlselect.collect import CollectConfig

    c = cfg.collect
    options = mode == "options"
    return CollectConfig(
        out=str(out / "data" / mode),
        transitions=c.target(mode),
        workers=cfg.workers,
        mode=mode,
        seed=c.seed + DATASET_MODES.index(mode),
        min_vehicles=c.min_vehicles,
        max_vehicles=c.max_vehicles,
        persistence=c.persistence,
        branch_actions=c.branch_actions if options else 0,
        greedy_fraction=c.greedy_fraction if options else 0.0,
        rollout_horizon=c.rollout_horizon if options else 0.0,
        steady_fraction=c.steady_fraction,
        boxed_fraction=c.boxed_fraction,
        steady_episode_duration=c.steady_episode_duration,
        env_overrides=dict(c.env),
    )


def collect_stage(
    cfg: ExperimentConfig, out: Path, progress: bool, modes: Sequence[str] = DATASET_MODES
) -> dict[str, int]:
    """Collect (or complete) the datasets of ``modes``; returns transitions per dataset.

    ``rlselect.collect.collect`` runs for every dataset, complete or not: it refuses a dataset
    collected with other settings (``CollectError``), returns at once for a complete one and
    keeps a dataset collected before the episode-prefix rule that holds the target as it is
    (:func:`rlselect.collect.kept_as_collected`)."""
    from rlselect.collect import collect
    from rlselect.dataset import read_manifest

    sizes: dict[str, int] = {}
    for mode in modes:
        config = collect_config(cfg, out, mode)
        collect(config, progress=progress)
        sizes[mode] = read_manifest(Path(config.out)).total
    return sizes


def collect_conflict(config: Any) -> str | None:
    """Why the dataset in ``config.out`` cannot be resumed by ``config`` (a
    :class:`rlselect.collect.CollectConfig`), or None: the comparison ``collect`` makes before it
    collects (:func:`rlselect.collect.settings_conflict`)."""
    from rlselect.collect import settings_conflict
    from rlselect.dataset import DatasetError, read_metadata

    root = Path(config.out)
    try:
        metadata = read_metadata(root)
    except (OSError, ValueError, DatasetError) as exc:
        return f"{root}: its metadata.json cannot be read ({exc})"
    return settings_conflict(config, metadata) if metadata else None


def _steady_text(c: CollectStage) -> str:
    parts = [f"{c.steady_fraction:.0%} steady-traffic scenes"] if c.steady_fraction > 0 else []
    if c.boxed_fraction > 0:
        parts.append(f"{c.boxed_fraction:.0%} boxed steady scenes")
    if parts and c.steady_episode_duration is not None:
        parts.append(f"steady scenes in {c.steady_episode_duration:g}-s episodes")
    return "".join(f", {p}" for p in parts)


def options_data_description(c: CollectStage) -> str:
    """How the options dataset was collected, in words (for the report)."""
    if c.greedy_fraction == 1.0:
        policy = "greedy option policy"
    elif c.greedy_fraction > 0:
        policy = f"greedy gap with probability {c.greedy_fraction:g}, else a random proposal"
    else:
        policy = "random option policy"
    if c.rollout_horizon > 0:
        policy += f", every proposal labelled with its {c.rollout_horizon:g}-s rollout return"
    elif c.branch_actions > 0:
        policy += f", up to {c.branch_actions} other proposals branched per decision"
    return policy + _steady_text(c)


@dataclass(frozen=True, slots=True)
class TrainJob:
    """One model to train."""

    mode: str
    seed: int
    data: str
    out: str
    stage: TrainStage


def _train_config(job: TrainJob, gap_dim: int, value_offset: float = 0.0) -> Any:
    """The job's :class:`TrainConfig`; ``gap_dim``: features per gap of its data;
    ``value_offset``: the network's constant (:func:`value_offset_of`)."""
    from rlselect.network import NetworkConfig
    from rlselect.trainer import TrainConfig

    s = job.stage
    options = job.mode == "options"
    return TrainConfig(
        steps=s.steps,
        batch_size=s.batch_size,
        gamma=s.gamma,
        lr=s.lr,
        tau=s.highlevel_tau if job.mode == "highlevel" and s.highlevel_tau is not None else s.tau,
        loss=s.loss,
        huber_delta=s.huber_delta,
        seed=job.seed,
        log_every=max(1, min(100, s.steps)),
        checkpoint_every=max(1, min(s.checkpoint_every, s.steps)),
        target_policy=s.options_target_policy if options else "max",
        network=NetworkConfig(
            mode=job.mode,
            gap_dim=gap_dim,
            phi_hidden=s.phi_hidden,
            phi_out=s.phi_out,
            rho_hidden=s.rho_hidden,
            rho_out=s.rho_out,
            head_hidden=(s.fc, s.fc),
            value_offset=value_offset,
        ),
    )


def value_offset_of(job: TrainJob, data: Any) -> float:
    """The q offset of ``job``'s network: ``options_value_offset`` for the options agent (``"auto"``
    read from ``data``, a ``TransitionTensors``), 0 for the high-level agent."""
    from rlselect.trainer import data_value_offset

    if job.mode != "options":
        return 0.0
    offset = job.stage.options_value_offset
    if offset == "auto":
        gamma = job.stage.gamma  # the collection's discount too (config_from_dict checks it)
        return data_value_offset(data, gamma, gamma)
    return float(offset)  # a finite number (config_from_dict checks it)


_UNCOMPARED_TRAIN_KEYS = ("log_every", "checkpoint_every", "num_threads")
"""TrainConfig fields that do not change the trained model (logging, checkpoint period, threads)."""


def _train_settings(job: TrainJob, gap_dim: int) -> tuple[dict[str, Any], dict[str, Any]] | str | None:
    """The settings of the model in ``job.out`` (its stored ``config.json``; fields added since
    count as their defaults) and of the :class:`TrainConfig` the job trains with, flat
    (``network.<field>``), as far as they make the model: None without a stored model, a message
    if it cannot be read. An ``"auto"`` value offset, read from the data, is not compared; a
    stored ``steps`` up to the job's is not a difference (``train_job`` resumes the model to
    more steps), a larger one is (a model is not trained back to fewer)."""
    from rlselect.network import NetworkConfig
    from rlselect.trainer import TrainConfig

    path = Path(job.out) / "config.json"
    if not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        old = {**TrainConfig().to_dict(), **stored}
        old["network"] = {**NetworkConfig().to_dict(), **stored.get("network", {})}
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        return f"{path} cannot be read ({exc})"
    offset = job.stage.options_value_offset if job.mode == "options" else 0.0
    new = _train_config(job, gap_dim, 0.0 if isinstance(offset, str) else float(offset)).to_dict()
    if isinstance(offset, str):
        new["network"]["value_offset"] = old["network"].get("value_offset")
    if is_int(old.get("steps")) and old["steps"] <= new["steps"]:
        old["steps"] = new["steps"]

    def flat(d: Mapping[str, Any]) -> dict[str, Any]:
        out = {k: v for k, v in d.items() if k != "network" and k not in _UNCOMPARED_TRAIN_KEYS}
        out.update({f"network.{k}": v for k, v in d["network"].items()})
        return json.loads(json.dumps(out))  # tuples as lists, as stored

    return flat(old), flat(new)


def train_conflict(job: TrainJob, gap_dim: int) -> str | None:
    """Why the model in ``job.out`` does not match ``job`` (:func:`_train_settings`), or None."""
    from rlselect.collect import settings_difference

    settings = _train_settings(job, gap_dim)
    if settings is None or isinstance(settings, str):
        return settings
    return settings_difference(f"{job.out} was trained", *settings)


def train_conflicts(cfg: ExperimentConfig, jobs: Sequence[TrainJob], out: Path) -> list[str]:
    """:func:`train_conflict` of every job, the models with the same difference in one clause
    (``"10 models under OUT/train (e.g. OUT/train/options/seed_0) were trained with other
    settings (lr): ..."``)."""
    from rlselect.collect import settings_difference

    problems: list[str] = []
    groups: dict[str, list[tuple[TrainJob, tuple[dict[str, Any], dict[str, Any]]]]] = {}
    for job in jobs:
        settings = _train_settings(job, gap_dim_of(cfg, job.mode))
        if isinstance(settings, str):
            problems.append(settings)
        elif settings is not None:
            difference = settings_difference("", *settings)
            if difference is not None:
                groups.setdefault(difference, []).append((job, settings))
    for members in groups.values():
        (first, settings), count = members[0], len(members)
        what = (
            f"{first.out} was"
            if count == 1
            else f"{count} models under {out / 'train'} (e.g. {first.out}) were"
        )
        problems.append(str(settings_difference(f"{what} trained", *settings)))
    return problems


def train_jobs(cfg: ExperimentConfig, out: Path) -> list[TrainJob]:
    """Every model of ``cfg``: ``models`` seeds per learned agent, under ``out/train``."""
    s = cfg.train
    return [
        TrainJob(
            mode, s.seed + k, str(out / "data" / mode), str(out / "train" / mode / f"seed_{s.seed + k}"), s
        )
        for mode in learned_agents(cfg)
        for k in range(s.models)
    ]


def check_resume(cfg: ExperimentConfig, out: Path) -> None:
    """:class:`ResumeError` (or ``rlselect.evaluate.EvalResumeError``) when ``out`` holds a
    dataset, a model or evaluated episodes that ``cfg`` would reuse although they were made with
    other settings; reads only small files, so it runs before any stage (and before
    ``OUT/config.json`` is rewritten).

    A model stored with fewer ``train.steps`` is fine (it is trained on to the config's), but
    episodes evaluated with its checkpoint are refused up front: that checkpoint will change,
    and the evaluation would refuse them only after the training. A model stored with more
    steps is refused (:func:`_train_settings`); models with the same difference are named in
    one clause (:func:`train_conflicts`)."""
    from rlselect.collect import kept_as_collected, prefix_end
    from rlselect.dataset import DatasetError, read_manifest
    from rlselect.eval_checks import check_resume as check_eval_resume

    problems: list[str] = []
    jobs = train_jobs(cfg, out)
    for mode in learned_agents(cfg):
        config = collect_config(cfg, out, mode)
        conflict = collect_conflict(config)
        if conflict is not None:
            problems.append(conflict)
            continue
        root = Path(config.out)
        trained = [j.out for j in jobs if j.mode == mode and (Path(j.out) / "config.json").is_file()]
        if trained and (root / "manifest.json").is_file():
            try:
                manifest = read_manifest(root)
            except (DatasetError, OSError, ValueError) as exc:
                problems.append(f"{root}: {exc}")
                continue
            extends = prefix_end(manifest, config.transitions) is None
            if extends and not kept_as_collected(root, manifest, config.transitions):
                problems.append(
                    f"{root} does not hold the episode prefix of {config.transitions} transitions "
                    f"({manifest.total} in {len(manifest.chunks)} episodes): collect would add episodes, "
                    f"but {trained[0]} was trained on the dataset as it is"
                )
    problems += train_conflicts(cfg, jobs, out)
    if problems:
        raise ResumeError(
            f"{out} cannot be resumed with this config: {'; '.join(problems)}; use another --out"
        )
    checkpoints: dict[str, list[str]] = {}
    further: list[str] = []  # checkpoints train_stage changes: models resumed to cfg.train.steps
    for job in jobs:
        last = Path(job.out) / "checkpoints" / "last.pt"
        checkpoints.setdefault(job.mode, []).append(str(last))
        if last.is_file() and not model_done(Path(job.out), cfg.train.steps):
            further.append(str(last))
    check_eval_resume(eval_plan(cfg, checkpoints), out / "eval", trained_further=further)


def model_done(run_dir: Path, steps: int) -> bool:
    """True when ``run_dir`` holds a finished run of at least ``steps`` steps with its checkpoint
    (:func:`check_resume` refuses a model stored with more steps than a config asks for)."""
    result = run_dir / "result.json"
    if not result.is_file() or not (run_dir / "checkpoints" / "last.pt").is_file():
        return False
    try:
        return int(json.loads(result.read_text())["step"]) >= steps
    except (ValueError, KeyError, OSError):
        return False


def train_job(job: TrainJob) -> dict[str, Any]:
    """Train (or finish training) one model; returns its result (module level: a process job)."""
    import torch

    from rlselect.batch import TransitionTensors
    from rlselect.dataset import load_tensors
    from rlselect.trainer import Trainer, paper_gap_features, resume_trainer

    torch.set_num_threads(1)
    out = Path(job.out)
    t0 = time.perf_counter()
    data = load_tensors(Path(job.data), mode=job.mode, gamma=job.stage.gamma)
    if job.mode == "options" and job.stage.options_paper_gap_features:
        data = paper_gap_features(data)

    def build(rows: TransitionTensors) -> Trainer:
        config = _train_config(job, int(rows.obs.gaps.shape[-1]), value_offset_of(job, rows))
        return Trainer(config, rows, out_dir=out)

    trainer, _resumed, note = resume_trainer(build(data), build, data, [Path(job.data)])
    if note is not None:
        print(f"train: note: {note}", flush=True)
    result = trainer.train(progress=False)
    return {
        "mode": job.mode,
        "seed": job.seed,
        "step": result.step,
        "wall_s": time.perf_counter() - t0,
        "steps_per_s": result.steps_per_s,
        "checkpoint": str(out / "checkpoints" / "last.pt"),
    }


def train_stage(cfg: ExperimentConfig, out: Path, progress: bool) -> dict[str, list[str]]:
    """Train every model not yet finished (in ``workers`` processes); checkpoints per agent."""
    from tqdm import tqdm

    s = cfg.train
    jobs = train_jobs(cfg, out)
    todo = [j for j in jobs if not model_done(Path(j.out), s.steps)]
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="train", unit="model",
              disable=not progress) as bar:  # fmt: skip
        if len(todo) == 1 or cfg.workers == 1:
            for job in todo:  # no process to spawn for a single worker
                train_job(job)
                bar.update(1)
        elif todo:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=max(1, min(cfg.workers, len(todo))), mp_context=ctx) as pool:
                for _ in pool.map(train_job, todo):
                    bar.update(1)
    ckpts: dict[str, list[str]] = {}
    for j in jobs:
        ckpts.setdefault(j.mode, []).append(str(Path(j.out) / "checkpoints" / "last.pt"))
    return ckpts


def eval_plan(cfg: ExperimentConfig, checkpoints: Mapping[str, Sequence[str]]) -> Any:
    """The :class:`rlselect.evaluate.EvalPlan` of ``cfg`` with the trained checkpoints."""
    from rlselect.eval_plan import EvalPlan

    e = cfg.evaluate
    return EvalPlan(
        agents=e.agents,
        n_values=e.n_values,
        scenarios_per_n=e.scenarios_per_n,
        random_runs=e.random_runs,
        critical=e.critical,
        checkpoints=tuple(sorted((a, tuple(p)) for a, p in checkpoints.items() if a in e.agents)),
        episode_seconds=e.episode_seconds,
        env_overrides=tuple(sorted(dict(e.env).items())),
    )


@dataclass(frozen=True, slots=True)
class PipelineResult:
    """What :func:`run_pipeline` produced."""

    report: Path
    summary_json: Path
    wall_s: float
    stage_s: dict[str, float]
    dataset_sizes: dict[str, int]


def _tau_text(s: TrainStage) -> str:
    """The target-network rate(s): one value, or the options / high-level pair when they differ."""
    if s.highlevel_tau is None or s.highlevel_tau == s.tau:
        return f"tau {s.tau:g}"
    return f"tau {s.tau:g} (options) / {s.highlevel_tau:g} (high-level)"


def _dataset_facts(c: CollectStage, sizes: Mapping[str, int]) -> dict[str, str]:
    facts: dict[str, str] = {}
    if "options" in sizes:
        facts["options dataset"] = f"{sizes['options']} transitions ({options_data_description(c)})"
    if "highlevel" in sizes:
        facts["high-level dataset"] = (
            f"{sizes['highlevel']} transitions (persistent pseudo-random policy, "
            f"p_keep = {c.persistence}{_steady_text(c)})"
        )
    return facts


def _train_facts(out: Path, checkpoints: Mapping[str, Sequence[str]]) -> dict[str, str]:
    facts: dict[str, str] = {}
    for mode, paths in checkpoints.items():
        steps, rates = [], []
        for p in paths:
            result = Path(p).parent.parent / "result.json"
            if result.is_file():
                r = json.loads(result.read_text())
                steps.append(int(r["step"]))
                rates.append(float(r.get("steps_per_s", 0.0)))
        if steps:
            facts[f"{AGENT_LABELS[mode]} models"] = (
                f"{len(paths)} (seeds differ), {min(steps)} gradient steps each"
                + (f", {sum(rates) / len(rates):.0f} steps/s on average (last run)" if any(rates) else "")
            )
    return facts


def run_pipeline(
    cfg: ExperimentConfig,
    out: Path,
    progress: bool = True,
    config_path: str = "",
    address: str | None = None,
) -> PipelineResult:
    """Run (or resume) every stage of ``cfg`` in ``out``; returns the report's path.

    Collection and evaluation run on one Ray (:func:`rlselect.execution.ray_session`, which
    both stages join) with ``cfg.workers`` simulators: the cluster at ``address`` (or
    ``RAY_ADDRESS``), else an embedded local Ray started once for the run.
    :func:`check_resume` first: :class:`ResumeError` / ``EvalResumeError`` when ``out`` holds
    data, models or episodes made with other settings (nothing is written then)."""
    from rlselect.execution import Execution, ray_session

    out = Path(out)
    check_resume(cfg, out)  # before anything in OUT is written, and before Ray starts
    with ray_session(Execution(workers=cfg.workers, address=address)):
        return _run_stages(cfg, out, progress, config_path, address)


def _run_stages(
    cfg: ExperimentConfig, out: Path, progress: bool, config_path: str, address: str | None
) -> PipelineResult:
    """The stages of :func:`run_pipeline`, its resume checks made."""
    from rlselect.eval_summary import write_results
    from rlselect.evaluate import run_evaluation
    from rlselect.plots import write_plots
    from rlselect.report import ReportContext, write_report

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_json(), indent=1), encoding="utf-8")
    t0 = time.perf_counter()
    stage_s: dict[str, float] = {}
    t = time.perf_counter()
    sizes = collect_stage(cfg, out, progress, modes=learned_agents(cfg))
    stage_s["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    checkpoints = train_stage(cfg, out, progress)
    stage_s["train"] = time.perf_counter() - t
    t = time.perf_counter()
    plan = eval_plan(cfg, checkpoints)
    eval_dir = out / "eval"
    report = run_evaluation(plan, eval_dir, workers=cfg.workers, address=address, progress=progress)
    if report.failed:
        raise RuntimeError(f"{len(report.failed)} evaluation episodes failed, e.g. {report.failed[0][1]}")
    summary, files = write_results(report.records, eval_dir, plan, extra={"config": cfg.to_json()})
    plots = write_plots(summary, eval_dir)
    stage_s["evaluate"] = time.perf_counter() - t
    wall = time.perf_counter() - t0
    e = cfg.evaluate
    facts: dict[str, str] = {
        "configuration": config_path or cfg.name,
        **_dataset_facts(cfg.collect, sizes),
        **_train_facts(out, checkpoints),
        "hyper-parameters": f"lr {cfg.train.lr:g}, {_tau_text(cfg.train)}, batch {cfg.train.batch_size}, "
        f"gamma {cfg.train.gamma}, phi {cfg.train.phi_hidden}/{cfg.train.phi_out}, "
        f"rho {cfg.train.rho_hidden}/{cfg.train.rho_out}, FC {cfg.train.fc}/{cfg.train.fc}",
        "random suite": f"n in {list(e.n_values)}, {e.scenarios_per_n} scenarios each, "
        f"{e.episode_seconds:g} s episodes; random agent {e.random_runs} runs",
        "critical scenarios": ", ".join(e.critical) or "none",
        "episodes evaluated": str(len(report.records)),
        "wall time of this call": f"{wall:.0f} s ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in stage_s.items())
        + f"; {cfg.workers} workers, {os.cpu_count()} CPUs)",
    }
    context = ReportContext(
        title=f"AQL-MAP: {cfg.name}",
        facts=tuple(facts.items()),
        figures=(
            (
                "Average speed against the number of surrounding vehicles (band: std over models/runs)",
                plots.speed,
            ),
            ("a) average speed and b) duration in the critical scenarios (error bars: std)", plots.critical),
        ),
        notes=(
            "A critical scenario counts as *solved* when the ego reaches the scenario's goal distance "
            "without collision at an average speed at least 1 m/s above the speed of the slow traffic "
            "it starts in (rlselect.evaluate.SOLVED_MARGIN).",
        ),
    )
    path = write_report(summary, out / "report.md", context)
    return PipelineResult(path, files.summary_json, wall, stage_s, sizes)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect demo`` and ``python -m rlselect reproduce``."""
    parser.add_argument("--out", default=None, help="run directory (default runs/<config name>)")
    parser.add_argument(
        "--config", default=None, help="experiment JSON (demo default: rlselect/configs/demo.json)"
    )
    parser.add_argument("--workers", type=int, default=None, help="override the config's worker count")
    parser.add_argument(
        "--address",
        default=None,
        help="collect and evaluate on the Ray cluster at this address (default: $RAY_ADDRESS, else an "
        "embedded local Ray with the config's workers)",
    )
    parser.add_argument(
        "--agents",
        default=None,
        help="comma-separated agents to run instead of the config's evaluate.agents (e.g. "
        "random,greedy,sumo,options: a learned agent left out is neither collected nor trained)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the pipeline of ``demo`` / ``reproduce``; the last line printed is the report path."""
    command = getattr(args, "command", "demo")
    if args.config is None:
        if command == "reproduce":
            print("reproduce: error: --config is required (e.g. rlselect/configs/paper.json)")
            return 2
        args.config = str(CONFIG_DIR / "demo.json")
    try:
        cfg = load_config(args.config)
    except (OSError, ValueError, TypeError) as exc:
        print(f"{command}: error: {args.config}: {exc}")
        return 2
    data = cfg.to_json()
    if args.workers is not None:
        data["workers"] = args.workers
    if args.agents is not None:
        data["evaluate"]["agents"] = [a.strip() for a in args.agents.split(",") if a.strip()]
    try:  # the overrides go through the config's own checks
        cfg = config_from_dict(data)
    except (ValueError, TypeError) as exc:
        print(f"{command}: error: {args.config} with --workers / --agents: {exc}")
        return 2
    from rlselect.collect import CollectError
    from rlselect.dataset import DatasetError
    from rlselect.eval_checks import EvalResumeError

    out = Path(args.out) if args.out else Path("runs") / cfg.name
    try:
        result = run_pipeline(
            cfg,
            out,
            progress=not args.no_progress,
            config_path=str(args.config),
            address=getattr(args, "address", None),
        )
    except (ResumeError, EvalResumeError, CollectError, DatasetError) as exc:  # OUT it cannot resume
        print(f"{command}: error: {exc}")
        return 2
    stages = {k: round(v, 1) for k, v in result.stage_s.items()}
    info = {"wall_s": round(result.wall_s, 1), "stages_s": stages, "datasets": result.dataset_sizes}
    print(json.dumps({**info, "summary": str(result.summary_json)}))
    print(f"report: {result.report}")
    return 0
