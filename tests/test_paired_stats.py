"""Paired statistics against known distributions, verdicts on constructed cases, the forest plot."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlselect.forest_plot import forest_plot
from rlselect.paired_stats import (
    OVERALL,
    PairedScenario,
    PairedStatsError,
    VerdictRow,
    bootstrap_interval,
    bootstrap_means,
    compare,
    comparison_rows,
    comparisons_from_records,
    comparisons_from_rows,
    pair_records,
    stratified_bootstrap_means,
    verdict,
    verdict_pairs,
    verdict_rows,
    verdict_table,
)


def _coverage(n: int, sigma: float, mu: float, reps: int, resamples: int, seed: int) -> tuple[float, float]:
    """(fraction of intervals covering mu, mean interval width) over ``reps`` normal samples."""
    rng = np.random.default_rng(seed)
    hits, widths = 0, []
    for r in range(reps):
        iv = bootstrap_interval(rng.normal(mu, sigma, n), n_resamples=resamples, seed=r)
        hits += iv.lower <= mu <= iv.upper
        widths.append(iv.upper - iv.lower)
    return hits / reps, float(np.mean(widths))


def test_interval_covers_the_true_mean_95_percent_of_the_time_and_has_the_normal_width() -> None:
    n, sigma, mu, reps = 50, 1.3, 0.4, 400
    coverage, width = _coverage(n, sigma, mu, reps, resamples=600, seed=11)
    # binomial tolerance: 3 standard errors of a 95 % coverage over 400 repetitions (+-0.033);
    # the percentile interval of the mean is slightly short at n = 50 (ddof 0, ~0.5 %)
    assert abs(coverage - 0.95) <= 3.0 * np.sqrt(0.95 * 0.05 / reps)
    assert width == pytest.approx(2 * 1.96 * sigma / np.sqrt(n), rel=0.05)


def test_stratified_overall_interval_covers_the_pooled_mean_with_its_analytic_width() -> None:
    """Densities with different means and spreads: the overall mean's variance is
    sum_k (n_k / N)^2 sigma_k^2 / n_k."""
    mus, sigmas, n_k, reps = (0.5, -0.2, 1.0), (0.5, 1.0, 2.0), 30, 300
    truth = float(np.mean(mus))
    sd = np.sqrt(sum((1 / 3) ** 2 * s**2 / n_k for s in sigmas))
    rng = np.random.default_rng(5)
    hits, widths = 0, []
    for r in range(reps):
        pairs = [
            PairedScenario(f"s{k}_{i}", density=10 * (k + 1), agent=float(x), baseline=0.0)
            for k, (m, s) in enumerate(zip(mus, sigmas, strict=True))
            for i, x in enumerate(rng.normal(m, s, n_k))
        ]
        iv = compare("a", "b", pairs, n_resamples=500, seed=r).overall
        hits += iv.lower <= truth <= iv.upper
        widths.append(iv.upper - iv.lower)
    assert abs(hits / reps - 0.95) <= 3.0 * np.sqrt(0.95 * 0.05 / reps)
    assert float(np.mean(widths)) == pytest.approx(2 * 1.96 * sd, rel=0.06)


def test_stratified_replicates_keep_every_density_in_every_resample() -> None:
    # a stratum of constant values contributes exactly its sum to every replicate
    reps = stratified_bootstrap_means([np.full(4, 2.0), np.array([0.0, 6.0])], n_resamples=200, seed=1)
    assert set(np.round(reps * 6, 9)) <= {8.0, 14.0, 20.0}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), c=st.floats(-5, 5), n=st.integers(1, 20))
def test_bootstrap_is_seeded_and_a_constant_sample_gives_a_point_interval(
    seed: int, c: float, n: int
) -> None:
    d = np.full(n, c)
    iv = bootstrap_interval(d, n_resamples=50, seed=seed)
    assert iv.lower == pytest.approx(c) and iv.upper == pytest.approx(c) and iv.n == n
    x = np.random.default_rng(seed).normal(size=max(n, 2))
    assert np.array_equal(bootstrap_means(x, 30, seed), bootstrap_means(x, 30, seed))
    assert bootstrap_interval(x, 30, seed=seed) == bootstrap_interval(x, 30, seed=seed)


@pytest.mark.parametrize(
    ("lower", "upper", "expected"),
    [
        (0.01, 0.5, "superior"),
        (-0.05, 0.3, "non-inferior"),
        (-0.099, -0.01, "non-inferior"),
        (-0.5, -0.11, "inferior"),
        (-0.3, 0.2, "undecided"),
        (-0.1, 0.0, "undecided"),  # lower == -margin is not > -margin
        (-0.3, -0.1, "undecided"),  # upper == -margin is not < -margin
        (0.0, 0.0, "non-inferior"),
    ],
)
def test_verdict_rule_at_the_margin(lower: float, upper: float, expected: str) -> None:
    assert verdict(lower, upper, margin=0.1) == expected


def test_verdicts_of_constructed_comparisons() -> None:
    rng = np.random.default_rng(0)

    def pairs(shift: float) -> list[PairedScenario]:
        return [
            PairedScenario(f"s{d}_{i}", d, agent=20.0 + shift + float(e), baseline=20.0)
            for d in (10, 20)
            for i, e in enumerate(rng.normal(0.0, 0.05, 40))
        ]

    assert compare("a", "g", pairs(1.0), n_resamples=2000).overall.verdict == "superior"
    assert compare("a", "g", pairs(-0.03), n_resamples=2000).overall.verdict == "non-inferior"
    assert compare("a", "g", pairs(-1.0), n_resamples=2000).overall.verdict == "inferior"
    wide = [PairedScenario(f"w{i}", 10, agent=float(x), baseline=0.0) for i, x in enumerate([-3.0, 3.0] * 3)]
    result = compare("a", "g", wide, n_resamples=2000)
    assert result.overall.verdict == "undecided"
    assert [k for k, _ in result.per_density] == [10]


def test_compare_is_per_density_and_refuses_bad_input() -> None:
    ps = [
        PairedScenario(f"s{i}", d, agent=float(d), baseline=0.0) for i, d in enumerate([20, 10, 20, 10, 30])
    ]
    c = compare("a", "g", ps, n_resamples=100)
    assert [(k, iv.n, iv.mean) for k, iv in c.per_density] == [(10, 2, 10.0), (20, 2, 20.0), (30, 1, 30.0)]
    assert c.overall.mean == pytest.approx(18.0) and c.overall.n == 5
    rows = comparison_rows(c)
    assert [r["density"] for r in rows] == [10, 20, 30, "all"] and rows[-1]["verdict"] == "superior"
    with pytest.raises(PairedStatsError, match="twice"):
        compare("a", "g", ps + ps[:1])
    with pytest.raises(PairedStatsError, match="no paired"):
        compare("a", "g", [])
    with pytest.raises(PairedStatsError) as err:
        bootstrap_interval([1.0, float("nan")])
    assert err.value.field == "differences"
    with pytest.raises(PairedStatsError, match="n_resamples"):
        bootstrap_interval([1.0], n_resamples=0)
    with pytest.raises(PairedStatsError, match="interval"):
        verdict(1.0, 0.0)


@dataclass(frozen=True)
class _Rec:
    agent: str
    scenario: str
    n_vehicles: int
    avg_speed: float


def test_records_are_averaged_over_models_and_paired_by_scenario() -> None:
    recs = [
        _Rec("options", "e1", 10, 24.0),
        _Rec("options", "e1", 10, 26.0),  # a second model
        _Rec("greedy", "e1", 10, 23.0),
        _Rec("options", "e2", 20, 20.0),
        _Rec("greedy", "e2", 20, 21.0),
        _Rec("greedy", "e3", 20, 19.0),  # unpaired: left out
        _Rec("sumo", "e1", 10, 22.0),
    ]
    pairs = pair_records(recs, "options", "greedy")
    assert [(p.scenario, p.density, p.difference) for p in pairs] == [("e1", 10, 2.0), ("e2", 20, -1.0)]
    comps = comparisons_from_records(recs, [("options", "greedy"), ("high_level", "greedy")], n_resamples=50)
    assert [(c.agent, c.baseline) for c in comps] == [("options", "greedy")]
    with pytest.raises(PairedStatsError, match="share no scenario"):
        pair_records(recs[:2], "options", "greedy")


def test_forest_plot_writes_a_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ps = [
        PairedScenario(f"s{d}_{i}", d, float(rng.normal(0.2, 1)), 0.0)
        for d in (10, 20, 30)
        for i in range(10)
    ]
    comps = [compare("options", "greedy", ps, n_resamples=200), compare("high_level", "greedy", ps[:20])]
    out = forest_plot(comps, tmp_path / "fig" / "forest.png", title="paired")
    assert out.is_file() and out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(PairedStatsError):
        forest_plot([], tmp_path / "none.png")


def test_verdict_rows_are_flat_and_round_trip_to_the_comparison() -> None:
    rng = np.random.default_rng(2)
    ps = [PairedScenario(f"s{d}_{i}", d, float(rng.normal(0.3, 1)), 0.0) for d in (20, 10) for i in range(6)]
    comp = compare("options", "greedy", ps, n_resamples=300, seed=4)
    rows = verdict_rows(comp)
    assert [r.density for r in rows] == [10, 20, OVERALL]
    assert rows[-1].interval == comp.overall and rows[-1].margin == comp.margin
    other = compare("options", "highlevel", ps[:6], n_resamples=300)
    assert comparisons_from_rows([*rows, *verdict_rows(other)]) == [comp, other]
    with pytest.raises(PairedStatsError, match="no overall row"):
        comparisons_from_rows(rows[:-1])
    with pytest.raises(PairedStatsError, match="twice"):
        comparisons_from_rows([*rows, rows[0]])
    with pytest.raises(PairedStatsError, match="verdict"):
        VerdictRow("a", "b", 10, 3, 0.0, -1.0, 1.0, 0.1, 0.95, "better")


def test_verdict_pairs_and_table_follow_the_agents_present() -> None:
    agents = ["random", "greedy", "highlevel", "options"]
    extra = [("options", "highlevel"), ("options", "sumo")]
    assert verdict_pairs(agents, "greedy", extra) == [
        ("random", "greedy"),
        ("highlevel", "greedy"),
        ("options", "greedy"),
        ("options", "highlevel"),
    ]
    assert verdict_pairs(["options", "highlevel"], "greedy", extra) == [("options", "highlevel")]
    recs = [_Rec("options", "e1", 10, 24.0), _Rec("greedy", "e1", 10, 23.0), _Rec("sumo", "e9", 10, 20.0)]
    rows = verdict_table(recs, [("options", "greedy"), ("sumo", "greedy")], n_resamples=20)
    assert [(r.agent, r.density, r.mean_diff) for r in rows] == [
        ("options", 10, 1.0),
        ("options", OVERALL, 1.0),
    ]
    assert rows[-1].verdict == "superior"
