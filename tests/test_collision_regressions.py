"""Episodes of the evaluation in which a planner-driven ego used to collide (SUMO integration).

Each replays the same (agent, run, scenario) as the evaluation did; see docs/results.md.
"""

from __future__ import annotations

from rlselect.evaluate import EvalPlan, ScenarioRef, replay


def test_a_car_cutting_into_a_vanished_gap_no_longer_hits_the_ego() -> None:
    """eval_n30_8, random run 3: v8 cut in from the right and split the followed gap at 8.2 s;
    the ego kept its last (accelerating) trajectory until the 1-s check and hit v8 at 9.6 s.
    Now the stale trajectory is checked against the vehicles ahead and replaced."""
    trace = replay(
        "random", ScenarioRef("eval_n30_8", "random", 30, 103008), EvalPlan(episode_seconds=15.0), model=3
    )
    assert trace.metrics["collisions"] == 0
    assert trace.metrics["end_reason"] == "time_limit"
    assert trace.metrics["safety_overrides"] >= 1
