"""How much better than greedy can a choice among the proposals be? A simulator oracle.

A diagnostic behind ``docs/decisions.md`` (rollout labels), not part of the packages. At
every decision the oracle tries every proposed gap from a snapshot of the simulation, follows
it and then the greedy agent for ``horizon`` seconds (or to the episode's end), and takes the
gap with the highest discounted return; ties within ``tolerance`` go to greedy's gap.
A restore restarts SUMO from the saved lanes, positions and speeds (``sim.world.HighwayWorld.
load_state``), so the oracle's traffic is not the unrestored episode's: ``--horizon 0`` runs
greedy with the same restores (at every decision with a choice of gaps), the reference to
compare the oracle with. That is
one step of policy improvement over greedy with exact (simulated) values: the headroom that a
learned options agent could at best reach by leaving greedy's gap. The same rollouts are the
labels of ``collect --rollout-horizon``.

Usage (repo root, the project's venv)::

    python experiments/rollout_oracle.py run --out runs/oracle/oracle.jsonl --horizon 20 --workers 2
    python experiments/selection_rules.py summary runs/oracle/oracle.jsonl

Records are the JSON lines of ``selection_rules.py`` (rule ``oracle:H``), appended per episode.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from numpy.typing import NDArray
from selection_rules import (  # the sibling script
    RecordsError,
    append_episodes,
    episode_record,
    read_records,
    suite_plan,
)

from rlselect.agents import GreedyAgent, valid_actions
from rlselect.collect import branching_env, rollout_returns
from rlselect.evaluate import ScenarioRef, make_env, run_episode, sim_scenario


class RolloutOracleAgent:
    """An evaluation agent (rlselect.agents.Agent protocol) that looks ahead in the simulator."""

    def __init__(self, env: Any, horizon: float, tolerance: float) -> None:
        """``env``: the environment the episode runs in; ``horizon`` [s]; ``tolerance``: returns
        closer than this to greedy's are ties, which greedy's gap wins [reward units]."""
        self.env = env
        self.horizon = horizon
        self.tolerance = tolerance
        self.greedy = GreedyAgent()

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]) -> int:
        """The gap with the best rollout return (the simulation is left at the decision)."""
        valid = valid_actions(obs)
        greedy = self.greedy.act(obs, info)
        if valid.size <= 1:  # no choice: no rollout, no restore
            return greedy
        if self.horizon <= 0.0:  # greedy in the oracle's world: restored where the oracle restores
            brancher = branching_env(self.env)
            brancher.restore(brancher.snapshot())
            return greedy
        returns = rollout_returns(self.env, obs, info, [int(a) for a in valid], self.horizon, self.greedy)
        best = max(returns, key=lambda a: returns[a].value)
        return best if returns[best].value > returns[greedy].value + self.tolerance else greedy


@dataclass(frozen=True)
class OracleJob:
    """One oracle episode on one scenario."""

    scenario: ScenarioRef
    horizon: float
    tolerance: float
    suite: str

    @property
    def label(self) -> str:
        """The rule's name in the records."""
        return f"oracle:{self.horizon:g}" if self.horizon > 0 else "restored_greedy"


def _episode(job: OracleJob) -> dict[str, Any]:
    env = make_env("options", suite_plan(job.suite, (("gap_speed_feature", True),)))
    try:
        agent = RolloutOracleAgent(env, job.horizon, job.tolerance)
        metrics, _ = run_episode(env, agent, sim_scenario(job.scenario))
    finally:
        env.close()
    return episode_record(job.label, job.scenario, metrics)


def run(out: Path, horizon: float, tolerance: float, workers: int, suite: str, names: Sequence[str]) -> None:
    """Every oracle episode of ``suite`` (or of the scenarios ``names``) not yet in ``out``."""
    jobs = [OracleJob(ref, horizon, tolerance, suite) for ref in suite_plan(suite).scenarios()]
    if names:
        jobs = [j for j in jobs if j.scenario.name in names]
    done = {(r["rule"], r["scenario"]) for r in read_records([out])} if out.exists() else set()
    jobs = [j for j in jobs if (j.label, j.scenario.name) not in done]
    append_episodes(_episode, jobs, out, workers, echo=True)


def main() -> None:
    """CLI: ``run``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run")
    p_run.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended)")
    p_run.add_argument("--horizon", type=float, default=20.0, help="look-ahead per gap [s]")
    p_run.add_argument("--tolerance", type=float, default=0.0, help="ties go to greedy [reward units]")
    p_run.add_argument("--workers", type=int, default=2)
    p_run.add_argument("--suite", choices=("validation", "test"), default="validation")
    p_run.add_argument("--scenarios", nargs="*", default=(), help="only these scenario names")
    args = parser.parse_args()
    if not args.horizon >= 0:
        p_run.error(f"--horizon must be >= 0 s (0: restored greedy), got {args.horizon}")
    if not args.tolerance >= 0:
        p_run.error(f"--tolerance must be >= 0, got {args.tolerance}")
    if args.workers < 1:
        p_run.error(f"--workers must be >= 1, got {args.workers}")
    unknown = sorted(set(args.scenarios) - {ref.name for ref in suite_plan(args.suite).scenarios()})
    if unknown:
        p_run.error(f"--scenarios: not in the {args.suite} suite: {', '.join(unknown)}")
    if args.out.is_dir():
        p_run.error(f"--out {args.out} is a directory, not a JSON-lines file")
    try:
        run(args.out, args.horizon, args.tolerance, args.workers, args.suite, args.scenarios)
    except RecordsError as exc:
        p_run.error(f"--out: {exc}")


if __name__ == "__main__":
    main()
