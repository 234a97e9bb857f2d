"""Paired comparison of two agents on the same scenarios: bootstrap intervals and verdicts.

For an agent against a baseline (every agent against greedy, options against high-level) the
unit of analysis is the scenario: its paired difference is the agent's mean speed minus the
baseline's on that scenario (each averaged over its models / runs first). Per density the mean
difference gets a percentile bootstrap interval (Efron & Tibshirani 1993, ch. 13) over the
density's scenarios; overall, scenarios are resampled within each density (stratified
bootstrap), so every replicate keeps the suite's design.

Verdict at margin ``delta`` (0.1 m/s by default), from the two-sided 95 % interval [lo, hi]
of the mean difference, checked in this order (the confidence-interval form of the standard
non-inferiority test, CONSORT extension for non-inferiority trials, Piaggio et al., JAMA 2012;
ICH E9 / E10):

* ``superior``: lo > 0
* ``non-inferior``: lo > -delta
* ``inferior``: hi < -delta
* ``undecided``: otherwise (the interval straddles -delta).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Verdict = Literal["superior", "non-inferior", "inferior", "undecided"]
"""Outcome of the comparison at the margin (module docstring)."""
VERDICTS: tuple[Verdict, ...] = ("superior", "non-inferior", "inferior", "undecided")
DEFAULT_MARGIN = 0.1
"""Non-inferiority margin [m/s] on the mean speed difference."""
DEFAULT_RESAMPLES = 10_000
"""Bootstrap resamples."""
DEFAULT_CONFIDENCE = 0.95
"""Two-sided confidence level of the intervals."""


class PairedStatsError(ValueError):
    """Bad input to the paired statistics; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class SpeedRecord(Protocol):
    """What :func:`pair_records` reads of an episode record (``EpisodeRecord`` has it)."""

    @property
    def agent(self) -> str: ...
    @property
    def scenario(self) -> str: ...
    @property
    def n_vehicles(self) -> int: ...
    @property
    def avg_speed(self) -> float: ...


@dataclass(frozen=True, slots=True)
class PairedScenario:
    """One scenario's paired values."""

    scenario: str
    density: int
    """Number of surrounding vehicles (the stratum)."""
    agent: float
    """The agent's mean speed on this scenario [m/s]."""
    baseline: float
    """The baseline's mean speed on this scenario [m/s]."""

    @property
    def difference(self) -> float:
        """agent - baseline [m/s]."""
        return self.agent - self.baseline


@dataclass(frozen=True, slots=True)
class Interval:
    """A bootstrap interval of the mean paired difference."""

    mean: float
    """Observed mean difference [m/s]."""
    lower: float
    """Lower bound [m/s]."""
    upper: float
    """Upper bound [m/s]."""
    n: int
    """Scenarios."""
    verdict: Verdict
    """At the comparison's margin (module docstring)."""


@dataclass(frozen=True, slots=True)
class PairedComparison:
    """An agent against a baseline: per density and overall."""

    agent: str
    baseline: str
    margin: float
    """[m/s]."""
    confidence: float
    per_density: tuple[tuple[int, Interval], ...]
    """(density, interval), densities ascending."""
    overall: Interval
    """Stratified by density."""


def verdict(lower: float, upper: float, margin: float = DEFAULT_MARGIN) -> Verdict:
    """The verdict of an interval [lower, upper] at ``margin`` (module docstring).

    Raises:
        PairedStatsError: for lower > upper, a non-finite bound or a negative margin.
    """
    if not (math.isfinite(lower) and math.isfinite(upper)) or lower > upper:
        raise PairedStatsError("interval", f"need finite lower <= upper, got [{lower!r}, {upper!r}]")
    if not margin >= 0.0:
        raise PairedStatsError("margin", f"must be >= 0, got {margin!r}")
    if lower > 0.0:
        return "superior"
    if lower > -margin:
        return "non-inferior"
    if upper < -margin:
        return "inferior"
    return "undecided"


