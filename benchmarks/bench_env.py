"""Benchmark of the SUMO highway environment; prints ONE JSON object.

* ``planner_in_loop``: options mode with a random policy (the paper's data collection) on
  seeded scenes of 10, 40 and 80 vehicles: simulated seconds per wall second, decisions
  (transitions) per second, SUMO steps per second;
* ``plain_sumo``: the same scenes stepped by SUMO alone (SUMO-driven ego, no planner, no
  observation): simulated seconds per wall second; ``ratio`` = planner-in-loop / plain;
* ``critical_scenarios``: time to the 1000 m goal of the paper's two critical scenes for a
  stay-in-gap agent, the long-term strategy of the paper and the SUMO (IDM) ego;
* ``collection``: random-policy collection on the training distribution (0..70 vehicles)
  with 1 and with 2 worker processes run side by side, and the projected wall time for
  5e5 transitions with 2 workers (measured, and from the workers' CPU time as if each had a
  free core: the 2-core machine is shared with other jobs).

Every rate is also given per CPU second of the measuring process (``*_cpu_s``): on a shared
machine wall-clock rates fall with the load, CPU-time rates much less.

Run: ``.venv/bin/python benchmarks/bench_env.py`` (about 1.5 minutes on 2 cores; ``--help``
for the options, whose defaults are the run above).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import time
from typing import Any

import numpy as np

SIM_SECONDS = 40.0
"""Simulated time per measured episode [s]."""
SCENES = (0, 1)
"""Scene seeds per vehicle count."""
SIZES = (10, 40, 80)
"""Vehicle counts of the planner-in-loop and plain-SUMO scenes."""
COLLECTION_SECONDS = 20.0
"""Wall time of each collection run (1 worker, then 2) [s]."""


def _planner_in_loop(
    n: int, sim_seconds: float = SIM_SECONDS, scenes: tuple[int, ...] = SCENES
) -> dict[str, float]:
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv
    from sim.scenarios import random

    env = HighwayEnv(HighwayConfig(episode_duration=sim_seconds))
    sim_time = wall = cpu = 0.0
    decisions = steps = 0
    for seed in scenes:
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(options={"scenario": random(n, 1000 + seed)})
        t0, c0 = time.perf_counter(), time.process_time()
        done = False
        while not done:
            a = int(rng.choice(np.flatnonzero(obs["action_mask"])))
            obs, _, term, trunc, info = env.step(a)
            decisions += 1
            done = term or trunc
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        sim_time += info["time"]
        steps += round(info["time"] / env.config.step_length)
    env.close()
    return {
        "sim_s_per_wall_s": sim_time / wall,
        "decisions_per_s": decisions / wall,
        "steps_per_s": steps / wall,
        "sim_s_per_cpu_s": sim_time / cpu,
        "decisions_per_cpu_s": decisions / cpu,
        "mean_option_s": sim_time / decisions,
    }


def _plain_sumo(
    n: int, sim_seconds: float = SIM_SECONDS, scenes: tuple[int, ...] = SCENES
) -> dict[str, float]:
    from sim.config import HighwayConfig
    from sim.scenarios import random
    from sim.world import HighwayWorld

    world = HighwayWorld(HighwayConfig(mode="sumo", episode_duration=sim_seconds))
    sim_time = wall = cpu = 0.0
    n_steps = round(sim_seconds / world.config.step_length)
    for seed in scenes:
        world.reset(random(n, 1000 + seed), ego_mode="sumo")
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            world.step()
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        sim_time += world.time
    world.cleanup()
    return {"sim_s_per_wall_s": sim_time / wall, "sim_s_per_cpu_s": sim_time / cpu}


def _collect(args: tuple[int, float]) -> tuple[int, float, float, float]:
    """Worker: random-policy collection for ``seconds`` of wall time;
    (transitions, wall s, sim s, cpu s)."""
    worker, seconds = args
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv

    env = HighwayEnv(HighwayConfig(episode_duration=60.0))
    rng = np.random.default_rng(worker)
    transitions, sim_time = 0, 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    episode = 0
    while time.perf_counter() - t0 < seconds:
        obs, _ = env.reset(seed=10_000 * worker + episode)
        episode += 1
        done = False
        while not done and time.perf_counter() - t0 < seconds:
            a = int(rng.choice(np.flatnonzero(obs["action_mask"])))
            obs, _, term, trunc, info = env.step(a)
            transitions += 1
            sim_time += info["duration"]
            done = term or trunc
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    env.close()
    return transitions, wall, sim_time, cpu


def _collection(seconds: float) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    out: dict[str, Any] = {}
    for workers in (1, 2):
        with ctx.Pool(workers) as pool:
            res = pool.map(_collect, [(w, seconds) for w in range(workers)])
        rate = sum(r[0] / r[1] for r in res)
        out[f"workers_{workers}"] = {
            "transitions_per_s": rate,
            "sim_s_per_wall_s": sum(r[2] / r[1] for r in res),
            "transitions_per_cpu_s_per_worker": sum(r[0] for r in res) / sum(r[3] for r in res),
            "cpu_share": sum(r[3] for r in res) / sum(r[1] for r in res),
        }
    rate2 = out["workers_2"]["transitions_per_s"]
    out["speedup_2_vs_1"] = rate2 / out["workers_1"]["transitions_per_s"]
    out["projected_hours_5e5_transitions_2_workers"] = 5e5 / rate2 / 3600.0
    # The same projection if both workers had a whole core each (the machine is shared).
    per_cpu = out["workers_2"]["transitions_per_cpu_s_per_worker"]
    out["projected_hours_5e5_transitions_2_free_cores"] = 5e5 / (2.0 * per_cpu) / 3600.0
    return out


def _critical() -> dict[str, Any]:
    """The critical scenarios driven by three scripted agents: "stay" (always the ego's own
    gap), "long_term" (the paper's strategy: g1 first, then the free lane) and "sumo" (IDM ego):
    time to the goal (1000 m) and average speed."""
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv
    from sim.scenarios import critical_boxed_in, critical_brake_to_merge

    out: dict[str, Any] = {}
    plans = {
        "critical_boxed_in": (lambda g: g.lane == 0, lambda g: g.leader == "C" and g.follower == "D"),
        "critical_brake_to_merge": (lambda g: g.lane == 2, lambda g: g.leader == "Q" and g.follower is None),
    }
    for mode in ("options", "sumo"):
        env = HighwayEnv(HighwayConfig(mode=mode))
        for sc in (critical_boxed_in(), critical_brake_to_merge()):
            for agent in ("stay", "long_term") if mode == "options" else ("sumo",):
                _, info = env.reset(options={"scenario": sc})
                done = False
                while not done:
                    a = 0
                    if agent == "stay":
                        a = next(
                            i for i, p in enumerate(info["proposals"]) if p.gap.lane == env.world.ego_lane
                        )
                    elif agent == "long_term":
                        ids = [p.gap.id for p in info["proposals"]]
                        a = next((i for want in plans[sc.name] for i, g in enumerate(ids) if want(g)), 0)
                    _, _, term, trunc, info = env.step(a)
                    done = term or trunc
                m = info["metrics"]
                out.setdefault(sc.name, {})[agent] = {
                    "duration_s": m["duration"],
                    "average_speed": m["average_speed"],
                    "lane_changes": m["lane_changes"],
                    "end": m["end_reason"],
                }
        env.close()
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; the defaults are the documented run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sim-seconds", type=float, default=SIM_SECONDS, help="simulated time per episode [s] (%(default)s)"
    )
    parser.add_argument(
        "--scenes",
        type=int,
        default=len(SCENES),
        help="scenes (seeds 0..N-1) per vehicle count (%(default)s)",
    )
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=list(SIZES), metavar="N", help="vehicle counts (%(default)s)"
    )
    parser.add_argument(
        "--collection-seconds",
        type=float,
        default=COLLECTION_SECONDS,
        help="wall time of each collection run [s] (%(default)s)",
    )
    args = parser.parse_args(argv)
    if not args.sim_seconds > 0:
        parser.error(f"--sim-seconds must be > 0, got {args.sim_seconds}")
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if min(args.sizes) < 0:
        parser.error(f"--sizes must be >= 0 vehicles, got {args.sizes}")
    if not args.collection_seconds > 0:
        parser.error(f"--collection-seconds must be > 0, got {args.collection_seconds}")
    return args


def main() -> None:
    args = parse_args()
    scenes = tuple(range(args.scenes))
    t_start = time.perf_counter()
    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpus": mp.cpu_count()},
        "sim_seconds_per_episode": args.sim_seconds,
        "scenes_per_count": len(scenes),
        "planner_in_loop": {},
        "plain_sumo": {},
        "ratio_planner_vs_plain": {},
        "ratio_planner_vs_plain_cpu": {},
    }
    for n in args.sizes:
        ctx = mp.get_context("spawn")
        with ctx.Pool(1) as pool:  # a fresh process per measurement: one libsumo each
            loop = pool.apply(_planner_in_loop, (n, args.sim_seconds, scenes))
            plain = pool.apply(_plain_sumo, (n, args.sim_seconds, scenes))
        result["planner_in_loop"][str(n)] = loop
        result["plain_sumo"][str(n)] = plain
        result["ratio_planner_vs_plain"][str(n)] = loop["sim_s_per_wall_s"] / plain["sim_s_per_wall_s"]
        result["ratio_planner_vs_plain_cpu"][str(n)] = loop["sim_s_per_cpu_s"] / plain["sim_s_per_cpu_s"]
    result["collection"] = _collection(seconds=args.collection_seconds)
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        result["critical_scenarios"] = pool.apply(_critical)
    result["benchmark_wall_s"] = time.perf_counter() - t_start
    print(json.dumps(result, indent=2, sort_keys=False))


if __name__ == "__main__":
    main()
