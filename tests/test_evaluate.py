"""Evaluation harness: units, resume, aggregation, CSV / JSON / PNG outputs (Ray: test_evaluate_ray.py)."""

from __future__ import annotations

import functools
import json
import math
import os
import zlib
from pathlib import Path
from typing import Any

import pytest

from rlselect.agents import valid_actions
from rlselect.evaluate import (
    ALL_DENSITIES,
    EpisodeRecord,
    EvalPlan,
    EvalUnit,
    UnitStore,
    aggregate,
    load_summary,
    paired_rows,
    read_episodes_csv,
    run_evaluation,
    run_unit_in_sim,
    write_results,
)
from rlselect.plots import write_plots
from rlselect.report import ReportContext, claim_checks, write_report

BASE = {"random": 20.0, "sumo": 22.0, "greedy": 23.0, "highlevel": 25.0, "options": 26.0}


def fake_runner(unit: EvalUnit, plan: EvalPlan, cache: dict[str, Any]) -> EpisodeRecord:
    """A deterministic stand-in for SUMO (module level: Ray workers import it)."""
    crash_marker = dict(plan.env_overrides).get("crash_marker")
    if crash_marker and unit.key == "greedy/m000/eval_n10_0" and not Path(crash_marker).exists():
        Path(crash_marker).write_text("crashed once")
        os._exit(3)  # a worker dying mid-episode
    cache.setdefault("episodes", 0)
    cache["episodes"] += 1
    jitter = zlib.crc32(unit.key.encode()) % 100 / 100.0
    n = max(unit.scenario.n_vehicles, 0)
    speed = BASE[unit.agent] - 0.05 * n + jitter
    critical = unit.scenario.kind == "critical"
    return EpisodeRecord(
        agent=unit.agent,
        model=unit.model,
        scenario=unit.scenario.name,
        kind=unit.scenario.kind,
        n_vehicles=unit.scenario.n_vehicles,
        seed=unit.scenario.seed,
        avg_speed=speed,
        distance=speed * 30.0,
        duration=30.0,
        lane_changes=1,
        collisions=0,
        min_ttc=float("inf"),
        min_thw=1.5,
        fallbacks=0,
        total_reward=30.0 * speed / 30.0,
        decisions=30,
        solved=critical and unit.agent == "options",
        wall_s=0.0,
    )


def _plan(**kw: Any) -> EvalPlan:
    defaults: dict[str, Any] = dict(
        n_values=(10, 40),
        scenarios_per_n=2,
        random_runs=2,
        checkpoints=(("highlevel", ("a.pt", "b.pt")), ("options", ("a.pt", "b.pt"))),
        tactical_train=0,
        tactical_held_out=0,
    )
    defaults.update(kw)
    return EvalPlan(**defaults)


def test_plan_units_cover_every_agent_model_and_scenario() -> None:
    plan = _plan()
    scenarios = plan.scenarios()
    assert [s.name for s in scenarios] == [
        "eval_n10_0",
        "eval_n10_1",
        "eval_n40_0",
        "eval_n40_1",
        "critical_boxed_in",
        "critical_brake_to_merge",
    ]
    units = plan.units()
    per_agent = {a: sum(u.agent == a for u in units) for a in plan.agents}
    assert per_agent == {"random": 12, "greedy": 6, "sumo": 6, "highlevel": 12, "options": 12}
    assert len({u.key for u in units}) == len(units)
    with pytest.raises(ValueError, match="checkpoints"):
        EvalPlan(agents=("options",)).units()
    ckpts = (("highlevel", ("x",) * 10), ("options", ("x",) * 10))
    paper = EvalPlan(checkpoints=ckpts, scenarios_per_n=10, tactical_train=0, tactical_held_out=0)
    assert len(paper.scenarios()) == 82  # the paper's 80 + 2 critical
    full = EvalPlan(checkpoints=ckpts)  # the default suite: 30 per density, 40 + 40 tactical scenes
    kinds = [s.kind for s in full.scenarios()]
    assert kinds.count("random") == 240 and kinds.count("critical") == 2 and kinds.count("tactical") == 80