def _as_differences(values: ArrayLike, field: str) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise PairedStatsError(field, f"need a non-empty 1-d array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PairedStatsError(field, "contains non-finite values")
    return arr


def _check(n_resamples: int, confidence: float) -> None:
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 1:
        raise PairedStatsError("n_resamples", f"must be an int >= 1, got {n_resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise PairedStatsError("confidence", f"must lie in (0, 1), got {confidence!r}")


def bootstrap_means(
    differences: ArrayLike, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> NDArray[np.float64]:
    """Bootstrap replicates of the mean of ``differences`` (n,), shape (n_resamples,)."""
    d = _as_differences(differences, "differences")
    _check(n_resamples, DEFAULT_CONFIDENCE)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_resamples, d.size))
    return np.asarray(d[idx].mean(axis=1), dtype=np.float64)


def stratified_bootstrap_means(
    strata: Sequence[ArrayLike], n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> NDArray[np.float64]:
    """Replicates of the pooled mean over ``strata`` (each (n_k,)), resampling within each
    stratum: mean_b = sum_k n_k mean_kb / sum_k n_k, shape (n_resamples,)."""
    arrays = [_as_differences(s, f"strata[{k}]") for k, s in enumerate(strata)]
    if not arrays:
        raise PairedStatsError("strata", "need at least one stratum")
    _check(n_resamples, DEFAULT_CONFIDENCE)
    rng = np.random.default_rng(seed)
    total = np.zeros(n_resamples)
    for d in arrays:
        idx = rng.integers(0, d.size, size=(n_resamples, d.size))
        total += d[idx].sum(axis=1)
    return np.asarray(total / sum(d.size for d in arrays), dtype=np.float64)


def percentile_interval(
    replicates: ArrayLike,
    observed: float,
    n: int,
    confidence: float = DEFAULT_CONFIDENCE,
    margin: float = DEFAULT_MARGIN,
) -> Interval:
    """The percentile interval of bootstrap ``replicates`` (B,) around the ``observed`` mean."""
    _check(1, confidence)
    reps = _as_differences(replicates, "replicates")
    alpha = 1.0 - confidence
    lo, hi = (float(x) for x in np.quantile(reps, [alpha / 2.0, 1.0 - alpha / 2.0]))
    return Interval(mean=float(observed), lower=lo, upper=hi, n=n, verdict=verdict(lo, hi, margin))


def bootstrap_interval(
    differences: ArrayLike,
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    margin: float = DEFAULT_MARGIN,
    seed: int = 0,
) -> Interval:
    """Percentile bootstrap interval of the mean of ``differences`` (n,) [m/s], and its verdict."""
    d = _as_differences(differences, "differences")
    _check(n_resamples, confidence)
    reps = bootstrap_means(d, n_resamples, seed)
    return percentile_interval(reps, float(d.mean()), d.size, confidence, margin)


def compare(
    agent: str,
    baseline: str,
    pairs: Iterable[PairedScenario],
    margin: float = DEFAULT_MARGIN,
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> PairedComparison:
    """``agent`` against ``baseline`` over ``pairs``: an interval per density and a stratified
    overall one (each density's stream from ``seed`` and the density, so adding a density
    leaves the others' intervals unchanged).

    Raises:
        PairedStatsError: for no pairs, a scenario given twice or bad settings.
    """
    items = list(pairs)
    if not items:
        raise PairedStatsError("pairs", f"no paired scenarios for {agent} against {baseline}")
    names = [p.scenario for p in items]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise PairedStatsError("pairs", f"scenarios given twice: {dup[:5]}")
    _check(n_resamples, confidence)
    by_density: dict[int, list[float]] = defaultdict(list)
    for p in items:
        by_density[p.density].append(p.difference)
    densities = sorted(by_density)
    per = tuple(
        (k, bootstrap_interval(by_density[k], n_resamples, confidence, margin, seed=_stream(seed, k)))
        for k in densities
    )
    strata = [np.asarray(by_density[k]) for k in densities]
    reps = stratified_bootstrap_means(strata, n_resamples, seed=_stream(seed, -1))
    observed = float(np.concatenate(strata).mean())
    overall = percentile_interval(reps, observed, len(items), confidence, margin)
    return PairedComparison(
        agent=agent, baseline=baseline, margin=margin, confidence=confidence, per_density=per, overall=overall
    )


def _stream(seed: int, key: int) -> int:
    """A child seed of ``seed`` for stratum ``key`` (-1: the overall interval)."""
    return int(np.random.SeedSequence([seed, key + 1]).generate_state(1)[0])


def pair_records(records: Iterable[SpeedRecord], agent: str, baseline: str) -> list[PairedScenario]:
    """Pairs of per-scenario mean speeds (averaged over each agent's models / runs) on the
    scenarios both agents ran, in scenario order.

    Raises:
        PairedStatsError: when the two share no scenario, or one scenario has two densities.
    """
    speeds: dict[tuple[str, str], list[float]] = defaultdict(list)
    density: dict[str, int] = {}
    for r in records:
        if r.agent not in (agent, baseline):
            continue
        if density.setdefault(r.scenario, r.n_vehicles) != r.n_vehicles:
            raise PairedStatsError("records", f"scenario {r.scenario!r} has two densities")
        speeds[(r.agent, r.scenario)].append(float(r.avg_speed))
    common = sorted({s for a, s in speeds if a == agent} & {s for a, s in speeds if a == baseline})
    if not common:
        raise PairedStatsError("records", f"{agent} and {baseline} share no scenario")
    return [
        PairedScenario(
            scenario=s,
            density=density[s],
            agent=float(np.mean(speeds[(agent, s)])),
            baseline=float(np.mean(speeds[(baseline, s)])),
        )
        for s in common
    ]


def comparisons_from_records(
    records: Sequence[SpeedRecord],
    pairs: Sequence[tuple[str, str]],
    margin: float = DEFAULT_MARGIN,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> list[PairedComparison]:
    """One :class:`PairedComparison` per (agent, baseline) in ``pairs`` whose agents share a
    scenario (e.g. every agent against ``greedy``, ``options`` against ``high_level``)."""
    scenarios: dict[str, set[str]] = defaultdict(set)
    for r in records:
        scenarios[r.agent].add(r.scenario)
    return [
        compare(a, b, pair_records(records, a, b), margin=margin, n_resamples=n_resamples, seed=seed)
        for a, b in pairs
        if scenarios[a] & scenarios[b]
    ]


def comparison_rows(comparison: PairedComparison) -> list[dict[str, str | int | float]]:
    """CSV-ready rows: one per density and one ``overall`` (density ``"all"``)."""
    rows: list[tuple[str | int, Interval]] = [(k, iv) for k, iv in comparison.per_density]
    rows.append(("all", comparison.overall))
    return [
        {
            "agent": comparison.agent,
            "baseline": comparison.baseline,
            "density": density,
            "n": iv.n,
            "mean_diff": iv.mean,
            "lower": iv.lower,
            "upper": iv.upper,
            "margin": comparison.margin,
            "verdict": iv.verdict,
        }
        for density, iv in rows
    ]


OVERALL = -1
"""``VerdictRow.density`` of a comparison's stratified overall row."""


@dataclass(frozen=True, slots=True)
class VerdictRow:
    """One row of the verdict table: a comparison at one density, or overall (flat, JSON-ready)."""

    agent: str
    baseline: str
    density: int
    """Surrounding vehicles, or :data:`OVERALL` for the stratified overall interval."""
    n: int
    """Paired scenarios."""
    mean_diff: float
    """Mean over scenarios of agent - baseline [m/s]."""
    lower: float
    """Lower bound of the bootstrap interval [m/s]."""
    upper: float
    """Upper bound [m/s]."""
    margin: float
    """Non-inferiority margin [m/s]."""
    confidence: float
    verdict: str
    """One of :data:`VERDICTS`."""

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise PairedStatsError("verdict", f"must be one of {VERDICTS}, got {self.verdict!r}")

    @property
    def interval(self) -> Interval:
        """The row as an :class:`Interval`."""
        v = next(x for x in VERDICTS if x == self.verdict)
        return Interval(mean=self.mean_diff, lower=self.lower, upper=self.upper, n=self.n, verdict=v)


def verdict_rows(comparison: PairedComparison) -> list[VerdictRow]:
    """The rows of ``comparison``: one per density (ascending), then the :data:`OVERALL` one."""
    rows = [*comparison.per_density, (OVERALL, comparison.overall)]
    return [
        VerdictRow(
            agent=comparison.agent,
            baseline=comparison.baseline,
            density=density,
            n=iv.n,
            mean_diff=iv.mean,
            lower=iv.lower,
            upper=iv.upper,
            margin=comparison.margin,
            confidence=comparison.confidence,
            verdict=iv.verdict,
        )
        for density, iv in rows
    ]


def comparisons_from_rows(rows: Iterable[VerdictRow]) -> list[PairedComparison]:
    """Inverse of :func:`verdict_rows` over a table of several comparisons, in the order of each
    comparison's first row (e.g. the forest plot of a stored summary).

    Raises:
        PairedStatsError: for a comparison without its overall row, or with two rows of one density.
    """
    grouped: dict[tuple[str, str], list[VerdictRow]] = {}
    for r in rows:
        grouped.setdefault((r.agent, r.baseline), []).append(r)
    out: list[PairedComparison] = []
    for (agent, baseline), rs in grouped.items():
        densities = [r.density for r in rs]
        if len(set(densities)) != len(densities):
            raise PairedStatsError("rows", f"{agent} against {baseline}: a density given twice")
        overall = [r for r in rs if r.density == OVERALL]
        if not overall:
            raise PairedStatsError("rows", f"{agent} against {baseline}: no overall row")
        per = tuple(sorted(((r.density, r.interval) for r in rs if r.density != OVERALL), key=lambda x: x[0]))
        out.append(
            PairedComparison(
                agent=agent,
                baseline=baseline,
                margin=overall[0].margin,
                confidence=overall[0].confidence,
                per_density=per,
                overall=overall[0].interval,
            )
        )
    return out


def verdict_pairs(
    agents: Sequence[str], baseline: str, extra: Sequence[tuple[str, str]] = ()
) -> list[tuple[str, str]]:
    """(agent, baseline) pairs among ``agents`` (in their order): each against ``baseline``
    (when present), then the ``extra`` pairs whose two agents are present."""
    present = set(agents)
    pairs = [(a, baseline) for a in agents if a != baseline and baseline in present]
    return pairs + [(a, b) for a, b in extra if a in present and b in present and (a, b) not in pairs]


def verdict_table(
    records: Sequence[SpeedRecord],
    pairs: Sequence[tuple[str, str]],
    margin: float = DEFAULT_MARGIN,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> list[VerdictRow]:
    """:func:`verdict_rows` of every comparison of :func:`comparisons_from_records` (a pair whose
    agents share no scenario gets no rows)."""
    comparisons = comparisons_from_records(records, pairs, margin, n_resamples, seed)
    return [row for comparison in comparisons for row in verdict_rows(comparison)]
