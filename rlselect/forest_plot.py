"""Forest plot of paired comparisons (:mod:`rlselect.paired_stats`).

One panel per comparison (agent - baseline); one row per density and a bold ``overall`` row
at the bottom: the observed mean paired difference [m/s] as a marker, its bootstrap interval as
a bar, coloured by verdict. Vertical lines mark zero (superiority) and ``-margin``
(non-inferiority).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rlselect.paired_stats import Interval, PairedComparison, PairedStatsError, Verdict

VERDICT_COLORS: dict[Verdict, str] = {
    "superior": "#1b7837",
    "non-inferior": "#5aae61",
    "inferior": "#c51b7d",
    "undecided": "#888888",
}
"""Bar colour per verdict."""


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _rows(comparison: PairedComparison) -> list[tuple[str, Interval]]:
    """(label, interval) from top to bottom: densities ascending, then overall."""
    rows = [(f"n = {k}", iv) for k, iv in comparison.per_density]
    return [*rows, ("overall", comparison.overall)]


def forest_plot(
    comparisons: Sequence[PairedComparison],
    path: Path,
    title: str | None = None,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """Write the forest plot of ``comparisons`` as PNG to ``path`` and return ``path``;
    ``labels``: display names of the agents in the panel titles (default: their names).

    Raises:
        PairedStatsError: for no comparisons.
    """
    if not comparisons:
        raise PairedStatsError("comparisons", "nothing to plot")
    plt = _pyplot()
    n_rows = max(len(c.per_density) + 1 for c in comparisons)
    fig, axes = plt.subplots(
        1,
        len(comparisons),
        figsize=(3.2 * len(comparisons) + 0.8, 0.32 * n_rows + 1.4),
        dpi=120,
        squeeze=False,
    )
    for ax, comp in zip(axes[0], comparisons, strict=True):
        rows = _rows(comp)
        for y, (label, iv) in enumerate(rows):
            color = VERDICT_COLORS[iv.verdict]
            bold = label == "overall"
            ax.plot([iv.lower, iv.upper], [y, y], color=color, lw=2.6 if bold else 1.6)
            ax.plot([iv.mean], [y], marker="D" if bold else "o", ms=6 if bold else 4, color=color)
        ax.axvline(0.0, color="black", lw=0.8)
        ax.axvline(-comp.margin, color="#b2182b", lw=0.8, ls="--")
        ax.set_yticks(range(len(rows)), [label for label, _ in rows])
        names = [(labels or {}).get(a, a) for a in (comp.agent, comp.baseline)]
        ax.set_title(f"{names[0]} - {names[1]}\noverall: {comp.overall.verdict}", fontsize=9)
        ax.set_xlabel("paired speed difference [m/s]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.invert_yaxis()
    handles = [plt.Line2D([], [], color=c, lw=2, label=v) for v, c in VERDICT_COLORS.items()]
    handles.append(plt.Line2D([], [], color="#b2182b", lw=0.8, ls="--", label="-margin"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0.0, 0.06, 1.0, 1.0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
