"""The records of an experiment config (``rlselect/configs/*.json``): one frozen dataclass per
stage and :class:`ExperimentConfig`, with the defaults of the paper's setup (Table I, "Training
data details", "Evaluation setup"). Parsed and checked by :mod:`rlselect.pipeline_config`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_KINDS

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
    tactical_fraction: float = 0.0
    """Both datasets: probability of a scene of the tactical family's training part per episode
    (``rlselect.collect.CollectConfig.tactical_fraction``)."""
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
    """"mse" or "huber" (``rlselect.train_config.LOSSES``); the paper names none."""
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
    over 1 - gamma (``rlselect.train_data.data_value_offset``); 0: the paper."""
    options_paper_gap_features: bool = False
    """Train the options agent on the paper's 5 gap features only: the planned-speed column of
    ``collect.env.gap_speed_feature`` data is dropped (``rlselect.train_data.paper_gap_features``);
    evaluate it without the feature."""


@dataclass(frozen=True, slots=True)
class EvalStage:
    """Evaluation (paper, "Evaluation setup")."""

    agents: tuple[str, ...] = tuple(AGENT_KINDS)
    n_values: tuple[int, ...] = (10, 20, 30, 40, 50, 60, 70, 80)
    scenarios_per_n: int = 30
    """Random scenarios per density (the paper: 10; 30 for paired intervals narrow enough to
    tell agents apart, docs/evaluation.md)."""
    random_runs: int = 10
    critical: tuple[str, ...] = ("critical_boxed_in", "critical_brake_to_merge")
    episode_seconds: float = 60.0
    env: Mapping[str, Any] = field(default_factory=dict)
    tactical_train: int = 40
    """Scenes drawn from the tactical family's training part (``sim.tactical_split.sample``)."""
    tactical_held_out: int = 40
    """Scenes drawn from the tactical family's held-out part (never in training data)."""
    tactical_seed: int = 400_000
    """Draw seed of the training part; the held-out part is drawn with ``tactical_seed + 1``."""
    tactical_control_fraction: float = 0.25
    """Share of no-escape control scenes among the tactical draws, in [0, 1]."""


NOISE_LEVEL_NAMES: tuple[str, ...] = ("low", "middle", "high")
"""The sensor noise levels of ``rlselect.eval_noise.NOISE_LEVELS``, mildest first."""


@dataclass(frozen=True, slots=True)
class NoiseStage:
    """Evaluation under sensor noise (issue 23) and an options model trained on noisy data; a
    config has it when its ``noise`` section is present. Runs on a reduced suite: the random
    suite with ``scenarios_per_n`` per density of ``evaluate.n_values``, the critical scenarios
    and ``tactical_held_out`` scenes of the tactical family's held-out part."""

    levels: tuple[str, ...] = NOISE_LEVEL_NAMES
    """Noise levels evaluated (names of ``rlselect.eval_noise.NOISE_LEVELS``)."""
    tracker_off: bool = True
    """Evaluate every level with the Kalman tracker off as well (raw detections, ``<level>-raw``)."""
    scenarios_per_n: int = 5
    """Random scenarios per density of the reduced suite."""
    tactical_held_out: int = 20
    """Held-out tactical scenes of the reduced suite (drawn as ``evaluate``'s, with its seed)."""
    models: int = 2
    """Learned models per agent in the noise runs (the first ones of ``train``), and noisy-data
    options models trained."""
    agents: tuple[str, ...] | None = None
    """Agents of the noise runs (None: ``evaluate.agents`` except the random and stay agents)."""
    train_level: str | None = "middle"
    """Noise level (tracker on) of the noisy options dataset and its models; None: neither."""
    transitions: int | None = None
    """Target of the noisy options dataset (None: the options dataset's target)."""


@dataclass(frozen=True, slots=True)
class ExperimentConfig:
    """A complete experiment (see ``rlselect/configs/*.json``)."""

    name: str = "experiment"
    workers: int = 2
    """Worker processes of every stage (collection, training, evaluation)."""
    collect: CollectStage = field(default_factory=CollectStage)
    train: TrainStage = field(default_factory=TrainStage)
    evaluate: EvalStage = field(default_factory=EvalStage)
    noise: NoiseStage | None = None
    """The noise runs and the noisy-data model (None: the config has no ``noise`` section)."""

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (the format :func:`load_config` reads; no ``noise`` key without noise runs)."""
        d = asdict(self)
        d["collect"]["env"] = dict(self.collect.env)
        d["evaluate"]["env"] = dict(self.evaluate.env)
        if self.noise is None:
            del d["noise"]
        return d


DATASET_MODES: tuple[str, ...] = ("options", "highlevel")
"""The two datasets, in collection order; dataset i is collected with seed ``collect.seed + i``."""


NOISY_DATASET = "options_noisy"
"""Directory name of the noisy options dataset (``OUT/data/...``) and its models (``OUT/train/...``)."""
REFERENCE_AGENTS: tuple[str, ...] = ("random", "stay")
"""Agents the noise runs leave out by default: the random agent and the stay reference."""


def learned_agents(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The learned agents that ``cfg`` evaluates: the datasets and models the pipeline builds."""
    return tuple(m for m in DATASET_MODES if m in cfg.evaluate.agents)


def noise_agents(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The agents of the noise runs: ``noise.agents``, else ``evaluate.agents`` less
    :data:`REFERENCE_AGENTS` (empty without a ``noise`` section)."""
    if cfg.noise is None:
        return ()
    if cfg.noise.agents is not None:
        return cfg.noise.agents
    return tuple(a for a in cfg.evaluate.agents if a not in REFERENCE_AGENTS)


def trains_noisy_model(cfg: ExperimentConfig) -> bool:
    """Whether ``cfg`` collects the noisy options dataset and trains its models: a ``noise``
    section with a ``train_level`` and the options agent among ``evaluate.agents``."""
    return cfg.noise is not None and cfg.noise.train_level is not None and "options" in learned_agents(cfg)
