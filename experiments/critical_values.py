"""What the options models think of the critical scenarios' escape, against the simulator.

A diagnostic behind ``docs/results.md`` ("Extension"), not part of the packages. For
the first decisions of each critical scenario (driven by greedy, which never escapes) it
prints every proposal's q under each model beside its ``--horizon``-second rollout return in
the simulator (the label ``collect --rollout-horizon`` would store): does a model see the
advantage of leaving greedy's gap where there is one?

Usage (repo root, the project's venv)::

    python experiments/critical_values.py --models runs/rollout-labels/train/options \
        --out docs/data/rollout-labels/test_critical_values.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from selection_rules import checkpoints_under, load_agent, models_dir, suite_plan  # the sibling script

from rlselect.agents import GreedyAgent, valid_actions
from rlselect.collect import rollout_returns
from rlselect.evaluate import make_env, sim_scenario


def critical_values(
    models: Path, speed_feature: bool, horizon: float, decisions: int
) -> list[dict[str, Any]]:
    """One record per (critical scenario, decision): greedy's gap, q per model, rollout returns."""
    agents = [load_agent(Path(p)) for p in checkpoints_under(models)]
    plan = suite_plan("validation", (("gap_speed_feature", True),) if speed_feature else ())
    greedy = GreedyAgent()
    out: list[dict[str, Any]] = []
    for ref in (r for r in plan.scenarios() if r.kind == "critical"):
        env = make_env("options", plan)
        try:
            obs, info = env.reset(options={"scenario": sim_scenario(ref)})
            for _ in range(decisions):
                valid = [int(a) for a in valid_actions(obs)]
                chosen = greedy.act(obs, info)
                if len(valid) > 1:
                    returns = rollout_returns(env, obs, info, valid, horizon, greedy)
                    q = np.stack([m.q_values(obs) for m in agents])
                    out.append(
                        {
                            "scenario": ref.name,
                            "time": float(info.get("time", 0.0)),
                            "greedy": chosen,
                            "q": {a: [round(float(x), 3) for x in q[:, a]] for a in valid},
                            "rollout": {a: round(returns[a].value, 3) for a in valid},
                        }
                    )
                obs, _, terminated, truncated, info = env.step(chosen)
                if terminated or truncated:
                    break
        finally:
            env.close()
    return out


def main() -> None:
    """CLI."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", type=models_dir, required=True, help="dir with seed_*/checkpoints/last.pt"
    )
    parser.add_argument("--speed-feature", action="store_true", help="models use the 6th gap feature")
    parser.add_argument("--horizon", type=float, default=20.0, help="rollout length [s]")
    parser.add_argument("--decisions", type=int, default=3, help="first decisions per scenario")
    parser.add_argument("--out", type=Path, required=True, help="JSON file")
    args = parser.parse_args()
    if not args.horizon > 0:
        parser.error(f"--horizon must be > 0 s, got {args.horizon}")
    if args.decisions < 1:
        parser.error(f"--decisions must be >= 1, got {args.decisions}")
    if args.out.is_dir():
        parser.error(f"--out {args.out} is a directory, not a JSON file")
    args.out.parent.mkdir(parents=True, exist_ok=True)  # before the run, not after it
    records = critical_values(args.models, args.speed_feature, args.horizon, args.decisions)
    args.out.write_text(json.dumps(records, indent=1))
    for r in records:
        gaps = ", ".join(
            f"gap {a}: q {np.mean(r['q'][a]):.2f} (models {min(r['q'][a]):.2f}..{max(r['q'][a]):.2f}), "
            f"G {r['rollout'][a]:.2f}"
            for a in r["rollout"]
        )
        print(f"{r['scenario']} t={r['time']:.0f} greedy {r['greedy']}: {gaps}")


if __name__ == "__main__":
    main()
