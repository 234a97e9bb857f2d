"""Markdown report of an evaluation: the results tables and the figures.

:func:`render_report` turns a :class:`rlselect.eval_summary.Summary` into Markdown: the average
speed per number of vehicles for every agent (mean +- std over models/runs), the critical
scenarios (speed, duration, solved), collisions / lane changes / planner fallbacks, the
figures (relative links) and a list of facts about the run (dataset sizes, training steps,
models), followed by automatic checks of the paper's claims against the measured numbers.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.eval_records import read_unit_records
from rlselect.eval_summary import ALL_DENSITIES, Summary, write_results

PAPER_ORDER: tuple[str, ...] = ("random", "sumo", "greedy", "highlevel", "options")
"""The paper's ordering of average speeds, slowest first (high-level <= options)."""


@dataclass(frozen=True, slots=True)
class ReportContext:
    """Facts about the run shown in the report."""

    title: str = "AQL-MAP evaluation"
    facts: tuple[tuple[str, str], ...] = ()
    """(label, value) pairs, e.g. ("options dataset", "12 345 transitions")."""
    figures: tuple[tuple[str, Path], ...] = ()
    """(caption, PNG path) pairs."""
    notes: tuple[str, ...] = field(default=())
    """Free paragraphs appended at the end."""


def _label(agent: str) -> str:
    return AGENT_LABELS.get(agent, agent)


def _pm(mean: float, std: float, digits: int = 2) -> str:
    if not math.isfinite(mean):
        return "n/a"
    if std > 0:
        return f"{mean:.{digits}f} ± {std:.{digits}f}"
    return f"{mean:.{digits}f}"


def speed_table(summary: Summary) -> str:
    """Markdown table: rows n, columns agents, cells mean ± std over models [m/s]."""
    agents = [a for a in summary.agents() if any(r.agent == a for r in summary.speed)]
    ns = sorted({r.n_vehicles for r in summary.speed})
    if not agents:
        return "_no random-suite episodes_\n"
    lines = ["| n | " + " | ".join(_label(a) for a in agents) + " |"]
    lines.append("|---:|" + "---:|" * len(agents))
    for n in ns:
        cells = []
        for a in agents:
            row = summary.speed_of(a, n)
            cells.append("" if row is None else _pm(row.speed_mean, row.speed_std_models))
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    means = []
    for a in agents:
        rows = [r for r in summary.speed if r.agent == a]
        means.append(sum(r.speed_mean for r in rows) / len(rows))
    lines.append("| **all** | " + " | ".join(f"**{m:.2f}**" for m in means) + " |")
    return "\n".join(lines) + "\n"


