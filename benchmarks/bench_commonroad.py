"""The gap planner and CommonRoad's reactive planner side by side on recorded highD/exiD traffic.

Prints ONE JSON object. On every scenario of ``--data`` (default ``../shared/commonroad``, its
``highD/`` and ``exiD/`` folders) both planners drive the planning problem in closed loop with
the same replanning period and horizon (default 0.2 s and 3.0 s) until the goal region is
reached, the run ends (collision, no trajectory) or ``--max-seconds`` have passed:

* ours: :func:`gapplanner.integrations.commonroad.drive` (greedy gap choice on the goal lanes,
  perception of each step only, the KS BMW 320i tracking the plan), in this interpreter;
* the peer: ``commonroad-reactive-planner`` 2025.1 through ``benchmarks/peer_reactive.py`` in
  ``--peer-python`` (``make peer-venv``); it plans against the scenario's collision checker,
  i.e. the obstacles' recorded future.

Both driven trajectories are judged by the same code, ``gapplanner.integrations.commonroad_check``
(the drivability checker: collision with every recorded obstacle over the whole run, road
boundary, KS feasibility for the BMW 320i, goal region), in this interpreter (``.venv``;
``--peer-python`` only runs the peer planner). The same code computes, per run, the RMS longitudinal
and lateral jerk (finite differences of speed and of speed x yaw rate), the minimum distance
between the ego's and any obstacle's rectangle, the minimum time-to-collision to any obstacle
whose rectangle overlaps the ego's lateral extent (ahead or behind, closing speed along the ego's
heading from the displacements; ``null`` when nothing closes in), the mean speed, and the median
and p95 wall time of one planning cycle. Totals: ``ours_success_rate``, ``peer_success_rate``,
``cycle_ms_median_ratio_peer_over_ours`` (the peer's median cycle over ours, all cycles of all
scenarios pooled; ours includes perception, ``ours_plan_call_ms_median`` is the ``plan`` call
alone)::

    nice .venv/bin/python benchmarks/bench_commonroad.py --out docs/data/commonroad_benchmark.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; a user mistake exits 2 with argparse's one line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "commonroad"), help="scenario folder")
    parser.add_argument(
        "--scenarios", nargs="*", default=None, help="scenario names (substrings) to run; default every one"
    )
    parser.add_argument("--max-seconds", type=float, default=20.0, help="longest run [s] (default 20)")
    parser.add_argument(
        "--horizon", type=float, default=3.0, help="planning horizon of both [s] (default 3.0)"
    )
    parser.add_argument(
        "--replan-period", type=float, default=0.2, help="replanning period [s] (default 0.2)"
    )
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peer" / "bin" / "python"))
    parser.add_argument("--no-peer", action="store_true", help="run our planner only")
    parser.add_argument("--peer-timeout", type=float, default=600.0, help="limit of one peer run [s]")
    parser.add_argument("--out", default=None, help="also write the JSON object to this file")
    args = parser.parse_args(argv)
    for name in ("max_seconds", "horizon", "replan_period", "peer_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if not Path(args.data).is_dir():
        parser.error(f"--data {args.data} is not a folder")
    if not args.no_peer and not Path(args.peer_python).exists():
        parser.error(f"--peer-python {args.peer_python} does not exist (make peer-venv, or --no-peer)")
    return args


def scenario_paths(data: str, names: list[str] | None) -> list[Path]:
    """The ``*.cr.xml`` files under ``data``, filtered by ``names`` (substrings)."""
    paths = sorted(Path(data).rglob("*.cr.xml"))
    if names:
        paths = [p for p in paths if any(n in p.name for n in names)]
    return paths


# ----------------------------------------------------------------------------- metrics


def _rectangle(x: float, y: float, heading: float, length: float, width: float) -> Any:
    from shapely.geometry import Polygon

    c, s = math.cos(heading), math.sin(heading)
    corners = [(0.5 * length, 0.5 * width), (-0.5 * length, 0.5 * width)]
    corners += [(-0.5 * length, -0.5 * width), (0.5 * length, -0.5 * width)]
    return Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in corners])


def run_metrics(
    scenario: Any, states: list[dict[str, float]], ego_length: float, ego_width: float
) -> dict[str, float]:
    """Jerks, clearances and speed of a driven run (module docstring)."""
    dt = float(scenario.dt)
    v = np.array([s["velocity"] for s in states])
    yaw = np.unwrap(np.array([s["orientation"] for s in states]))
    out: dict[str, float] = {"mean_speed": float(v.mean()), "duration_s": (len(states) - 1) * dt}
    if len(states) >= 4:
        lon_jerk = np.diff(v, 2) / dt**2
        lat_acc = v[1:] * np.diff(yaw) / dt
        lat_jerk = np.diff(lat_acc) / dt
        out["rms_lon_jerk"] = float(np.sqrt(np.mean(lon_jerk**2)))
        out["rms_lat_jerk"] = float(np.sqrt(np.mean(lat_jerk**2)))
    min_distance, min_ttc = math.inf, math.inf
    for i, st in enumerate(states):
        k = int(st["time_step"])
        ego = _rectangle(st["x"], st["y"], st["orientation"], ego_length, ego_width)
        heading = np.array([math.cos(st["orientation"]), math.sin(st["orientation"])])
        normal = np.array([-heading[1], heading[0]])
        ego_velocity = st["velocity"] * heading
        for obstacle in scenario.dynamic_obstacles:
            now = obstacle.state_at_time(k)
            if now is None:
                continue
            shape = obstacle.obstacle_shape
            body = _rectangle(
                float(now.position[0]),
                float(now.position[1]),
                float(now.orientation),
                float(shape.length),
                float(shape.width),
            )
            min_distance = min(min_distance, float(ego.distance(body)))
            before = obstacle.state_at_time(k - 1)
            if before is None:
                continue
            rel = np.asarray(now.position, dtype=np.float64) - np.array([st["x"], st["y"]])
            lon, lat = float(rel @ heading), float(rel @ normal)
            if abs(lat) >= 0.5 * (ego_width + float(shape.width)):
                continue
            obstacle_velocity = (np.asarray(now.position) - np.asarray(before.position)) / dt
            gap = abs(lon) - 0.5 * (ego_length + float(shape.length))
            closing = float((ego_velocity - obstacle_velocity) @ heading) * (1.0 if lon > 0 else -1.0)
            if closing > 1e-6:
                min_ttc = min(min_ttc, max(gap, 0.0) / closing)
        del i
    out["min_distance"] = min_distance
    out["min_ttc"] = min_ttc
    return out


def cycle_stats(cycle_s: list[float]) -> dict[str, float]:
    """Median and p95 of the planning cycles [ms]."""
    if not cycle_s:
        return {"cycle_ms_median": math.nan, "cycle_ms_p95": math.nan, "cycles": 0}
    ms = 1000.0 * np.asarray(cycle_s)
    return {
        "cycle_ms_median": float(np.median(ms)),
        "cycle_ms_p95": float(np.percentile(ms, 95)),
        "cycles": len(cycle_s),
    }


# ----------------------------------------------------------------------------- runs


def judge(scenario_path: Path, record: dict[str, Any]) -> dict[str, Any]:
    """The drivability checker's report of ``record``, in this interpreter."""
    from dataclasses import asdict

    from gapplanner.integrations.commonroad_check import check_run

    report = check_run(str(scenario_path), record)
    out = asdict(report)
    out["messages"] = list(report.messages)
    out["success"] = report.success
    return out


