"""Planning-cycle latency of :class:`gapplanner.Planner` against a naive CasADi Opti baseline.

Prints ONE JSON object. For random 3-lane scenes with 10, 40 and 80 vehicles (placed over a
1 km stretch around the ego, non-overlapping, seeded) it measures the whole ``plan()`` cycle
(validation, gap enumeration, lateral manoeuvres, every candidate, checks, records), the gaps
and QPs per cycle, how many candidates the unconstrained shortcut decided, and, in the same
run, the same QPs solved naively: one CasADi ``Opti`` problem built and solved (IPOPT) per QP,
lateral and longitudinal, on a few of the same scenes. The OSQP back-end is timed as well, and
the default configuration without delayed lane changes (``lane_change_delays=(0.0,)``), and
``plan_gap`` toward one chosen gap per scene (what the environment calls every step), also
per kind of gap (keep lane, keep lane at rest on the lane centre, lane change).

Run on one core::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        taskset -c 1 .venv/bin/python benchmarks/bench_planner.py [--quick]

The top-level ``cycle_ms_median_80`` (thread-CPU median of ``plan()`` at 80 vehicles [ms]) and
``speedup_vs_naive_80`` (the naive baseline's cycle time over ``plan()``'s on the same scenes)
summarise the run, with ``stage_ms_80``: the thread-CPU median [ms] of each stage of the cycle
(validation, enumeration, fallback, build, decide), its stage function timed alone on the same
scenes; ``planner_package`` says which ``gapplanner`` was timed (``PYTHONPATH``
selects another checkout, e.g. an older commit's worktree, for a before/after comparison).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np

import gapplanner
from gapplanner import EgoState, ObjectState, Planner, PlannerConfig, StraightRoad
from gapplanner.candidates import own_gap
from gapplanner.fallback import DEFAULT_RAMP_JERK, unchecked_braking_trajectory
from gapplanner.gaps import enumerate_gaps
from gapplanner.planner import LateralProfile, LongitudinalProblems
from gapplanner.records import Gap
from gapplanner.validation import Scene, validate_inputs

STAGES = ("validation", "enumeration", "fallback", "build", "decide")
"""The stages of one ``plan()`` cycle that ``stage_ms_80`` times, in cycle order."""


def random_scene(
    n_vehicles: int, seed: int, road: StraightRoad, stretch: float = 1000.0
) -> tuple[EgoState, list[ObjectState]]:
    """Ego at s = 0 in a random lane; ``n_vehicles`` non-overlapping vehicles over ``stretch`` m.

    ``tests/test_planner_exactness.py --write`` records these scenes (1 km) in the planner's
    exactness reference: a change here changes the scenes a rewritten reference holds."""
    rng = np.random.default_rng(seed)
    ego_lane = int(rng.integers(road.n_lanes))
    ego = EgoState(
        s=0.0,
        d=road.lane_center(ego_lane) + float(rng.uniform(-0.3, 0.3)),
        speed=float(rng.uniform(18.0, 30.0)),
        accel=float(rng.uniform(-0.5, 0.5)),
    )
    placed: dict[int, list[float]] = {lane: [] for lane in range(road.n_lanes)}
    placed[ego_lane].append(0.0)
    objects: list[ObjectState] = []
    attempts = 0
    while len(objects) < n_vehicles and attempts < 100 * n_vehicles:
        attempts += 1
        lane = int(rng.integers(road.n_lanes))
        s = float(rng.uniform(-0.5 * stretch, 0.5 * stretch))
        if any(abs(s - other) < 8.0 for other in placed[lane]):  # 5 m cars, >= 3 m apart
            continue
        placed[lane].append(s)
        objects.append(
            ObjectState(
                id=f"v{len(objects)}",
                s=s,
                d=road.lane_center(lane),
                speed=float(rng.uniform(15.0, 33.0)),
            )
        )
    return ego, objects


_T = TypeVar("_T")


def _timed_cycles(
    planner: Planner,
    scenes: list[tuple[EgoState, list[ObjectState]]],
    repeats: int,
    reachable: list[int] | None = None,
    cpu_ms: list[float] | None = None,
) -> tuple[list[float], list[int], list[int], list[float], list[int]]:
    """Wall-clock latencies [ms] of ``repeats`` cycles per scene and the per-scene counts; the
    thread CPU times [ms] go to ``cpu_ms`` (on a shared machine they exclude time spent waiting
    for the core), the reachable gaps per scene to ``reachable``."""
    lat_ms, gaps, qps, shortcut, candidates = [], [], [], [], []
    for ego, objects in scenes:
        result = planner.plan(ego, objects)  # warm-up, and the per-cycle counts
        if reachable is not None:
            reachable.append(len(result.reachable))
        gaps.append(len(result.gaps))
        qps.append(result.n_qp_solves)
        candidates.append(result.n_candidates)
        shortcut.append(result.stats["n_shortcut"] / max(result.n_candidates, 1))
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            planner.plan(ego, objects)
            lat_ms.append(1e3 * (time.perf_counter() - t0))
            if cpu_ms is not None:
                cpu_ms.append(1e3 * (time.thread_time() - c0))
    return lat_ms, gaps, qps, shortcut, candidates


def _timed_plan_gap(
    planner: Planner,
    scenes: list[tuple[EgoState, list[ObjectState]]],
    repeats: int,
    seed: int,
) -> tuple[list[float], list[float], float]:
    """Wall-clock and thread-CPU latencies [ms] of ``plan_gap`` toward one gap per scene, as
    the environment follows a chosen option: a random reachable gap (the own gap when none
    is reachable). Also returns the share of lane-change gaps among the chosen ones."""
    rng = np.random.default_rng(seed)
    wall, cpu, changes = [], [], 0
    for ego, objects in scenes:
        result = planner.plan(ego, objects)
        pool = result.reachable or tuple(g for g in result.gaps if g.gap.lane == result.ego_lane)
        gap_id = pool[int(rng.integers(len(pool)))].gap.id
        changes += gap_id.lane != result.ego_lane
        planner.plan_gap(ego, objects, gap_id)  # warm-up
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            planner.plan_gap(ego, objects, gap_id)
            wall.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.thread_time() - c0))
    return wall, cpu, changes / max(len(scenes), 1)


def _timed_plan_gap_kinds(
    planner: Planner,
    scenes: list[tuple[EgoState, list[ObjectState]]],
    repeats: int,
    seed: int,
) -> dict[str, list[float]]:
    """Thread-CPU latencies [ms] of ``plan_gap`` per kind of gap, on every scene that has one:
    ``keep_lane`` (the own gap), ``keep_lane_at_rest`` (the own gap, the ego moved onto its
    lane centre with zero lateral speed and acceleration) and ``lane_change`` (a random
    neighbour-lane gap)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {"keep_lane": [], "keep_lane_at_rest": [], "lane_change": []}
    for ego, objects in scenes:
        result = planner.plan(ego, objects)
        lane = result.ego_lane
        own = [p.gap.id for p in result.gaps if p.gap.lane == lane and p.gap.rear_s <= ego.s <= p.gap.front_s]
        side = [p.gap.id for p in result.gaps if p.gap.lane != lane]
        rest = dataclasses.replace(ego, d=planner.road.lane_center(lane), lat_speed=0.0, lat_accel=0.0)
        jobs = []
        if own:
            jobs += [("keep_lane", ego, own[0]), ("keep_lane_at_rest", rest, own[0])]
        if side:
            jobs.append(("lane_change", ego, side[int(rng.integers(len(side)))]))
        for kind, e, gap_id in jobs:
            planner.plan_gap(e, objects, gap_id)  # warm-up
            for _ in range(repeats):
                c0 = time.thread_time()
                planner.plan_gap(e, objects, gap_id)
                out[kind].append(1e3 * (time.thread_time() - c0))
    return out


