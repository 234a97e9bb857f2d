"""Paired comparison of agents taken from different evaluation runs.

Each ``--take LABEL=CSV:AGENT`` reads one agent's episodes from an ``episodes.csv`` (any run
of the same suite) and names it LABEL. The reference (``--reference``, a LABEL) is compared
with every other label by scenario, as the report's ``paired.csv`` does
(:func:`rlselect.evaluate.paired_rows`), beside each label's tables
(:func:`rlselect.evaluate.aggregate`). Output: one JSON object.

    python experiments/paired_runs.py --reference one_config \\
        --take one_config=docs/data/rollout-labels/test_episodes.csv:options \\
        --take two_datasets=docs/data/rollout-labels-two-datasets/test_episodes.csv:options \\
        --take greedy=docs/data/rollout-labels/test_episodes.csv:greedy \\
        --figures runs/example_

With ``--figures PREFIX`` it also draws the report's two figures of the takes (the reference
as the options agent).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from rlselect.evaluate import (
    ALL_DENSITIES,
    PAIRED_REFERENCE,
    EpisodeRecord,
    Summary,
    aggregate,
    read_episodes_csv,
)


def parse_take(text: str) -> tuple[str, Path, str]:
    """``LABEL=CSV:AGENT`` -> (label, csv path, agent)."""
    label, sep, rest = text.partition("=")
    path, sep2, agent = rest.rpartition(":")
    if not (sep and sep2 and label and path and agent):
        raise argparse.ArgumentTypeError(f"--take wants LABEL=CSV:AGENT, got {text!r}")
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"{path}: not an existing file (in --take {text!r})")
    return label, Path(path), agent


def labelled_records(takes: list[tuple[str, Path, str]], reference: str) -> list[EpisodeRecord]:
    """The episodes of every take, agent renamed to its label; the reference is named
    :data:`PAIRED_REFERENCE` so that :func:`paired_rows` compares against it."""
    labels = [label for label, _, _ in takes]
    if reference not in labels:
        raise SystemExit(f"--reference {reference!r} is not a --take label ({labels})")
    if len(set(labels)) != len(labels) or (PAIRED_REFERENCE in labels and reference != PAIRED_REFERENCE):
        raise SystemExit(f"labels must be distinct and not {PAIRED_REFERENCE!r} unless it is the reference")
    files = {path: read_episodes_csv(path) for _, path, _ in takes}  # each CSV read once
    out: list[EpisodeRecord] = []
    for label, path, agent in takes:
        recs = [r for r in files[path] if r.agent == agent]
        if not recs:
            raise SystemExit(f"{path} has no episode of agent {agent!r}")
        name = PAIRED_REFERENCE if label == reference else label
        out += [dataclasses.replace(r, agent=name) for r in recs]
    return out


def write_figures(summary: Summary, prefix: str, title: str | None) -> list[Path]:
    """The report's two figures of the labelled records' summary: ``<prefix>speed_vs_density.png``
    and ``<prefix>critical.png`` (a take labelled with an agent kind gets that kind's colour)."""
    from rlselect.plots import plot_critical, plot_speed_vs_density

    return [
        plot_speed_vs_density(summary, Path(f"{prefix}speed_vs_density.png"), title=title),
        plot_critical(summary, Path(f"{prefix}critical.png")),
    ]


def compare(summary: Summary, reference: str) -> dict[str, Any]:
    """Per label: speed per density and over the densities [m/s], lane changes and fallbacks
    per episode, collisions, critical scenarios; and the reference minus every other label,
    paired by scenario [m/s]. ``summary`` aggregates :func:`labelled_records`."""

    def label(agent: str) -> str:
        return reference if agent == PAIRED_REFERENCE else agent

    agents: dict[str, dict[str, Any]] = {}
    for name in summary.agents():
        rows = [r for r in summary.speed if r.agent == name]
        if rows:
            agents[label(name)] = {
                "speed_by_n": {str(r.n_vehicles): round(r.speed_mean, 3) for r in rows},
                "speed_over_densities": round(sum(r.speed_mean for r in rows) / len(rows), 3),
            }
    for t in summary.totals:
        agents[label(t.agent)].update(
            lane_changes=round(t.lane_changes_mean, 2),
            fallbacks=round(t.fallbacks_mean, 2),
            collisions=t.collisions,
        )
    for c in summary.critical:
        agents.setdefault(label(c.agent), {}).setdefault("critical", {})[c.scenario] = {
            "speed": round(c.speed_mean, 2),
            "solved": round(c.solved_fraction, 3),
            "runs": c.runs,
        }
    paired: dict[str, dict[str, Any]] = {}
    for p in summary.paired:
        key = "all" if p.n_vehicles == ALL_DENSITIES else str(p.n_vehicles)
        paired.setdefault(p.agent, {})[key] = {
            "diff": round(p.diff_mean, 3),
            "ci95": round(p.ci95, 3),
            "won": p.wins,
            "lost": p.losses,
        }
    return {"reference": reference, "agents": agents, "reference_minus": paired}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reference", required=True, help="the label compared with every other")
    parser.add_argument("--take", type=parse_take, action="append", required=True, metavar="LABEL=CSV:AGENT")
    parser.add_argument(
        "--figures", metavar="PREFIX", help="also write PREFIXspeed_vs_density.png, PREFIXcritical.png"
    )
    parser.add_argument("--title", help="title of the speed figure")
    args = parser.parse_args()
    try:
        records = labelled_records(args.take, args.reference)
    except KeyError as exc:
        parser.error(f"--take: a CSV that is not an evaluation's episodes.csv (no column {exc})")
    except ValueError as exc:  # an unparsable number, not text
        parser.error(f"--take: a CSV that is not an evaluation's episodes.csv ({exc})")
    summary = aggregate(records)
    if args.figures:
        write_figures(summary, args.figures, args.title)
    print(json.dumps(compare(summary, args.reference), indent=1))


if __name__ == "__main__":
    main()
