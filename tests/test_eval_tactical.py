"""The tactical family in evaluation: the plan's scenes and reference runs, the records' final
positions, the judgement of pattern scenes and controls, success rates with Wilson intervals."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from rlselect.eval_episode import final_ds_text, named_ref, record_from_metrics, sim_scenario
from rlselect.eval_plan import EvalPlan, EvalUnit, ScenarioRef
from rlselect.eval_records import EpisodeRecord
from rlselect.eval_tactical import (
    ALL_PATTERNS,
    MissingReferenceError,
    SuccessRow,
    TacticalResult,
    judge_tactical,
    success_rows,
    tactical_markdown,
    wilson_interval,
)
from sim.tactical import OutcomeError, scene_name, scene_seed
from sim.tactical_patterns import TacticalParams
from sim.tactical_split import sample, scene

BOXED = TacticalParams(speed=20.0, timing=2.3)
"""A training-part boxed_in scene: the ego must end ahead of A, C and E at >= 21 m/s."""
PATTERN = scene_name("boxed_in", BOXED)
CONTROL = scene_name("boxed_in", replace(BOXED, control=True))
HELD_OUT = scene_name("trap_lane", TacticalParams(speed=18.0, timing=6.0))
PASSED = {"A": 12.0, "C": 30.0, "E": 4.0}


def _record(
    agent: str,
    scenario: str,
    *,
    avg_speed: float = 25.0,
    lane_changes: int = 0,
    collisions: int = 0,
    final_ds: dict[str, float] | None = None,
    model: int = 0,
    kind: str = "tactical",
) -> EpisodeRecord:
    return EpisodeRecord(
        agent=agent,
        model=model,
        scenario=scenario,
        kind=kind,
        n_vehicles=7,
        seed=scene_seed(scenario),
        avg_speed=avg_speed,
        distance=60.0 * avg_speed,
        duration=60.0,
        lane_changes=lane_changes,
        collisions=collisions,
        min_ttc=float("inf"),
        min_thw=1.0,
        fallbacks=0,
        total_reward=50.0,
        decisions=60,
        solved=False,
        wall_s=1.0,
        final_ds=json.dumps(final_ds) if final_ds is not None else "",
    )


def _controls(agent: str = "options", **kw: float) -> list[EpisodeRecord]:
    """The control scene: stay at 20 m/s, greedy with 1 lane change, and ``agent``'s run."""
    return [
        _record("stay", CONTROL, avg_speed=20.0),
        _record("greedy", CONTROL, avg_speed=20.0, lane_changes=1),
        _record(agent, CONTROL, **kw),  # type: ignore[arg-type]
    ]


# ----------------------------------------------------------------------------- the plan


def test_the_plan_draws_both_parts_and_adds_the_reference_runs_of_the_controls() -> None:
    plan = EvalPlan(agents=("sumo",), n_values=(10,), scenarios_per_n=1, critical=(), tactical_train=12,
                    tactical_held_out=8, tactical_seed=7)  # fmt: skip
    refs = plan.scenarios()
    tactical = [r for r in refs if r.kind == "tactical"]
    train, held = sample("train", 12, 7), sample("held-out", 8, 8)
    assert [r.name for r in tactical] == [s.name for s in (*train, *held)]
    assert all(
        r.seed == scene_seed(r.name) and r.n_vehicles == sim_scenario(r).vehicle_count for r in tactical
    )
    controls = {s.name for s in (*train, *held) if s.is_control}
    assert controls and {r.name for r in tactical if r.is_control} == controls
    units = plan.units()
    assert len({u.key for u in units}) == len(units)
    for agent in ("greedy", "stay"):  # neither is among the plan's agents
        assert {u.scenario.name for u in units if u.agent == agent} == controls
    assert sum(u.agent == "sumo" for u in units) == len(refs)
    again = EvalPlan(agents=("greedy", "stay"), n_values=(), critical=(), tactical_train=12,
                     tactical_held_out=8, tactical_seed=7).units()  # fmt: skip
    assert len(again) == 2 * len(tactical)  # agents that are references already: no second run


def test_a_plan_without_tactical_scenes_keeps_the_paper_suite() -> None:
    plan = EvalPlan(scenarios_per_n=10, tactical_train=0, tactical_held_out=0)
    assert [r.kind for r in plan.scenarios()] == ["random"] * 80 + ["critical"] * 2
    assert not any(u.agent == "stay" for u in replace(plan, agents=("greedy",)).units())


def test_tactical_scene_refs_resolve_to_the_generated_scenario() -> None:
    ref = named_ref(PATTERN)
    assert ref.kind == "tactical" and ref.seed == scene_seed(PATTERN)
    assert sim_scenario(ref) == scene("boxed_in", BOXED).scenario
    with pytest.raises(ValueError, match="not a tactical scene name"):
        sim_scenario(ScenarioRef("eval_n10_0", "tactical", 10, 1))


