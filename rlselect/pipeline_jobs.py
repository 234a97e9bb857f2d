"""What each stage of the pipeline runs: the collection, training and evaluation configs of an
:class:`rlselect.pipeline_settings.ExperimentConfig` (one ``CollectConfig`` per dataset, one
:class:`TrainJob` per model, one ``EvalPlan``) and of its noise stage (the noisy options dataset,
its models, one ``EvalPlan`` per noise condition).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rlselect.pipeline_settings import (
    DATASET_MODES,
    NOISY_DATASET,
    ExperimentConfig,
    TrainStage,
    learned_agents,
    noise_agents,
    trains_noisy_model,
)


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
        tactical_fraction=c.tactical_fraction,
        env_overrides=dict(c.env),
    )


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


@dataclass(frozen=True, slots=True)
class TrainJob:
    """One model to train."""

    mode: str
    seed: int
    data: str
    out: str
    stage: TrainStage


def train_config(job: TrainJob, gap_dim: int, value_offset: float = 0.0) -> Any:
    """The job's :class:`TrainConfig`; ``gap_dim``: features per gap of its data;
    ``value_offset``: the network's constant (:func:`value_offset_of`)."""
    from rlselect.network import NetworkConfig
    from rlselect.train_config import TrainConfig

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
    from rlselect.train_data import data_value_offset

    if job.mode != "options":
        return 0.0
    offset = job.stage.options_value_offset
    if offset == "auto":
        gamma = job.stage.gamma  # the collection's discount too (config_from_dict checks it)
        return data_value_offset(data, gamma, gamma)
    return float(offset)  # a finite number (config_from_dict checks it)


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
        tactical_train=e.tactical_train,
        tactical_held_out=e.tactical_held_out,
        tactical_seed=e.tactical_seed,
        tactical_control_fraction=e.tactical_control_fraction,
    )


def checkpoints_of(jobs: Sequence[TrainJob]) -> dict[str, list[str]]:
    """The checkpoint (``<job.out>/checkpoints/last.pt``) of every job, per agent, in job order."""
    checkpoints: dict[str, list[str]] = {}
    for job in jobs:
        checkpoints.setdefault(job.mode, []).append(str(Path(job.out) / "checkpoints" / "last.pt"))
    return checkpoints


# ----------------------------------------------------------------------------- noise runs


def noisy_collect_config(cfg: ExperimentConfig, out: Path) -> Any:
    """The :class:`rlselect.collect.CollectConfig` of the noisy options dataset ``out/data/
    options_noisy``: the options dataset's with seed ``collect.seed + 2`` and the sensor noise of
    ``noise.train_level`` (tracker on) over ``collect.env``; ``noise.transitions``, when set, is
    its target (the target is no part of a dataset's identity). Needs a ``noise`` section with a
    ``train_level``."""
    from rlselect.eval_noise import NoiseCondition, condition_overrides

    noise = cfg.noise
    if noise is None or noise.train_level is None:
        raise ValueError("noisy_collect_config: the config has no noise.train_level")
    base = collect_config(cfg, out, "options")
    target = base.transitions if noise.transitions is None else noise.transitions
    return replace(
        base,
        out=str(out / "data" / NOISY_DATASET),
        transitions=target,
        seed=cfg.collect.seed + 2,
        env_overrides={
            **dict(cfg.collect.env),
            **condition_overrides(NoiseCondition(noise.train_level, True)),
        },
    )


def noisy_train_jobs(cfg: ExperimentConfig, out: Path) -> list[TrainJob]:
    """The noisy-data options models (``noise.models`` seeds from ``train.seed``, the options
    agent's training) under ``out/train/options_noisy``; none unless :func:`trains_noisy_model`."""
    if not trains_noisy_model(cfg) or cfg.noise is None:
        return []
    s = cfg.train
    data = str(out / "data" / NOISY_DATASET)
    root = out / "train" / NOISY_DATASET
    return [
        TrainJob("options", s.seed + k, data, str(root / f"seed_{s.seed + k}"), s)
        for k in range(cfg.noise.models)
    ]


@dataclass(frozen=True, slots=True)
class NoiseRun:
    """One evaluation of the noise stage: a condition's plan and where its units are stored."""

    name: str
    """Directory name under ``OUT/noise``: ``none``, ``<condition>``, ``<condition>-noisy-data``."""
    condition: str
    """The noise condition's name (``rlselect.eval_noise.NoiseCondition.name``), ``none`` noise-free."""
    noisy_data: bool
    """True for the options models trained on the noisy dataset."""
    plan: Any
    """The run's :class:`rlselect.eval_plan.EvalPlan`."""


def noise_plan(
    cfg: ExperimentConfig,
    agents: Sequence[str],
    checkpoints: Mapping[str, Sequence[str]],
    overrides: Mapping[str, Any],
) -> Any:
    """The reduced suite of the noise runs (``noise.scenarios_per_n`` per density, the critical
    scenarios, ``noise.tactical_held_out`` held-out tactical scenes) for ``agents`` with the first
    ``noise.models`` checkpoints of each learned agent and ``overrides`` over ``evaluate.env``."""
    noise = cfg.noise
    if noise is None:
        raise ValueError("noise_plan: the config has no noise section")
    base = eval_plan(cfg, {})
    return replace(
        base,
        agents=tuple(agents),
        scenarios_per_n=noise.scenarios_per_n,
        tactical_train=0,
        tactical_held_out=noise.tactical_held_out,
        checkpoints=tuple(
            sorted((a, tuple(p[: noise.models])) for a, p in checkpoints.items() if a in agents)
        ),
        env_overrides=tuple(sorted({**dict(cfg.evaluate.env), **dict(overrides)}.items())),
    )


def noise_runs(
    cfg: ExperimentConfig, checkpoints: Mapping[str, Sequence[str]], noisy: Sequence[str]
) -> list[NoiseRun]:
    """Every evaluation of the noise stage, in run order: the noise-free baseline ``none`` and
    each condition of ``noise.levels`` (``rlselect.eval_noise.noise_conditions``) for
    :func:`rlselect.pipeline_settings.noise_agents` with ``checkpoints``; then, with ``noisy``
    (the noisy-data options checkpoints), the same for the options agent alone as
    ``<condition>-noisy-data``. Empty without a ``noise`` section."""
    noise = cfg.noise
    if noise is None:
        return []
    from rlselect.eval_noise import CLEAN, condition_overrides, noise_conditions

    conditions: list[tuple[str, dict[str, Any]]] = [(CLEAN, {})] + [
        (c.name, condition_overrides(c)) for c in noise_conditions(noise.levels, noise.tracker_off)
    ]
    agents = noise_agents(cfg)
    runs = [NoiseRun(name, name, False, noise_plan(cfg, agents, checkpoints, o)) for name, o in conditions]
    if noisy:
        runs += [
            NoiseRun(f"{name}-noisy-data", name, True, noise_plan(cfg, ("options",), {"options": noisy}, o))
            for name, o in conditions
        ]
    return runs