def _gaps_and_own(scene: Scene, road: StraightRoad, cfg: PlannerConfig) -> tuple[tuple[Gap, ...], Gap | None]:
    """The enumeration stage of ``plan()``: the gaps and the ego's own gap."""
    gaps = enumerate_gaps(scene, road, cfg, None)
    return gaps, own_gap(scene, gaps)


def _timed_stages(
    planner: Planner, scenes: list[tuple[EgoState, list[ObjectState]]], repeats: int
) -> dict[str, list[float]]:
    """Thread-CPU latencies [ms] of each stage of ``plan()`` (:data:`STAGES`), each stage function
    called ``repeats`` times per scene on that scene's output of the stages before it, as
    ``Planner._plan`` calls them: validation (:func:`~gapplanner.validation.validate_inputs`),
    enumeration (:func:`~gapplanner.gaps.enumerate_gaps` and
    :func:`~gapplanner.candidates.own_gap`), fallback
    (:func:`~gapplanner.fallback.unchecked_braking_trajectory`), build (lateral profiles and
    candidates, ``CandidateBuilder.build``) and decide (``CandidateDecider.decide``)."""
    cfg, road = planner.config, planner.road
    builder, decider = planner._builder, planner._decider
    out: dict[str, list[float]] = {stage: [] for stage in STAGES}

    def timed(stage: str, fn: Callable[..., _T], *args: object) -> _T:
        result = fn(*args)  # warm-up, and the input of the next stage
        for _ in range(repeats):
            c0 = time.thread_time()
            fn(*args)
            out[stage].append(1e3 * (time.thread_time() - c0))
        return result

    for ego, objects in scenes:
        scene = timed("validation", validate_inputs, ego, objects, road, cfg.lane_occupancy_margin)
        gaps, own = timed("enumeration", _gaps_and_own, scene, road, cfg)
        timed("fallback", unchecked_braking_trajectory, scene.ego, cfg, DEFAULT_RAMP_JERK, road)
        if gaps:
            cycle = timed("build", builder.build, scene, gaps, own)
            timed("decide", decider.decide, cycle)
    return out