def test_plan_checks_name_bad_tactical_settings() -> None:
    from rlselect.eval_checks import PlanError, check_plan

    base = EvalPlan(agents=("greedy",), n_values=(), critical=(), tactical_train=1, tactical_held_out=0)
    bad = [("tactical_train", -1, "--tactical-train"), ("tactical_seed", 1.5, "--tactical-seed"),
           ("tactical_control_fraction", 1.5, "--tactical-control-fraction")]  # fmt: skip
    for field, value, flag in bad:
        with pytest.raises(PlanError, match=f"^{flag}: must be"):
            changes: dict[str, Any] = {field: value}
            check_plan(replace(base, **changes))
    check_plan(base)


# ----------------------------------------------------------------------------- the records


def test_final_ds_holds_the_judged_vehicles_and_a_vehicle_that_left_counts_as_ahead() -> None:
    final_s = {"ego": 1500.0, "A": 1488.0, "C": 1470.0, "E": 3000.0, "B": 900.0}  # E left at the road's end
    text = final_ds_text(named_ref(PATTERN), final_s)
    assert json.loads(text) == {"A": 12.0, "C": 30.0, "E": -1500.0}
    assert final_ds_text(named_ref(CONTROL), final_s) == ""  # controls judge no positions
    assert final_ds_text(ScenarioRef("eval_n10_0", "random", 10, 1), final_s) == ""
    assert final_ds_text(named_ref(PATTERN), {"ego": 1500.0, "A": 1.0}) == ""  # incomplete: judged as missing


def test_record_from_metrics_fills_final_ds_and_keeps_solved_for_critical_scenes() -> None:
    metrics = {"collisions": 0, "average_speed": 28.0, "goal_reached": True, "distance": 1680.0,
               "duration": 60.0, "lane_changes": 2, "min_ttc": 3.0, "min_thw": 1.2, "planner_fallbacks": 0,
               "total_reward": 55.0, "decisions": 40,
               "final_s": {"ego": 2000.0, "A": 1900.0, "C": 1950.0, "E": 1990.0}}  # fmt: skip
    ref = named_ref(PATTERN)
    rec = record_from_metrics(EvalUnit("greedy", 0, ref), sim_scenario(ref), metrics, 1.0)
    assert rec.kind == "tactical" and not rec.solved
    assert rec.final_ds_map() == {"A": 100.0, "C": 50.0, "E": 10.0}


def test_records_stored_before_final_ds_still_load() -> None:
    data = _record("greedy", PATTERN).to_json()
    del data["final_ds"]
    assert EpisodeRecord.from_json(data).final_ds == ""


def test_final_ds_survives_the_episodes_csv(tmp_path: Path) -> None:
    from rlselect.eval_records import read_episodes_csv
    from rlselect.eval_summary import write_results

    records = [_record("options", PATTERN, avg_speed=27.0, final_ds=PASSED), *_controls(avg_speed=19.9)]
    _, files = write_results(records, tmp_path)
    back = read_episodes_csv(files.episodes_csv)  # in the CSV's own order

    def by_unit(recs: list[EpisodeRecord]) -> dict[tuple[str, str], dict[str, float]]:
        return {(r.agent, r.scenario): r.final_ds_map() for r in recs}

    assert by_unit(back) == by_unit(records) and len(back) == len(records)
    assert sorted(judge_tactical(back), key=str) == sorted(judge_tactical(records), key=str)


# ----------------------------------------------------------------------------- judging


def test_a_pattern_success_and_each_way_to_fail() -> None:
    records = [
        _record("options", PATTERN, avg_speed=27.0, final_ds=PASSED),
        _record("options", PATTERN, avg_speed=27.0, final_ds=PASSED, collisions=1, model=1),
        _record("options", PATTERN, avg_speed=27.0, final_ds={**PASSED, "C": -3.0}, model=2),
        _record("options", PATTERN, avg_speed=20.5, final_ds=PASSED, model=3),
    ]
    results = judge_tactical(records)
    assert [r.success for r in results] == [True, False, False, False]
    first = results[0]
    assert (first.pattern, first.split, first.control, first.failures) == ("boxed_in", "train", False, ())
    assert "collision" in results[1].failures[0]
    assert results[2].failures == ("not ahead of ['C']",)
    assert results[3].failures == ("mean speed 20.50 m/s < 21.00 m/s",)


def test_a_pattern_record_without_final_positions_is_a_typed_error() -> None:
    with pytest.raises(OutcomeError, match=f"{PATTERN}.*final_ds lacks"):
        judge_tactical([_record("options", PATTERN, final_ds=None)])


