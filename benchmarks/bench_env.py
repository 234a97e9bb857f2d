"""Benchmark of the SUMO highway environment; prints ONE JSON object.

Top-level figures, each against its baseline measured in the same run:

* ``env_ratio_80``: simulated seconds per wall second of the environment with the planner in
  the loop (options mode, random policy: the paper's data collection) divided by the same for
  *plain SUMO* on the same 80-vehicle scenes, the two measured back to back, scene by scene,
  in one process. Plain SUMO = :class:`sim.world.HighwayWorld` stepping SUMO with the
  SUMO-driven (IDM) ego: SUMO's step, the context-subscription read and the collision check;
  no planner, no ego control, no observation (``plain_sumo_definition``).
  ``env_ratio_80_cpu`` is the same ratio from CPU time (less sensitive to a shared machine).
* ``speedup_2_vs_1``: transitions per second of a real collection
  (:func:`rlselect.collect.collect`, default ``CollectConfig``: options mode, random policy,
  0..70 vehicles) with 2 workers over the same with 1 worker, into temporary directories.
* ``projected_hours_5e5_transitions_2_workers``: 5e5 transitions at the 2-worker run's
  throughput (wall time including the workers' start-up), linear in transitions
  (``projection`` says from how many); ``..._2_free_cores`` is the projection from the CPU
  time the collection's processes used, as if each worker had a core of its own.

Details: ``planner_in_loop`` and ``plain_sumo`` for every ``--sizes`` count, ``profile_80``
(one 80-vehicle episode split into time in the planner, in libsumo calls and in ``sim``'s
own Python, plus cProfile's top functions), ``collection`` and ``critical_scenarios`` (time to
the 1000 m goal of the paper's two critical scenes for three scripted agents).

Run: ``.venv/bin/python benchmarks/bench_env.py`` (about 2 minutes on 2 free cores; ``--help``
for the options, whose defaults are that run; ``--transitions 50000`` for the full-size
collection measurement).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import multiprocessing as mp
import os
import platform
import pstats
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

SIM_SECONDS = 40.0
"""Simulated time per measured episode [s]."""
SCENES = 2
"""Scenes (seeds 1000 + 0..N-1) per vehicle count."""
SIZES = (10, 40, 80)
"""Vehicle counts of the planner-in-loop and plain-SUMO scenes."""
TRANSITIONS = 2000
"""Transitions of the 2-worker collection run (the issue's full size: 50000)."""
TARGET_TRANSITIONS = 500_000
"""The dataset size of the projection."""
PLAIN_SUMO_DEFINITION = (
    "sim.world.HighwayWorld(HighwayConfig(mode='sumo')).step() on the same scenes "
    "(sim.scenarios.random(n, 1000 + i)) with the SUMO-driven (IDM) ego: SUMO's step, the "
    "context-subscription read and the collision check; no planner, no ego control, no observation"
)


def _random_episode(env: Any, scenario: Any, rng: np.random.Generator) -> dict[str, Any]:
    """One options-mode episode with uniform random choices; its last info."""
    obs, info = env.reset(options={"scenario": scenario})
    done = False
    decisions = 0
    while not done:
        action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        obs, _, terminated, truncated, info = env.step(action)
        decisions += 1
        done = terminated or truncated
    info["decisions"] = decisions
    return info


def _env_vs_plain(n: int, sim_seconds: float, scenes: int) -> dict[str, dict[str, float]]:
    """Planner in the loop and plain SUMO on the same scenes, alternating scene by scene."""
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv
    from sim.scenarios import random
    from sim.world import HighwayWorld

    env = HighwayEnv(HighwayConfig(episode_duration=sim_seconds))
    world = HighwayWorld(HighwayConfig(mode="sumo", episode_duration=sim_seconds))
    n_steps = round(sim_seconds / world.config.step_length)
    loop = {"sim": 0.0, "wall": 0.0, "cpu": 0.0, "decisions": 0.0, "steps": 0.0}
    plain = {"sim": 0.0, "wall": 0.0, "cpu": 0.0}
    for seed in range(scenes):
        scenario = random(n, 1000 + seed)
        world.reset(scenario, ego_mode="sumo")
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            world.step()
        plain["wall"] += time.perf_counter() - t0
        plain["cpu"] += time.process_time() - c0
        plain["sim"] += world.time
        world.close()  # libsumo runs one simulation per process
        t0, c0 = time.perf_counter(), time.process_time()
        info = _random_episode(env, scenario, np.random.default_rng(seed))
        loop["wall"] += time.perf_counter() - t0
        loop["cpu"] += time.process_time() - c0
        loop["sim"] += info["time"]
        loop["decisions"] += info["decisions"]
        loop["steps"] += round(info["time"] / env.config.step_length)
        env.close()
    env.world.cleanup()
    world.cleanup()
    return {
        "planner_in_loop": {
            "sim_s_per_wall_s": loop["sim"] / loop["wall"],
            "sim_s_per_cpu_s": loop["sim"] / loop["cpu"],
            "decisions_per_s": loop["decisions"] / loop["wall"],
            "steps_per_s": loop["steps"] / loop["wall"],
            "ms_cpu_per_step": 1e3 * loop["cpu"] / loop["steps"],
            "mean_option_s": loop["sim"] / loop["decisions"],
        },
        "plain_sumo": {
            "sim_s_per_wall_s": plain["sim"] / plain["wall"],
            "sim_s_per_cpu_s": plain["sim"] / plain["cpu"],
            "ms_cpu_per_step": 1e3 * plain["cpu"] * world.config.step_length / plain["sim"],
        },
    }


def _timed(fn: Callable[..., Any], totals: dict[str, float], key: str) -> Callable[..., Any]:
    """``fn`` that adds its CPU time to ``totals[key]`` [s]."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        c0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[key] += time.process_time() - c0

    return wrapper


def _profile(n: int, sim_seconds: float, seed: int = 0, top: int = 12) -> dict[str, Any]:
    """One ``n``-vehicle episode split by CPU time into the planner (``plan``, ``plan_gap``,
    ``conflicts``), libsumo calls (every call through ``SumoRuntime.call``, the step included)
    and the rest (``sim``'s own Python: reads, actuation, sensor, metrics, observations), then
    the same episode under cProfile (top functions by own time)."""
    from sim.config import HighwayConfig
    from sim.env import HighwayEnv
    from sim.scenarios import random

    env = HighwayEnv(HighwayConfig(episode_duration=sim_seconds))
    scenario = random(n, 1000 + seed)
    totals = {"planner": 0.0, "libsumo": 0.0, "libsumo_step": 0.0}
    runtime = env.world.runtime
    call = runtime.call

    def sumo_call(fn: Callable[..., Any], *args: object) -> Any:
        c0 = time.process_time()
        try:
            return call(fn, *args)
        finally:
            dt = time.process_time() - c0
            totals["libsumo"] += dt
            if getattr(fn, "__name__", "") == "simulationStep":
                totals["libsumo_step"] += dt

    _random_episode(env, random(n, 999), np.random.default_rng(seed))  # warm-up
    planner = env.planner
    originals = {name: getattr(planner, name) for name in ("plan", "plan_gap", "conflicts")}
    for name, fn in originals.items():
        setattr(planner, name, _timed(fn, totals, "planner"))
    runtime.call = sumo_call  # type: ignore[method-assign]
    c0 = time.process_time()
    info = _random_episode(env, scenario, np.random.default_rng(seed))
    cpu = time.process_time() - c0
    for name, fn in originals.items():
        setattr(planner, name, fn)
    runtime.call = call  # type: ignore[method-assign]
    steps = round(info["time"] / env.config.step_length)
    rest = cpu - totals["planner"] - totals["libsumo"]
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    _random_episode(env, scenario, np.random.default_rng(seed))
    profiler.disable()
    env.close()
    env.world.cleanup()
    stats = pstats.Stats(profiler)
    rows = sorted(stats.stats.items(), key=lambda item: -item[1][2])[:top]  # type: ignore[attr-defined]
    return {
        "vehicles": n,
        "steps": steps,
        "decisions": info["decisions"],
        "ms_cpu_per_step": {
            "total": 1e3 * cpu / steps,
            "planner": 1e3 * totals["planner"] / steps,
            "libsumo": 1e3 * totals["libsumo"] / steps,
            "libsumo_simulation_step": 1e3 * totals["libsumo_step"] / steps,
            "sim_python": 1e3 * rest / steps,
        },
        "share": {
            "planner": totals["planner"] / cpu,
            "libsumo": totals["libsumo"] / cpu,
            "sim_python": rest / cpu,
        },
        "cprofile_top_own_time": [
            {
                "function": f"{Path(file).name}:{line}({name})",
                "calls": int(calls),
                "own_s": round(own, 4),
                "cumulative_s": round(cumulative, 4),
            }
            for (file, line, name), (_, calls, own, cumulative, _) in rows
        ],
    }


class _CpuSampler:
    """CPU time [s] of this process and all its descendants, sampled every ``period`` seconds
    (a descendant that lives shorter than a period is missed)."""

    def __init__(self, period: float = 0.5) -> None:
        import psutil

        self._psutil = psutil
        self._me = psutil.Process()
        self._period = period
        self._seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        t = self._me.cpu_times()
        self._own0 = t.user + t.system

    def _sample(self) -> None:
        for child in self._me.children(recursive=True):
            try:
                t = child.cpu_times()
            except (self._psutil.NoSuchProcess, self._psutil.AccessDenied):
                continue
            self._seen[child.pid] = t.user + t.system

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            self._sample()

    def __enter__(self) -> _CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def cpu_s(self) -> float:
        """CPU time used so far by this process (since the start) and its descendants."""
        t = self._me.cpu_times()
        return t.user + t.system - self._own0 + sum(self._seen.values())


def _collect_once(workers: int, transitions: int, root: str) -> dict[str, float]:
    from rlselect.collect import CollectConfig, collect

    load0 = os.getloadavg()[0]
    with _CpuSampler() as sampler:
        result = collect(
            CollectConfig(
                out=str(Path(root) / f"workers_{workers}"), transitions=transitions, workers=workers
            ),
            progress=False,
        )
    cpu = sampler.cpu_s
    return {
        "transitions": result.new_transitions,
        "episodes": result.episodes,
        "failed": result.failed,
        "wall_s": result.wall_s,
        "startup_s": result.startup_s,
        "transitions_per_s": result.new_transitions / result.wall_s,
        "transitions_per_s_after_startup": result.new_transitions / (result.wall_s - result.startup_s),
        "cpu_s": cpu,
        "transitions_per_cpu_s": result.new_transitions / cpu,
        "cpu_share_of_2_cores": cpu / (2.0 * result.wall_s),
        "load_average_1min_before": load0,
        "load_average_1min_after": os.getloadavg()[0],
    }


def _note(what: str, value: Any) -> None:
    """A finished phase's figures on stderr (a run cut short keeps what it measured)."""
    print(f"bench_env {what}: {json.dumps(value)}", file=sys.stderr, flush=True)


def _collection(transitions: int, baseline_transitions: int, root: str | None) -> dict[str, Any]:
    """1-worker then 2-worker collection into ``root``/workers_<n> (temporary if ``None``)."""
    with tempfile.TemporaryDirectory(prefix="bench-env-collect-") as tmp:
        folder = root if root is not None else tmp
        one = _collect_once(1, baseline_transitions, folder)
        _note("collection workers_1", one)
        two = _collect_once(2, transitions, folder)
        _note("collection workers_2", two)
    hours = TARGET_TRANSITIONS / two["transitions_per_s"] / 3600.0
    free = TARGET_TRANSITIONS / (2.0 * two["transitions_per_cpu_s"]) / 3600.0
    return {
        "workers_1": one,
        "workers_2": two,
        "speedup_2_vs_1": two["transitions_per_s"] / one["transitions_per_s"],
        "projected_hours_5e5_transitions_2_workers": hours,
        "projected_hours_5e5_transitions_2_free_cores": free,
        "projection": (
            f"linear in transitions from a measured run of {int(two['transitions'])} transitions "
            "(2 workers, wall time including worker start-up); free cores: from the CPU time of "
            "the collecting process and its descendants, as if each worker had a core of its own"
        ),
    }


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
        default=SCENES,
        help="scenes (seeds 1000 + 0..N-1) per vehicle count (%(default)s)",
    )
    parser.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=list(SIZES),
        metavar="N",
        help="vehicle counts, 80 among them (%(default)s)",
    )
    parser.add_argument(
        "--transitions",
        type=int,
        default=TRANSITIONS,
        help="transitions of the 2-worker collection run (%(default)s; the full-size measurement: 50000)",
    )
    parser.add_argument(
        "--baseline-transitions",
        type=int,
        default=None,
        help="transitions of the 1-worker collection run (default: --transitions)",
    )
    parser.add_argument(
        "--collect-dir",
        default=None,
        help="empty or missing folder for the collection runs' datasets, kept (default: a temporary one)",
    )
    parser.add_argument("--no-critical", action="store_true", help="skip the critical scenarios")
    args = parser.parse_args(argv)
    if not args.sim_seconds > 0:
        parser.error(f"--sim-seconds must be > 0, got {args.sim_seconds}")
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if min(args.sizes) < 0:
        parser.error(f"--sizes must be >= 0 vehicles, got {args.sizes}")
    if 80 not in args.sizes:
        parser.error(f"--sizes must include 80 (env_ratio_80), got {args.sizes}")
    if args.transitions < 1:
        parser.error(f"--transitions must be >= 1, got {args.transitions}")
    if args.baseline_transitions is None:
        args.baseline_transitions = args.transitions
    if args.baseline_transitions < 1:
        parser.error(f"--baseline-transitions must be >= 1, got {args.baseline_transitions}")
    if (
        args.collect_dir is not None
        and Path(args.collect_dir).exists()
        and any(Path(args.collect_dir).iterdir())
    ):
        parser.error(f"--collect-dir must be an empty or missing folder, got {args.collect_dir}")
    return args


