"""How likely is issue 5's band target on a suite of k scenarios per density?

The target: in every density band, the options agent's mean average speed over the band's
scenarios is >= every baseline's. With k scenarios per band that mean is itself a draw. This
script takes an evaluation's per-episode records (``episodes.csv``), reduces them to one speed
per (agent, scenario) (the mean over models or runs, as the report does), and resamples k
scenarios per band with replacement, the same scenarios for every agent. It prints, per band
and over all bands together, the share of draws in which the target holds:

* ``observed``: the bands' per-scenario speeds as measured;
* ``equal``: the options agent's speeds shifted per band so that its mean equals the best
  baseline's (an agent exactly as fast as the best baseline in every band, with the measured
  scenario-to-scenario spread);
* ``needed``: shifted so that it leads the best baseline in band n by
  ``z sd_n / sqrt(k)`` with ``z = Phi^-1(p^(1/bands))`` (normal approximation; ``sd_n`` the
  per-scenario spread of its difference to that baseline), the smallest lead that gives the
  target probability ``p`` (``--odds``) when every band needs the same per-band probability.

The bands are drawn independently, so "all bands" is close to the product of the per-band
shares. Only the agents in the CSV count as baselines.

    python experiments/band_target_odds.py docs/data/rollout-labels-two-datasets/seed300000_episodes.csv \
        --scenarios 10 30 100 > docs/data/rollout-labels-two-datasets/seed300000_band_target_odds.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from rlselect.evaluate import read_episodes_csv, scenario_speeds

REFERENCE = "options"


def band_speeds(path: Path) -> tuple[list[str], dict[int, np.ndarray]]:
    """Agents (reference first) and, per density, speeds [m/s] of shape (scenarios, agents)."""
    speed, density = scenario_speeds(read_episodes_csv(path))
    agents = sorted({a for a, _ in speed})
    if REFERENCE not in agents or len(agents) < 2:
        raise SystemExit(f"{path}: needs the {REFERENCE!r} agent and at least one baseline, has {agents}")
    agents = [REFERENCE, *(a for a in agents if a != REFERENCE)]
    bands: dict[int, np.ndarray] = {}
    for n in sorted(set(density.values())):
        shared = [s for s in sorted(density) if density[s] == n and all((a, s) in speed for a in agents)]
        bands[n] = np.array([[speed[(a, s)] for a in agents] for s in shared])
    return agents, bands


def met_share(speeds: np.ndarray, k: int, draws: int, rng: np.random.Generator) -> np.ndarray:
    """Per draw, whether the reference's mean over k resampled scenarios is >= every other's.

    ``speeds``: (scenarios, agents), reference in column 0; returns a bool array (draws,).
    """
    idx = rng.integers(0, speeds.shape[0], size=(draws, k))
    means = speeds[idx].mean(axis=1)  # (draws, agents)
    met: np.ndarray = means[:, 0] >= means[:, 1:].max(axis=1)
    return met


def best_baseline(speeds: np.ndarray) -> int:
    """Column of the baseline with the highest mean in ``speeds`` (scenarios, agents)."""
    return 1 + int(np.argmax(speeds[:, 1:].mean(axis=0)))


def needed_lead(speeds: np.ndarray, k: int, n_bands: int, p: float) -> float:
    """Lead over the best baseline [m/s] for probability ``p`` over ``n_bands`` bands."""
    from scipy import stats

    diff = speeds[:, 0] - speeds[:, best_baseline(speeds)]
    return float(stats.norm.ppf(p ** (1.0 / n_bands)) * diff.std(ddof=1) / np.sqrt(k))


def odds(
    bands: dict[int, np.ndarray], k: int, draws: int, seed: int, lead: dict[int, float] | None
) -> dict[str, Any]:
    """Share of draws meeting the target per band and in all bands at once; with ``lead``,
    the options agent's speeds are first shifted to that mean lead [m/s] over the best baseline."""
    rng = np.random.default_rng(seed)
    per_band: dict[str, float] = {}
    every = np.ones(draws, dtype=bool)
    for n, speeds in bands.items():
        s = speeds.copy()
        if lead is not None:
            s[:, 0] += lead[n] + s[:, best_baseline(s)].mean() - s[:, 0].mean()
        met = met_share(s, k, draws, rng)
        per_band[str(n)] = round(float(met.mean()), 4)
        every &= met
    return {"per_band": per_band, "all_bands": round(float(every.mean()), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("episodes_csv", type=Path)
    parser.add_argument("--scenarios", type=int, nargs="+", default=[10], help="k per band")
    parser.add_argument("--draws", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--odds", type=float, default=0.5, help="target probability of 'needed'")
    args = parser.parse_args()
    if not args.episodes_csv.is_file():
        parser.error(f"{args.episodes_csv}: not an existing file")
    if min(args.scenarios) < 1:
        parser.error(f"--scenarios must be >= 1 per band, got {args.scenarios}")
    if args.draws < 1:
        parser.error(f"--draws must be >= 1, got {args.draws}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if not 0.0 < args.odds < 1.0:
        parser.error(f"--odds must be a probability in (0, 1), got {args.odds}")
    try:
        agents, bands = band_speeds(args.episodes_csv)
    except KeyError as exc:
        parser.error(f"{args.episodes_csv}: not an evaluation's episodes.csv (no column {exc})")
    except ValueError as exc:  # an unparsable number, not text
        parser.error(f"{args.episodes_csv}: not an evaluation's episodes.csv ({exc})")
    result: dict[str, Any] = {
        "episodes_csv": str(args.episodes_csv),
        "agents": agents,
        "scenarios_per_band": {str(n): int(s.shape[0]) for n, s in bands.items()},
        "options_minus_best_baseline_mean": {
            str(n): round(float(s[:, 0].mean() - s[:, best_baseline(s)].mean()), 3) for n, s in bands.items()
        },
        "best_baseline": {str(n): agents[best_baseline(s)] for n, s in bands.items()},
        "per_scenario_sd_options_minus_best_baseline": {
            str(n): round(float((s[:, 0] - s[:, best_baseline(s)]).std(ddof=1)), 3) for n, s in bands.items()
        },
        "draws": args.draws,
    }
    for k in args.scenarios:
        lead = {n: needed_lead(s, k, len(bands), args.odds) for n, s in bands.items()}
        result[f"k={k}"] = {
            "observed": odds(bands, k, args.draws, args.seed, lead=None),
            "equal": odds(bands, k, args.draws, args.seed, lead=dict.fromkeys(bands, 0.0)),
            "needed": {
                "odds": args.odds,
                "lead": {str(n): round(v, 3) for n, v in lead.items()},
                **odds(bands, k, args.draws, args.seed, lead=lead),
            },
        }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