def test_controls_are_judged_against_the_stay_and_greedy_runs() -> None:
    ok = judge_tactical(_controls(avg_speed=19.85, lane_changes=2))  # 99.25 % of staying, greedy's + 1
    assert [(r.agent, r.success) for r in ok] == [("greedy", True), ("options", True)]  # stay is not judged
    slow = judge_tactical(_controls(avg_speed=19.7))
    assert slow[-1].failures == ("mean speed 19.70 m/s < 19.80 m/s (99 % of staying)",)
    busy = judge_tactical(_controls(lane_changes=3))
    assert busy[-1].failures == ("3 lane changes > 2 (greedy's + 1)",)
    assert not judge_tactical(_controls(collisions=1))[-1].success


@pytest.mark.parametrize("missing", ["stay", "greedy"])
def test_a_control_without_its_reference_run_names_the_scene(missing: str) -> None:
    records = [r for r in _controls() if r.agent != missing]
    with pytest.raises(MissingReferenceError, match=f"{CONTROL}.*'{missing}' reference run") as info:
        judge_tactical(records)
    assert info.value.scene == CONTROL and info.value.agent == missing


def test_only_tactical_records_are_judged_and_the_held_out_split_is_read_from_the_name() -> None:
    records = [
        _record("greedy", "eval_n10_0", kind="random"),
        _record("options", HELD_OUT, avg_speed=23.0, final_ds={"A1": 5.0, "T": 2.0}),
    ]
    (result,) = judge_tactical(records)
    assert (result.pattern, result.split, result.success) == ("trap_lane", "held-out", True)


# ----------------------------------------------------------------------------- rates


def test_wilson_interval_matches_the_textbook_values() -> None:
    """8 of 10: [0.4902, 0.9433] (Brown, Cai and DasGupta 2001; any statistics table)."""
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(3, 2)


def _result(agent: str, pattern: str, split: str, control: bool, success: bool) -> TacticalResult:
    return TacticalResult(agent, 0, f"{pattern}-{split}", pattern, split, control, success, (), 0, 20.0)


def test_success_rows_per_pattern_and_over_all_patterns() -> None:
    results = [_result("options", "boxed_in", "held-out", False, i < 8) for i in range(10)]
    results += [_result("options", "trap_lane", "held-out", False, i < 1) for i in range(2)]
    results += [_result("options", "boxed_in", "held-out", True, True) for _ in range(3)]
    results += [_result("greedy", "boxed_in", "train", False, False)]
    rows = success_rows(results)
    keys = [(r.agent, r.pattern, r.split, r.control) for r in rows]
    assert keys == [
        ("greedy", "boxed_in", "train", False),
        ("greedy", ALL_PATTERNS, "train", False),
        ("options", "boxed_in", "held-out", False),
        ("options", "trap_lane", "held-out", False),
        ("options", ALL_PATTERNS, "held-out", False),
        ("options", "boxed_in", "held-out", True),
        ("options", ALL_PATTERNS, "held-out", True),
    ]
    boxed = rows[2]
    assert (boxed.n, boxed.successes, boxed.rate) == (10, 8, 0.8)
    assert (boxed.lo, boxed.hi) == pytest.approx(wilson_interval(8, 10))
    assert (rows[4].n, rows[4].successes) == (12, 9)
    text = tactical_markdown(rows)
    assert text.count("\n") == 2 + len(rows)
    assert "| AQL-MAP options | held-out | patterns | boxed_in | 10 | 8 | 80 % | [49, 94] % |" in text
    assert "**all**" in text and tactical_markdown([]) == ""
    assert isinstance(rows[0], SuccessRow)


# ----------------------------------------------------------------------------- SUMO


@pytest.mark.sumo
def test_greedy_and_stay_on_a_control_and_a_pattern_scene_in_sumo(tmp_path: Path) -> None:
    """Two training scenes (seed 1, half controls): a slow_platoon control and a brake_to_merge
    scene. Greedy keeps its lane in brake_to_merge (no gap is faster in the short term) and fails
    it for not passing P, Q and S; it passes the control, judged against the stay run."""
    from rlselect.evaluate import run_evaluation

    plan = EvalPlan(agents=("greedy",), n_values=(), critical=(), tactical_train=2, tactical_held_out=0,
                    tactical_seed=1, tactical_control_fraction=0.5)  # fmt: skip
    report = run_evaluation(plan, tmp_path / "eval", workers=0, progress=False)
    assert report.failed == () and len(report.records) == 3  # greedy x 2, stay on the control
    stay = next(r for r in report.records if r.agent == "stay")
    assert stay.lane_changes == 0 and stay.collisions == 0 and stay.final_ds == ""
    pattern = next(r for r in report.records if r.agent == "greedy" and r.scenario.startswith("tac__brake"))
    assert set(pattern.final_ds_map()) == {"P", "Q", "S"}
    results = {r.pattern: r for r in judge_tactical(report.records)}
    assert set(results) == {"slow_platoon", "brake_to_merge"}
    assert results["slow_platoon"].control and results["slow_platoon"].success
    brake = results["brake_to_merge"]
    assert not brake.success and any(f.startswith("not ahead of") for f in brake.failures)