def main() -> None:
    args = parse_args()
    t_start, load_start = time.perf_counter(), os.getloadavg()[0]
    ctx = mp.get_context("spawn")
    details: dict[str, Any] = {"planner_in_loop": {}, "plain_sumo": {}, "ratio": {}, "ratio_cpu": {}}
    for n in args.sizes:
        with ctx.Pool(1) as pool:  # a fresh process per count: one libsumo each
            res = pool.apply(_env_vs_plain, (n, args.sim_seconds, args.scenes))
        loop, plain = res["planner_in_loop"], res["plain_sumo"]
        details["planner_in_loop"][str(n)] = loop
        details["plain_sumo"][str(n)] = plain
        details["ratio"][str(n)] = loop["sim_s_per_wall_s"] / plain["sim_s_per_wall_s"]
        details["ratio_cpu"][str(n)] = loop["sim_s_per_cpu_s"] / plain["sim_s_per_cpu_s"]
        _note(f"env vs plain SUMO, {n} vehicles", res)
    with ctx.Pool(1) as pool:
        details["profile_80"] = pool.apply(_profile, (80, args.sim_seconds))
    _note("profile_80", details["profile_80"]["ms_cpu_per_step"])
    collection = _collection(args.transitions, args.baseline_transitions, args.collect_dir)
    result: dict[str, Any] = {
        "env_ratio_80": details["ratio"]["80"],
        "env_ratio_80_cpu": details["ratio_cpu"]["80"],
        "speedup_2_vs_1": collection["speedup_2_vs_1"],
        "projected_hours_5e5_transitions_2_workers": collection["projected_hours_5e5_transitions_2_workers"],
        "projected_hours_5e5_transitions_2_free_cores": collection[
            "projected_hours_5e5_transitions_2_free_cores"
        ],
        "projection": collection["projection"],
        "plain_sumo_definition": PLAIN_SUMO_DEFINITION,
        "machine": {
            "python": platform.python_version(),
            "cpus": mp.cpu_count(),
            "load_average_1min_at_start": load_start,
        },
        "sim_seconds_per_episode": args.sim_seconds,
        "scenes_per_count": args.scenes,
        **details,
        "collection": collection,
    }
    if not args.no_critical:
        with ctx.Pool(1) as pool:
            result["critical_scenarios"] = pool.apply(_critical)
    result["benchmark_wall_s"] = time.perf_counter() - t_start
    print(json.dumps(result, indent=2, sort_keys=False))


if __name__ == "__main__":
    main()
