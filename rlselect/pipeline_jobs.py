"""What each stage of the pipeline runs: the collection, training and evaluation configs of an
:class:`rlselect.pipeline_settings.ExperimentConfig` (one ``CollectConfig`` per dataset, one
:class:`TrainJob` per model, one ``EvalPlan``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rlselect.pipeline_settings import DATASET_MODES, ExperimentConfig, TrainStage, learned_agents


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
    )
