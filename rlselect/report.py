"""Markdown report of an evaluation: the results tables and the figures.

:func:`render_report` turns a :class:`rlselect.eval_summary.Summary` into Markdown: the average
speed per number of vehicles for every agent (mean +- std over models/runs), the paired
verdicts against greedy (bootstrap intervals, :mod:`rlselect.paired_stats`), the critical
scenarios (speed, duration, solved), the tactical scenes' success rates
(:mod:`rlselect.eval_tactical`), lane changes per agent and scene kind, collisions / planner
fallbacks, the figures (relative links) and a list of facts about the run (dataset sizes,
training steps, models), followed by automatic checks of the paper's claims and of the
evaluation's targets against the measured numbers (:mod:`rlselect.report_checks`), and any
extra sections of the caller (e.g. the noise table).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.eval_records import read_unit_records
from rlselect.eval_summary import ALL_DENSITIES, Summary, write_results
from rlselect.eval_tactical import tactical_markdown
from rlselect.paired_stats import DEFAULT_RESAMPLES, OVERALL
from rlselect.report_checks import LANE_CHANGE_RATIO_TARGET, claim_checks, target_checks

if TYPE_CHECKING:
    from rlselect.plots import PlotFiles

VERDICT_ABBREVIATIONS: Mapping[str, str] = MappingProxyType(
    {"superior": "S", "non-inferior": "NI", "inferior": "I", "undecided": "U"}
)
"""Short verdicts in the cells of the verdict table."""
FOREST_CAPTION = (
    "Paired speed difference against the baseline per density and overall (95 % bootstrap interval)"
)
"""Caption of the forest plot in the report."""


class ReportError(ValueError):
    """Bad input to the report; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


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


def verdict_table(summary: Summary) -> str:
    """Markdown: one row per comparison (agent - baseline), one column per density and overall;
    cells: mean paired difference [95 % interval] and the short verdict [m/s]."""
    if not summary.verdicts:
        return "_no paired comparison (the random suite needs the baseline and another agent)_\n"
    pairs = list(dict.fromkeys((r.agent, r.baseline) for r in summary.verdicts))
    ns = sorted({r.density for r in summary.verdicts if r.density != OVERALL})
    lines = ["| agent - baseline | " + " | ".join(f"n={n}" for n in ns) + " | overall | verdict |"]
    lines.append("|---|" + "---:|" * (len(ns) + 1) + "---|")
    for agent, baseline in pairs:
        cells = []
        for n in [*ns, OVERALL]:
            r = summary.verdict_of(agent, baseline, n)
            cells.append(
                "-"
                if r is None
                else f"{r.mean_diff:+.2f} [{r.lower:+.2f}, {r.upper:+.2f}] {VERDICT_ABBREVIATIONS[r.verdict]}"
            )
        overall = summary.verdict_of(agent, baseline)
        verdict = f"**{overall.verdict}**" if overall is not None else "-"
        lines.append(f"| {_label(agent)} - {_label(baseline)} | " + " | ".join(cells) + f" | {verdict} |")
    return "\n".join(lines) + "\n"


def lane_change_table(summary: Summary) -> str:
    """Markdown: lane changes per episode, rows agents, columns scene kinds (episodes in brackets),
    and the ratio options / greedy in random traffic against :data:`LANE_CHANGE_RATIO_TARGET`."""
    if not summary.lane_changes:
        return "_no episodes_\n"
    kinds = list(dict.fromkeys(r.scene_kind for r in summary.lane_changes))
    agents = [a for a in summary.agents() if any(r.agent == a for r in summary.lane_changes)]
    lines = ["| agent | " + " | ".join(kinds) + " |", "|---|" + "---:|" * len(kinds)]
    for a in agents:
        cells = [
            ""
            if (r := summary.lane_changes_of(a, k)) is None
            else f"{r.lane_changes_mean:.2f} ({r.episodes})"
            for k in kinds
        ]
        lines.append(f"| {_label(a)} | " + " | ".join(cells) + " |")
    ratio = summary.lane_change_ratio()
    if ratio is not None:
        lines.append(
            f"\nOptions / greedy in random traffic: **{ratio:.2f}** (target <= {LANE_CHANGE_RATIO_TARGET:g})."
        )
    return "\n".join(lines) + "\n"


def tactical_section(summary: Summary) -> str:
    """Markdown of the tactical scenes: ``rlselect.eval_tactical.tactical_markdown`` of the
    summary's success rows, or why they could not be judged; "" without tactical scenes."""
    if summary.tactical_error:
        return f"The tactical scenes could not be judged: {summary.tactical_error}\n"
    if not summary.tactical:
        return ""
    return tactical_markdown(summary.tactical).rstrip() + "\n"


def _checks_table(checks: Sequence[tuple[str, bool | None, str]], head: str) -> list[str]:
    lines = [f"| {head} | holds | detail |", "|---|---|---|"]
    for claim, holds, detail in checks:
        mark = "n/a" if holds is None else ("yes" if holds else "**no**")
        lines.append(f"| {claim} | {mark} | {detail} |")
    return [*lines, ""]


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


