"""The paper's evaluation: every agent on the random suite, the two critical scenarios and the
tactical scene family (``docs/tactical.md``; judged by :mod:`rlselect.eval_tactical`).

:func:`run_evaluation` runs the units of an :class:`~rlselect.eval_plan.EvalPlan` (one episode
each) that ``OUT/units/`` does not hold yet, as Ray tasks (:mod:`rlselect.execution`:
``--workers N`` on an embedded local Ray, ``--address`` on a cluster, ``--workers 0`` in this
process), and stores each finished unit atomically (:class:`~rlselect.eval_records.UnitStore`);
a restarted evaluation skips the stored ones. Every unit's episode is seeded by the unit alone,
so its record is the same with ``--workers 0``, 1 or 2.

The evaluation's other jobs live in their own modules, re-exported here for callers of the
whole harness:

=========================  ============================================================
module                     job
=========================  ============================================================
``rlselect.eval_plan``     what to run: :class:`EvalPlan`, :class:`EvalUnit`, scenarios
``rlselect.eval_records``  :class:`EpisodeRecord`, :class:`UnitStore`, reading records
``rlselect.eval_episode``  one episode in SUMO: :func:`run_unit_in_sim`, :func:`replay`
``rlselect.eval_checks``   :func:`check_plan`, :func:`check_checkpoints`, :func:`check_resume`
``rlselect.eval_summary``  :func:`aggregate`, :class:`Summary`, :func:`write_results`
``rlselect.eval_tactical`` tactical scenes judged, success rates with Wilson intervals
=========================  ============================================================
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
import traceback
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rlselect.agent_kinds import AGENT_KINDS, ALL_AGENT_KINDS
from rlselect.eval_checks import (
    EvalResumeError,
    PlanError,
    check_checkpoints,
    check_plan,
    check_resume,
    checkpoint_identity,
    cli_flag,
    is_finite_number,
    is_int,
    plan_settings,
    resume_conflicts,
    unit_settings,
)
from rlselect.eval_episode import (
    DecisionTrace,
    EpisodeTrace,
    agent_seed,
    build_agent,
    env_config,
    make_env,
    record_from_metrics,
    replay,
    run_episode,
    run_unit_in_sim,
    sim_scenario,
    traffic_speed,
)
from rlselect.eval_noise import NOISE_LEVELS, NoiseCondition, condition_overrides
from rlselect.eval_plan import (
    CRITICAL_SCENARIOS,
    PAPER_N_VALUES,
    SOLVED_MARGIN,
    EvalPlan,
    EvalUnit,
    ScenarioRef,
    with_checkpoints,
)
from rlselect.eval_records import (
    SETTINGS_KEY,
    EpisodeRecord,
    UnitStore,
    atomic_write_text,
    load_records,
    read_episodes_csv,
    read_unit_records,
)
from rlselect.eval_summary import (
    ALL_DENSITIES,
    PAIRED_REFERENCE,
    AgentTotals,
    CriticalRow,
    PairedRow,
    ResultFiles,
    SpeedRow,
    Summary,
    aggregate,
    load_summary,
    paired_rows,
    scenario_speeds,
    write_results,
)
from rlselect.execution import Execution, ExecutionConfigError, add_execution_arguments, ray_session
from rlselect.report import write_figures_and_report

__all__ = [
    "ALL_DENSITIES",
    "CRITICAL_SCENARIOS",
    "PAIRED_REFERENCE",
    "PAPER_N_VALUES",
    "SETTINGS_KEY",
    "SOLVED_MARGIN",
    "AgentTotals",
    "CriticalRow",
    "DecisionTrace",
    "EpisodeRecord",
    "EpisodeTrace",
    "EvalPlan",
    "EvalReport",
    "EvalResumeError",
    "EvalUnit",
    "PairedRow",
    "PlanError",
    "ResultFiles",
    "ScenarioRef",
    "SpeedRow",
    "Summary",
    "UnitOutcome",
    "UnitRunner",
    "UnitStore",
    "add_arguments",
    "agent_seed",
    "aggregate",
    "atomic_write_text",
    "batch_units",
    "build_agent",
    "check_checkpoints",
    "check_plan",
    "check_resume",
    "checkpoint_identity",
    "cli_flag",
    "close_cache",
    "env_config",
    "is_finite_number",
    "is_int",
    "load_records",
    "load_summary",
    "make_env",
    "noise_env_overrides",
    "paired_rows",
    "read_episodes_csv",
    "read_unit_records",
    "record_from_metrics",
    "replay",
    "run",
    "run_episode",
    "run_evaluation",
    "run_unit_batch",
    "run_unit_in_sim",
    "scenario_speeds",
    "sim_scenario",
    "traffic_speed",
    "unit_settings",
    "with_checkpoints",
]

UnitRunner = Callable[[EvalUnit, EvalPlan, dict[str, Any]], EpisodeRecord]
"""Runs one unit; the dict is a cache (environments, agents) shared by the units of one batch
(:func:`run_unit_batch`) that it may fill. A module-level function, so that a Ray worker can
import it."""

MAX_BATCH_UNITS = 8
"""Most units one Ray task runs (:func:`batch_units`)."""
BATCHES_PER_WORKER = 4
"""Batches per worker a plan is cut into at least, while batches hold more than one unit: the
last batches then finish close together (load balance)."""
WORKER_RETRIES = 3
"""Ray's ``max_retries`` of a batch: reruns of a task whose worker process died."""