def critical_table(summary: Summary) -> str:
    """Markdown table of the critical scenarios."""
    if not summary.critical:
        return "_no critical-scenario episodes_\n"
    lines = [
        "| scenario | agent | runs | avg speed [m/s] | duration [s] | solved | collisions |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for sc in sorted({r.scenario for r in summary.critical}):
        for a in summary.agents():
            row = summary.critical_of(a, sc)
            if row is None:
                continue
            lines.append(
                f"| {sc} | {_label(a)} | {row.runs} | {_pm(row.speed_mean, row.speed_std)} | "
                f"{_pm(row.duration_mean, row.duration_std, 1)} | {row.solved_fraction:.0%} | "
                f"{row.collisions} |"
            )
    return "\n".join(lines) + "\n"


def totals_table(summary: Summary) -> str:
    """Markdown table of collisions, lane changes, fallbacks and safety margins per agent."""
    if not summary.totals:
        return ""
    lines = [
        "| agent | episodes | collisions | episodes with a collision | lane changes / episode | "
        "planner fallbacks / episode | min ttc [s] | min thw [s] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for t in summary.totals:
        lines.append(
            f"| {_label(t.agent)} | {t.episodes} | {t.collisions} | {t.collision_episodes} | "
            f"{t.lane_changes_mean:.2f} | {t.fallbacks_mean:.2f} | {t.min_ttc:.2f} | {t.min_thw:.2f} |"
        )
    return "\n".join(lines) + "\n"


def paired_table(summary: Summary) -> str:
    """Markdown: options minus each agent per density, mean ± 95 % half-width [m/s]; wins/losses."""
    ns = sorted({r.n_vehicles for r in summary.paired if r.n_vehicles != ALL_DENSITIES})
    agents = [a for a in summary.agents() if any(r.agent == a for r in summary.paired)]
    header = "| options minus | " + " | ".join(f"n={n}" for n in ns) + " | all | wins / losses |"
    lines = [header, "|---|" + "---:|" * (len(ns) + 2)]
    for a in agents:
        cells = []
        for n in [*ns, ALL_DENSITIES]:
            r = summary.paired_of(a, n)
            if r is None:
                cells.append("-")
                continue
            text = f"{r.diff_mean:+.2f} ± {r.ci95:.2f}"
            cells.append(f"**{text}**" if r.significant else text)
        pooled = summary.paired_of(a, ALL_DENSITIES)
        record = f"{pooled.wins} / {pooled.losses}" if pooled is not None else "-"
        lines.append(f"| {_label(a)} | " + " | ".join(cells) + f" | {record} |")
    return "\n".join(lines) + "\n"


def claim_checks(summary: Summary) -> list[tuple[str, bool | None, str]]:
    """The paper's claims checked on ``summary``: (claim, holds? (None = not testable), detail)."""
    out: list[tuple[str, bool | None, str]] = []
    overall: dict[str, float] = {}
    for a in summary.agents():
        rows = [r for r in summary.speed if r.agent == a]
        if rows:
            overall[a] = sum(r.speed_mean for r in rows) / len(rows)
    present = [a for a in PAPER_ORDER if a in overall]
    if len(present) >= 2:
        measured = sorted(present, key=lambda a: overall[a])
        # the paper's chain over the agents present: strict, except the tie allowed between
        # high-level and options (with the high-level agent absent, greedy < options)
        holds = all(
            overall[x] <= overall[y] if (x, y) == ("highlevel", "options") else overall[x] < overall[y]
            for x, y in itertools.pairwise(present)
        )
        out.append(
            (
                "ordering random < SUMO < greedy < high-level <= options (mean over densities)",
                holds,
                "measured: " + " < ".join(f"{_label(a)} {overall[a]:.2f}" for a in measured),
            )
        )
    if "options" in overall:
        ns = sorted({r.n_vehicles for r in summary.speed})
        bad = []
        for n in ns:
            o = summary.speed_of("options", n)
            for a in overall:
                r = summary.speed_of(a, n)
                if a != "options" and o is not None and r is not None and r.speed_mean > o.speed_mean:
                    bad.append(f"n={n}: {_label(a)} {r.speed_mean:.2f} > {o.speed_mean:.2f}")
        out.append(("options >= every baseline in every density", not bad, "; ".join(bad) or "holds"))
    if summary.paired:
        behind = [
            f"n={r.n_vehicles}: {_label(r.agent)} {r.diff_mean:+.2f} ± {r.ci95:.2f}"
            for r in summary.paired
            if r.n_vehicles != ALL_DENSITIES and r.significant and r.diff_mean < 0
        ]
        out.append(
            (
                "no baseline is faster than options in any density beyond the paired 95 % interval",
                not behind,
                "; ".join(behind) or "holds",
            )
        )
    scen = sorted({r.scenario for r in summary.critical})
    if scen:
        solvers = {
            a
            for a in summary.agents()
            if all(
                (row := summary.critical_of(a, s)) is not None and row.solved_fraction >= 0.5 for s in scen
            )
        }
        holds = solvers == {"options"}
        out.append(
            (
                "only the options agent solves both critical scenarios (solved in >= 50 % of runs)",
                holds,
                "agents solving both: " + (", ".join(_label(a) for a in sorted(solvers)) or "none"),
            )
        )
    planner_agents = [t for t in summary.totals if t.agent != "sumo"]
    if planner_agents:
        coll = {t.agent: t.collisions for t in planner_agents}
        crit_coll = {a: sum(r.collisions for r in summary.critical if r.agent == a) for a in coll}
        total = {a: coll[a] + crit_coll[a] for a in coll}
        out.append(
            (
                "no agent built on the planner collides",
                all(v == 0 for v in total.values()),
                ", ".join(f"{_label(a)} {v}" for a, v in total.items()),
            )
        )
    return out


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


def render_report(summary: Summary, context: ReportContext, base_dir: Path) -> str:
    """The Markdown text; figure links are relative to ``base_dir`` (the report's folder)."""
    parts = [f"# {context.title}\n"]
    if context.facts:
        parts.append("## Run\n")
        parts += [f"- **{k}**: {v}" for k, v in context.facts]
        parts.append("")
    parts.append("## Average speed in the random suite [m/s]\n")
    parts.append(
        "Mean over models (learned agents) or runs (random agent) of the per-model mean over the "
        "density's scenarios; ± is the standard deviation over models/runs.\n"
    )
    parts.append(speed_table(summary))
    if summary.paired:
        parts.append("## The options agent against each baseline, paired by scenario [m/s]\n")
        parts.append(
            "Mean over the density's scenarios of options' speed minus the agent's (each the mean "
            "over models / runs on that scenario), ± the half-width of its 95 % Student-t interval; "
            "bold: the interval excludes 0. Wins / losses: scenarios of the whole suite where "
            "options is faster / slower.\n"
        )
        parts.append(paired_table(summary))
    parts.append("## Critical scenarios\n")
    parts.append(critical_table(summary))
    parts.append("## Collisions, lane changes, planner fallbacks (random suite)\n")
    parts.append(totals_table(summary))
    if context.figures:
        parts.append("## Figures\n")
        for caption, path in context.figures:
            parts.append(f"![{caption}]({_rel(path, base_dir)})\n\n*{caption}*\n")
    checks = claim_checks(summary)
    if checks:
        parts.append("## The paper's claims on these numbers\n")
        parts.append("| claim | holds | detail |\n|---|---|---|")
        for claim, holds, detail in checks:
            mark = "n/a" if holds is None else ("yes" if holds else "**no**")
            parts.append(f"| {claim} | {mark} | {detail} |")
        parts.append("")
    for note in context.notes:
        parts.append(note + "\n")
    return "\n".join(parts).rstrip() + "\n"


def write_report(summary: Summary, path: Path, context: ReportContext) -> Path:
    """Write :func:`render_report` to ``path`` (Markdown) and return it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_report(summary, context, path.parent), encoding="utf-8")
    return path


def write_figures_and_report(
    summary: Summary, out_dir: Path, context: ReportContext | None = None
) -> list[Path]:
    """The evaluation's figures (``rlselect.plots``) and ``report.md`` in ``out_dir``; their paths.
    ``context``: facts and notes of the report (its figures are these two)."""
    from rlselect.plots import write_plots

    plots = write_plots(summary, out_dir)
    figures = (
        ("Average speed against the number of vehicles (band: std over models/runs)", plots.speed),
        ("Average speed and duration in the critical scenarios", plots.critical),
    )
    context = replace(context or ReportContext(), figures=figures)
    return [plots.speed, plots.critical, write_report(summary, Path(out_dir) / "report.md", context)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect report``."""
    parser.add_argument("out", help="evaluation directory (its units/ are read, its outputs rewritten)")
    parser.add_argument("--title", default=None, help="report title (default: the report's own)")
    parser.add_argument("--no-plots", action="store_true", help="CSV and JSON only")


def run(args: argparse.Namespace) -> int:
    """Re-aggregate every stored episode of an evaluation directory (``OUT/units``, including
    units copied in from other runs) into its CSV, JSON, figures and report; prints JSON."""
    out = Path(args.out)
    if not out.is_dir():
        print(f"report: error: {out} is not a directory")
        return 2
    records, unreadable = read_unit_records(out)
    if unreadable:
        shown = "; ".join(f"{p} ({why})" for p, why in unreadable[:3])
        more = f" and {len(unreadable) - 3} more" if len(unreadable) > 3 else ""
        print(f"report: error: {len(unreadable)} unit file(s) cannot be read: {shown}{more}")
        return 2
    if not records:
        print(f"report: error: no stored episodes under {out / 'units'}")
        return 2
    try:
        plan = previous_plan(out)
    except ValueError as exc:
        print(f"report: error: {exc}")
        return 2
    summary, files = write_results(records, out, plan)
    written = [str(p) for p in files.paths()]
    if not args.no_plots:
        context = ReportContext() if args.title is None else ReportContext(title=args.title)
        written += [str(p) for p in write_figures_and_report(summary, out, context)]
    print(json.dumps({"episodes": len(records), "files": written}))
    return 0


def previous_plan(out_dir: Path) -> Any:
    """The ``plan`` of ``out_dir/summary.json`` (None without the file); ``ValueError`` naming the
    file if it is not a readable JSON object."""
    path = Path(out_dir) / "summary.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not readable JSON ({exc}); repair or remove it") from exc
    if not isinstance(data, Mapping):
        raise ValueError(f"{path} is a JSON {type(data).__name__}, not an object; repair or remove it")
    return data.get("plan")


def facts_from(mapping: Mapping[str, Any]) -> tuple[tuple[str, str], ...]:
    """``ReportContext.facts`` from a mapping (values formatted with ``str``)."""
    return tuple((str(k), str(v)) for k, v in mapping.items())


def figures_from(pairs: Sequence[tuple[str, Path]]) -> tuple[tuple[str, Path], ...]:
    """``ReportContext.figures`` from (caption, path) pairs."""
    return tuple((c, Path(p)) for c, p in pairs)
