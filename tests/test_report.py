"""The report on constructed episode records (no SUMO): paired verdicts and their forest plot,
lane changes per scene kind, the tactical section, the targets, extra sections, ``report OUT``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rlselect.eval_records import EpisodeRecord
from rlselect.eval_summary import SCENE_KINDS, Summary, aggregate, lane_change_rows, scene_kind, write_results
from rlselect.paired_stats import OVERALL
from rlselect.report import ReportContext, ReportError, render_report, write_figures_and_report
from rlselect.report_checks import target_checks
from sim.tactical import TacticalScene
from sim.tactical_split import sample

DENSITIES = (10, 20)
SCENARIOS_PER_N = 8
SHIFT = {"random": -3.0, "greedy": 0.0, "highlevel": -1.0, "options": 0.6}
"""True mean speed of each agent relative to greedy [m/s]."""
LANE_CHANGES = {"random": 5, "greedy": 2, "highlevel": 1, "options": 3, "stay": 0}


def _record(
    agent: str, model: int, scenario: str, kind: str, n: int, speed: float, changes: int
) -> EpisodeRecord:
    return EpisodeRecord(
        agent=agent, model=model, scenario=scenario, kind=kind, n_vehicles=n, seed=0, avg_speed=speed,
        distance=speed * 30.0, duration=30.0, lane_changes=changes, collisions=0, min_ttc=float("inf"),
        min_thw=2.0, fallbacks=0, total_reward=0.0, decisions=30, solved=agent == "options", wall_s=0.0,
    )  # fmt: skip


def suite_records(seed: int = 3) -> list[EpisodeRecord]:
    """Random suite (two models / runs for the random and learned agents, per-model noise 0.05
    m/s around a scenario level shared by all agents), two critical scenes, six tactical
    training and twelve held-out scenes (:func:`_tactical_records`)."""
    rng = np.random.default_rng(seed)
    recs: list[EpisodeRecord] = []
    for n in DENSITIES:
        for i in range(SCENARIOS_PER_N):
            level = 25.0 - 0.1 * n + float(rng.normal(0.0, 2.0))  # the scenario's traffic
            for agent, shift in SHIFT.items():
                for m in range(1 if agent == "greedy" else 2):
                    speed = level + shift + float(rng.normal(0.0, 0.05))
                    recs.append(_record(agent, m, f"eval_n{n}_{i}", "random", n, speed, LANE_CHANGES[agent]))
    for sc in ("critical_boxed_in", "critical_brake_to_merge"):
        recs += [_record(a, 0, sc, "critical", 6, 20.0 + SHIFT[a], 1) for a in SHIFT]
    for scene in sample("train", 6, 11, 0.5) + sample("held-out", 12, 12, 0.25):
        recs += _tactical_records(scene)
    return recs


def _tactical_records(scene: TacticalScene) -> list[EpisodeRecord]:
    """Greedy, high-level and options on ``scene`` (and the stay run on a control): on a pattern
    scene options passes every vehicle it must at 1 m/s above the scene's least speed, the
    others stay behind 1 m/s below it; on a control everyone drives the stay run's speed."""
    n = len(scene.scenario.vehicles or ())
    out = []
    for agent in ["greedy", "highlevel", "options"] + (["stay"] if scene.is_control else []):
        speed, final_ds = 20.0, ""
        if not scene.is_control:
            sign = 1.0 if agent == "options" else -1.0
            speed = (scene.criterion.min_speed or 0.0) + sign
            final_ds = json.dumps({vid: 5.0 * sign for vid in scene.criterion.ahead_of})
        record = _record(agent, 0, scene.name, "tactical", n, speed, LANE_CHANGES[agent])
        out.append(replace(record, final_ds=final_ds))
    return out


# ------------------------------------------------------------------------------------ tests


