"""Figures like the paper's: speed against traffic density, and the two critical scenarios.

* :func:`plot_speed_vs_density`: average speed [m/s] against the number of surrounding
  vehicles, one line per agent, a band of +- one standard deviation over models/runs
  (the paper's "performance in the randomly generated scenarios").
* :func:`plot_critical`: two panels, a) average speed [m/s] and b) duration [s] per agent,
  one bar per critical scenario (blue: boxed in, green: brake to merge), error bars = std.
* the forest plot of the paired verdicts (:mod:`rlselect.forest_plot`), when the summary has
  any (``paired_forest.png``).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from rlselect.agent_kinds import AGENT_LABELS
from rlselect.eval_summary import Summary
from rlselect.forest_plot import forest_plot
from rlselect.paired_stats import comparisons_from_rows

AGENT_COLORS: Mapping[str, str] = MappingProxyType(
    {
        "random": "#8c8c8c",
        "greedy": "#ff7f0e",
        "sumo": "#9467bd",
        "highlevel": "#1f77b4",
        "options": "#d62728",
    }
)
EXTRA_AGENT_COLORS: tuple[str, ...] = ("#2ca02c", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
"""Colours of agents not in :data:`AGENT_COLORS` (e.g. a variant), in order of appearance."""
CRITICAL_COLORS: tuple[str, ...] = ("#1f77b4", "#2ca02c", "#bcbd22", "#17becf")
CRITICAL_LABELS: Mapping[str, str] = MappingProxyType(
    {
        "critical_boxed_in": "boxed in (Fig. 7 cars)",
        "critical_brake_to_merge": "brake to merge (Fig. 3 cars)",
    }
)


@dataclass(frozen=True, slots=True)
class PlotFiles:
    """The PNG files written by :func:`write_plots`."""

    speed: Path
    critical: Path
    forest: Path | None = None
    """The forest plot of the paired verdicts; ``None`` without any."""

    def paths(self) -> list[Path]:
        """Every file written."""
        return [self.speed, self.critical] + ([self.forest] if self.forest is not None else [])


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_speed_vs_density(summary: Summary, path: Path, title: str | None = None) -> Path:
    """Average speed vs number of vehicles with std bands; written as PNG to ``path``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    extra = itertools.cycle(EXTRA_AGENT_COLORS)
    for agent in summary.agents():
        rows = sorted((r for r in summary.speed if r.agent == agent), key=lambda r: r.n_vehicles)
        if not rows:
            continue
        n = np.array([r.n_vehicles for r in rows], dtype=float)
        mu = np.array([r.speed_mean for r in rows])
        sd = np.array([r.speed_std_models for r in rows])
        color = AGENT_COLORS.get(agent) or next(extra)
        ax.plot(n, mu, marker="o", ms=3.5, lw=1.6, color=color, label=AGENT_LABELS.get(agent, agent))
        if np.any(sd > 0):
            ax.fill_between(n, mu - sd, mu + sd, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("number of surrounding vehicles")
    ax.set_ylabel("average speed [m/s]")
    ax.set_title(title or "Average speed in the randomly generated scenarios")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(plt, fig, path)


def _save(plt: Any, fig: Any, path: Path) -> Path:
    """Lay out ``fig``, write it as PNG at ``path`` (folders created) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_critical(summary: Summary, path: Path) -> Path:
    """Average speed and duration per agent in each critical scenario; PNG at ``path``."""
    plt = _pyplot()
    agents = [a for a in summary.agents() if any(r.agent == a for r in summary.critical)]
    scenarios = sorted({r.scenario for r in summary.critical})
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.8), dpi=120)
    width = 0.8 / max(1, len(scenarios))
    x = np.arange(len(agents), dtype=float)
    for panel, (ax, attr, label) in enumerate(
        zip(axes, ("speed", "duration"), ("average speed [m/s]", "duration [s]"), strict=True)
    ):
        for j, sc in enumerate(scenarios):
            mu, sd = [], []
            for a in agents:
                row = summary.critical_of(a, sc)
                mu.append(getattr(row, f"{attr}_mean") if row else np.nan)
                sd.append(getattr(row, f"{attr}_std") if row else 0.0)
            ax.bar(
                x + (j - (len(scenarios) - 1) / 2) * width,
                mu,
                width,
                yerr=sd,
                capsize=3,
                color=CRITICAL_COLORS[j % len(CRITICAL_COLORS)],
                label=CRITICAL_LABELS.get(sc, sc),
            )
        ax.set_xticks(x)
        ax.set_xticklabels([AGENT_LABELS.get(a, a) for a in agents], rotation=25, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.set_title(("a) ", "b) ")[panel] + ("Average speed" if attr == "speed" else "Duration"))
        ax.grid(True, axis="y", alpha=0.3)
    if scenarios:
        axes[0].legend(fontsize=7, loc="lower left")
    return _save(plt, fig, path)


def plot_verdicts(summary: Summary, path: Path) -> Path | None:
    """The forest plot of ``summary.verdicts`` (one panel per comparison) as PNG at ``path``;
    ``None`` (nothing written) without verdicts."""
    if not summary.verdicts:
        return None
    comparisons = comparisons_from_rows(summary.verdicts)
    return forest_plot(
        comparisons, path, title="Paired mean-speed differences (random suite)", labels=AGENT_LABELS
    )


def write_plots(summary: Summary, out_dir: Path) -> PlotFiles:
    """``speed_vs_density.png``, ``critical.png`` and, with paired verdicts,
    ``paired_forest.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    return PlotFiles(
        speed=plot_speed_vs_density(summary, out_dir / "speed_vs_density.png"),
        critical=plot_critical(summary, out_dir / "critical.png"),
        forest=plot_verdicts(summary, out_dir / "paired_forest.png"),
    )
