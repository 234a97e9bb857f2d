"""Automatic checks of an evaluation's :class:`~rlselect.eval_summary.Summary`: the paper's claims
(:func:`claim_checks`) and the evaluation's targets (:func:`target_checks`: non-inferiority to
greedy, lane changes, the tactical held-out part and controls). Each check is (statement, holds?
(None: not measurable), detail with the measured numbers and, for a missed target, by how much).
"""

from __future__ import annotations

import itertools
import math

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.eval_summary import ALL_DENSITIES, VERDICT_BASELINE, Summary
from rlselect.eval_tactical import ALL_PATTERNS, SuccessRow

PAPER_ORDER: tuple[str, ...] = ("random", "sumo", "greedy", "highlevel", "options")
"""The paper's ordering of average speeds, slowest first (high-level <= options)."""
LANE_CHANGE_RATIO_TARGET = 1.5
"""Most lane changes per episode of options over greedy's in random traffic [-]."""
TACTICAL_SOLVE_TARGET = 0.9
"""Least fraction of held-out tactical scenes (not controls) the options agent solves."""
CONTROL_PASS_TARGET = 0.9
"""Least fraction of tactical controls the options agent passes."""


def _label(agent: str) -> str:
    return AGENT_LABELS.get(agent, agent)


def _tactical_rows(summary: Summary, agent: str, split: str, control: bool) -> list[SuccessRow]:
    """The rows over every pattern of ``agent`` in ``split`` ("any": every split)."""
    return [
        r
        for r in summary.tactical
        if (r.agent, r.pattern, r.control) == (agent, ALL_PATTERNS, control) and split in ("any", r.split)
    ]


def _rate_text(row: SuccessRow) -> str:
    return f"{row.successes}/{row.n} = {row.rate:.0%} [{row.lo:.0%}, {row.hi:.0%}]"


def target_checks(summary: Summary) -> list[tuple[str, bool | None, str]]:
    """The evaluation's targets on ``summary``: (target, met? (None = not measurable), detail with
    the measured numbers and, where missed, by how much). Only targets whose data is present."""
    out: list[tuple[str, bool | None, str]] = []
    ni = summary.verdict_of("options", VERDICT_BASELINE)
    if ni is not None:
        met = ni.lower > -ni.margin
        detail = (
            f"{ni.mean_diff:+.2f} m/s [{ni.lower:+.2f}, {ni.upper:+.2f}] over {ni.n} scenarios: {ni.verdict}"
        )
        if not met:
            detail += f"; the lower bound misses -{ni.margin:g} by {-ni.margin - ni.lower:.2f} m/s"
        out.append(
            (
                f"random traffic: options non-inferior to greedy (lower bound > -{ni.margin:g} m/s)",
                met,
                detail,
            )
        )
    ratio = summary.lane_change_ratio()
    if ratio is not None:
        detail = f"ratio {ratio:.2f}"
        if ratio > LANE_CHANGE_RATIO_TARGET:
            detail += f", {ratio - LANE_CHANGE_RATIO_TARGET:.2f} above the target"
        out.append(
            (
                f"random traffic: options changes lanes <= {LANE_CHANGE_RATIO_TARGET:g} x as often as greedy",
                ratio <= LANE_CHANGE_RATIO_TARGET,
                detail,
            )
        )
    held = _tactical_rows(summary, "options", "held-out", control=False)
    if held:
        row = held[0]
        detail = _rate_text(row)
        if row.rate < TACTICAL_SOLVE_TARGET:
            detail += f"; {TACTICAL_SOLVE_TARGET - row.rate:.0%} short"
        out.append(
            (
                f"held-out tactical scenes: options solves >= {TACTICAL_SOLVE_TARGET:.0%}",
                row.rate >= TACTICAL_SOLVE_TARGET,
                detail,
            )
        )
        others = [
            (a, r[0]) for a in ("greedy", "highlevel") if (r := _tactical_rows(summary, a, "held-out", False))
        ]
        if others:
            out.append(
                (
                    "held-out tactical scenes: options' interval above greedy's and the high-level agent's",
                    all(row.lo > r.hi for _, r in others),
                    "; ".join(f"{_label(a)} {_rate_text(r)}" for a, r in [("options", row), *others]),
                )
            )
    controls = _tactical_rows(summary, "options", "any", control=True)
    if controls:
        n, ok = sum(r.n for r in controls), sum(r.successes for r in controls)
        rate = ok / n if n else math.nan
        detail = f"{ok}/{n} = {rate:.0%} (" + "; ".join(f"{r.split} {_rate_text(r)}" for r in controls) + ")"
        if not rate >= CONTROL_PASS_TARGET:
            detail += f"; {CONTROL_PASS_TARGET - rate:.0%} short"
        out.append(
            (
                f"tactical controls: options passes >= {CONTROL_PASS_TARGET:.0%}",
                rate >= CONTROL_PASS_TARGET,
                detail,
            )
        )
    return out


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