def run_ours(scenario: Any, problems: Any, args: argparse.Namespace) -> dict[str, Any]:
    """Our closed-loop run as the JSON record."""
    from gapplanner.integrations.commonroad import DriveConfig, drive

    config = DriveConfig(replan_period=args.replan_period, horizon=args.horizon, max_seconds=args.max_seconds)
    start = time.perf_counter()
    run = drive(scenario, problems, config=config)
    record = run.as_json()
    record["wall_s"] = time.perf_counter() - start
    return record


def run_peer(scenario_path: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The reactive planner's closed-loop run as the JSON record (``status`` "error" on failure)."""
    command = [
        args.peer_python,
        str(ROOT / "benchmarks" / "peer_reactive.py"),
        "--scenario",
        str(scenario_path),
        "--horizon",
        str(args.horizon),
        "--replan-period",
        str(args.replan_period),
        "--max-seconds",
        str(args.max_seconds),
    ]
    start = time.perf_counter()
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=args.peer_timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "states": [], "cycle_s": []}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = [line for line in done.stderr.splitlines() if "leaked" not in line][-3:]
        return {"status": "error", "error": tail, "states": [], "cycle_s": []}
    record: dict[str, Any] = json.loads(lines[-1])
    record["wall_s"] = time.perf_counter() - start
    record["vehicle_type_id"] = 2  # the reactive planner's default vehicle: BMW 320i
    return record


