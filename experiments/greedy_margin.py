"""The options agent anchored to greedy: it leaves greedy's gap only for a q advantage > m.

A diagnostic of session 12 (``docs/results.md``, "Session 12"), not part of the packages. Each
model of the options agent acts alone, as in the evaluation's protocol, with

    a = argmax_a q(a)   if  q(argmax) - q(g) > margin,   else  g   (g: the greedy agent's gap)

so that near-ties between gaps go to greedy's choice; margin 0 is the evaluated options agent
(its plain argmax). The episodes run through the product's evaluation
(``rlselect.evaluate.run_evaluation`` with this agent built in place of the options agent:
parallel, resumable, one unit file per episode), so ``python -m rlselect report OUT`` gives
the tables, the paired comparison and the figures. Baseline units copied into ``OUT/units``
first are reused, as by ``evaluate``.

    python experiments/greedy_margin.py --out runs/s12/margin/val_0.15 --margin 0.15 \\
        --models runs/s11/mixbox --suite validation
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rlselect.agents import (
    AGENT_KINDS,
    Agent,
    GreedyAgent,
    QAgent,
    load_learned_agent,
    masked_argmax,
    valid_actions,
)
from rlselect.evaluate import EvalPlan, EvalUnit, build_agent, run_evaluation, run_unit_in_sim, write_results
from rlselect.report import write_figures_and_report

SUITES: Mapping[str, Mapping[str, int]] = {
    "validation": {"suite_seed": 200_000, "scenarios_per_n": 6},
    "test": {"suite_seed": 100_000, "scenarios_per_n": 10},
}
"""The validation suite of sessions 3-11 and the evaluation's test suite."""


class GreedyMarginAgent:
    """One options model that keeps greedy's gap unless its best gap is ``margin`` better in q."""

    def __init__(self, model: QAgent, margin: float) -> None:
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}")
        self.model, self.margin, self.greedy = model, float(margin), GreedyAgent()

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> int:
        """The model's argmax if it beats greedy's gap by more than the margin, else greedy's."""
        if valid_actions(obs).size == 0:
            return 0
        q = self.model.q_values(obs)
        best = masked_argmax(q, np.asarray(obs["action_mask"]))
        if self.margin == 0.0:
            return best
        g = self.greedy.act(obs, info)
        return best if q[best] - q[g] > self.margin else g


def build(unit: EvalUnit, margin: float) -> Agent:
    """The unit's agent: the margin agent for an options model, :func:`build_agent` otherwise."""
    if unit.agent != "options" or unit.checkpoint is None:
        return build_agent(unit)
    return GreedyMarginAgent(load_learned_agent(unit.checkpoint), margin)


def main() -> None:
    """Parse the arguments, run the episodes not yet stored, write results and the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="evaluation directory (created / resumed)")
    parser.add_argument("--margin", type=float, required=True, help="q advantage to leave greedy's gap")
    parser.add_argument("--models", type=Path, required=True, help="dir with seed_*/checkpoints/last.pt")
    parser.add_argument("--suite", choices=sorted(SUITES), default="validation")
    parser.add_argument(  # highlevel: a learned agent whose checkpoints this script does not take
        "--agents",
        nargs="+",
        default=["greedy", "options"],
        choices=[a for a in AGENT_KINDS if a != "highlevel"],
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (0: in this one)")
    args = parser.parse_args()
    if not args.margin >= 0:
        parser.error(f"--margin must be >= 0, got {args.margin}")
    if args.workers < 0:
        parser.error(f"--workers must be >= 0, got {args.workers}")
    if not args.models.is_dir():
        parser.error(f"--models {args.models}: not an existing directory")
    checkpoints = tuple(sorted(str(p) for p in args.models.glob("seed_*/checkpoints/last.pt")))
    if not checkpoints:
        parser.error(f"--models: no seed_*/checkpoints/last.pt under {args.models}")
    plan = EvalPlan(agents=tuple(args.agents), checkpoints=(("options", checkpoints),), **SUITES[args.suite])
    runner = functools.partial(run_unit_in_sim, build=functools.partial(build, margin=args.margin))
    report = run_evaluation(plan, args.out, workers=args.workers, runner=runner, progress=False)
    summary, files = write_results(report.records, args.out, plan, extra={"greedy_margin": args.margin})
    written = [*files.paths(), *write_figures_and_report(summary, args.out)]
    print(json.dumps({"episodes": len(report.records), "ran": report.ran, "failed": len(report.failed),
                      "wall_s": round(report.wall_s, 1), "files": [str(p) for p in written]}))  # fmt: skip


if __name__ == "__main__":
    main()
