"""Evaluation under sensor noise: the noise levels, their env overrides and the noise table.

A *condition* is a noise level (:data:`NOISE_LEVELS`) seen through the Kalman tracker
(``"middle"``) or as raw detections with the tracker off (``"middle-raw"``,
``sim.config.SensorConfig.tracker``). :func:`condition_overrides` gives the env overrides of
``rlselect evaluate`` (``--noise middle [--no-tracker]``) and of collection.

:func:`noise_rows` compares each condition's episodes with the noise-free ones of the same
(agent, model, scenario): the speed loss is clean minus noisy mean speed [m/s], averaged per
scenario over its models, with a stratified 95 % bootstrap interval over the scenarios
(strata: number of vehicles; :func:`rlselect.paired_stats.compare`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from rlselect.eval_records import EpisodeRecord
from rlselect.paired_stats import PairedScenario, compare
from sim.config import HighwayConfig

CLEAN = "none"
"""Condition name of the noise-free episodes in :func:`noise_rows`."""
RAW_SUFFIX = "-raw"
"""Suffix of a condition's name with the tracker off."""
DEFAULT_STEP_LENGTH: float = HighwayConfig().step_length
"""SUMO step [s] of the default ``sim.config.HighwayConfig``: converts fallback steps to time."""


class NoiseError(ValueError):
    """Bad input to the noise evaluation; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True, slots=True)
class NoiseLevel:
    """Sensor noise of one level (``sim.config.SensorConfig``'s fields)."""

    name: str
    position_std: float
    """Std of the noise on the longitudinal position s [m]."""
    lateral_std: float
    """Std of the noise on the lateral offset d [m]."""
    speed_std: float
    """Std of the noise on the speed [m/s]."""
    dropout_prob: float
    """Probability that an object is missed in one frame [-]."""


NOISE_LEVELS: Mapping[str, NoiseLevel] = MappingProxyType(
    {
        "low": NoiseLevel("low", position_std=0.5, lateral_std=0.1, speed_std=0.3, dropout_prob=0.0),
        "middle": NoiseLevel("middle", position_std=1.0, lateral_std=0.2, speed_std=0.6, dropout_prob=0.05),
        "high": NoiseLevel("high", position_std=2.0, lateral_std=0.4, speed_std=1.0, dropout_prob=0.10),
    }
)
"""The three levels of issue 23 (position sigma 0.5 / 1 / 2 m, speed 0.3 / 0.6 / 1 m/s,
dropout 0 / 5 / 10 %), mildest first."""


@dataclass(frozen=True, slots=True)
class NoiseCondition:
    """A noise level through the tracker (``tracker=True``) or as raw detections."""

    level: str
    """A key of :data:`NOISE_LEVELS`."""
    tracker: bool = True

    def __post_init__(self) -> None:
        if self.level not in NOISE_LEVELS:
            raise NoiseError("level", f"must be one of {sorted(NOISE_LEVELS)}, got {self.level!r}")
        if not isinstance(self.tracker, bool):
            raise NoiseError("tracker", f"must be a bool, got {self.tracker!r}")

    @property
    def name(self) -> str:
        """``"middle"`` with the tracker, ``"middle-raw"`` without."""
        return self.level if self.tracker else self.level + RAW_SUFFIX

    @property
    def noise(self) -> NoiseLevel:
        """The level's noise."""
        return NOISE_LEVELS[self.level]


def noise_conditions(
    levels: Sequence[str] = ("low", "middle", "high"), tracker_off: bool = True
) -> list[NoiseCondition]:
    """Each level through the tracker and, with ``tracker_off``, raw right after it.

    Raises:
        NoiseError: for an unknown level or one given twice.
    """
    if len(set(levels)) != len(levels):
        raise NoiseError("levels", f"a level given twice: {list(levels)}")
    out: list[NoiseCondition] = []
    for level in levels:
        out.append(NoiseCondition(level, True))
        if tracker_off:
            out.append(NoiseCondition(level, False))
    return out


def condition_overrides(cond: NoiseCondition) -> dict[str, Any]:
    """Env overrides (dotted ``sim.HighwayConfig`` keys) of ``cond``; ``sensor.tracker`` only
    when it is off, so the tracker-on overrides are the four noise fields alone."""
    n = cond.noise
    out: dict[str, Any] = {
        "sensor.position_std": n.position_std,
        "sensor.lateral_std": n.lateral_std,
        "sensor.speed_std": n.speed_std,
        "sensor.dropout_prob": n.dropout_prob,
    }
    if not cond.tracker:
        out["sensor.tracker"] = False
    return out


@dataclass(frozen=True, slots=True)
class NoiseRow:
    """One agent under one condition, against its noise-free episodes."""

    label: str
    """Free text naming e.g. the model set (``"options (noisy data)"``); may be empty."""
    agent: str
    condition: str
    """:attr:`NoiseCondition.name`, or :data:`CLEAN` for the noise-free reference row."""
    n: int
    """Paired episodes (agent, model, scenario) (all clean episodes in the reference row)."""
    mean_speed: float
    """Mean ego speed of the condition's paired episodes [m/s]."""
    speed_loss: float
    """Mean of clean - noisy speed over the paired scenarios [m/s] (> 0: slower under noise)."""
    speed_loss_pct: float
    """speed_loss / mean clean speed of the paired episodes [%]."""
    loss_lo: float
    """Lower bound of the 95 % bootstrap interval of speed_loss [m/s]."""
    loss_hi: float
    """Upper bound [m/s]."""
    collisions: int
    """Episodes that ended in a collision."""
    fallback_rate: float
    """Share of driving time on the planner's fallback [-]."""
    gap_switch_rate: float
    """Gap switches per decision (``EpisodeRecord.gap_switches`` / ``decisions``) [-]."""


def _rates(records: Sequence[EpisodeRecord], step_length: float) -> tuple[int, float, float]:
    """(collisions, fallback share of time, gap switches per decision) of ``records``."""
    duration = sum(r.duration for r in records)
    decisions = sum(r.decisions for r in records)
    fallback = step_length * sum(r.fallbacks for r in records) / duration if duration > 0 else 0.0
    switches = sum(r.gap_switches for r in records) / decisions if decisions > 0 else 0.0
    return sum(1 for r in records if r.collisions > 0), fallback, switches


def _key(r: EpisodeRecord) -> tuple[str, int, str]:
    return (r.agent, r.model, r.scenario)


def _index(records: Sequence[EpisodeRecord], field: str) -> dict[tuple[str, int, str], EpisodeRecord]:
    out: dict[tuple[str, int, str], EpisodeRecord] = {}
    for r in records:
        if _key(r) in out:
            raise NoiseError(field, f"two records of {r.agent} model {r.model} on {r.scenario}")
        out[_key(r)] = r
    return out


def _condition_row(
    label: str,
    agent: str,
    condition: str,
    pairs: Sequence[tuple[EpisodeRecord, EpisodeRecord]],
    step_length: float,
    seed: int,
) -> NoiseRow:
    """The row of ``pairs`` (clean, noisy) of one agent under one condition."""
    by_scenario: dict[str, list[tuple[float, float]]] = defaultdict(list)
    density: dict[str, int] = {}
    for clean, noisy in pairs:
        by_scenario[clean.scenario].append((clean.avg_speed, noisy.avg_speed))
        density[clean.scenario] = clean.n_vehicles
    scenes = [
        PairedScenario(
            scenario=s,
            density=density[s],
            agent=float(np.mean([v[1] for v in vs])),
            baseline=float(np.mean([v[0] for v in vs])),
        )
        for s, vs in sorted(by_scenario.items())
    ]
    overall = compare(agent, CLEAN, scenes, seed=seed).overall
    clean_speed = float(np.mean([c.avg_speed for c, _ in pairs]))
    noisy_records = [nz for _, nz in pairs]
    collisions, fallback, switches = _rates(noisy_records, step_length)
    loss = -overall.mean
    return NoiseRow(
        label=label,
        agent=agent,
        condition=condition,
        n=len(pairs),
        mean_speed=float(np.mean([nz.avg_speed for nz in noisy_records])),
        speed_loss=loss,
        speed_loss_pct=100.0 * loss / clean_speed if clean_speed > 0 else float("nan"),
        loss_lo=-overall.upper,
        loss_hi=-overall.lower,
        collisions=collisions,
        fallback_rate=fallback,
        gap_switch_rate=switches,
    )


def noise_rows(
    clean: Sequence[EpisodeRecord],
    noisy: Mapping[str, Sequence[EpisodeRecord]],
    label: str = "",
    step_length: float = DEFAULT_STEP_LENGTH,
    seed: int = 0,
) -> list[NoiseRow]:
    """Per agent (in order of first appearance in ``clean``): the noise-free reference row
    (condition :data:`CLEAN`, loss 0), then one row per condition of ``noisy`` (its order),
    paired per (agent, model, scenario) with ``clean``; episodes without a counterpart are
    left out, and a condition without any pair for an agent gives no row.

    Args:
        clean: the noise-free episodes.
        noisy: condition name -> its episodes.
        label: copied into every row.
        step_length: SUMO step [s] (fallback steps -> time).
        seed: bootstrap seed.

    Raises:
        NoiseError: for two records of one (agent, model, scenario) in one set, or a
            condition named :data:`CLEAN`.
    """
    if CLEAN in noisy:
        raise NoiseError("noisy", f"{CLEAN!r} names the noise-free episodes, not a condition")
    clean_index = _index(clean, "clean")
    agents = list(dict.fromkeys(r.agent for r in clean))
    rows: list[NoiseRow] = []
    for agent in agents:
        own = [r for r in clean if r.agent == agent]
        collisions, fallback, switches = _rates(own, step_length)
        speed = float(np.mean([r.avg_speed for r in own]))
        rows.append(
            NoiseRow(label, agent, CLEAN, len(own), speed, 0.0, 0.0, 0.0, 0.0, collisions, fallback, switches)
        )
        for condition, records in noisy.items():
            index = _index(records, f"noisy[{condition}]")
            pairs = [(clean_index[k], r) for k, r in index.items() if k[0] == agent and k in clean_index]
            if pairs:
                rows.append(_condition_row(label, agent, condition, pairs, step_length, seed))
    return rows


def noise_markdown(rows: Sequence[NoiseRow]) -> str:
    """A markdown table of ``rows`` (a label column when any row has a label)."""
    labelled = any(r.label for r in rows)
    head = [
        "agent",
        "condition",
        "n",
        "mean speed [m/s]",
        "speed loss [m/s] (95 % CI)",
        "loss [%]",
        "collisions",
        "fallback time [%]",
        "gap switches / decision",
    ]
    if labelled:
        head.insert(0, "model")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        loss = "-" if r.condition == CLEAN else f"{r.speed_loss:+.2f} [{r.loss_lo:+.2f}, {r.loss_hi:+.2f}]"
        pct = "-" if r.condition == CLEAN else f"{r.speed_loss_pct:+.1f}"
        cells = [
            r.agent,
            r.condition,
            str(r.n),
            f"{r.mean_speed:.2f}",
            loss,
            pct,
            str(r.collisions),
            f"{100.0 * r.fallback_rate:.2f}",
            f"{r.gap_switch_rate:.3f}",
        ]
        if labelled:
            cells.insert(0, r.label or "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
