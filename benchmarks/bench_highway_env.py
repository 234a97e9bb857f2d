"""The gap planner against HighwayEnv's own IDM/MOBIL ego on seeded ``highway-v0`` episodes.

    .venv/bin/python benchmarks/bench_highway_env.py                    # 100 seeds x 2 settings x 2 drivers
    .venv/bin/python benchmarks/bench_highway_env.py --quick            # 2 seeds, 10 s episodes
    .venv/bin/python benchmarks/bench_highway_env.py --episodes 20 --jsonl runs.jsonl --out summary.json
    .venv/bin/python benchmarks/bench_highway_env.py --settings dense --drivers planner \
        --seed 40 --episodes 10 --jsonl part.jsonl                      # one setting and driver, seeds 40-49

Settings: ``default`` (HighwayEnv's defaults: 50 vehicles, ``vehicles_density`` 1, 4 lanes, 40 s)
and ``dense`` (the same 50 vehicles spawned at ``vehicles_density`` 2, half the spacing). Both
drivers run in the same config (``ContinuousAction``, 15 Hz policy = simulation frequency) and
seeds ``seed .. seed + episodes - 1``; ``--drivers`` runs only some (the summary reports what the
``--jsonl`` file holds for the others; ``--no-run`` only summarises that file). ``--jsonl``
appends one line per episode and skips the episodes already in it (a run can be continued).
Prints one JSON object: per setting and driver the collisions (and their kinds:
``struck_from_behind`` = hit from behind in its own lane), mean speed, lane changes; top-level
``planner_collisions``, ``idm_collisions``, ``planner_mean_speed``, ``idm_mean_speed`` per setting.
See docs/highway_env.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gapplanner.integrations.highway_env_episode import DRIVERS, EpisodeMetrics, TrafficSetting, run_episode

SETTINGS = {
    "default": TrafficSetting("default", vehicles_count=50, vehicles_density=1.0),
    "dense": TrafficSetting("dense", vehicles_count=50, vehicles_density=2.0),
}
"""The benchmark's traffic settings by name."""

CRASH_KINDS = ("struck_from_behind", "rear_end", "side")


def summarise(runs: Sequence[EpisodeMetrics]) -> dict[str, Any]:
    """Figures of one (setting, driver): counts, means [m/s], per-episode CPU [s]."""
    speeds = np.array([r.mean_speed for r in runs])
    out: dict[str, Any] = {
        "episodes": len(runs),
        "collisions": sum(r.crashed for r in runs),
        **{kind: sum(r.crash_kind == kind for r in runs) for kind in CRASH_KINDS},
        "collision_seeds": sorted(r.seed for r in runs if r.crashed),
        "mean_speed": float(speeds.mean()) if len(runs) else math.nan,
        "mean_speed_std": float(speeds.std()) if len(runs) else math.nan,
        "lane_changes_mean": float(np.mean([r.lane_changes for r in runs])) if runs else math.nan,
        "time_mean": float(np.mean([r.time for r in runs])) if runs else math.nan,
        "cpu_s_per_episode": float(np.mean([r.cpu_s for r in runs])) if runs else math.nan,
    }
    if runs and runs[0].driver == "planner":
        steps = sum(r.planner_plans + r.planner_gap_plans for r in runs)
        out["planner_ms_per_call"] = 1e3 * sum(r.planner_cpu_s for r in runs) / max(steps, 1)
        out["fallback_replans"] = sum(r.planner_fallback_steps for r in runs)
        out["override_replans"] = sum(r.planner_overrides for r in runs)
    return out


