"""What an evaluation runs: the plan, its scenarios and its units (one episode each).

A unit of work is one episode: (agent, model, scenario). ``model`` is the run seed for the
random agent, the index of the trained checkpoint for a learned agent, and 0 for the
deterministic greedy, SUMO and stay agents.

Scenarios: the random suite (``scenarios_per_n`` per density), the paper's critical scenarios,
and scenes of the tactical family (``sim.tactical_split``; ``docs/tactical.md``) drawn from its
training part and its held-out part. A tactical no-escape control is judged against two
reference runs of the same scene, which :meth:`EvalPlan.units` adds on its own: the ``stay``
agent (its mean speed) and the greedy agent (its lane changes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_KINDS, ALL_AGENT_KINDS


@dataclass(frozen=True, slots=True)
class ScenarioRef:
    """A reproducible evaluation scenario."""

    name: str
    """Unique name, e.g. ``eval_n40_3``, ``critical_boxed_in`` or a tactical scene's name
    (``tac__boxed_in__v20.00_s0.0_t2.30_d2_m1_c0``, which encodes its parameters)."""
    kind: str
    """``random`` (the density suite), ``critical`` or ``tactical``."""
    n_vehicles: int
    """Number of surrounding vehicles at the start (-1: the critical scenario's own)."""
    seed: int
    """Scenario seed (the random suite), the seed SUMO runs with (critical: -1, its own) or
    ``sim.tactical.scene_seed(name)`` (tactical)."""

    @property
    def is_control(self) -> bool:
        """A tactical no-escape control (judged against the stay and greedy runs)."""
        if self.kind != "tactical":
            return False
        from sim.tactical import parse_name

        parsed = parse_name(self.name)
        return parsed is not None and parsed[1].control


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
STAY_AGENT = "stay"
"""The reference agent of tactical controls (:data:`rlselect.agent_kinds.REFERENCE_KINDS`)."""
GREEDY_AGENT = "greedy"
"""The agent whose lane changes bound a tactical control's (``sim.tactical.CONTROL_EXTRA_CHANGES``)."""
SOLVED_MARGIN = 1.0
"""A critical scenario is solved when the ego reaches its goal without collision at an average
speed at least this much above the speed of the slow traffic it starts in [m/s]."""


@dataclass(frozen=True, slots=True)
class EvalPlan:
    """What to evaluate. Defaults: the paper's agents, densities and critical scenarios with 30
    random scenarios per density (the paper: 10) and 40 + 40 tactical scenes."""

    agents: tuple[str, ...] = tuple(AGENT_KINDS)
    n_values: tuple[int, ...] = PAPER_N_VALUES
    scenarios_per_n: int = 30
    """Random scenarios per density (the paper's suite: 10)."""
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
    tactical_train: int = 40
    """Tactical scenes drawn from the family's training part (``sim.tactical_split.sample``)."""
    tactical_held_out: int = 40
    """Tactical scenes drawn from the held-out part (never in training data)."""
    tactical_seed: int = 400_000
    """Draw seed of the training part; the held-out part is drawn with ``tactical_seed + 1``."""
    tactical_control_fraction: float = 0.25
    """Probability that a drawn tactical scene is a no-escape control, in [0, 1]."""

    def checkpoints_of(self, agent: str) -> tuple[str, ...]:
        """Checkpoint paths of ``agent`` (empty for non-learned agents)."""
        return dict(self.checkpoints).get(agent, ())

    def scenarios(self) -> list[ScenarioRef]:
        """The random suite (ordered by n, then index), the critical scenarios, then the
        tactical scenes: ``sample("train", tactical_train, tactical_seed)`` and
        ``sample("held-out", tactical_held_out, tactical_seed + 1)`` in draw order (a scene
        drawn twice is kept once, so a part can hold a scene fewer than asked)."""
        out = [
            ScenarioRef(f"eval_n{n}_{i}", "random", n, self.suite_seed + 100 * n + i)
            for n in self.n_values
            for i in range(self.scenarios_per_n)
        ]
        out += [ScenarioRef(name, "critical", -1, -1) for name in self.critical]
        return out + self.tactical_scenarios()

    def tactical_scenarios(self) -> list[ScenarioRef]:
        """The tactical scenes of :meth:`scenarios` (training part first)."""
        if self.tactical_train == 0 and self.tactical_held_out == 0:
            return []  # no sim import for plans without tactical scenes
        from sim.tactical import scene_seed
        from sim.tactical_split import sample

        drawn = sample("train", self.tactical_train, self.tactical_seed, self.tactical_control_fraction)
        drawn += sample(
            "held-out", self.tactical_held_out, self.tactical_seed + 1, self.tactical_control_fraction
        )
        out: dict[str, ScenarioRef] = {}
        for scene in drawn:
            name = scene.name
            out.setdefault(
                name, ScenarioRef(name, "tactical", scene.scenario.vehicle_count, scene_seed(name))
            )
        return list(out.values())

    def units(self) -> list[EvalUnit]:
        """Every episode of the plan: each agent's models on every scenario, then the reference
        runs of the tactical controls that the agents do not already give: ``stay`` and greedy
        (model 0) on every control scene."""
        units: list[EvalUnit] = []
        scenarios = self.scenarios()
        for agent in self.agents:
            kind = ALL_AGENT_KINDS[agent]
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
        keys = {u.key for u in units}
        for agent in (GREEDY_AGENT, STAY_AGENT):
            for sc in scenarios:
                ref = EvalUnit(agent, 0, sc)
                if sc.is_control and ref.key not in keys:
                    units.append(ref)
                    keys.add(ref.key)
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