def summary(
    scenario: Any, record: dict[str, Any], verdict: dict[str, Any], ego: tuple[float, float]
) -> dict[str, Any]:
    """One planner's entry for one scenario."""
    out: dict[str, Any] = {"status": record.get("status"), "success": bool(verdict.get("success", False))}
    out["checks"] = {
        k: verdict.get(k)
        for k in ("collision_free", "road_compliant", "feasible", "goal_reached", "starts_at_initial_state")
    }
    if verdict.get("messages") or verdict.get("error"):
        out["messages"] = verdict.get("messages") or verdict.get("error")
    out.update(cycle_stats(record.get("cycle_s", [])))
    if record.get("plan_s"):
        out["plan_call_ms_median"] = float(np.median(record["plan_s"])) * 1000.0
    if len(record.get("states", [])) >= 2:
        out.update(run_metrics(scenario, record["states"], *ego))
    return out


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float (an infinite TTC: nothing closing in) as ``None``."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def _commit() -> str:
    """Short commit of the working tree ("unknown" outside git)."""
    done = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    return done.stdout.strip() or "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print (and with ``--out`` write) its JSON object."""
    args = parse_args(argv)
    from commonroad.common.file_reader import CommonRoadFileReader

    from gapplanner.integrations.commonroad_vehicle import vehicle_parameters

    paths = scenario_paths(args.data, args.scenarios)
    if not paths:
        print(f"error: no scenario under {args.data} matches {args.scenarios}", file=sys.stderr)
        return 2
    params, _ = vehicle_parameters(2)
    ego = (params.length, params.width)
    per_scenario: dict[str, Any] = {}
    ours_cycles: list[float] = []
    ours_plans: list[float] = []
    peer_cycles: list[float] = []
    for path in paths:
        scenario, problems = CommonRoadFileReader(str(path)).open()
        name = path.name.removesuffix(".cr.xml")
        ours = run_ours(scenario, problems, args)
        ours_cycles += ours["cycle_s"]
        ours_plans += ours["plan_s"]
        entry = {"ours": summary(scenario, ours, judge(path, ours), ego)}
        if not args.no_peer:
            peer = run_peer(path, args)
            peer_cycles += peer.get("cycle_s", [])
            verdict = judge(path, peer) if len(peer["states"]) >= 2 else {}
            entry["peer"] = summary(scenario, peer, verdict, ego)
        per_scenario[name] = entry
        print(
            f"{name}: ours {entry['ours']['success']}"
            + (f", peer {entry['peer']['success']}" if "peer" in entry else ""),
            file=sys.stderr,
        )
    n = len(per_scenario)
    result: dict[str, Any] = {
        "benchmark": "bench_commonroad",
        "horizon_s": args.horizon,
        "replan_period_s": args.replan_period,
        "max_seconds": args.max_seconds,
        "vehicle": "KS model, VehicleType.BMW_320i (both planners)",
        "checker_python": sys.executable,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "commit": _commit(),
        "ours_success_rate": sum(e["ours"]["success"] for e in per_scenario.values()) / n,
        "ours_cycle_ms_median": float(np.median(ours_cycles)) * 1000.0 if ours_cycles else math.nan,
        "ours_plan_call_ms_median": float(np.median(ours_plans)) * 1000.0 if ours_plans else math.nan,
    }
    if not args.no_peer:
        result["peer_success_rate"] = sum(e["peer"]["success"] for e in per_scenario.values()) / n
        result["peer_cycle_ms_median"] = float(np.median(peer_cycles)) * 1000.0 if peer_cycles else math.nan
        result["cycle_ms_median_ratio_peer_over_ours"] = (
            result["peer_cycle_ms_median"] / result["ours_cycle_ms_median"]
        )
        result["success_at_least_peer_on_every_scenario"] = all(
            e["ours"]["success"] >= e["peer"]["success"] for e in per_scenario.values()
        )
    result["scenarios"] = per_scenario
    text = json.dumps(_finite(result), indent=1, allow_nan=False)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
