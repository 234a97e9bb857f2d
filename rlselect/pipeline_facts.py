"""The run facts of the pipeline's report (``OUT/report.md``): datasets, models, hyper-parameters,
in words.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.pipeline_settings import (
    NOISY_DATASET,
    CollectStage,
    EvalStage,
    ExperimentConfig,
    TrainStage,
    noise_agents,
    trains_noisy_model,
)


def _steady_text(c: CollectStage) -> str:
    parts = [f"{c.steady_fraction:.0%} steady-traffic scenes"] if c.steady_fraction > 0 else []
    if c.boxed_fraction > 0:
        parts.append(f"{c.boxed_fraction:.0%} boxed steady scenes")
    if parts and c.steady_episode_duration is not None:
        parts.append(f"steady scenes in {c.steady_episode_duration:g}-s episodes")
    if c.tactical_fraction > 0:
        parts.append(f"{c.tactical_fraction:.0%} tactical scenes of the training part")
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


def tau_text(s: TrainStage) -> str:
    """The target-network rate(s): one value, or the options / high-level pair when they differ."""
    if s.highlevel_tau is None or s.highlevel_tau == s.tau:
        return f"tau {s.tau:g}"
    return f"tau {s.tau:g} (options) / {s.highlevel_tau:g} (high-level)"


def dataset_facts(c: CollectStage, sizes: Mapping[str, int]) -> dict[str, str]:
    facts: dict[str, str] = {}
    if "options" in sizes:
        facts["options dataset"] = f"{sizes['options']} transitions ({options_data_description(c)})"
    if "highlevel" in sizes:
        facts["high-level dataset"] = (
            f"{sizes['highlevel']} transitions (persistent pseudo-random policy, "
            f"p_keep = {c.persistence}{_steady_text(c)})"
        )
    return facts


def train_facts(out: Path, checkpoints: Mapping[str, Sequence[str]]) -> dict[str, str]:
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


def tactical_text(e: EvalStage) -> str:
    """The tactical scenes of the main evaluation, in words."""
    if e.tactical_train == 0 and e.tactical_held_out == 0:
        return "none"
    return (
        f"{e.tactical_train} of the training part (seed {e.tactical_seed}), {e.tactical_held_out} of the "
        f"held-out part (seed {e.tactical_seed + 1}), {e.tactical_control_fraction:.0%} no-escape controls"
    )


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def noise_facts(cfg: ExperimentConfig, out: Path, episodes: int, noisy_size: int | None) -> dict[str, str]:
    """The noise stage's run facts: conditions, reduced suite, agents, the noisy-data models."""
    noise = cfg.noise
    if noise is None:
        return {}
    levels = ", ".join(noise.levels) + (
        " (Kalman tracker on, and off: <level>-raw)" if noise.tracker_off else ""
    )
    facts = {
        "noise conditions": f"{levels}; noise-free baseline 'none'",
        "noise suite": f"n in {list(cfg.evaluate.n_values)}, {_count(noise.scenarios_per_n, 'scenario')} "
        f"each, the critical scenarios, {noise.tactical_held_out} held-out tactical scenes; agents "
        + ", ".join(AGENT_LABELS.get(a, a) for a in noise_agents(cfg))
        + f", the first {_count(noise.models, 'model')} of each learned agent; {episodes} episodes",
    }
    if trains_noisy_model(cfg) and noisy_size is not None:
        facts["noisy options dataset"] = (
            f"{noisy_size} transitions at noise level {noise.train_level} (tracker on), seed "
            f"{cfg.collect.seed + 2}, otherwise as the options dataset ({out / 'data' / NOISY_DATASET})"
        )
        facts["noisy-data options models"] = f"{noise.models}, trained as the options agent's models"
    return facts


MIDDLE_NOISE_MAX_LOSS_PCT = 5.0
"""Target of issue 23: at the middle noise level (tracker on) the options agent loses at most this
much of its noise-free mean speed [%], with no collision."""


def noise_targets(rows: Sequence[Any]) -> list[str]:
    """The middle-noise target for every options row under ``middle`` (``rlselect.eval_noise.
    NoiseRow``): met, or missed by how much."""
    lines = []
    for row in rows:
        if row.agent != "options" or row.condition != "middle":
            continue
        who = row.label or AGENT_LABELS["options"]
        excess = row.speed_loss_pct - MIDDLE_NOISE_MAX_LOSS_PCT
        verdict = "met" if excess <= 0 else f"missed by {excess:.1f} points" if math.isfinite(excess) else "?"
        loss = f"speed loss {row.speed_loss_pct:.1f} % (target <= {MIDDLE_NOISE_MAX_LOSS_PCT:g} %: {verdict})"
        crashes = f"{row.collisions} collisions (target 0: {'met' if row.collisions == 0 else 'missed'})"
        lines.append(f"- middle noise, tracker on, {who}: {loss}, {crashes}")
    return lines


def noise_section(table: str, rows: Sequence[Any] = ()) -> str:
    """The report's noise section: what the table compares, ``table``
    (``rlselect.eval_noise.noise_markdown``), then the middle-noise target (:func:`noise_targets`)
    of ``rows``."""
    targets = noise_targets(rows)
    return (
        "Every agent on the reduced suite under each sensor-noise condition, paired per (agent, model, "
        "scenario) against the same episodes without noise (OUT/noise/none); 'options (noisy data)' is "
        "the options agent trained on the noisy dataset, paired against its own noise-free episodes "
        "(OUT/noise/none-noisy-data). Per-run records: OUT/noise/<run>/units/; the rows: "
        "OUT/noise/summary.json.\n\n" + table + ("\n" + "\n".join(targets) + "\n" if targets else "")
    )
