"""The paper's evaluation: every agent on the random suite and the two critical scenarios.

A unit of work is one episode: (agent, model, scenario). ``model`` is the run seed for the
random agent, the index of the trained checkpoint for a learned agent, and 0 for the
deterministic greedy and SUMO agents. Units run in worker processes (``spawn`` context, one
SUMO per process, environments and agents cached per worker), the finished ones are stored
one JSON file each, atomically, under ``OUT/units/``; a restarted evaluation skips them.

Outputs in ``OUT`` (see :func:`write_results`):

* ``episodes.csv``: one row per episode (:class:`EpisodeRecord`).
* ``speed_by_n.csv``: per agent and number of vehicles n, the average speed [m/s]: mean over
  models of the per-model mean over the n's scenarios, its std over models, and the std over
  all episodes; collisions, lane changes and planner fallbacks.
* ``critical.csv``: per agent and critical scenario, average speed and duration (mean and std
  over models), collisions and the fraction of runs that solved it.
* ``summary.json``: all of the above plus the plan that produced them.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import multiprocessing as mp
import os
import time
import traceback
import zlib
from collections import defaultdict
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rlselect.agents import AGENT_KINDS, Agent, make_agent
from rlselect.dataset import atomic_write, sha256_file

# ----------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class ScenarioRef:
    """A reproducible evaluation scenario."""

    name: str
    """Unique name, e.g. ``n40_s3`` or ``critical_boxed_in``."""
    kind: str
    """``random`` (the density suite) or ``critical``."""
    n_vehicles: int
    """Number of surrounding vehicles at the start."""
    seed: int
    """Scenario seed (the random suite) or the seed SUMO runs with (critical)."""


@dataclass(frozen=True, slots=True)
class EvalUnit:
    """One episode to run."""

    agent: str
    model: int
    scenario: ScenarioRef
    checkpoint: str | None = None
    """Checkpoint path of a learned agent's model ``model``; ``None`` otherwise."""

    @property
    def key(self) -> str:
        """Stable identity, also the unit's file name stem."""
        return f"{self.agent}/m{self.model:03d}/{self.scenario.name}"


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """The measured outcome of one episode."""

    agent: str
    model: int
    scenario: str
    kind: str
    n_vehicles: int
    seed: int
    avg_speed: float
    """Mean ego speed over the episode [m/s]."""
    distance: float
    """Distance travelled by the ego [m]."""
    duration: float
    """Simulated episode length [s]."""
    lane_changes: int
    collisions: int
    min_ttc: float
    """Smallest time-to-collision seen [s] (inf if never defined)."""
    min_thw: float
    """Smallest time headway seen [s] (inf if never defined)."""
    fallbacks: int
    """Decisions at which the planner had no reachable gap and drove its fallback."""
    total_reward: float
    """Sum of the per-decision rewards (undiscounted across decisions)."""
    decisions: int
    """Number of agent decisions (environment steps)."""
    solved: bool
    """Critical scenarios: the ego reached the scenario's goal (see docs/experiment.md)."""
    wall_s: float
    """Wall time of the episode [s]."""
    safety_overrides: int = 0
    """SUMO steps at which a followed trajectory was no longer clear and was replaced
    (``sim.metrics.EpisodeMetrics.safety_overrides``)."""

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (non-finite floats as strings ``inf``/``nan``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                v = str(v)
            out[f.name] = v
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        """Inverse of :meth:`to_json`."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            v = data[f.name]
            if f.type in ("float", float):
                v = float(v)
            elif f.type in ("int", int):
                v = int(v)
            elif f.type in ("bool", bool):
                v = v.strip().lower() == "true" if isinstance(v, str) else bool(v)  # CSV text too
            kwargs[f.name] = v
        return cls(**kwargs)


# ----------------------------------------------------------------------------- plan


PAPER_N_VALUES: tuple[int, ...] = (10, 20, 30, 40, 50, 60, 70, 80)
CRITICAL_SCENARIOS: tuple[str, ...] = ("critical_boxed_in", "critical_brake_to_merge")
"""sim's names of the paper's two critical scenarios (its figures "7 cars" and "3 cars")."""
SOLVED_MARGIN = 1.0
"""A critical scenario is solved when the ego reaches its goal without collision at an average
speed at least this much above the speed of the slow traffic it starts in [m/s]."""


@dataclass(frozen=True, slots=True)
class EvalPlan:
    """What to evaluate. Defaults are the paper's suite."""

    agents: tuple[str, ...] = tuple(AGENT_KINDS)
    n_values: tuple[int, ...] = PAPER_N_VALUES
    scenarios_per_n: int = 10
    suite_seed: int = 100_000
    """Seed base of the random suite: scenario i of density n has seed suite_seed + 100 n + i
    (with the default, exactly ``sim.scenarios.evaluation_suite``)."""
    critical: tuple[str, ...] = CRITICAL_SCENARIOS
    random_runs: int = 10
    """Runs (seeds) of the random agent."""
    checkpoints: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """Per learned agent, its checkpoint paths (one per training seed)."""
    episode_seconds: float = 60.0
    """Simulated length of a random-suite episode [s]; the critical scenarios bring their own
    time limit and goal distance (sim.scenarios)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Extra ``sim.HighwayConfig`` fields applied to every episode."""

    def checkpoints_of(self, agent: str) -> tuple[str, ...]:
        """Checkpoint paths of ``agent`` (empty for non-learned agents)."""
        return dict(self.checkpoints).get(agent, ())

    def scenarios(self) -> list[ScenarioRef]:
        """The random suite (ordered by n, then index) followed by the critical scenarios."""
        out = [
            ScenarioRef(f"eval_n{n}_{i}", "random", n, self.suite_seed + 100 * n + i)
            for n in self.n_values
            for i in range(self.scenarios_per_n)
        ]
        out += [ScenarioRef(name, "critical", -1, -1) for name in self.critical]
        return out

    def units(self) -> list[EvalUnit]:
        """Every episode of the plan."""
        units: list[EvalUnit] = []
        scenarios = self.scenarios()
        for agent in self.agents:
            kind = AGENT_KINDS[agent]
            if kind.learned:
                ckpts = self.checkpoints_of(agent)
                if not ckpts:
                    raise ValueError(f"learned agent {agent!r} has no checkpoints in the plan")
                models: list[tuple[int, str | None]] = list(enumerate(ckpts))
            elif kind.stochastic:
                models = [(r, None) for r in range(self.random_runs)]
            else:
                models = [(0, None)]
            for m, ckpt in models:
                units += [EvalUnit(agent, m, sc, ckpt) for sc in scenarios]
        return units

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict."""
        d = asdict(self)
        d["checkpoints"] = {a: list(p) for a, p in self.checkpoints}
        d["env_overrides"] = dict(self.env_overrides)
        return d


# ----------------------------------------------------------------------------- checks


class PlanError(ValueError):
    """An evaluation that cannot run as asked (a bad setting, scenario or checkpoint), found
    by :func:`check_plan` / :func:`check_checkpoints` before any simulator starts."""


class EvalResumeError(ValueError):
    """The output directory holds episodes that were evaluated with other settings than the
    plan's (:func:`check_resume`)."""


def cli_flag(name: str) -> str:
    """The ``evaluate`` option of :class:`EvalPlan` field ``name`` (names it in messages)."""
    return {"env_overrides": "--env", "checkpoints": "--checkpoint"}.get(name, "--" + name.replace("_", "-"))


def is_int(value: Any) -> bool:
    """An ``int`` and not a ``bool`` (config and plan checks)."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """A finite float or an int (not a bool) within float's range (``10**400`` is not)."""
    if not (is_int(value) or isinstance(value, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float's range
        return False


def _repeated(values: Sequence[Any]) -> list[Any]:
    return sorted({v for v in values if list(values).count(v) > 1}, key=str)


def check_plan(plan: EvalPlan, label: Callable[[str], str] = cli_flag, checkpoints: bool = True) -> None:
    """:class:`PlanError` for a plan whose episodes cannot run, before any simulator starts.

    Checks the agents (known, not repeated), ``n_values`` (integers >= 0, not repeated),
    ``scenarios_per_n`` >= 1, ``suite_seed`` >= 0, the critical scenarios (sim's names, not
    repeated), ``random_runs`` (>= 1 with the random agent), ``episode_seconds`` (finite, > 0),
    ``env_overrides`` (every environment the agents need is built as a ``sim.HighwayConfig``)
    and that every scenario can be placed on that road. With ``checkpoints``, also that every
    learned agent has a checkpoint and that none is given for an agent the plan leaves out
    (the files are read by :func:`check_checkpoints`). ``label(field)`` names a plan field in
    the messages (default: the ``evaluate`` option).
    """
    from sim import scenarios

    def fail(name: str, what: str) -> NoReturn:
        raise PlanError(f"{label(name)}: {what}")

    agents = list(plan.agents)
    unknown = [a for a in agents if a not in AGENT_KINDS]
    if unknown or not agents:
        what = f"unknown agents {unknown}" if unknown else "no agent"
        fail("agents", f"{what}; known: {list(AGENT_KINDS)}")
    if _repeated(agents):
        fail("agents", f"{_repeated(agents)} given more than once")
    bad_n = [n for n in plan.n_values if not is_int(n) or n < 0]
    if bad_n:
        fail("n_values", f"numbers of vehicles must be integers >= 0, got {bad_n}")
    if _repeated(plan.n_values):
        fail("n_values", f"{_repeated(plan.n_values)} given more than once")
    if plan.n_values and (not is_int(plan.scenarios_per_n) or plan.scenarios_per_n < 1):
        fail("scenarios_per_n", f"must be an integer >= 1, got {plan.scenarios_per_n!r}")
    if not is_int(plan.suite_seed) or plan.suite_seed < 0:
        fail("suite_seed", f"must be an integer >= 0, got {plan.suite_seed!r}")
    known = [sc.name for sc in scenarios.critical_scenarios()]
    bogus = [c for c in plan.critical if c not in known]
    if bogus:
        fail("critical", f"unknown critical scenarios {bogus}; known: {known}")
    if _repeated(plan.critical):
        fail("critical", f"{_repeated(plan.critical)} given more than once")
    least_runs = 1 if any(AGENT_KINDS[a].stochastic for a in agents) else 0
    if not is_int(plan.random_runs) or plan.random_runs < least_runs:
        fail("random_runs", f"must be an integer >= {least_runs}, got {plan.random_runs!r}")
    seconds = plan.episode_seconds
    if not is_finite_number(seconds) or seconds <= 0:
        fail("episode_seconds", f"must be a finite number > 0, got {seconds!r}")
    refs = plan.scenarios()
    if not refs:
        fail("n_values", f"nothing to evaluate: no density and no {label('critical')} scenario")
    for mode in sorted({AGENT_KINDS[a].env_mode for a in agents}):
        try:
            config = env_config(mode, plan)
        except (ValueError, RuntimeError) as exc:  # HighwayConfigError, CollectError (apply_overrides)
            fail("env_overrides", str(exc))
        except (TypeError, AttributeError) as exc:  # a value sim.config does not type-check ({"traffic": 1})
            fail("env_overrides", f"{dict(plan.env_overrides)} cannot be applied: {exc}")
        for ref in refs:
            try:
                scenarios.materialize(sim_scenario(ref), config)
            except ValueError as exc:  # ScenarioError
                fail("n_values" if ref.kind == "random" else "critical", str(exc))
    if checkpoints:
        for agent, _paths in plan.checkpoints:
            if agent not in AGENT_KINDS or not AGENT_KINDS[agent].learned:
                learned = [a for a, k in AGENT_KINDS.items() if k.learned]
                fail("checkpoints", f"{agent!r} is not a learned agent; learned: {learned}")
            if agent not in agents:
                fail("checkpoints", f"given for agent {agent!r}, which {label('agents')} {agents} leaves out")
        for agent in agents:
            if AGENT_KINDS[agent].learned and not plan.checkpoints_of(agent):
                fail("checkpoints", f"learned agent {agent!r} needs at least one ({agent}=PATH)")


def check_checkpoints(plan: EvalPlan, label: Callable[[str], str] = cli_flag) -> None:
    """:class:`PlanError` unless every checkpoint of the plan is a trainer checkpoint of its
    agent's network (the options agent's ``gap_dim`` also fits ``env_overrides``'
    ``gap_speed_feature``). Reads each file once (they are small)."""
    from rlselect.trained_agent import checkpoint_network
    from rlselect.trainer import CheckpointError

    for agent, paths in plan.checkpoints:
        for path in paths:
            try:
                network = checkpoint_network(Path(path))
            except CheckpointError as exc:
                text = str(exc)  # names the path first: "<path>: no such file", "<path> is not ..."
                rest = text[len(str(path)) :] if text.startswith(str(path)) else f": {text}"
                raise PlanError(f"{label('checkpoints')} {agent}={path}{rest}") from exc
            if network.mode != agent:
                raise PlanError(
                    f"{label('checkpoints')} {agent}={path}: it holds the {network.mode!r} network, "
                    f"agent {agent!r} needs the {agent!r} one"
                )
            if agent == "options":
                feature = bool(env_config(AGENT_KINDS[agent].env_mode, plan).gap_speed_feature)
                if network.gap_dim != (6 if feature else 5):
                    raise PlanError(
                        f"{label('checkpoints')} {agent}={path}: the network reads {network.gap_dim} "
                        f"features per gap, the environment gives {6 if feature else 5} "
                        f"(gap_speed_feature = {str(feature).lower()} in {label('env_overrides')})"
                    )


# ----------------------------------------------------------------------------- storage


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`rlselect.dataset.atomic_write`)."""
    with atomic_write(path) as handle:
        handle.write(text.encode("utf-8"))


SETTINGS_KEY = "settings"
"""Key of a stored unit's :func:`unit_settings` next to its record's fields."""


class UnitStore:
    """Finished units, one JSON file each under ``root/units/<agent>/m<model>/<scenario>.json``:
    the record's fields and, under :data:`SETTINGS_KEY`, the unit's :func:`unit_settings`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.units_dir = self.root / "units"

    def path(self, unit: EvalUnit) -> Path:
        """File of ``unit``."""
        return self.units_dir / f"{unit.key}.json"

    def done(self, unit: EvalUnit) -> bool:
        """True when ``unit`` has a readable stored record."""
        return self.load(unit) is not None

    def entry(self, unit: EvalUnit) -> tuple[EpisodeRecord, dict[str, Any] | None] | None:
        """The stored record of ``unit`` and its settings (``None`` in a unit stored before
        they were); ``None`` if absent or unreadable (then it is rerun)."""
        p = self.path(unit)
        if not p.is_file():
            return None
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            settings = data.get(SETTINGS_KEY)
            return EpisodeRecord.from_json(data), dict(settings) if isinstance(settings, dict) else None
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def load(self, unit: EvalUnit) -> EpisodeRecord | None:
        """The stored record of ``unit``; ``None`` if absent or unreadable (then it is rerun)."""
        entry = self.entry(unit)
        return None if entry is None else entry[0]

    def save(self, unit: EvalUnit, record: EpisodeRecord, settings: Mapping[str, Any] | None = None) -> None:
        """Store ``record`` for ``unit`` atomically, with the unit's ``settings`` if given."""
        data = record.to_json()
        if settings is not None:
            data[SETTINGS_KEY] = dict(settings)
        atomic_write_text(self.path(unit), json.dumps(data, indent=1))


def checkpoint_identity(path: str | Path) -> str | None:
    """``sha256:<hex>`` of a checkpoint file; ``None`` when there is no such file (yet)."""
    p = Path(path)
    return f"sha256:{sha256_file(p)}" if p.is_file() else None


def _json_normal(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def unit_settings(
    unit: EvalUnit, plan: EvalPlan, identities: Mapping[str, str | None] | None = None
) -> dict[str, Any]:
    """What determines ``unit``'s episode besides its key: the scenario seed (from
    ``suite_seed``), the environment overrides, the episode length (random suite; a critical
    scenario brings its own) and the checkpoint's :func:`checkpoint_identity` (learned agents;
    ``identities`` caches them by path). Stored with the unit, compared by :func:`check_resume`."""
    settings: dict[str, Any] = {
        "scenario_seed": int(unit.scenario.seed),
        "env_overrides": _json_normal(dict(plan.env_overrides)),
    }
    if unit.scenario.kind == "random":
        settings["episode_seconds"] = float(plan.episode_seconds)
    if unit.checkpoint is not None:
        ids = identities if identities is not None else {}
        settings["checkpoint"] = (
            ids[unit.checkpoint] if unit.checkpoint in ids else checkpoint_identity(unit.checkpoint)
        )
    return settings


def _plan_settings(plan: EvalPlan, units: Sequence[EvalUnit]) -> dict[str, dict[str, Any]]:
    identities = {p: checkpoint_identity(p) for _, paths in plan.checkpoints for p in set(paths)}
    return {u.key: unit_settings(u, plan, identities) for u in units}


def _effective_env(mode: str, overrides: Any, plan: EvalPlan, cache: dict[tuple[str, str], Any]) -> Any:
    """The ``sim.HighwayConfig`` (as JSON) that ``overrides`` give the ``mode`` environment of
    ``plan`` (:func:`env_config`), or None if they do not build one (then the raw overrides are
    compared). ``cache`` holds them by (mode, overrides)."""
    key = (mode, json.dumps(overrides, sort_keys=True, default=str))
    if key not in cache:
        cache[key] = None
        if isinstance(overrides, Mapping):
            trial = replace(plan, env_overrides=tuple(sorted(overrides.items())))
            with contextlib.suppress(ValueError, RuntimeError, TypeError, AttributeError):
                cache[key] = _json_normal(asdict(env_config(mode, trial)))
    return cache[key]


def _resume_conflicts(
    out_dir: Path,
    plan: EvalPlan,
    units: Sequence[EvalUnit],
    entries: Mapping[str, tuple[EpisodeRecord, dict[str, Any] | None] | None],
    settings: Mapping[str, Mapping[str, Any]],
) -> str | None:
    """The message of :class:`EvalResumeError` when a stored unit's settings differ from the
    plan's; a setting that either side does not know (an old unit, a missing checkpoint) is not
    compared. Environment overrides are compared by the environment they give the unit's agent
    (``{"gamma": 0.99}``, the default, equals ``{}``); the message names the overrides."""
    groups: dict[tuple[str, str, str], list[str]] = defaultdict(list)
    envs: dict[tuple[str, str], Any] = {}
    for unit in units:
        entry = entries.get(unit.key)
        if entry is None or entry[1] is None:
            continue
        stored, now = entry[1], settings[unit.key]
        for name in sorted(set(stored) & set(now)):
            old, new = stored[name], now[name]
            if old is None or new is None or old == new:
                continue
            if name == "env_overrides":
                mode = AGENT_KINDS[unit.agent].env_mode
                before, after = (_effective_env(mode, o, plan, envs) for o in (old, new))
                if before is not None and before == after:
                    continue
            what = name if name != "checkpoint" else f"checkpoint of {unit.agent} model {unit.model}"
            if name == "checkpoint":  # sha256:<first 12 hex digits>
                groups[(what, str(old)[:19], str(new)[:19])].append(unit.key)
            else:
                groups[(what, json.dumps(old), json.dumps(new))].append(unit.key)
    if not groups:
        return None
    parts = [
        f"{what} {old} (now {new}) in {len(keys)} stored unit{'s' if len(keys) > 1 else ''}, e.g. {keys[0]}"
        for (what, old, new), keys in list(groups.items())[:5]
    ]
    more = f"; and {len(groups) - 5} more" if len(groups) > 5 else ""
    return f"{out_dir} was evaluated with other settings: {'; '.join(parts)}{more}; use another --out"


def _stale_after_training(
    out_dir: Path,
    units: Sequence[EvalUnit],
    entries: Mapping[str, tuple[EpisodeRecord, dict[str, Any] | None] | None],
    trained_further: Collection[str],
) -> str | None:
    """The message of :class:`EvalResumeError` when stored units belong to checkpoints that
    will change before the evaluation runs (models trained further): their stored identity
    would no longer match, and :func:`run_evaluation` would refuse them only then."""
    changing = set(trained_further)
    stale: dict[str, list[str]] = defaultdict(list)
    for unit in units:
        entry = entries.get(unit.key)
        if unit.checkpoint not in changing or entry is None or entry[1] is None:
            continue
        if entry[1].get("checkpoint") is not None:  # compared, so refused after the training
            stale[str(unit.checkpoint)].append(unit.key)
    if not stale:
        return None
    count = sum(len(keys) for keys in stale.values())
    checkpoint, keys = next(iter(stale.items()))
    models = f"{len(stale)} model{'s' if len(stale) > 1 else ''}"
    return (
        f"{out_dir} holds {count} evaluated episode{'s' if count > 1 else ''} of {models} that this run "
        f"trains further (e.g. {keys[0]}, of {checkpoint}): their checkpoints will change, so the "
        f"evaluation would refuse them after the training; remove {out_dir} or use another --out"
    )


def check_resume(plan: EvalPlan, out_dir: Path, trained_further: Collection[str] = ()) -> None:
    """:class:`EvalResumeError` when a unit of ``plan`` is stored in ``out_dir`` with other
    :func:`unit_settings` than the plan gives it (it would be reused, not rerun), or is stored
    for one of the checkpoints ``trained_further`` (paths of models that will be trained on
    before the evaluation, e.g. to more steps). Units the plan adds (agents, models, scenarios)
    are fine."""
    store = UnitStore(out_dir)
    units = plan.units()
    entries = {u.key: store.entry(u) for u in units}
    message = _resume_conflicts(Path(out_dir), plan, units, entries, _plan_settings(plan, units))
    if message is None:
        message = _stale_after_training(Path(out_dir), units, entries, trained_further)
    if message is not None:
        raise EvalResumeError(message)


# ----------------------------------------------------------------------------- running


UnitRunner = Callable[[EvalUnit, EvalPlan, dict[str, Any]], EpisodeRecord]
"""Runs one unit; the dict is a per-worker cache (environments, agents) it may fill."""


@dataclass(frozen=True, slots=True)
class EvalReport:
    """What :func:`run_evaluation` did."""

    records: tuple[EpisodeRecord, ...]
    ran: int
    """Units run in this call (the others were already stored)."""
    failed: tuple[tuple[str, str], ...] = field(default=())
    """(unit key, error text) of units that failed in every attempt."""
    wall_s: float = 0.0


def _order_for_balance(units: Sequence[EvalUnit]) -> list[EvalUnit]:
    """Longest first (dense scenes, critical last among equals), for better load balance."""
    return sorted(units, key=lambda u: (-u.scenario.n_vehicles, u.agent, u.model, u.scenario.name))


def _close_cache(cache: dict[str, Any]) -> None:
    for value in cache.values():
        close = getattr(value, "close", None)
        if callable(close):
            with contextlib.suppress(Exception):
                close()
    cache.clear()


def _worker_main(runner: UnitRunner, plan: EvalPlan, conn: Any) -> None:
    """Worker process: receive units over ``conn``, send back records, until ``None`` arrives.

    One duplex pipe per worker (not shared queues): a worker that dies mid-episode can
    neither corrupt another worker's channel nor leave a lock held, and the parent always
    knows which unit it was running.
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch when an agent first loads it
    cache: dict[str, Any] = {}
    try:
        while True:
            unit = conn.recv()
            if unit is None:
                break
            try:
                record = runner(unit, plan, cache)
                conn.send(("done", unit.key, record))
            except Exception:
                conn.send(("error", unit.key, traceback.format_exc()))
                _close_cache(cache)  # a failed SUMO is not reused
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        _close_cache(cache)
        conn.close()


def run_evaluation(
    plan: EvalPlan,
    out_dir: Path,
    *,
    workers: int = 2,
    runner: UnitRunner | None = None,
    max_attempts: int = 2,
    progress: bool = True,
) -> EvalReport:
    """Run every unit of ``plan`` not yet stored in ``out_dir``; return all records.

    ``workers`` >= 1 spawns that many processes; 0 runs in this process (tests, debugging).
    A unit that raises, or whose worker dies, is retried up to ``max_attempts`` times in
    total; after that it is reported in ``failed`` and left unstored (a rerun retries it).
    Every unit is stored with its :func:`unit_settings`; :class:`EvalResumeError` (before
    anything runs) when a stored unit of ``plan`` has other settings than the plan gives it.
    """
    from tqdm import tqdm

    runner = runner if runner is not None else run_unit_in_sim
    store = UnitStore(out_dir)
    units = plan.units()
    settings = _plan_settings(plan, units)
    entries = {u.key: store.entry(u) for u in units}
    conflict = _resume_conflicts(Path(out_dir), plan, units, entries, settings)
    if conflict is not None:
        raise EvalResumeError(conflict)
    pending = _order_for_balance([u for u in units if entries[u.key] is None])
    by_key = {u.key: u for u in pending}
    attempts: dict[str, int] = defaultdict(int)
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
    try:
        if workers <= 0:
            cache: dict[str, Any] = {}
            try:
                for unit in pending:
                    while True:
                        attempts[unit.key] += 1
                        try:
                            store.save(unit, runner(unit, plan, cache), settings[unit.key])
                            bar.update(1)
                            break
                        except Exception:
                            _close_cache(cache)
                            if attempts[unit.key] >= max_attempts:
                                failed[unit.key] = traceback.format_exc()
                                break
            finally:
                _close_cache(cache)
        elif pending:
            _run_parallel(
                plan, pending, by_key, store, runner, workers, max_attempts, attempts, failed, bar, settings
            )
    finally:
        bar.close()
    records = [r for r in (store.load(u) for u in units) if r is not None]
    return EvalReport(
        records=tuple(records),
        ran=len(pending) - len(failed),
        failed=tuple(sorted(failed.items())),
        wall_s=time.perf_counter() - t0,
    )


def _run_parallel(
    plan: EvalPlan,
    pending: list[EvalUnit],
    by_key: dict[str, EvalUnit],
    store: UnitStore,
    runner: UnitRunner,
    workers: int,
    max_attempts: int,
    attempts: dict[str, int],
    failed: dict[str, str],
    bar: Any,
    settings: Mapping[str, Mapping[str, Any]] | None = None,
) -> None:
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    todo = list(reversed(pending))  # pop() from the end = longest first
    n_workers = max(1, min(workers, len(pending)))
    busy: dict[int, str] = {}  # worker id -> unit key
    procs: dict[int, Any] = {}
    conns: dict[int, Any] = {}
    next_id = 0

    def start_worker() -> None:
        nonlocal next_id
        parent, child = ctx.Pipe(duplex=True)
        p = ctx.Process(target=_worker_main, args=(runner, plan, child), daemon=True)
        p.start()
        child.close()
        procs[next_id], conns[next_id] = p, parent
        next_id += 1

    def dispatch(wid: int) -> None:
        for _ in range(3):  # a worker found dead on send is replaced, the unit not charged
            if not todo:
                return
            unit = todo.pop()
            try:
                conns[wid].send(unit)
            except OSError:
                todo.append(unit)
                stop_worker(wid)
                start_worker()
                wid = next_id - 1
                continue
            attempts[unit.key] += 1
            busy[wid] = unit.key
            return

    def retry_or_fail(key: str, reason: str) -> None:
        if attempts[key] >= max_attempts:
            failed[key] = reason
            bar.update(1)
        else:
            todo.append(by_key[key])

    def stop_worker(wid: int) -> None:
        with contextlib.suppress(OSError):
            conns[wid].close()
        procs[wid].join(timeout=5.0)
        if procs[wid].is_alive():
            procs[wid].terminate()
            procs[wid].join(timeout=5.0)
        del procs[wid], conns[wid]

    for _ in range(n_workers):
        start_worker()
    try:
        for wid in list(procs):
            dispatch(wid)
        while busy:
            ready = wait([conns[w] for w in busy] + [procs[w].sentinel for w in busy], timeout=5.0)
            for wid in list(busy):
                conn, proc = conns[wid], procs[wid]
                message = None
                if conn in ready:
                    try:
                        message = conn.recv()
                    except (EOFError, OSError):
                        message = None
                if message is None:
                    if proc.is_alive() and proc.sentinel not in ready:
                        continue
                    key = busy.pop(wid)
                    proc.join(timeout=1.0)
                    retry_or_fail(key, f"worker died (exit code {proc.exitcode}) running {key}")
                    stop_worker(wid)
                    if todo:
                        start_worker()
                        dispatch(next_id - 1)
                    continue
                kind, key, payload = message
                busy.pop(wid)
                if kind == "done":
                    store.save(by_key[key], payload, None if settings is None else settings[key])
                    bar.update(1)
                else:
                    retry_or_fail(key, str(payload))
                dispatch(wid)
    finally:
        for wid in list(procs):
            with contextlib.suppress(OSError):
                conns[wid].send(None)
        for wid in list(procs):
            stop_worker(wid)


# ----------------------------------------------------------------------------- aggregation


@dataclass(frozen=True, slots=True)
class SpeedRow:
    """Average speed of one agent at one density (random suite)."""

    agent: str
    n_vehicles: int
    speed_mean: float
    """Mean over models of the per-model mean speed over the n's scenarios [m/s]."""
    speed_std_models: float
    """Std (ddof 0) of the per-model means [m/s]; 0 with one model."""
    speed_std_episodes: float
    """Std over all episodes of this agent and n [m/s]."""
    models: int
    episodes: int
    collisions: int
    lane_changes_mean: float
    """Per episode."""
    fallbacks_mean: float
    """Planner fallbacks per episode."""
    reward_mean: float
    """Total reward per episode."""


@dataclass(frozen=True, slots=True)
class CriticalRow:
    """One agent in one critical scenario."""

    agent: str
    scenario: str
    speed_mean: float
    """[m/s], mean over models/runs."""
    speed_std: float
    duration_mean: float
    """[s]."""
    duration_std: float
    solved_fraction: float
    collisions: int
    runs: int


@dataclass(frozen=True, slots=True)
class AgentTotals:
    """Per agent over every episode of the random suite."""

    agent: str
    episodes: int
    collisions: int
    collision_episodes: int
    lane_changes_mean: float
    fallbacks_total: int
    fallbacks_mean: float
    speed_mean: float
    min_ttc: float
    min_thw: float
    safety_overrides_total: int = 0
    """Steps at which a stale trajectory was replaced (:attr:`EpisodeRecord.safety_overrides`)."""


PAIRED_REFERENCE = "options"
"""The agent that :class:`PairedRow` compares every other agent with."""
ALL_DENSITIES = -1
"""``PairedRow.n_vehicles`` of the row that pools every density."""


@dataclass(frozen=True, slots=True)
class PairedRow:
    """The options agent against one other agent at one density, paired by scenario.

    Both agents drive the same scenarios, so the per-scenario difference removes what the
    scenarios share (their traffic) but not what the agents' different decisions set off: in
    this traffic a small change early in an episode can move its average speed by several m/s
    (``docs/results.md``, "Session 10"), and the interval below is that spread's.
    """

    agent: str
    """The agent compared with (the baseline)."""
    n_vehicles: int
    """Density, or :data:`ALL_DENSITIES` for every scenario of the random suite."""
    diff_mean: float
    """Mean over scenarios of (options' speed - the agent's speed), each the mean over the
    models / runs of that agent on the scenario [m/s]."""
    ci95: float
    """Half-width of the 95 % Student-t confidence interval of ``diff_mean`` [m/s] (nan with
    fewer than two scenarios)."""
    scenarios: int
    wins: int
    """Scenarios where options is faster."""
    losses: int
    """Scenarios where the agent is faster."""

    @property
    def significant(self) -> bool:
        """The interval excludes 0."""
        return bool(math.isfinite(self.ci95) and abs(self.diff_mean) > self.ci95)


@dataclass(frozen=True, slots=True)
class Summary:
    """Aggregated evaluation results."""

    speed: tuple[SpeedRow, ...]
    critical: tuple[CriticalRow, ...]
    totals: tuple[AgentTotals, ...]
    paired: tuple[PairedRow, ...] = ()
    """Options against every other agent (:class:`PairedRow`); empty without options."""

    def agents(self) -> list[str]:
        """Agents present, in the canonical order of :data:`AGENT_KINDS`."""
        present = {r.agent for r in self.speed} | {r.agent for r in self.critical}
        order = [a for a in AGENT_KINDS if a in present]
        return order + sorted(present - set(order))

    def speed_of(self, agent: str, n: int) -> SpeedRow | None:
        """The row of ``agent`` at density ``n``."""
        for r in self.speed:
            if r.agent == agent and r.n_vehicles == n:
                return r
        return None

    def critical_of(self, agent: str, scenario: str) -> CriticalRow | None:
        """The row of ``agent`` in ``scenario``."""
        for r in self.critical:
            if r.agent == agent and r.scenario == scenario:
                return r
        return None

    def paired_of(self, agent: str, n: int) -> PairedRow | None:
        """The paired row of ``agent`` at density ``n`` (:data:`ALL_DENSITIES`: pooled)."""
        for r in self.paired:
            if r.agent == agent and r.n_vehicles == n:
                return r
        return None

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict."""
        return _json_safe(
            {
                "speed": [asdict(r) for r in self.speed],
                "critical": [asdict(r) for r in self.critical],
                "totals": [asdict(r) for r in self.totals],
                "paired": [asdict(r) for r in self.paired],
            }
        )

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Summary:
        """Inverse of :meth:`to_json`."""
        return cls(
            speed=tuple(SpeedRow(**_floats(r)) for r in data["speed"]),
            critical=tuple(CriticalRow(**_floats(r)) for r in data["critical"]),
            totals=tuple(AgentTotals(**_floats(r)) for r in data["totals"]),
            paired=tuple(PairedRow(**_floats(r)) for r in data.get("paired", ())),
        )


def _floats(row: Mapping[str, Any]) -> dict[str, Any]:
    return {
        k: (float(v) if isinstance(v, str) and v in ("inf", "-inf", "nan") else v) for k, v in row.items()
    }


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def _mean(xs: Iterable[float]) -> float:
    a = np.asarray(list(xs), dtype=np.float64)
    return float(a.mean()) if a.size else float("nan")


def _std(xs: Iterable[float]) -> float:
    a = np.asarray(list(xs), dtype=np.float64)
    return float(a.std()) if a.size else float("nan")


def scenario_speeds(records: Iterable[EpisodeRecord]) -> tuple[dict[tuple[str, str], float], dict[str, int]]:
    """Random-suite speed per (agent, scenario) [m/s], the mean over models / runs, and the
    number of vehicles of each scenario."""
    per_scenario: dict[tuple[str, str], list[float]] = defaultdict(list)
    density: dict[str, int] = {}
    for r in records:
        if r.kind == "random":
            per_scenario[(r.agent, r.scenario)].append(r.avg_speed)
            density[r.scenario] = r.n_vehicles
    return {key: _mean(v) for key, v in per_scenario.items()}, density


def paired_rows(records: Iterable[EpisodeRecord], reference: str = PAIRED_REFERENCE) -> list[PairedRow]:
    """``reference`` against every other agent, per density and pooled (:class:`PairedRow`);
    only scenarios of the random suite that both agents drove count (an agent without such a
    scenario gets no row)."""
    from scipy import stats

    speed, density = scenario_speeds(records)
    agents = sorted({a for a, _ in speed} - {reference})
    rows: list[PairedRow] = []
    for agent in agents:
        shared = [s for s in sorted(density) if (reference, s) in speed and (agent, s) in speed]
        if not shared:
            continue
        diffs = {s: speed[(reference, s)] - speed[(agent, s)] for s in shared}
        for n in [*sorted({density[s] for s in shared}), ALL_DENSITIES]:
            d = np.array([v for s, v in diffs.items() if n in (ALL_DENSITIES, density[s])])
            ci = float("nan")
            if d.size >= 2:
                ci = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
            rows.append(
                PairedRow(agent, n, float(d.mean()), ci, int(d.size), int((d > 0).sum()), int((d < 0).sum()))
            )
    return rows


def aggregate(records: Iterable[EpisodeRecord]) -> Summary:
    """Aggregate episode records into the paper's tables (see the module docstring)."""
    recs = list(records)
    speed_rows: list[SpeedRow] = []
    groups: dict[tuple[str, int], list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "random":
            groups[(r.agent, r.n_vehicles)].append(r)
    for (agent, n), rs in groups.items():
        per_model: dict[int, list[float]] = defaultdict(list)
        for r in rs:
            per_model[r.model].append(r.avg_speed)
        model_means = [_mean(v) for v in per_model.values()]
        speed_rows.append(
            SpeedRow(
                agent=agent,
                n_vehicles=n,
                speed_mean=_mean(model_means),
                speed_std_models=_std(model_means),
                speed_std_episodes=_std(r.avg_speed for r in rs),
                models=len(per_model),
                episodes=len(rs),
                collisions=sum(r.collisions for r in rs),
                lane_changes_mean=_mean(r.lane_changes for r in rs),
                fallbacks_mean=_mean(r.fallbacks for r in rs),
                reward_mean=_mean(r.total_reward for r in rs),
            )
        )
    crit_rows: list[CriticalRow] = []
    cgroups: dict[tuple[str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "critical":
            cgroups[(r.agent, r.scenario)].append(r)
    for (agent, scenario), rs in cgroups.items():
        crit_rows.append(
            CriticalRow(
                agent=agent,
                scenario=scenario,
                speed_mean=_mean(r.avg_speed for r in rs),
                speed_std=_std(r.avg_speed for r in rs),
                duration_mean=_mean(r.duration for r in rs),
                duration_std=_std(r.duration for r in rs),
                solved_fraction=_mean(float(r.solved) for r in rs),
                collisions=sum(r.collisions for r in rs),
                runs=len(rs),
            )
        )
    totals: list[AgentTotals] = []
    by_agent: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "random":
            by_agent[r.agent].append(r)
    for agent, rs in by_agent.items():
        totals.append(
            AgentTotals(
                agent=agent,
                episodes=len(rs),
                collisions=sum(r.collisions for r in rs),
                collision_episodes=sum(1 for r in rs if r.collisions > 0),
                lane_changes_mean=_mean(r.lane_changes for r in rs),
                fallbacks_total=sum(r.fallbacks for r in rs),
                fallbacks_mean=_mean(r.fallbacks for r in rs),
                safety_overrides_total=sum(r.safety_overrides for r in rs),
                speed_mean=_mean(r.avg_speed for r in rs),
                min_ttc=min((r.min_ttc for r in rs), default=float("inf")),
                min_thw=min((r.min_thw for r in rs), default=float("inf")),
            )
        )
    order = {a: i for i, a in enumerate(AGENT_KINDS)}

    def akey(a: str) -> int:
        return order.get(a, len(order))

    paired = paired_rows(recs) if any(r.agent == PAIRED_REFERENCE for r in recs) else []
    return Summary(
        speed=tuple(sorted(speed_rows, key=lambda r: (akey(r.agent), r.n_vehicles))),
        critical=tuple(sorted(crit_rows, key=lambda r: (akey(r.agent), r.scenario))),
        totals=tuple(sorted(totals, key=lambda r: akey(r.agent))),
        paired=tuple(
            sorted(paired, key=lambda r: (akey(r.agent), r.n_vehicles == ALL_DENSITIES, r.n_vehicles))
        ),
    )


def _write_csv(path: Path, rows: Sequence[Any]) -> None:
    if not rows:
        atomic_write_text(path, "")
        return
    names = [f.name for f in fields(rows[0])]
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(names)
    for r in rows:
        w.writerow([_fmt(getattr(r, n)) for n in names])
    atomic_write_text(path, buf.getvalue())


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


@dataclass(frozen=True, slots=True)
class ResultFiles:
    """Paths written by :func:`write_results`."""

    episodes_csv: Path
    speed_csv: Path
    critical_csv: Path
    summary_json: Path
    paired_csv: Path | None = None
    """``paired.csv`` (:class:`PairedRow`), when the options agent was evaluated."""

    def paths(self) -> list[Path]:
        """Every file written."""
        found = [self.summary_json, self.speed_csv, self.critical_csv, self.episodes_csv]
        return found + ([self.paired_csv] if self.paired_csv is not None else [])


def write_results(
    records: Sequence[EpisodeRecord],
    out_dir: Path,
    plan: EvalPlan | Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> tuple[Summary, ResultFiles]:
    """Aggregate ``records`` and write the CSV and JSON files into ``out_dir``; ``plan``: the
    plan, or its JSON form (as read back from an earlier ``summary.json``)."""
    out_dir = Path(out_dir)
    summary = aggregate(records)
    files = ResultFiles(
        episodes_csv=out_dir / "episodes.csv",
        speed_csv=out_dir / "speed_by_n.csv",
        critical_csv=out_dir / "critical.csv",
        summary_json=out_dir / "summary.json",
        paired_csv=out_dir / "paired.csv" if summary.paired else None,
    )
    ordered = sorted(records, key=lambda r: (r.agent, r.model, r.kind, r.n_vehicles, r.scenario))
    _write_csv(files.episodes_csv, ordered)
    _write_csv(files.speed_csv, summary.speed)
    _write_csv(files.critical_csv, summary.critical)
    if files.paired_csv is not None:
        _write_csv(files.paired_csv, summary.paired)
    payload: dict[str, Any] = {"summary": summary.to_json(), "episodes": len(records)}
    if plan is not None:
        payload["plan"] = _json_safe(plan.to_json() if isinstance(plan, EvalPlan) else dict(plan))
    if extra:
        payload["extra"] = _json_safe(dict(extra))
    atomic_write_text(files.summary_json, json.dumps(payload, indent=1, default=str))
    return summary, files


def load_summary(path: Path) -> Summary:
    """The :class:`Summary` stored in a ``summary.json``."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    return Summary.from_json(data["summary"])


def read_unit_records(out_dir: Path) -> tuple[list[EpisodeRecord], list[tuple[Path, str]]]:
    """Every stored unit record under ``out_dir/units``, and the unit files that are not a
    readable episode record, each with the reason."""
    recs: list[EpisodeRecord] = []
    bad: list[tuple[Path, str]] = []
    for p in sorted((Path(out_dir) / "units").rglob("*.json")):
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            if not isinstance(data, Mapping):
                raise TypeError(f"a JSON {type(data).__name__}, not an object")
            recs.append(EpisodeRecord.from_json(data))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            text = str(exc).strip().splitlines()
            bad.append((p, f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__))
    return recs, bad


def load_records(out_dir: Path) -> list[EpisodeRecord]:
    """Every readable stored unit record under ``out_dir/units`` (:func:`read_unit_records`)."""
    return read_unit_records(out_dir)[0]


def read_episodes_csv(path: Path) -> list[EpisodeRecord]:
    """The records of an ``episodes.csv`` written by :func:`write_results` (its floats carry
    6 significant digits), e.g. to re-aggregate committed records without their units."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return [EpisodeRecord.from_json(row) for row in csv.DictReader(handle)]


def with_checkpoints(plan: EvalPlan, checkpoints: Mapping[str, Sequence[str | Path]]) -> EvalPlan:
    """``plan`` with the learned agents' checkpoint lists replaced."""
    merged = dict(plan.checkpoints)
    merged.update({a: tuple(str(p) for p in ps) for a, ps in checkpoints.items()})
    return replace(plan, checkpoints=tuple(sorted(merged.items())))


# ----------------------------------------------------------------------------- SUMO glue


def agent_seed(unit: EvalUnit) -> int:
    """Seed of the random agent of ``unit``: derived from (run index, scenario) alone, so its
    draws do not depend on which worker ran which episodes before, nor on their order."""
    ref = unit.scenario
    return zlib.crc32(f"{unit.model}:{ref.kind}:{ref.name}:{ref.seed}".encode())


def build_agent(unit: EvalUnit) -> Agent:
    """A fresh agent for ``unit`` (a random agent seeded by :func:`agent_seed`)."""
    return make_agent(unit.agent, seed=agent_seed(unit), checkpoint=unit.checkpoint)


def sim_scenario(ref: ScenarioRef) -> Any:
    """The ``sim.scenarios.Scenario`` of ``ref``."""
    from sim import scenarios

    if ref.kind == "critical":
        for sc in scenarios.critical_scenarios():
            if sc.name == ref.name:
                return sc
        known = [sc.name for sc in scenarios.critical_scenarios()]
        raise ValueError(f"unknown critical scenario {ref.name!r}; sim has {known}")
    return scenarios.Scenario(name=ref.name, seed=ref.seed, n_vehicles=ref.n_vehicles)


def env_config(mode: str, plan: EvalPlan) -> Any:
    """The ``sim.HighwayConfig`` of the ``mode`` environment: the plan's episode length and
    overrides (builds no simulator; ``HighwayConfigError`` / ``CollectError`` for bad ones)."""
    from rlselect.collect import apply_overrides
    from sim.config import HighwayConfig

    config = HighwayConfig(mode=mode, episode_duration=plan.episode_seconds)  # type: ignore[arg-type]
    return apply_overrides(config, dict(plan.env_overrides))


def make_env(mode: str, plan: EvalPlan) -> Any:
    """``gymnasium.make("sim/Highway-v0")`` in ``mode`` with the plan's episode length and overrides."""
    import gymnasium

    import sim

    return gymnasium.make(sim.ENV_ID, config=env_config(mode, plan))


@dataclass(frozen=True, slots=True)
class DecisionTrace:
    """What happened at one decision of a replayed episode."""

    time: float
    """Simulated time of the decision [s]."""
    action: int
    chosen_lane: int
    """Lane of the chosen gap (options) or the ego lane after the decision (others); -1 if none."""
    gaps: tuple[tuple[int, float, float, bool], ...]
    """Every proposal at the decision: (lane, rear s [m], front s [m], chosen?)."""


@dataclass(frozen=True, slots=True)
class EpisodeTrace:
    """A replayed episode: the ego's path per SUMO step and the decisions."""

    t: tuple[float, ...]
    """[s]"""
    s: tuple[float, ...]
    """Ego centre position [m]."""
    d: tuple[float, ...]
    """Ego lateral offset from the right road edge [m]."""
    speed: tuple[float, ...]
    """[m/s]"""
    decisions: tuple[DecisionTrace, ...]
    metrics: dict[str, Any]


def run_episode(
    env: Any, agent: Agent, scenario: Any, trace: bool = False
) -> tuple[dict[str, Any], EpisodeTrace | None]:
    """Drive one episode of ``scenario`` with ``agent``; (sim's episode metrics, optional trace)."""
    obs, info = env.reset(options={"scenario": scenario})
    agent.reset()
    ts: list[float] = []
    ss: list[float] = []
    ds: list[float] = []
    vs: list[float] = []
    decisions: list[DecisionTrace] = []
    metrics = info.get("metrics")
    while metrics is None:
        action = agent.act(obs, info)
        mask = np.asarray(obs["action_mask"])
        if mask.any() and not mask[action]:
            raise RuntimeError(f"{type(agent).__name__} returned masked-out action {action}")
        if trace:
            props = info.get("proposals") or ()
            gaps = tuple(
                (int(p.gap.lane), float(p.gap.rear_s), float(p.gap.front_s), i == action)
                for i, p in enumerate(props)
            )
            lane = int(props[action].gap.lane) if action < len(props) else int(info.get("ego_lane", -1))
            decisions.append(DecisionTrace(float(info.get("time", 0.0)), int(action), lane, gaps))
        obs, _reward, terminated, truncated, info = env.step(action)
        if trace and "trace" in info:
            tr = info["trace"]
            ts += [float(x) for x in tr["t"]]
            ss += [float(x) for x in tr["s"]]
            ds += [float(x) for x in tr["d"]]
            vs += [float(x) for x in tr["speed"]]
        metrics = info.get("metrics")
        if metrics is None and (terminated or truncated):
            raise RuntimeError("episode ended without metrics in info")
    out = None
    if trace:
        out = EpisodeTrace(tuple(ts), tuple(ss), tuple(ds), tuple(vs), tuple(decisions), dict(metrics))
    return dict(metrics), out


def traffic_speed(scenario: Any) -> float:
    """Speed of the slow traffic a critical scenario starts in [m/s]: its vehicles' top desired speed."""
    vehicles = getattr(scenario, "vehicles", None) or ()
    return max((float(v.desired_speed) for v in vehicles), default=0.0)


def record_from_metrics(
    unit: EvalUnit, scenario: Any, metrics: Mapping[str, Any], wall_s: float
) -> EpisodeRecord:
    """An :class:`EpisodeRecord` from sim's ``info["metrics"]``."""
    collisions = int(metrics["collisions"])
    avg_speed = float(metrics["average_speed"])
    solved = (
        unit.scenario.kind == "critical"
        and bool(metrics["goal_reached"])
        and collisions == 0
        and avg_speed >= traffic_speed(scenario) + SOLVED_MARGIN
    )
    return EpisodeRecord(
        agent=unit.agent,
        model=unit.model,
        scenario=unit.scenario.name,
        kind=unit.scenario.kind,
        n_vehicles=int(getattr(scenario, "vehicle_count", unit.scenario.n_vehicles)),
        seed=int(getattr(scenario, "seed", unit.scenario.seed)),
        avg_speed=avg_speed,
        distance=float(metrics["distance"]),
        duration=float(metrics["duration"]),
        lane_changes=int(metrics["lane_changes"]),
        collisions=collisions,
        min_ttc=float(metrics["min_ttc"]),
        min_thw=float(metrics["min_thw"]),
        fallbacks=int(metrics["planner_fallbacks"]),
        total_reward=float(metrics["total_reward"]),
        decisions=int(metrics["decisions"]),
        solved=solved,
        wall_s=wall_s,
        safety_overrides=int(metrics.get("safety_overrides", 0)),
    )


def run_unit_in_sim(
    unit: EvalUnit, plan: EvalPlan, cache: dict[str, Any], build: Callable[[EvalUnit], Agent] = build_agent
) -> EpisodeRecord:
    """Run ``unit`` in SUMO; ``cache`` keeps one environment per mode and the loaded agents.

    ``build`` makes the unit's agent (default :func:`build_agent`); another one evaluates a
    variant of an agent with this module's machinery, e.g.
    ``run_evaluation(plan, out, runner=functools.partial(run_unit_in_sim, build=my_build))``
    (a module-level ``my_build``, so that worker processes can unpickle it)."""
    mode = AGENT_KINDS[unit.agent].env_mode
    env_key = f"env:{mode}"
    if env_key not in cache:
        for key in [k for k in cache if k.startswith("env:")]:  # one SUMO per process
            cache.pop(key).close()
        cache[env_key] = make_env(mode, plan)
    # Learned agents are cached (their checkpoint is loaded once per process); every other
    # agent is built for its unit, so an episode never depends on the episodes run before it.
    agent_key = f"agent:{unit.agent}:{unit.model}:{unit.checkpoint}"
    if unit.checkpoint is None:
        agent = build(unit)
    else:
        if agent_key not in cache:
            cache[agent_key] = build(unit)
        agent = cache[agent_key]
    scenario = sim_scenario(unit.scenario)
    t0 = time.perf_counter()
    metrics, _ = run_episode(cache[env_key], agent, scenario)
    return record_from_metrics(unit, scenario, metrics, time.perf_counter() - t0)


def replay(
    agent: str,
    scenario: str | ScenarioRef,
    plan: EvalPlan | None = None,
    model: int = 0,
    checkpoint: str | None = None,
) -> EpisodeTrace:
    """Re-run one evaluation episode in this process and return its :class:`EpisodeTrace`.

    ``scenario`` is a :class:`ScenarioRef` or the name of a critical scenario. The same
    (agent, model, scenario) gives the same episode as in the evaluation.
    """
    plan = plan if plan is not None else EvalPlan()
    ref = scenario if isinstance(scenario, ScenarioRef) else ScenarioRef(scenario, "critical", -1, -1)
    unit = EvalUnit(agent, model, ref, checkpoint)
    env = make_env(AGENT_KINDS[agent].env_mode, plan)
    try:
        _, tr = run_episode(env, build_agent(unit), sim_scenario(ref), trace=True)
    finally:
        env.close()
    assert tr is not None
    return tr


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
    parser.add_argument("--agents", nargs="+", default=list(d.agents), choices=list(AGENT_KINDS))
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        type=_parse_checkpoint,
        metavar="AGENT=PATH",
        help="a trained model of a learned agent (repeat once per model seed)",
    )
    parser.add_argument("--n-values", type=int, nargs="+", default=list(d.n_values))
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
    parser.add_argument("--episode-seconds", type=float, default=d.episode_seconds)
    parser.add_argument("--workers", type=int, default=2, help="worker processes (0: in process)")
    parser.add_argument("--env", action="append", default=[], type=_parse_env, metavar="KEY=VALUE",
                        help="sim.HighwayConfig override, JSON value, dotted keys (repeatable)")  # fmt: skip
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``evaluate`` from parsed arguments: units, results, figures, report; prints JSON.

    Every input is checked before a simulator starts (:func:`check_plan`, the checkpoints,
    :func:`check_resume` in ``run_evaluation``): a bad one is one ``evaluate: error:`` line
    and exit code 2, nothing is written."""
    if args.workers < 0:
        print(f"evaluate: error: --workers: must be >= 0 (0: in this process), got {args.workers}")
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
        checkpoints=tuple(sorted((a, tuple(p)) for a, p in ckpts.items())),
        episode_seconds=args.episode_seconds,
        env_overrides=tuple(sorted(dict(args.env).items())),
    )
    try:
        check_plan(plan)
        check_checkpoints(plan)
    except PlanError as exc:
        print(f"evaluate: error: {exc}")
        return 2
    out = Path(args.out)
    try:
        report = run_evaluation(plan, out, workers=args.workers, progress=not args.no_progress)
    except EvalResumeError as exc:
        print(f"evaluate: error: {exc}")
        return 2
    summary, files = write_results(report.records, out, plan)
    written = [str(p) for p in files.paths()]
    if not args.no_plots:
        from rlselect.report import write_figures_and_report

        written += [str(p) for p in write_figures_and_report(summary, out)]
    counts = {"episodes": len(report.records), "ran": report.ran, "failed": len(report.failed)}
    print(json.dumps({**counts, "wall_s": round(report.wall_s, 1), "files": written}))
    for key, err in report.failed:
        print(f"evaluate: failed {key}: {err.strip().splitlines()[-1] if err.strip() else err}")
    return 1 if report.failed else 0