def _naive_lon(cfg: PlannerConfig, pr: LongitudinalProblems, c: int) -> None:
    """Build and solve candidate ``c`` as a fresh CasADi Opti problem (IPOPT)."""
    import casadi as ca

    n, dt, w, h = cfg.n_steps, cfg.dt, cfg.weights, cfg.time_headway
    opti = ca.Opti()
    u = opti.variable(n)
    x = opti.variable(3, n + 1)
    opti.subject_to(x[:, 0] == pr.x0)
    for k in range(n):
        s, v, a = x[0, k], x[1, k], x[2, k]
        opti.subject_to(x[0, k + 1] == s + dt * v + dt**2 / 2 * a + dt**3 / 6 * u[k])
        opti.subject_to(x[1, k + 1] == v + dt * a + dt**2 / 2 * u[k])
        opti.subject_to(x[2, k + 1] == a + dt * u[k])
    opti.subject_to(opti.bounded(-cfg.max_decel, x[2, 1:], cfg.max_accel))
    opti.subject_to(opti.bounded(0.0, x[1, 1:], cfg.max_speed))
    for k in range(n):
        if np.isfinite(pr.lead_upper[c, k]):
            opti.subject_to(x[0, k + 1] + h * x[1, k + 1] <= pr.lead_upper[c, k])
        if np.isfinite(pr.follow_lower[c, k]):
            opti.subject_to(x[0, k + 1] >= pr.follow_lower[c, k])
    opti.minimize(
        w.lon_jerk * ca.sumsqr(u)
        + w.speed * ca.sumsqr(x[1, 1:] - pr.v_des)
        + w.gap_fit * (x[0, n] - pr.s_target[c]) ** 2
    )
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    with contextlib.suppress(RuntimeError):  # infeasible: the naive way finds out the hard way
        opti.solve()


def _naive_lat(cfg: PlannerConfig, ego: EgoState, prof: LateralProfile, target: float, hold: float) -> None:
    import casadi as ca

    n, dt, w = cfg.n_steps, cfg.dt, cfg.weights
    opti = ca.Opti()
    u = opti.variable(n)
    x = opti.variable(3, n + 1)
    opti.subject_to(x[:, 0] == np.array([ego.d, ego.lat_speed, ego.lat_accel]))
    for k in range(n):
        d, dv, da = x[0, k], x[1, k], x[2, k]
        opti.subject_to(x[0, k + 1] == d + dt * dv + dt**2 / 2 * da + dt**3 / 6 * u[k])
        opti.subject_to(x[1, k + 1] == dv + dt * da + dt**2 / 2 * u[k])
        opti.subject_to(x[2, k + 1] == da + dt * u[k])
    opti.subject_to(opti.bounded(-cfg.max_lat_accel, x[2, 1:], cfg.max_lat_accel))
    if prof.duration is not None:
        k_delay = round((prof.delay or 0.0) / dt)
        k_end = k_delay + round(prof.duration / dt)
        if k_delay > 0:  # delayed: at rest on the current lane centre at the delay
            opti.subject_to(x[:, k_delay] == np.array([hold, 0.0, 0.0]))
        opti.subject_to(x[:, k_end] == np.array([target, 0.0, 0.0]))
        if k_end < n:
            opti.subject_to(u[k_end:] == 0)
    opti.minimize(w.lat_jerk * ca.sumsqr(u) + w.lane_center * ca.sumsqr(x[0, 1:] - target))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    with contextlib.suppress(RuntimeError):
        opti.solve()