def paired_speed_gain(planner: Sequence[EpisodeMetrics], idm: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Planner minus IDM mean speed over the seeds both ran [m/s]: mean and its standard error."""
    by_seed = {r.seed: r.mean_speed for r in idm}
    diffs = np.array([r.mean_speed - by_seed[r.seed] for r in planner if r.seed in by_seed])
    if diffs.size == 0:
        return {"seeds": 0, "mean": math.nan, "stderr": math.nan}
    stderr = float(diffs.std(ddof=1) / math.sqrt(diffs.size)) if diffs.size > 1 else math.nan
    return {"seeds": int(diffs.size), "mean": float(diffs.mean()), "stderr": stderr}


def report(runs: Sequence[EpisodeMetrics], settings: Sequence[str], meta: dict[str, Any]) -> dict[str, Any]:
    """The printed JSON object."""
    table: dict[str, Any] = {}
    for name in settings:
        table[name] = {"setting": dataclasses.asdict(SETTINGS[name])}
        for driver in DRIVERS:
            table[name][driver] = summarise([r for r in runs if r.setting == name and r.driver == driver])
        table[name]["planner_minus_idm_speed"] = paired_speed_gain(
            [r for r in runs if r.setting == name and r.driver == "planner"],
            [r for r in runs if r.setting == name and r.driver == "idm"],
        )
    out: dict[str, Any] = {"meta": meta, "settings": table}
    for driver in DRIVERS:
        out[f"{driver}_collisions"] = {name: table[name][driver]["collisions"] for name in settings}
        out[f"{driver}_mean_speed"] = {name: table[name][driver]["mean_speed"] for name in settings}
    return out


def _finite_or_none(value: Any) -> Any:
    """``value`` with every NaN float replaced by ``None`` (strict JSON has no NaN)."""
    if isinstance(value, float):
        return None if math.isnan(value) else value
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _git(*args: str) -> str:
    """Output of ``git args`` (a short commit), ``"unknown"`` outside a checkout."""
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _load(path: Path | None) -> list[EpisodeMetrics]:
    if path is None or not path.exists():
        return []
    return [EpisodeMetrics(**json.loads(line)) for line in path.read_text().splitlines() if line.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=100, help="seeded episodes per setting and driver")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--settings", default="default,dense", help=f"comma-separated, of {sorted(SETTINGS)}")
    parser.add_argument("--drivers", default=",".join(DRIVERS), help=f"comma-separated, of {list(DRIVERS)}")
    parser.add_argument("--quick", action="store_true", help="2 episodes of 10 s per setting and driver")
    parser.add_argument("--jsonl", type=Path, help="append per-episode records here; skip those present")
    parser.add_argument(
        "--no-run", action="store_true", help="run nothing: summarise the --jsonl records of the seeds"
    )
    parser.add_argument("--out", type=Path, help="also write the summary JSON here")
    args = parser.parse_args(argv)
    settings = [s for s in args.settings.split(",") if s]
    drivers = [d for d in args.drivers.split(",") if d]
    unknown = [s for s in settings if s not in SETTINGS] + [d for d in drivers if d not in DRIVERS]
    if unknown or args.episodes < 1:
        parser.error(f"unknown settings or drivers {unknown}" if unknown else "--episodes must be >= 1")
    episodes = 2 if args.quick else args.episodes
    if args.quick:
        for name in settings:
            SETTINGS[name] = dataclasses.replace(SETTINGS[name], duration=10.0)
    runs = [r for r in _load(args.jsonl) if r.setting in settings and not args.quick]
    done = {(r.driver, r.setting, r.seed) for r in runs}
    for seed in range(args.seed, args.seed + episodes) if not args.no_run else ():
        for name in settings:
            for driver in drivers:
                if (driver, name, seed) in done:
                    continue
                record = run_episode(driver, SETTINGS[name], seed)
                runs.append(record)
                print(f"{name} {driver} seed {seed}: crashed={record.crashed} ({record.crash_kind}) "
                      f"v={record.mean_speed:.2f} lc={record.lane_changes}", file=sys.stderr)  # fmt: skip
                if args.jsonl is not None and not args.quick:
                    with args.jsonl.open("a") as fh:
                        fh.write(
                            json.dumps(dataclasses.asdict(record)) + "\n"
                        )  # NaN kept: read back by _load
    seeds = set(range(args.seed, args.seed + episodes))
    runs = [r for r in runs if r.seed in seeds]
    meta = {
        "commit": _git("rev-parse", "--short", "HEAD"),
        "driver_commit": _git("log", "-1", "--format=%h", "--", "gapplanner/integrations/highway_env*"),
        "seeds": [args.seed, args.seed + episodes - 1],
        "quick": bool(args.quick),
        "policy_frequency_hz": 15,
        "replan_period_s": 0.2,
        "perception": "perfect (true states of env.unwrapped.road.vehicles within 150 m)",
    }
    summary = report(runs, settings, meta)
    text = json.dumps(_finite_or_none(summary), indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
