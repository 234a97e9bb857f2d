"""Where an ensemble rule leaves greedy's gap: one JSON line per deviating decision (session 7).

Drives one validation episode (``selection_rules.py``'s suite) with an ensemble rule and
writes, for every decision where the rule's gap differs from greedy's, the decision time,
the ego features and, for both gaps, the gap features (``GAP_FEATURE_NAMES``), the planned
mean speed (greedy's score) [m/s], the ensemble's mean q and the smallest advantage over
greedy's gap among the models. The last line is the episode's speed and lane changes::

    python experiments/trace_deviations.py --models runs/s6/branch runs/s3/final/options_huber \
        --rule unanimous:0 --scenario eval_n40_2 --out runs/s7/deviations.jsonl
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray
from selection_rules import (  # the sibling script
    EnsembleRuleAgent,
    check_rule,
    checkpoints_under,
    models_dir,
    validation_plan,
)

from gapplanner.records import GAP_FEATURE_NAMES
from rlselect.agents import valid_actions
from rlselect.evaluate import make_env, run_episode, sim_scenario


class DeviationTracer(EnsembleRuleAgent):
    """The rule's agent, writing a record whenever its gap is not greedy's."""

    def __init__(self, checkpoints: Sequence[Path], rule: str, sink: TextIO, scenario: str) -> None:
        super().__init__(checkpoints, rule)
        self.sink, self.scenario = sink, scenario

    @staticmethod
    def gap_record(
        obs: Mapping[str, NDArray[Any]], q: NDArray[np.float64], i: int, anchor: int, score: float
    ) -> dict[str, Any]:
        """Features, planned speed [m/s], mean q and least advantage over ``anchor`` of gap ``i``."""
        features = np.asarray(obs["gaps"])[i]
        return {
            "index": i,
            **{name: round(float(v), 3) for name, v in zip(GAP_FEATURE_NAMES, features, strict=False)},
            "planned_speed": round(score, 2),
            "q_mean": round(float(q[:, i].mean()), 2),
            "advantage_min": round(float((q[:, i] - q[:, anchor]).min()), 2),
        }

    def act(self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]) -> int:
        """The rule's action; a record when it is not greedy's (the anchor: no anchor models)."""
        if valid_actions(obs).size == 0:
            return 0
        action, q, greedy = self.decide(obs, info)
        if action != greedy:
            scores = self.greedy.scores(obs, info)
            record = {
                "scenario": self.scenario,
                "rule": self.rule,
                "time": round(float(info.get("time", 0.0)), 1),
                "ego": [round(float(v), 3) for v in np.asarray(obs["ego"])],
                "greedy": self.gap_record(obs, q, greedy, greedy, float(scores[greedy])),
                "chosen": self.gap_record(obs, q, action, greedy, float(scores[action])),
            }
            self.sink.write(json.dumps(record) + "\n")
        return action


def main() -> None:
    """CLI: trace one validation episode."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", type=models_dir, nargs="+", required=True, help="seed_* directories' parents"
    )
    parser.add_argument("--rule", required=True, help="a selection_rules.py rule, e.g. unanimous:0")
    parser.add_argument("--scenario", required=True, help="validation scenario name, e.g. eval_n40_2")
    parser.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended)")
    args = parser.parse_args()
    plan = validation_plan()
    refs = {r.name: r for r in plan.scenarios()}
    if args.scenario not in refs:
        parser.error(f"unknown --scenario {args.scenario!r}; one of {sorted(refs)}")
    checkpoints = checkpoints_under(args.models)
    try:
        check_rule(args.rule, len(checkpoints))
    except ValueError as exc:
        parser.error(f"--rule: {exc}")
    if args.out.is_dir():
        parser.error(f"--out {args.out} is a directory, not a JSON-lines file")
    env = make_env("options", plan)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as sink:
        try:
            agent = DeviationTracer(checkpoints, args.rule, sink, args.scenario)
            metrics, _ = run_episode(env, agent, sim_scenario(refs[args.scenario]))
        finally:
            env.close()
        end = {"scenario": args.scenario, "rule": args.rule, "avg_speed": float(metrics["average_speed"])}
        sink.write(json.dumps({**end, "lane_changes": int(metrics["lane_changes"])}) + "\n")


if __name__ == "__main__":
    main()
