"""Wall time of a small evaluation on real SUMO, in process or on an embedded Ray.

``python benchmarks/bench_evaluate.py --workers 2`` runs the random and greedy agents on
``--n-values`` x ``--scenarios-per-n`` scenarios plus both critical ones into a fresh
directory and prints one JSON line: the wall time [s] with and without the Ray start, the
summed episode time [s] and a digest of the records (equal digests: equal records, whatever
``--workers``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path

from rlselect.evaluate import EvalPlan, run_evaluation
from rlselect.execution import Execution, ray_session


def main() -> None:
    """Parse the options, run the evaluation once, print the JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="Ray workers; 0 runs in process (default 2)")
    parser.add_argument("--n-values", type=int, nargs="+", default=[20, 40], help="traffic densities")
    parser.add_argument("--scenarios-per-n", type=int, default=2, help="random scenarios per density")
    parser.add_argument("--episode-seconds", type=float, default=30.0, help="episode length [s]")
    args = parser.parse_args()
    if args.workers < 0:
        parser.error(f"--workers must be >= 0, got {args.workers}")
    if any(n < 0 for n in args.n_values):
        parser.error(f"--n-values must be >= 0, got {args.n_values}")
    if args.scenarios_per_n < 1:
        parser.error(f"--scenarios-per-n must be >= 1, got {args.scenarios_per_n}")
    if not (math.isfinite(args.episode_seconds) and args.episode_seconds > 0):
        parser.error(f"--episode-seconds must be > 0, got {args.episode_seconds}")
    plan = EvalPlan(
        agents=("random", "greedy"),
        n_values=tuple(args.n_values),
        scenarios_per_n=args.scenarios_per_n,
        random_runs=1,
        episode_seconds=args.episode_seconds,
        tactical_train=0,
        tactical_held_out=0,
    )
    out = Path(tempfile.mkdtemp(prefix="bench_evaluate_"))
    t0 = time.perf_counter()
    with ray_session(Execution(workers=args.workers)):
        started = time.perf_counter() - t0
        report = run_evaluation(plan, out, workers=args.workers, progress=False)
    wall = time.perf_counter() - t0
    records = sorted(
        (r.agent, r.model, r.scenario, r.avg_speed, r.distance, r.decisions) for r in report.records
    )
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    print(
        json.dumps(
            {
                "commit": commit,
                "workers": args.workers,
                "units": len(plan.units()),
                "failed": len(report.failed),
                "wall_s": round(wall, 2),
                "ray_start_s": round(started, 2),
                "episode_s": round(sum(r.wall_s for r in report.records), 2),
                "records_sha256": hashlib.sha256(json.dumps(records).encode()).hexdigest()[:12],
            }
        )
    )


if __name__ == "__main__":
    main()
