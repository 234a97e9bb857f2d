"""The run facts of the pipeline's report (``OUT/report.md``): datasets, models, hyper-parameters,
in words.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.pipeline_settings import CollectStage, TrainStage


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