def _check_sections(extra_sections: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    out = []
    for i, item in enumerate(extra_sections):
        if not (isinstance(item, tuple | list) and len(item) == 2 and all(isinstance(x, str) for x in item)):
            raise ReportError(
                f"extra_sections[{i}]", f"need a (title, markdown) pair of strings, got {item!r}"
            )
        if not item[0].strip():
            raise ReportError(f"extra_sections[{i}]", "the title is empty")
        out.append((item[0].strip(), item[1]))
    return out


def render_report(
    summary: Summary, context: ReportContext, base_dir: Path, extra_sections: Sequence[tuple[str, str]] = ()
) -> str:
    """The Markdown text; figure links are relative to ``base_dir`` (the report's folder);
    ``extra_sections``: (title, markdown) pairs appended as sections of their own.

    Raises:
        ReportError: for an extra section that is not a pair of strings with a title.
    """
    extra = _check_sections(extra_sections)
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
    if summary.verdicts:
        parts.append("## Paired verdicts: every agent against greedy, options against high-level [m/s]\n")
        parts.append(
            "Random suite. Per scenario the agent's mean speed minus the baseline's (each the mean "
            "over its models / runs); the mean over the density's scenarios with its 95 % percentile "
            f"bootstrap interval ({DEFAULT_RESAMPLES} resamples of scenarios; overall: resampled within "
            f"each density). Verdict at a margin of {summary.verdicts[0].margin:g} m/s: S superior "
            "(lower bound > 0), NI non-inferior (lower bound > -margin), I inferior (upper bound < "
            "-margin), U undecided.\n"
        )
        parts.append(verdict_table(summary))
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
    tactical = tactical_section(summary)
    if tactical:
        parts.append("## Tactical scenes\n")
        parts.append(
            "Success per episode by the scene's own criterion (docs/tactical.md): a pattern scene is "
            "solved without collision, ahead of the vehicles that block it and at least at its "
            "escape speed; a no-escape control passes without collision, at >= 99 % of the stay-in-lane "
            "run's speed and with at most one lane change more than greedy. The held-out part never "
            "appears in training data. Interval: 95 % Wilson score over episodes.\n"
        )
        parts.append(tactical)
    parts.append("## Lane changes per episode by scene kind\n")
    parts.append(lane_change_table(summary))
    parts.append("## Collisions, lane changes, planner fallbacks (random suite)\n")
    parts.append(totals_table(summary))
    if context.figures:
        parts.append("## Figures\n")
        for caption, path in context.figures:
            parts.append(f"![{caption}]({_rel(path, base_dir)})\n\n*{caption}*\n")
    checks = claim_checks(summary)
    if checks:
        parts.append("## The paper's claims on these numbers\n")
        parts += _checks_table(checks, "claim")
    targets = target_checks(summary)
    if targets:
        parts.append("## The evaluation's targets on these numbers\n")
        parts += _checks_table(targets, "target")
    for title, text in extra:
        parts.append(f"## {title}\n")
        parts.append(text.rstrip() + "\n")
    for note in context.notes:
        parts.append(note + "\n")
    return "\n".join(parts).rstrip() + "\n"


def write_report(
    summary: Summary, path: Path, context: ReportContext, extra_sections: Sequence[tuple[str, str]] = ()
) -> Path:
    """Write :func:`render_report` to ``path`` (Markdown) and return it."""
    path = Path(path)
    text = render_report(summary, context, path.parent, extra_sections)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def report_figures(plots: PlotFiles) -> tuple[tuple[str, Path], ...]:
    """(caption, path) of every figure of :func:`rlselect.plots.write_plots` (``ReportContext.figures``)."""
    figures = [
        ("Average speed against the number of vehicles (band: std over models/runs)", plots.speed),
        ("Average speed and duration in the critical scenarios", plots.critical),
    ]
    if plots.forest is not None:
        figures.append((FOREST_CAPTION, plots.forest))
    return tuple(figures)


def write_figures_and_report(
    summary: Summary,
    out_dir: Path,
    context: ReportContext | None = None,
    extra_sections: Sequence[tuple[str, str]] = (),
) -> list[Path]:
    """The evaluation's figures (``rlselect.plots``) and ``report.md`` in ``out_dir``; their paths.
    ``context``: facts and notes of the report (its figures are :func:`report_figures`);
    ``extra_sections``: (title, markdown) sections appended to the report."""
    from rlselect.plots import write_plots

    plots = write_plots(summary, out_dir)
    context = replace(context or ReportContext(), figures=report_figures(plots))
    report = write_report(summary, Path(out_dir) / "report.md", context, extra_sections)
    return [*plots.paths(), report]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect report``."""
    parser.add_argument("out", help="evaluation directory (its units/ are read, its outputs rewritten)")
    parser.add_argument("--title", default=None, help="report title (default: the report's own)")
    parser.add_argument("--no-plots", action="store_true", help="CSV and JSON only")
    parser.add_argument(
        "--section",
        action="append",
        default=[],
        metavar="TITLE=FILE",
        help="append the Markdown of FILE as a section titled TITLE (repeatable; e.g. a noise table)",
    )


def _read_sections(specs: Sequence[str]) -> list[tuple[str, str]]:
    """(title, markdown) of every ``TITLE=FILE`` of ``--section``.

    Raises:
        ReportError: for a spec without ``=`` or title, or a file that cannot be read.
    """
    out = []
    for spec in specs:
        title, sep, name = spec.partition("=")
        if not sep or not title.strip():
            raise ReportError("--section", f"expects TITLE=FILE, got {spec!r}")
        try:
            out.append((title.strip(), Path(name).read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError) as exc:
            raise ReportError("--section", f"cannot read {name!r}: {exc}") from exc
    return out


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
        sections = _read_sections(getattr(args, "section", []))
    except ValueError as exc:
        print(f"report: error: {exc}")
        return 2
    summary, files = write_results(records, out, plan)
    written = [str(p) for p in files.paths()]
    if not args.no_plots:
        context = ReportContext() if args.title is None else ReportContext(title=args.title)
        written += [str(p) for p in write_figures_and_report(summary, out, context, sections)]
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