def test_in_process_evaluation_resumes_from_its_stored_units(tmp_path: Path) -> None:
    """``--workers 0``; on Ray: tests/test_evaluate_ray.py."""
    out = tmp_path / "eval"
    plan = _plan()
    report = run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False)
    assert report.failed == ()
    assert len(report.records) == len(plan.units()) == report.ran
    store = UnitStore(out)
    victims = plan.units()[:3]
    for u in victims:
        store.path(u).unlink()
    store.path(plan.units()[3]).write_text("{ torn")  # a corrupt unit is rerun, not trusted
    again = run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False)
    assert again.ran == 4
    assert len(again.records) == len(plan.units())
    assert sorted(r.to_json()["scenario"] for r in again.records) == sorted(
        u.scenario.name for u in plan.units()
    )


def test_reduced_evaluation_writes_csv_json_png_and_report(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    plan = _plan()
    report = run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False)
    summary, files = write_results(report.records, out, plan)
    plots = write_plots(summary, out)
    for p in (
        files.episodes_csv,
        files.speed_csv,
        files.critical_csv,
        files.summary_json,
        plots.speed,
        plots.critical,
    ):
        assert p.is_file() and p.stat().st_size > 0, p
    assert plots.speed.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = files.speed_csv.read_text().splitlines()[0].split(",")
    assert {
        "agent",
        "n_vehicles",
        "speed_mean",
        "speed_std_models",
        "collisions",
        "lane_changes_mean",
        "fallbacks_mean",
    } <= set(header)
    crit_header = files.critical_csv.read_text().splitlines()[0].split(",")
    assert {"scenario", "speed_mean", "duration_mean", "solved_fraction"} <= set(crit_header)
    loaded = load_summary(files.summary_json)
    assert loaded == summary
    from_csv = read_episodes_csv(files.episodes_csv)  # typed again, booleans included

    def key(r: EpisodeRecord) -> tuple[str, int, str]:
        return (r.agent, r.model, r.scenario)

    assert sorted(map(key, from_csv)) == sorted(map(key, report.records))
    for a, b in zip(sorted(from_csv, key=key), sorted(report.records, key=key), strict=True):
        assert (a.solved, a.lane_changes, a.kind) == (b.solved, b.lane_changes, b.kind)
        assert a.avg_speed == pytest.approx(b.avg_speed, rel=1e-5)
    false_text = {**report.records[0].to_json(), "solved": "False"}
    assert EpisodeRecord.from_json(false_text).solved is False
    assert json.loads(files.summary_json.read_text())["plan"]["n_values"] == [10, 40]
    row = summary.speed_of("random", 10)
    assert row is not None and row.models == 2 and row.episodes == 4
    # per-model means, then mean and std over models
    per_model = [
        sum(
            r.avg_speed for r in report.records if r.agent == "random" and r.model == m and r.n_vehicles == 10
        )
        / 2
        for m in (0, 1)
    ]
    assert row.speed_mean == pytest.approx(sum(per_model) / 2)
    assert row.speed_std_models == pytest.approx(abs(per_model[0] - per_model[1]) / 2)
    md = write_report(
        summary,
        out / "report.md",
        ReportContext(figures=(("speed", plots.speed), ("critical", plots.critical))),
    )
    text = md.read_text()
    assert "](speed_vs_density.png)" in text and "| 40 |" in text
    checks = {c: h for c, h, _ in claim_checks(summary)}
    assert all(checks.values()), checks
    assert files.paired_csv is not None and "options minus" in text


