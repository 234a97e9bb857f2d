"""What an evaluation runs: the plan, its scenarios and its units (one episode each).

A unit of work is one episode: (agent, model, scenario). ``model`` is the run seed for the
random agent, the index of the trained checkpoint for a learned agent, and 0 for the
deterministic greedy and SUMO agents.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_KINDS


@dataclass(frozen=True, slots=True)
class ScenarioRef:
    """A reproducible evaluation scenario."""

    name: str
    """Unique name, e.g. ``n40_s3`` or ``critical_boxed_in``."""
    kind: str
    """``random`` (the density suite) or ``critical``."""
    n_vehicles: int
    """Number of surrounding vehicles at the start."""
    seed: int
    """Scenario seed (the random suite) or the seed SUMO runs with (critical)."""


@dataclass(frozen=True, slots=True)
class EvalUnit:
    """One episode to run."""

    agent: str
    model: int
    scenario: ScenarioRef
    checkpoint: str | None = None
    """Checkpoint path of a learned agent's model ``model``; ``None`` otherwise."""

    @property
    def key(self) -> str:
        """Stable identity, also the unit's file name stem."""
        return f"{self.agent}/m{self.model:03d}/{self.scenario.name}"


PAPER_N_VALUES: tuple[int, ...] = (10, 20, 30, 40, 50, 60, 70, 80)
CRITICAL_SCENARIOS: tuple[str, ...] = ("critical_boxed_in", "critical_brake_to_merge")
"""sim's names of the paper's two critical scenarios (its figures "7 cars" and "3 cars")."""
SOLVED_MARGIN = 1.0
"""A critical scenario is solved when the ego reaches its goal without collision at an average
speed at least this much above the speed of the slow traffic it starts in [m/s]."""


@dataclass(frozen=True, slots=True)
class EvalPlan:
    """What to evaluate. Defaults are the paper's suite."""

    agents: tuple[str, ...] = tuple(AGENT_KINDS)
    n_values: tuple[int, ...] = PAPER_N_VALUES
    scenarios_per_n: int = 10
    suite_seed: int = 100_000
    """Seed base of the random suite: scenario i of density n has seed suite_seed + 100 n + i
    (with the default, exactly ``sim.scenarios.evaluation_suite``)."""
    critical: tuple[str, ...] = CRITICAL_SCENARIOS
    random_runs: int = 10
    """Runs (seeds) of the random agent."""
    checkpoints: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """Per learned agent, its checkpoint paths (one per training seed)."""
    episode_seconds: float = 60.0
    """Simulated length of a random-suite episode [s]; the critical scenarios bring their own
    time limit and goal distance (sim.scenarios)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Extra ``sim.HighwayConfig`` fields applied to every episode."""

    def checkpoints_of(self, agent: str) -> tuple[str, ...]:
        """Checkpoint paths of ``agent`` (empty for non-learned agents)."""
        return dict(self.checkpoints).get(agent, ())

    def scenarios(self) -> list[ScenarioRef]:
        """The random suite (ordered by n, then index) followed by the critical scenarios."""
        out = [
            ScenarioRef(f"eval_n{n}_{i}", "random", n, self.suite_seed + 100 * n + i)
            for n in self.n_values
            for i in range(self.scenarios_per_n)
        ]
        out += [ScenarioRef(name, "critical", -1, -1) for name in self.critical]
        return out

    def units(self) -> list[EvalUnit]:
        """Every episode of the plan."""
        units: list[EvalUnit] = []
        scenarios = self.scenarios()
        for agent in self.agents:
            kind = AGENT_KINDS[agent]
            if kind.learned:
                ckpts = self.checkpoints_of(agent)
                if not ckpts:
                    raise ValueError(f"learned agent {agent!r} has no checkpoints in the plan")
                models: list[tuple[int, str | None]] = list(enumerate(ckpts))
            elif kind.stochastic:
                models = [(r, None) for r in range(self.random_runs)]
            else:
                models = [(0, None)]
            for m, ckpt in models:
                units += [EvalUnit(agent, m, sc, ckpt) for sc in scenarios]
        return units

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict."""
        d = asdict(self)
        d["checkpoints"] = {a: list(p) for a, p in self.checkpoints}
        d["env_overrides"] = dict(self.env_overrides)
        return d


def with_checkpoints(plan: EvalPlan, checkpoints: Mapping[str, Sequence[str | Path]]) -> EvalPlan:
    """``plan`` with the learned agents' checkpoint lists replaced."""
    merged = dict(plan.checkpoints)
    merged.update({a: tuple(str(p) for p in ps) for a, ps in checkpoints.items()})
    return replace(plan, checkpoints=tuple(sorted(merged.items())))