def test_lane_changes_per_agent_and_scene_kind_and_the_ratio_to_greedy() -> None:
    recs = suite_records()
    rows = lane_change_rows(recs)
    kinds = list(dict.fromkeys(r.scene_kind for r in rows))
    assert kinds == [k for k in SCENE_KINDS if k in kinds]
    assert set(kinds) == set(SCENE_KINDS), kinds  # the samples hold every tactical kind
    by = {(r.agent, r.scene_kind): r for r in rows}
    random_options = by[("options", "random")]
    assert random_options.episodes == 2 * len(DENSITIES) * SCENARIOS_PER_N
    assert random_options.lane_changes_mean == 3.0 and random_options.lane_changes_std == 0.0
    assert ("stay", "tactical control") in by and ("stay", "random") not in by
    split_of = {s.name: ("control" if s.is_control else s.split) for s in sample("held-out", 4, 12, 0.5)}
    for name, kind in split_of.items():
        assert scene_kind(replace(recs[0], kind="tactical", scenario=name)) == (
            "tactical control" if kind == "control" else "tactical held-out"
        )
    summary = Summary(speed=(), critical=(), totals=(), lane_changes=tuple(rows))
    assert summary.lane_change_ratio() == pytest.approx(1.5)
    assert summary.lane_change_ratio("options", "greedy", "tactical train") == pytest.approx(1.5)
    assert summary.lane_change_ratio("options", "sumo") is None


def test_verdicts_every_agent_against_greedy_and_options_against_high_level() -> None:
    summary = aggregate(suite_records())
    pairs = list(dict.fromkeys((r.agent, r.baseline) for r in summary.verdicts))
    assert pairs == [
        ("random", "greedy"),
        ("highlevel", "greedy"),
        ("options", "greedy"),
        ("options", "highlevel"),
    ]
    for agent, baseline, expected in [
        ("options", "greedy", "superior"),  # +0.6 m/s, paired noise ~0.05 m/s
        ("highlevel", "greedy", "inferior"),
        ("random", "greedy", "inferior"),
        ("options", "highlevel", "superior"),
    ]:
        overall = summary.verdict_of(agent, baseline)
        assert overall is not None and overall.verdict == expected, overall
        assert overall.n == len(DENSITIES) * SCENARIOS_PER_N
        assert overall.mean_diff == pytest.approx(SHIFT[agent] - SHIFT[baseline], abs=0.05)
        assert overall.lower < overall.mean_diff < overall.upper
        assert [r.density for r in summary.verdicts if (r.agent, r.baseline) == (agent, baseline)] == [
            *DENSITIES,
            OVERALL,
        ]
    loaded = Summary.from_json(json.loads(json.dumps(summary.to_json())))
    assert loaded.verdicts == summary.verdicts and loaded.lane_changes == summary.lane_changes
    assert loaded.tactical == summary.tactical and len(loaded.tactical) > 0


def test_a_scenario_counts_once_with_the_mean_over_models_and_tactical_episodes_are_not_paired() -> None:
    recs = [
        _record("options", 0, "a", "random", 10, 20.0, 0),
        _record("options", 1, "a", "random", 10, 24.0, 0),  # scenario a: options 22
        _record("greedy", 0, "a", "random", 10, 21.0, 0),
        _record("options", 0, "b", "random", 10, 20.0, 0),
        _record("greedy", 0, "b", "random", 10, 20.0, 0),
        _record("options", 0, "t", "critical", 6, 99.0, 0),  # not the random suite
        _record("greedy", 0, "t", "critical", 6, 0.0, 0),
    ]
    summary = aggregate(recs)
    row = summary.verdict_of("options", "greedy", 10)
    assert row is not None and row.n == 2 and row.mean_diff == pytest.approx(0.5)
    assert row.lower == pytest.approx(0.0) and row.upper == pytest.approx(1.0)  # resamples of {1, 0}
    assert summary.verdict_of("options", "highlevel") is None
    assert aggregate([r for r in recs if r.agent == "options"]).verdicts == ()