@dataclass(frozen=True, slots=True)
class UnitOutcome:
    """What one unit of a batch came to."""

    key: str
    """:attr:`EvalUnit.key`."""
    record: EpisodeRecord | None
    """The episode's record; None when every attempt raised."""
    error: str = ""
    """The traceback of the last failed attempt (empty when ``record`` is set)."""


@dataclass(frozen=True, slots=True)
class EvalReport:
    """What :func:`run_evaluation` did."""

    records: tuple[EpisodeRecord, ...]
    ran: int
    """Units run in this call (the others were already stored)."""
    failed: tuple[tuple[str, str], ...] = field(default=())
    """(unit key, error text) of units that failed in every attempt."""
    wall_s: float = 0.0


def close_cache(cache: dict[str, Any]) -> None:
    """Close every value of a runner's cache that has a ``close`` (the environments) and empty it."""
    for value in cache.values():
        close = getattr(value, "close", None)
        if callable(close):
            with contextlib.suppress(Exception):
                close()
    cache.clear()


def run_unit_batch(
    runner: UnitRunner, plan: EvalPlan, units: Sequence[EvalUnit], max_attempts: int = 2
) -> list[UnitOutcome]:
    """Run ``units`` one after the other with one cache, so that they share the environment.

    The body of one Ray task, and the in-process path. A unit that raises is retried (with a
    fresh cache: a failed SUMO is not reused) up to ``max_attempts`` times in total, then its
    outcome carries the traceback. The cache is closed at the end.
    """
    cache: dict[str, Any] = {}
    outcomes: list[UnitOutcome] = []
    try:
        for unit in units:
            error = ""
            for _ in range(max(1, max_attempts)):
                try:
                    outcomes.append(UnitOutcome(unit.key, runner(unit, plan, cache)))
                    break
                except Exception:
                    error = traceback.format_exc()
                    close_cache(cache)
            else:
                outcomes.append(UnitOutcome(unit.key, None, error))
    finally:
        close_cache(cache)
    return outcomes


