"""Learner benchmark: training speed (Table I network, batch 64, CPU) and collection throughput.

Prints ONE JSON object:

* ``train_synthetic``: gradient steps/s on random transitions padded like the SUMO env's
  observation (``max_vehicles`` x 3 vehicles, ``max_gaps`` x 5 gaps, uniform counts), and the
  projected wall time of the paper's 75K steps;
* ``collect``: transitions/s of ``collect`` with 1 and 2 worker processes on real SUMO
  (options mode, same seeds, same transition target) and their ratio;
* ``train_real``: the same training measurement on the dataset the 2-worker run collected
  (padding trimmed to what the data uses, as ``train`` does).

Usage: ``.venv/bin/python benchmarks/bench_train.py [--steps 3000] [--transitions 1200]
[--repeats 2] [--full-train] [--no-collect]``. The machine is shared, so each worker count
runs ``--repeats`` times, interleaved, and the fastest run of each is reported.
``--full-train`` also runs all 75K steps once and reports the measured wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rlselect.collect import CollectConfig, collect
from rlselect.dataset import load_tensors

if TYPE_CHECKING:  # torch: imported where it trains, so --help and the argument checks start fast
    from rlselect.batch import TransitionTensors

PAPER_STEPS = 75_000


def bench_training(data: TransitionTensors, steps: int, warmup: int = 200) -> dict[str, Any]:
    """Steps/s of :class:`Trainer` at Table I settings on ``data`` (after ``warmup`` steps)."""
    import torch

    from rlselect.trainer import TrainConfig, Trainer

    trainer = Trainer(TrainConfig(steps=warmup + steps), data)
    trainer.train(steps=warmup, progress=False)
    t0 = time.perf_counter()
    trainer.train(steps=warmup + steps, progress=False)
    wall = time.perf_counter() - t0
    rate = steps / wall
    return {
        "steps": steps,
        "batch_size": trainer.config.batch_size,
        "torch_threads": torch.get_num_threads(),
        "transitions": data.size,
        "vehicle_slots": int(data.obs.vehicles.shape[1]),
        "gap_slots": int(data.obs.gaps.shape[1]),
        "mean_vehicles": float(data.obs.vehicles_mask.sum(1).float().mean()),
        "mean_proposals": float(data.obs.action_mask.sum(1).float().mean()),
        "steps_per_s": round(rate, 1),
        "projected_75k_s": round(PAPER_STEPS / rate, 1),
    }


def bench_full_training(data: TransitionTensors) -> dict[str, Any]:
    """Wall time of all 75K Table I steps."""
    from rlselect.trainer import TrainConfig, Trainer

    t0 = time.perf_counter()
    Trainer(TrainConfig(), data).train(progress=False)
    return {"steps": PAPER_STEPS, "wall_s": round(time.perf_counter() - t0, 1)}


def bench_collection(root: Path, transitions: int, workers: int) -> dict[str, Any]:
    """Transitions/s of a fresh options-mode collection on real SUMO (wall clock, including
    worker start-up), plus the CPU seconds the workers and the parent spent."""
    out = root / f"w{workers}"
    shutil.rmtree(out, ignore_errors=True)
    config = CollectConfig(out=str(out), transitions=transitions, workers=workers, seed=0)
    load = os.getloadavg()[0]
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    self0 = resource.getrusage(resource.RUSAGE_SELF)
    result = collect(config, progress=False)
    children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    self1 = resource.getrusage(resource.RUSAGE_SELF)
    worker_cpu = (children1.ru_utime + children1.ru_stime) - (children0.ru_utime + children0.ru_stime)
    parent_cpu = (self1.ru_utime + self1.ru_stime) - (self0.ru_utime + self0.ru_stime)
    return {
        "workers": workers,
        "transitions": result.transitions,
        "episodes": result.episodes,
        "wall_s": round(result.wall_s, 2),
        "transitions_per_s": round(result.transitions_per_s, 1),
        "startup_s": round(result.startup_s, 2),
        "transitions_per_s_after_startup": round(
            result.new_transitions / max(result.wall_s - result.startup_s, 1e-9), 1
        ),
        "worker_cpu_s": round(worker_cpu, 2),
        "parent_cpu_s": round(parent_cpu, 2),
        "worker_restarts": result.worker_restarts,
        "load_avg_before": round(load, 2),
    }


def best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the highest throughput (the least disturbed by other load)."""
    return max(runs, key=lambda r: float(r["transitions_per_s"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="timed gradient steps")
    parser.add_argument("--transitions", type=int, default=1200, help="per collection run")
    parser.add_argument("--max-vehicles", type=int, default=40, help="synthetic vehicle slots")
    parser.add_argument("--max-gaps", type=int, default=16, help="synthetic gap slots")
    parser.add_argument("--repeats", type=int, default=2, help="collection runs per worker count")
    parser.add_argument("--full-train", action="store_true", help="also time all 75K steps")
    parser.add_argument("--no-collect", action="store_true", help="skip the SUMO runs")
    args = parser.parse_args()
    for flag in ("steps", "transitions", "max_vehicles", "max_gaps", "repeats"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    import torch

    from rlselect.synthetic import random_transitions

    report: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "load_avg_1min": round(os.getloadavg()[0], 2),
        }
    }
    synthetic = random_transitions(50_000, max_vehicles=args.max_vehicles, max_gaps=args.max_gaps)
    report["train_synthetic"] = bench_training(synthetic, args.steps)
    if args.full_train:
        report["train_full_75k_synthetic"] = bench_full_training(synthetic)
    if not args.no_collect:
        with tempfile.TemporaryDirectory(prefix="bench_collect_") as tmp:
            root = Path(tmp)
            ones: list[dict[str, Any]] = []
            twos: list[dict[str, Any]] = []
            for _ in range(args.repeats):  # interleaved, so drifting load hits both alike
                ones.append(bench_collection(root, args.transitions, 1))
                twos.append(bench_collection(root, args.transitions, 2))
            one, two = best(ones), best(twos)
            report["collect"] = {
                "mode": "options",
                "repeats": args.repeats,
                "one_worker": one,
                "two_workers": two,
                "speedup_2_vs_1": round(two["transitions_per_s"] / one["transitions_per_s"], 2),
                "speedup_2_vs_1_after_startup": round(
                    two["transitions_per_s_after_startup"] / one["transitions_per_s_after_startup"], 2
                ),
                # transitions per worker-CPU-second, 2 workers vs 1: what is left of the ideal
                # 2x once other processes' load is taken out (1.0 = no parallel overhead)
                "cpu_efficiency_2_vs_1": round(
                    (two["transitions"] / two["worker_cpu_s"]) / (one["transitions"] / one["worker_cpu_s"]),
                    3,
                ),
                "all_rates_1": [r["transitions_per_s"] for r in ones],
                "all_rates_2": [r["transitions_per_s"] for r in twos],
            }
            report["train_real"] = bench_training(load_tensors(root / "w2"), args.steps)
    report["machine"]["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