def test_the_report_renders_every_section_and_the_forest_plot(tmp_path: Path) -> None:
    recs = suite_records()
    summary, files = write_results(recs, tmp_path)
    noise = ("Sensor noise", "| agent | loss |\n|---|---:|\n| options | 1 % |")
    written = write_figures_and_report(summary, tmp_path, ReportContext(title="T"), extra_sections=[noise])
    forest = tmp_path / "paired_forest.png"
    assert forest in written and forest.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (tmp_path / "report.md").read_text()
    for heading in (
        "## Average speed in the random suite",
        "## Paired verdicts: every agent against greedy",
        "## Critical scenarios",
        "## Tactical scenes",
        "## Lane changes per episode by scene kind",
        "## Figures",
        "## The evaluation's targets on these numbers",
        "## Sensor noise",
    ):
        assert heading in text, heading
    assert "](paired_forest.png)" in text and "| options | 1 % |" in text
    assert text.index("## The evaluation's targets") < text.index("## Sensor noise")
    assert "| AQL-MAP options - Greedy |" in text and "| **superior** |" in text
    assert "Options / greedy in random traffic: **1.50**" in text
    for kind in SCENE_KINDS:
        assert (
            f" {kind} |"
            in text.splitlines()[text.splitlines().index("## Lane changes per episode by scene kind") + 2]
        )
    data = json.loads(files.summary_json.read_text())["summary"]
    assert {r["verdict"] for r in data["verdicts"]} >= {"superior", "inferior"}
    assert any(r["agent"] == "options" and r["split"] == "held-out" for r in data["tactical"])
    assert files.verdicts_csv is not None and files.verdicts_csv.read_text().startswith(
        "agent,baseline,density"
    )
    assert files.tactical_csv is not None and files.lane_changes_csv is not None


def test_targets_say_whether_they_are_met_and_by_how_much() -> None:
    good = {c: (h, d) for c, h, d in target_checks(aggregate(suite_records()))}
    assert len(good) == 5 and all(h for h, _ in good.values()), good
    bad_recs = [
        replace(r, avg_speed=r.avg_speed - 1.0, lane_changes=4) if r.agent == "options" else r
        for r in suite_records()
    ]
    bad = {c: (h, d) for c, h, d in target_checks(aggregate(bad_recs))}
    non_inferior = next(v for c, v in bad.items() if "non-inferior" in c)
    assert non_inferior[0] is False and "misses -0.1 by" in non_inferior[1]
    lanes = next(v for c, v in bad.items() if "lane" in c)
    assert lanes[0] is False and "ratio 2.00, 0.50 above the target" in lanes[1]


def test_tactical_records_that_cannot_be_judged_leave_a_note() -> None:
    recs = [r for r in suite_records() if r.agent != "stay"]  # the controls' reference runs are missing
    summary = aggregate(recs)
    assert summary.tactical == () and "MissingReferenceError" in summary.tactical_error
    assert "'stay' reference run" in summary.tactical_error
    text = render_report(summary, ReportContext(), Path("."))
    assert "The tactical scenes could not be judged: MissingReferenceError: tactical scene 'tac__" in text
    assert Summary.from_json(summary.to_json()).tactical_error == summary.tactical_error
    assert not any("tactical" in c for c, _, _ in target_checks(summary))


@pytest.mark.parametrize("bad", [[("", "text")], [("title",)], [("title", 3)], ["ab"]])
def test_extra_sections_must_be_titled_pairs_of_strings(bad: Any) -> None:
    with pytest.raises(ReportError, match=r"extra_sections\[0\]"):
        render_report(aggregate(suite_records()[:4]), ReportContext(), Path("."), extra_sections=bad)


def test_report_command_writes_the_same_sections_from_stored_units(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from rlselect.cli import main

    for r in suite_records():
        path = tmp_path / "units" / r.agent / f"m{r.model:03d}" / f"{r.scenario}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(r.to_json()))
    noise = tmp_path / "noise.md"
    noise.write_text("| condition | loss |\n|---|---:|\n| middle | 2 % |\n")
    assert main(["report", str(tmp_path), "--section", f"Sensor noise={noise}"]) == 0
    files = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["files"]
    assert {Path(f).name for f in files} >= {
        "verdicts.csv",
        "lane_changes.csv",
        "tactical.csv",
        "paired_forest.png",
    }
    text = (tmp_path / "report.md").read_text()
    assert "## Paired verdicts: every agent against greedy" in text and "## Tactical scenes" in text
    assert "## The evaluation's targets on these numbers" in text
    assert "## Sensor noise\n\n| condition | loss |" in text and text.rstrip().endswith("| middle | 2 % |")
    assert main(["report", str(tmp_path), "--section", "no-equals-sign"]) == 2
    assert "--section: expects TITLE=FILE" in capsys.readouterr().out
    assert main(["report", str(tmp_path), "--section", f"Gone={tmp_path / 'missing.md'}"]) == 2
