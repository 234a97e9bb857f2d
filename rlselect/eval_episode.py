"""One evaluation episode in SUMO: the unit's agent, environment and scenario, and its record.

:func:`run_unit_in_sim` is the default unit runner of :func:`rlselect.evaluate.run_evaluation`;
:func:`replay` re-runs one episode in this process with a per-step trace.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from rlselect.agent_kinds import ALL_AGENT_KINDS
from rlselect.agents import Agent, make_agent
from rlselect.eval_plan import SOLVED_MARGIN, EvalPlan, EvalUnit, ScenarioRef
from rlselect.eval_records import EpisodeRecord


def agent_seed(unit: EvalUnit) -> int:
    """Seed of the random agent of ``unit``: derived from (run index, scenario) alone, so its
    draws do not depend on which worker ran which episodes before, nor on their order."""
    ref = unit.scenario
    return zlib.crc32(f"{unit.model}:{ref.kind}:{ref.name}:{ref.seed}".encode())


def build_agent(unit: EvalUnit) -> Agent:
    """A fresh agent for ``unit`` (a random agent seeded by :func:`agent_seed`)."""
    return make_agent(unit.agent, seed=agent_seed(unit), checkpoint=unit.checkpoint)


FINAL_S_KEY = "final_s"
"""Key of the final positions (the environment's terminal ``info["final_s"]``: vehicle id ->
centre s [m], the ego under ``sim.traffic.EGO_ID``) in :func:`run_episode`'s metrics."""


def sim_scenario(ref: ScenarioRef) -> Any:
    """The ``sim.scenarios.Scenario`` of ``ref`` (a tactical one: ``sim.tactical.generate`` of
    the pattern and parameters its name encodes).

    Raises:
        ValueError: an unknown critical scenario or a name that is no tactical scene's.
    """
    from sim import scenarios

    if ref.kind == "tactical":
        from sim.tactical import generate, parse_name

        parsed = parse_name(ref.name)  # TacticalParamsError (a ValueError) for a malformed tac__ name
        if parsed is None:
            raise ValueError(f"tactical scenario {ref.name!r} is not a tactical scene name (tac__...)")
        return generate(*parsed)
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
    """Drive one episode of ``scenario`` with ``agent``; (sim's episode metrics with the final
    positions under :data:`FINAL_S_KEY`, optional trace)."""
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
    return {**metrics, FINAL_S_KEY: dict(info.get(FINAL_S_KEY) or {})}, out


def traffic_speed(scenario: Any) -> float:
    """Speed of the slow traffic a critical scenario starts in [m/s]: its vehicles' top desired speed."""
    vehicles = getattr(scenario, "vehicles", None) or ()
    return max((float(v.desired_speed) for v in vehicles), default=0.0)


def final_ds_text(ref: ScenarioRef, final_s: Mapping[str, float]) -> str:
    """:attr:`EpisodeRecord.final_ds` of a tactical pattern scene: JSON ``{id: ego s - vehicle s}``
    [m] over the scene's ``criterion.ahead_of`` (sorted keys, mm resolution); "" for any other
    scene, or when ``final_s`` lacks the ego or a judged vehicle (then judging the record fails
    with a typed error, ``rlselect.eval_tactical``)."""
    if ref.kind != "tactical" or not final_s:
        return ""
    from sim.tactical import parse_name
    from sim.tactical_split import scene
    from sim.traffic import EGO_ID

    parsed = parse_name(ref.name)
    if parsed is None:
        return ""
    ids = scene(*parsed).criterion.ahead_of
    if not ids or EGO_ID not in final_s or any(v not in final_s for v in ids):
        return ""
    ego_s = float(final_s[EGO_ID])
    return json.dumps({v: round(ego_s - float(final_s[v]), 3) for v in ids}, sort_keys=True)


def record_from_metrics(
    unit: EvalUnit, scenario: Any, metrics: Mapping[str, Any], wall_s: float
) -> EpisodeRecord:
    """An :class:`EpisodeRecord` from sim's ``info["metrics"]`` (and, for a tactical pattern
    scene, the final positions under :data:`FINAL_S_KEY`)."""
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
        gap_switches=int(metrics.get("gap_switches", 0)),
        final_ds=final_ds_text(unit.scenario, metrics.get(FINAL_S_KEY) or {}),
    )


def run_unit_in_sim(
    unit: EvalUnit, plan: EvalPlan, cache: dict[str, Any], build: Callable[[EvalUnit], Agent] = build_agent
) -> EpisodeRecord:
    """Run ``unit`` in SUMO; ``cache`` keeps one environment per mode and the loaded agents.

    ``build`` makes the unit's agent (default :func:`build_agent`); another one evaluates a
    variant of an agent with this module's machinery, e.g.
    ``run_evaluation(plan, out, runner=functools.partial(run_unit_in_sim, build=my_build))``
    (``my_build`` a module-level function of a module the Ray workers can import)."""
    mode = ALL_AGENT_KINDS[unit.agent].env_mode
    env_key = f"env:{mode}"
    if env_key not in cache:
        for key in [k for k in cache if k.startswith("env:")]:  # one SUMO per process
            cache.pop(key).close()
        cache[env_key] = make_env(mode, plan)
    # Learned agents are cached (their checkpoint is loaded once per batch); every other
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


def named_ref(name: str) -> ScenarioRef:
    """The :class:`ScenarioRef` of a critical scenario's or a tactical scene's name."""
    if name.startswith("tac__"):
        from sim.tactical import generate, parse_name

        parsed = parse_name(name)
        assert parsed is not None
        sc = generate(*parsed)
        return ScenarioRef(sc.name, "tactical", sc.vehicle_count, sc.seed)
    return ScenarioRef(name, "critical", -1, -1)


def replay(
    agent: str,
    scenario: str | ScenarioRef,
    plan: EvalPlan | None = None,
    model: int = 0,
    checkpoint: str | None = None,
) -> EpisodeTrace:
    """Re-run one evaluation episode in this process and return its :class:`EpisodeTrace`.

    ``scenario`` is a :class:`ScenarioRef`, the name of a critical scenario or a tactical
    scene's name (``tac__...``). The same (agent, model, scenario) gives the same episode as in
    the evaluation.
    """
    plan = plan if plan is not None else EvalPlan()
    ref = scenario if isinstance(scenario, ScenarioRef) else named_ref(scenario)
    unit = EvalUnit(agent, model, ref, checkpoint)
    env = make_env(ALL_AGENT_KINDS[agent].env_mode, plan)
    try:
        _, tr = run_episode(env, build_agent(unit), sim_scenario(ref), trace=True)
    finally:
        env.close()
    assert tr is not None
    return tr