def naive_cycle_ms(planner: Planner, ego: EgoState, objects: list[ObjectState]) -> tuple[float, int]:
    """Time to solve every QP of one cycle naively (one Opti per QP); (ms, number of QPs)."""
    cfg, road = planner.config, planner.road
    problems, profiles, _ = planner.longitudinal_problems(ego, objects)
    t0 = time.perf_counter()
    hold = road.lane_center(road.lane_of(ego.d))
    for prof in profiles:
        _naive_lat(cfg, ego, prof, road.lane_center(prof.target_lane), hold)
    for c in range(problems.s_target.shape[0]):
        _naive_lon(cfg, problems, c)
    return 1e3 * (time.perf_counter() - t0), len(profiles) + int(problems.s_target.shape[0])


def _stats(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values)
    return {
        "median_ms": round(float(np.median(arr)), 4),
        "p90_ms": round(float(np.percentile(arr, 90)), 4),
        "mean_ms": round(float(arr.mean()), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40, help="random scenes per size")
    parser.add_argument("--repeats", type=int, default=25, help="timed cycles per scene")
    parser.add_argument("--naive-scenes", type=int, default=2, help="scenes per size, naive")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 40, 80])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="cProfile the 80-vehicle cycle")
    parser.add_argument(
        "--quick", action="store_true", help="a short run: 8 scenes per size, 5 repeats, 1 naive scene"
    )
    args = parser.parse_args()
    if args.quick:
        args.scenes, args.repeats, args.naive_scenes = min(args.scenes, 8), min(args.repeats, 5), 1
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.naive_scenes < 1:
        parser.error(f"--naive-scenes must be >= 1, got {args.naive_scenes}")
    if min(args.sizes) < 0:
        parser.error(f"--sizes must be >= 0 vehicles, got {args.sizes}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")

    road = StraightRoad(n_lanes=3, lane_width=3.2)
    cfg = PlannerConfig()
    daqp_planner = Planner(cfg, road)
    osqp_planner = Planner(PlannerConfig(solver="osqp"), road)
    # Immediate lane changes only (lane_change_delays=(0.0,)): what the delays cost and gain.
    immediate_planner = Planner(PlannerConfig(lane_change_delays=(0.0,)), road)
    out: dict[str, object] = {
        "cycle_ms_median_80": None,
        "speedup_vs_naive_80": None,
        "stage_ms_80": None,
        "cycle_ms_median_80_is": "thread-CPU median of plan() at 80 vehicles [ms] (sizes.80.daqp_cpu)",
        "speedup_vs_naive_80_is": "naive cycle (one Opti/IPOPT per QP) / plan(), same scenes, 80 vehicles",
        "stage_ms_80_is": "thread-CPU median of each stage function of plan() at 80 vehicles [ms], "
        "timed alone on the same scenes (sizes.80.stages_cpu)",
        "command": "python benchmarks/bench_planner.py "
        + " ".join(
            f"--{k.replace('_', '-')} {v}"
            for k, v in vars(args).items()
            if k not in ("profile", "sizes", "quick")
        )
        + " --sizes "
        + " ".join(map(str, args.sizes)),
        "planner_package": os.path.dirname(gapplanner.__file__),
        "python": platform.python_version(),
        "machine": platform.processor() or platform.machine(),
        "threads": {
            k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
        },
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "horizon_s": cfg.horizon,
        "dt_s": cfg.dt,
        "lane_change_durations_s": list(cfg.lane_change_durations),
        "lane_change_delays_s": list(cfg.lane_change_delays),
        "sizes": {},
    }
    sizes: dict[str, object] = {}
    for size in args.sizes:
        scenes = [random_scene(size, args.seed + 1000 * size + i, road) for i in range(args.scenes)]
        reach: list[int] = []
        reach_immediate: list[int] = []
        cpu_ms: list[float] = []
        imm_cpu_ms: list[float] = []
        lat_ms, gaps, qps, shortcut, cands = _timed_cycles(daqp_planner, scenes, args.repeats, reach, cpu_ms)
        imm_ms, _, imm_qps, _, imm_cands = _timed_cycles(
            immediate_planner, scenes, args.repeats, reach_immediate, imm_cpu_ms
        )
        gap_ms, gap_cpu_ms, gap_changes = _timed_plan_gap(
            daqp_planner, scenes, args.repeats, args.seed + size
        )
        gap_kinds = _timed_plan_gap_kinds(daqp_planner, scenes, args.repeats, args.seed + size)
        stage_ms = _timed_stages(daqp_planner, scenes, args.repeats)
        osqp_ms, _, osqp_qps, _, _ = _timed_cycles(osqp_planner, scenes, max(1, args.repeats // 5))
        # Naive: the same problems, one Opti per QP, on the first few scenes.
        naive_ms, naive_qps, fast_ms = [], [], []
        for ego, objects in scenes[: args.naive_scenes]:
            ms, n_qp = naive_cycle_ms(daqp_planner, ego, objects)
            naive_ms.append(ms)
            naive_qps.append(n_qp)
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                daqp_planner.plan(ego, objects)
            fast_ms.append(1e3 * (time.perf_counter() - t0) / args.repeats)
        sizes[str(size)] = {
            "daqp": _stats(lat_ms),
            "daqp_cpu": _stats(cpu_ms),
            "stages_cpu": {stage: _stats(ms) for stage, ms in stage_ms.items() if ms},
            "osqp": _stats(osqp_ms),
            "plan_gap": {
                "daqp": _stats(gap_ms),
                "daqp_cpu": _stats(gap_cpu_ms),
                "lane_change_share": round(gap_changes, 3),
                "daqp_cpu_by_kind": {kind: _stats(ms) for kind, ms in gap_kinds.items() if ms},
            },
            "gaps_per_cycle": round(float(np.mean(gaps)), 2),
            "candidates_per_cycle": round(float(np.mean(cands)), 2),
            "qp_solves_per_cycle": round(float(np.mean(qps)), 2),
            "osqp_qp_solves_per_cycle": round(float(np.mean(osqp_qps)), 2),
            "shortcut_fraction": round(float(np.mean(shortcut)), 3),
            "reachable_per_cycle": round(float(np.mean(reach)), 3),
            "immediate_only": {
                "daqp": _stats(imm_ms),
                "daqp_cpu": _stats(imm_cpu_ms),
                "candidates_per_cycle": round(float(np.mean(imm_cands)), 2),
                "qp_solves_per_cycle": round(float(np.mean(imm_qps)), 2),
                "reachable_per_cycle": round(float(np.mean(reach_immediate)), 3),
            },
            "naive": {
                "scenes": len(naive_ms),
                "qps_per_cycle": round(float(np.mean(naive_qps)), 2),
                "ms_per_cycle": round(float(np.mean(naive_ms)), 2),
                "ms_per_qp": round(float(np.sum(naive_ms) / max(np.sum(naive_qps), 1)), 3),
                "planner_ms_same_scenes": round(float(np.mean(fast_ms)), 4),
                "speedup": round(float(np.mean(naive_ms) / np.mean(fast_ms)), 1),
            },
        }
    out["sizes"] = sizes
    if "80" in sizes:
        at_80 = sizes["80"]
        assert isinstance(at_80, dict)
        out["cycle_ms_median_80"] = at_80["daqp_cpu"]["median_ms"]
        out["speedup_vs_naive_80"] = at_80["naive"]["speedup"]
        out["stage_ms_80"] = {stage: s["median_ms"] for stage, s in at_80["stages_cpu"].items()}
    print(json.dumps(out, indent=1))
    if args.profile:
        import cProfile
        import pstats

        scenes = [random_scene(80, args.seed + 80_000 + i, road) for i in range(10)]
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(50):
            for ego, objects in scenes:
                daqp_planner.plan(ego, objects)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