def batch_units(units: Sequence[EvalUnit], workers: int) -> list[tuple[EvalUnit, ...]]:
    """``units`` cut into the batches of one Ray task each, longest episodes first.

    A batch holds units of one environment mode, so that they share one simulator (a fresh
    SUMO costs about 0.1 s, an episode of the suite 0.4-0.8 s). Batches hold at most
    :data:`MAX_BATCH_UNITS` units and are small enough to give every one of ``workers``
    :data:`BATCHES_PER_WORKER` batches. Order: dense scenes first, critical ones last among
    equals (better load balance); batches in the order of their first unit.
    """
    ordered = sorted(units, key=lambda u: (-u.scenario.n_vehicles, u.agent, u.model, u.scenario.name))
    size = max(1, min(MAX_BATCH_UNITS, math.ceil(len(ordered) / (BATCHES_PER_WORKER * max(1, workers)))))
    batches: list[list[EvalUnit]] = []
    open_batch: dict[str, list[EvalUnit]] = {}
    for unit in ordered:
        mode = ALL_AGENT_KINDS[unit.agent].env_mode if unit.agent in ALL_AGENT_KINDS else unit.agent
        batch = open_batch.get(mode)
        if batch is None or len(batch) >= size:
            batch = open_batch[mode] = []
            batches.append(batch)
        batch.append(unit)
    return [tuple(b) for b in batches]


def _run_batches_on_ray(
    ray: Any,
    runner: UnitRunner,
    plan: EvalPlan,
    batches: Sequence[tuple[EvalUnit, ...]],
    workers: int,
    max_attempts: int,
    on_outcome: Callable[[UnitOutcome], None],
) -> None:
    """Run ``batches`` as Ray tasks, at most ``workers`` at once; ``on_outcome`` (in this process)
    gets every unit's outcome as its batch finishes.

    The driver, not the task, writes the records: ``OUT`` need not be on a file system the
    cluster's machines share, and a killed driver loses only the batches in flight. A batch
    whose worker died in every one of :data:`WORKER_RETRIES` reruns is split into single units,
    which are tried once more each; a single unit that still kills its worker fails.
    """
    task = ray.remote(num_cpus=1, max_retries=WORKER_RETRIES)(run_unit_batch)
    runner_ref, plan_ref = ray.put(runner), ray.put(plan)
    todo = deque(batches)
    in_flight: dict[Any, tuple[EvalUnit, ...]] = {}
    try:
        while todo or in_flight:
            while todo and len(in_flight) < workers:
                batch = todo.popleft()
                in_flight[task.remote(runner_ref, plan_ref, batch, max_attempts)] = batch
            (ref,), _ = ray.wait(list(in_flight), num_returns=1)
            batch = in_flight.pop(ref)
            try:
                outcomes: list[UnitOutcome] = ray.get(ref)
            except ray.exceptions.RayError as exc:
                if len(batch) > 1:
                    todo.extendleft((unit,) for unit in reversed(batch))
                    continue
                text = str(exc).strip().splitlines()
                reason = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
                outcomes = [UnitOutcome(batch[0].key, None, f"worker died running {batch[0].key} ({reason})")]
            for outcome in outcomes:
                on_outcome(outcome)
    finally:
        for ref in in_flight:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)


