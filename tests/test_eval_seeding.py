"""The random agent's draws depend on (run index, scenario) only, not on scheduling."""

from __future__ import annotations

import numpy as np

from rlselect.evaluate import EvalUnit, ScenarioRef, agent_seed, build_agent


def _draws(unit: EvalUnit, n: int = 20) -> list[int]:
    agent = build_agent(unit)
    agent.reset()
    obs = {"action_mask": np.array([1, 1, 0, 1, 1, 1, 0, 1], dtype=np.int8)}
    return [agent.act(obs, {}) for _ in range(n)]


def test_random_agent_is_reproducible_per_unit_whatever_ran_before() -> None:
    unit = EvalUnit("random", 3, ScenarioRef("n40_s7", "random", 40, 7), None)
    other = EvalUnit("random", 3, ScenarioRef("n10_s1", "random", 10, 1), None)
    first = _draws(unit)
    _draws(other)  # a different episode in between, as in a worker that ran other units first
    assert _draws(unit) == first
    assert agent_seed(unit) != agent_seed(other)
    assert agent_seed(unit) != agent_seed(EvalUnit("random", 4, unit.scenario, None))