def test_report_cli_reaggregates_stored_units(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rlselect.cli import main

    out = tmp_path / "eval"
    plan = _plan()
    run_evaluation(plan, out, workers=0, runner=fake_runner, progress=False)
    assert main(["report", str(out), "--title", "Refreshed"]) == 0
    written = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert written["episodes"] == len(plan.units())
    report = (out / "report.md").read_text()
    assert report.startswith("# Refreshed") and "paired by scenario" in report
    assert (out / "paired.csv").read_text().startswith("agent,n_vehicles,diff_mean,ci95")
    assert load_summary(out / "summary.json").paired_of("greedy", ALL_DENSITIES) is not None
    assert main(["report", str(tmp_path / "empty")]) == 2


def test_aggregate_counts_collisions_and_critical_solutions() -> None:
    plan = _plan(agents=("greedy", "options"))
    recs = [fake_runner(u, plan, {}) for u in plan.units()]
    recs[0] = EpisodeRecord(**{**recs[0].to_json(), "collisions": 1, "min_ttc": 0.5})
    summary = aggregate(recs)
    greedy = next(t for t in summary.totals if t.agent == "greedy")
    assert greedy.collisions == 1 and greedy.min_ttc == 0.5
    crit = summary.critical_of("options", "critical_boxed_in")
    assert crit is not None and crit.solved_fraction == 1.0 and crit.runs == 2


@pytest.mark.sumo
def test_reduced_sumo_evaluation_cli_writes_csv_json_png(tmp_path: Path) -> None:
    """``python -m rlselect evaluate`` on real SUMO: 3 agents, 1 random + 1 critical scenario."""
    from rlselect.cli import main

    out = tmp_path / "eval"
    argv = ["evaluate", "--out", str(out), "--agents", "random", "greedy", "sumo",
            "--n-values", "20", "--scenarios-per-n", "1", "--random-runs", "1",
            "--critical", "critical_brake_to_merge", "--episode-seconds", "8",
            "--tactical-train", "0", "--tactical-held-out", "0", "--workers", "0",
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    for name in ("episodes.csv", "speed_by_n.csv", "critical.csv", "summary.json",
                 "speed_vs_density.png", "critical.png", "report.md"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    summary = load_summary(out / "summary.json")
    for agent in ("random", "greedy", "sumo"):
        row = summary.speed_of(agent, 20)
        assert row is not None and 0.0 < row.speed_mean < 40.0
        assert summary.critical_of(agent, "critical_brake_to_merge") is not None
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 6
    assert main(argv) == 0  # resumed: nothing left to run
    assert json.loads((out / "summary.json").read_text())["episodes"] == 6


class _LastProposal:
    """A stand-in agent variant: always the last proposed gap; counts its decisions."""

    def __init__(self) -> None:
        self.decisions = 0

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Any, info: Any) -> int:
        self.decisions += 1
        return int(valid_actions(obs)[-1])


@pytest.mark.sumo
def test_a_custom_agent_builder_runs_through_the_sumo_runner(tmp_path: Path) -> None:
    built: list[tuple[str, _LastProposal]] = []

    def build(unit: EvalUnit) -> _LastProposal:
        built.append((unit.key, _LastProposal()))
        return built[-1][1]

    plan = EvalPlan(agents=("greedy",), n_values=(20,), scenarios_per_n=2, critical=(), episode_seconds=6.0,
                    tactical_train=0, tactical_held_out=0)  # fmt: skip
    runner = functools.partial(run_unit_in_sim, build=build)
    report = run_evaluation(plan, tmp_path / "eval", workers=0, runner=runner, progress=False)
    assert [key for key, _ in built] == ["greedy/m000/eval_n20_0", "greedy/m000/eval_n20_1"]
    assert all(agent.decisions >= 1 for _, agent in built)
    assert len(report.records) == 2 and all(r.avg_speed > 0 for r in report.records)


def test_claim_checks_report_a_violated_ordering_and_a_second_solver() -> None:
    """The checks are not tautological: swap greedy and options, let random solve too, crash once."""
    plan = _plan()
    recs = []
    for u in plan.units():
        r = fake_runner(u, plan, {})
        speed = {"greedy": 26.0, "options": 23.0}.get(r.agent, r.avg_speed)
        solved = r.kind == "critical" and r.agent in ("options", "random")
        collisions = 1 if r.agent == "options" and r.scenario == "eval_n10_0" else 0
        recs.append(
            EpisodeRecord(**{**r.to_json(), "avg_speed": speed, "solved": solved, "collisions": collisions})
        )
    checks = {c: h for c, h, _ in claim_checks(aggregate(recs))}
    assert checks, "no claims were checked"
    failing = [c for c, h in checks.items() if h is False]
    assert any("ordering" in c for c in failing), checks
    assert any("every density" in c for c in failing), checks
    assert any("only the options agent" in c for c in failing), checks
    assert any("collides" in c for c in failing), checks
    assert any("paired" in c for c in failing), checks


def _episode(agent: str, model: int, scenario: str, n: int, speed: float) -> EpisodeRecord:
    return EpisodeRecord(
        agent=agent, model=model, scenario=scenario, kind="random", n_vehicles=n, seed=0, avg_speed=speed,
        distance=speed * 60.0, duration=60.0, lane_changes=0, collisions=0, min_ttc=float("inf"),
        min_thw=2.0, fallbacks=0, total_reward=0.0, decisions=60, solved=False, wall_s=0.0,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("speeds", "holds"),
    [
        ({"greedy": 24.27, "sumo": 23.35, "options": 24.23}, False),  # a measured run without high-level
        ({"greedy": 24.27, "sumo": 23.35, "options": 24.30}, True),
        ({"greedy": 24.0, "highlevel": 24.1, "options": 24.1}, True),  # the tie the paper allows
        ({"greedy": 24.0, "highlevel": 24.2, "options": 24.1}, False),
        ({"random": 22.0, "greedy": 24.0}, True),
    ],
)
def test_the_ordering_claim_chains_the_agents_present(speeds: dict[str, float], holds: bool) -> None:
    """With an agent left out (``--agents``), its neighbours in the paper's order are compared."""
    recs = [_episode(a, 0, "eval_n10_0", 10, v) for a, v in speeds.items()]
    checks = {c: h for c, h, _ in claim_checks(aggregate(recs))}
    ordering = [h for c, h in checks.items() if c.startswith("ordering")]
    assert ordering == [holds], checks


def test_paired_rows_difference_scenario_means_with_a_student_t_interval() -> None:
    # Options: two models; greedy: one run. Per-scenario options means: 21, 23, 20 (n=10), 30 (n=40).
    options = {"a": (20.0, 22.0), "b": (23.0, 23.0), "c": (19.0, 21.0), "d": (30.0, 30.0)}
    greedy = {"a": 22.0, "b": 22.0, "c": 20.0, "d": 29.0}
    n_of = {"a": 10, "b": 10, "c": 10, "d": 40}
    recs = [_episode("options", m, s, n_of[s], v) for s, vs in options.items() for m, v in enumerate(vs)]
    recs += [_episode("greedy", 0, s, n_of[s], v) for s, v in greedy.items()]
    recs.append(_episode("greedy", 0, "e", 10, 25.0))  # options never drove it: not paired
    recs.append(_episode("sumo", 0, "f", 10, 22.0))  # no scenario shared with options: no row
    rows = {(r.agent, r.n_vehicles): r for r in paired_rows(recs)}
    assert set(rows) == {("greedy", 10), ("greedy", 40), ("greedy", ALL_DENSITIES)}
    low = rows[("greedy", 10)]  # diffs -1, +1, 0
    assert (low.diff_mean, low.scenarios, low.wins, low.losses) == (pytest.approx(0.0), 3, 1, 1)
    assert low.ci95 == pytest.approx(4.302653 * 1.0 / 3**0.5, rel=1e-5)  # t(0.975, 2) * sd / sqrt(3)
    assert not low.significant
    one = rows[("greedy", 40)]
    assert one.diff_mean == pytest.approx(1.0) and one.scenarios == 1 and not one.significant  # nan interval
    pooled = rows[("greedy", ALL_DENSITIES)]
    assert pooled.scenarios == 4 and pooled.diff_mean == pytest.approx(0.25)
    summary = aggregate(recs)
    assert summary.paired_of("greedy", 10) == low
    loaded = type(summary).from_json(json.loads(json.dumps(summary.to_json())))  # nan survives JSON
    assert loaded.paired_of("greedy", 10) == low and math.isnan(loaded.paired[1].ci95)
