"""Checks before an evaluation runs: the plan, its checkpoints, and a resume's stored units.

:func:`check_plan` and :func:`check_checkpoints` raise :class:`PlanError` before any
simulator starts; :func:`check_resume` raises :class:`EvalResumeError` when an output
directory holds units evaluated with other settings (:func:`unit_settings`) than the plan's.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections import defaultdict
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, NoReturn

from rlselect.agent_kinds import AGENT_KINDS, ALL_AGENT_KINDS
from rlselect.atomic_files import sha256_file
from rlselect.eval_episode import env_config, sim_scenario
from rlselect.eval_plan import EvalPlan, EvalUnit
from rlselect.eval_records import EpisodeRecord, UnitStore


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
    repeated), ``tactical_train`` / ``tactical_held_out`` / ``tactical_seed`` (integers >= 0),
    ``tactical_control_fraction`` (in [0, 1]), ``random_runs`` (>= 1 with the random agent),
    ``episode_seconds`` (finite, > 0),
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
    unknown = [a for a in agents if a not in ALL_AGENT_KINDS]
    if unknown or not agents:
        what = f"unknown agents {unknown}" if unknown else "no agent"
        fail("agents", f"{what}; known: {list(ALL_AGENT_KINDS)}")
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
    for name in ("tactical_train", "tactical_held_out", "tactical_seed"):
        value = getattr(plan, name)
        if not is_int(value) or value < 0:
            fail(name, f"must be an integer >= 0, got {value!r}")
    fraction = plan.tactical_control_fraction
    if not is_finite_number(fraction) or not 0.0 <= fraction <= 1.0:
        fail("tactical_control_fraction", f"must be a number in [0, 1], got {fraction!r}")
    least_runs = 1 if any(ALL_AGENT_KINDS[a].stochastic for a in agents) else 0
    if not is_int(plan.random_runs) or plan.random_runs < least_runs:
        fail("random_runs", f"must be an integer >= {least_runs}, got {plan.random_runs!r}")
    seconds = plan.episode_seconds
    if not is_finite_number(seconds) or seconds <= 0:
        fail("episode_seconds", f"must be a finite number > 0, got {seconds!r}")
    refs = plan.scenarios()
    if not refs:
        fail("n_values", f"nothing to evaluate: no density, no {label('critical')} and no tactical scenario")
    run_agents = set(agents) | ({"greedy", "stay"} if any(r.is_control for r in refs) else set())
    for mode in sorted({ALL_AGENT_KINDS[a].env_mode for a in run_agents}):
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
                where = {"random": "n_values", "critical": "critical"}.get(ref.kind, "tactical_seed")
                fail(where, str(exc))
    if checkpoints:
        for agent, _paths in plan.checkpoints:
            if agent not in AGENT_KINDS or not AGENT_KINDS[agent].learned:
                learned = [a for a, k in AGENT_KINDS.items() if k.learned]
                fail("checkpoints", f"{agent!r} is not a learned agent; learned: {learned}")
            if agent not in agents:
                fail("checkpoints", f"given for agent {agent!r}, which {label('agents')} {agents} leaves out")
        for agent in agents:
            if ALL_AGENT_KINDS[agent].learned and not plan.checkpoints_of(agent):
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
    or tactical scenario brings its own, a tactical scene's name encodes it whole) and the
    checkpoint's :func:`checkpoint_identity` (learned agents; ``identities`` caches them by
    path). Stored with the unit, compared by :func:`check_resume`."""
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


def plan_settings(plan: EvalPlan, units: Sequence[EvalUnit]) -> dict[str, dict[str, Any]]:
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


def resume_conflicts(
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
                mode = ALL_AGENT_KINDS[unit.agent].env_mode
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
    message = resume_conflicts(Path(out_dir), plan, units, entries, plan_settings(plan, units))
    if message is None:
        message = _stale_after_training(Path(out_dir), units, entries, trained_further)
    if message is not None:
        raise EvalResumeError(message)