def run_evaluation(
    plan: EvalPlan,
    out_dir: Path,
    *,
    workers: int = 2,
    address: str | None = None,
    runner: UnitRunner | None = None,
    max_attempts: int = 2,
    progress: bool = True,
) -> EvalReport:
    """Run every unit of ``plan`` not yet stored in ``out_dir``; return all records.

    ``workers`` >= 1 runs that many units at once as Ray tasks (an embedded Ray, or the cluster
    at ``address`` / ``RAY_ADDRESS``; :mod:`rlselect.execution`); 0 runs in this process. A unit
    that raises is retried up to ``max_attempts`` times in total, a task whose worker dies is
    rerun by Ray; a unit that fails in the end is reported in ``failed`` and left unstored (a
    rerun retries it). Every unit is stored with its :func:`unit_settings`;
    :class:`EvalResumeError` (before anything runs) when a stored unit of ``plan`` has other
    settings than the plan gives it. On a cluster, the learned agents' checkpoint paths must
    be readable on every machine.
    """
    from tqdm import tqdm

    execution = Execution(workers=workers, address=address)
    runner = runner if runner is not None else run_unit_in_sim
    store = UnitStore(out_dir)
    units = plan.units()
    settings = plan_settings(plan, units)
    entries = {u.key: store.entry(u) for u in units}
    conflict = resume_conflicts(Path(out_dir), plan, units, entries, settings)
    if conflict is not None:
        raise EvalResumeError(conflict)
    pending = [u for u in units if entries[u.key] is None]
    by_key = {u.key: u for u in pending}
    failed: dict[str, str] = {}
    t0 = time.perf_counter()
    bar = tqdm(
        total=len(units),
        initial=len(units) - len(pending),
        desc="evaluate",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )

    def keep(outcome: UnitOutcome) -> None:
        if outcome.record is None:
            failed[outcome.key] = outcome.error
        else:
            store.save(by_key[outcome.key], outcome.record, settings[outcome.key])
        bar.update(1)

    try:
        if pending:
            batches = batch_units(pending, max(1, execution.workers))
            with ray_session(execution) as ray:
                if ray is None:
                    for batch in batches:
                        for outcome in run_unit_batch(runner, plan, batch, max_attempts):
                            keep(outcome)
                else:
                    _run_batches_on_ray(ray, runner, plan, batches, execution.workers, max_attempts, keep)
    finally:
        bar.close()
    records = [r for r in (store.load(u) for u in units) if r is not None]
    return EvalReport(
        records=tuple(records),
        ran=len(pending) - len(failed),
        failed=tuple(sorted(failed.items())),
        wall_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------- CLI


def _parse_checkpoint(text: str) -> tuple[str, str]:
    agent, sep, path = text.partition("=")
    if not sep or agent not in AGENT_KINDS or not AGENT_KINDS[agent].learned:
        learned = [a for a, k in AGENT_KINDS.items() if k.learned]
        raise argparse.ArgumentTypeError(f"--checkpoint expects AGENT=PATH with AGENT in {learned}")
    return agent, path


def _parse_env(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env expects KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(raw)
    except json.JSONDecodeError:
        return key, raw


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect evaluate``."""
    d = EvalPlan()
    parser.add_argument("--out", required=True, help="result directory (created / resumed)")
    parser.add_argument("--agents", nargs="+", default=list(d.agents), choices=list(ALL_AGENT_KINDS))
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        type=_parse_checkpoint,
        metavar="AGENT=PATH",
        help="a trained model of a learned agent (repeat once per model seed)",
    )
    parser.add_argument(
        "--n-values", type=int, nargs="*", default=list(d.n_values), help="densities (none: no random suite)"
    )
    parser.add_argument("--scenarios-per-n", type=int, default=d.scenarios_per_n)
    parser.add_argument(
        "--suite-seed",
        type=int,
        default=d.suite_seed,
        help=f"seed base of the random suite (default {d.suite_seed}: the test suite; e.g. 200000 for a "
        "validation suite with disjoint seeds)",
    )
    parser.add_argument("--critical", nargs="*", default=list(d.critical), help="critical scenarios")
    parser.add_argument("--random-runs", type=int, default=d.random_runs)
    parser.add_argument(
        "--tactical-train",
        type=int,
        default=d.tactical_train,
        metavar="N",
        help=f"scenes of the tactical family's training part (default {d.tactical_train}; 0: none)",
    )
    parser.add_argument(
        "--tactical-held-out",
        type=int,
        default=d.tactical_held_out,
        metavar="N",
        help=f"scenes of the tactical family's held-out part (default {d.tactical_held_out}; 0: none)",
    )
    parser.add_argument(
        "--tactical-seed",
        type=int,
        default=d.tactical_seed,
        metavar="S",
        help=f"draw seed of the tactical training part, S + 1: held-out (default {d.tactical_seed})",
    )
    parser.add_argument(
        "--tactical-control-fraction",
        type=float,
        default=d.tactical_control_fraction,
        metavar="P",
        help=f"P(a drawn tactical scene is a no-escape control) (default {d.tactical_control_fraction})",
    )
    parser.add_argument("--episode-seconds", type=float, default=d.episode_seconds)
    add_execution_arguments(parser)
    parser.add_argument("--env", action="append", default=[], type=_parse_env, metavar="KEY=VALUE",
                        help="sim.HighwayConfig override, JSON value, dotted keys (repeatable)")  # fmt: skip
    parser.add_argument(
        "--noise",
        choices=["none", *NOISE_LEVELS],
        default="none",
        help="sensor noise level (rlselect.eval_noise.NOISE_LEVELS), merged into the --env overrides",
    )
    parser.add_argument(
        "--no-tracker",
        action="store_true",
        help="with --noise: the planner gets the raw noisy detections, no Kalman tracker",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def noise_env_overrides(env: dict[str, Any], noise: str, no_tracker: bool) -> dict[str, Any]:
    """``env`` (the ``--env`` overrides) with those of ``--noise`` / ``--no-tracker`` merged in.

    Raises:
        ValueError: ``--no-tracker`` without a noise level, or an ``--env`` key of the noise
            overrides with another value.
    """
    if noise == "none":
        if no_tracker:
            raise ValueError("--no-tracker: needs --noise low|middle|high (without noise, no tracker runs)")
        return dict(env)
    extra = condition_overrides(NoiseCondition(noise, tracker=not no_tracker))
    clash = sorted(k for k, v in extra.items() if k in env and env[k] != v)
    if clash:
        key = clash[0]
        raise ValueError(f"--env {key}={env[key]!r} contradicts --noise {noise} ({key}={extra[key]!r})")
    return {**env, **extra}


def run(args: argparse.Namespace) -> int:
    """Run ``evaluate`` from parsed arguments: units, results, figures, report; prints JSON.

    Every input is checked before a simulator starts (:func:`check_plan`, the checkpoints,
    :func:`check_resume` in ``run_evaluation``): a bad one is one ``evaluate: error:`` line
    and exit code 2, nothing is written."""
    if args.workers < 0:
        print(f"evaluate: error: --workers: must be >= 0 (0: in this process), got {args.workers}")
        return 2
    address = getattr(args, "address", None)
    try:
        Execution(workers=args.workers, address=address)
    except ExecutionConfigError as exc:
        print(f"evaluate: error: {exc.command_line_message()}")
        return 2
    try:
        env = noise_env_overrides(dict(args.env), args.noise, args.no_tracker)
    except ValueError as exc:
        print(f"evaluate: error: {exc}")
        return 2
    ckpts: dict[str, list[str]] = defaultdict(list)
    for agent, path in args.checkpoint:
        ckpts[agent].append(path)
    plan = EvalPlan(
        agents=tuple(args.agents),
        n_values=tuple(args.n_values),
        scenarios_per_n=args.scenarios_per_n,
        suite_seed=args.suite_seed,
        critical=tuple(args.critical),
        random_runs=args.random_runs,
        tactical_train=args.tactical_train,
        tactical_held_out=args.tactical_held_out,
        tactical_seed=args.tactical_seed,
        tactical_control_fraction=args.tactical_control_fraction,
        checkpoints=tuple(sorted((a, tuple(p)) for a, p in ckpts.items())),
        episode_seconds=args.episode_seconds,
        env_overrides=tuple(sorted(env.items())),
    )
    try:
        check_plan(plan)
        check_checkpoints(plan)
    except PlanError as exc:
        print(f"evaluate: error: {exc}")
        return 2
    out = Path(args.out)
    try:
        report = run_evaluation(
            plan, out, workers=args.workers, address=address, progress=not args.no_progress
        )
    except EvalResumeError as exc:
        print(f"evaluate: error: {exc}")
        return 2
    summary, files = write_results(report.records, out, plan)
    written = [str(p) for p in files.paths()]
    if not args.no_plots:
        written += [str(p) for p in write_figures_and_report(summary, out)]
    counts = {"episodes": len(report.records), "ran": report.ran, "failed": len(report.failed)}
    print(json.dumps({**counts, "wall_s": round(report.wall_s, 1), "files": written}))
    for key, err in report.failed:
        print(f"evaluate: failed {key}: {err.strip().splitlines()[-1] if err.strip() else err}")
    return 1 if report.failed else 0
