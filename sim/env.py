"""The gymnasium environment: SUMO highway + gap planner + options (semi-MDP).

``gymnasium.make("sim/Highway-v0", config=HighwayConfig(...))``. See ``docs/environment.md``
and ``docs/architecture.md`` for the observation contract.

One SUMO step (``step_length``, 0.2 s) = perceive, replan, actuate. Decisions fall on the
1-s grid (``decision_interval``):

* **options** (``mode="options"``): the action indexes the proposal list (reachable gaps in
  ``PlanResult`` order, ``action_mask``). The chosen gap is followed, replanned every step
  toward the same :class:`GapId` (``Planner.plan_gap``). Every second it is checked: the
  option ends when the gap is *reached* (ego centre in the gap's lane within
  ``reach_lateral_tolerance`` of its centre line and the ego's body between the follower's
  front and the leader's rear), when it is *no longer available* (its identity vanished or it
  became unreachable), or after ``max_option_duration``. Between checks a step whose replan
  fails keeps following the last valid trajectory (time-shifted). ``step`` runs the whole
  option and returns ``sum_i gamma^i r_i`` over its k 1-s intervals with ``info["duration"]
  = k``, so the learner discounts the next state with gamma^k.
* **high_level** (``mode="high_level"``): ``Discrete(3)``: 0 keep, 1 left, 2 right, one
  interval per step, lane changes of exactly 3 s. Keep follows the ego's current gap (its
  lane's gap containing the ego's centre; the planner's fallback when that is unreachable,
  so keep is always possible); left/right follow the cheapest reachable gap of the lane left /
  right of the ego centre's lane and are masked when there is none. During an unfinished lane
  change (the centre not yet within ``reach_lateral_tolerance`` of a lane centre line) the
  action that started it targets the same lane again, so repeating it continues the change
  rather than aiming one lane further once the centre has crossed the boundary.
* **sumo** (``mode="sumo"``): the ego is driven by SUMO (IDM baseline); ``Discrete(1)``, one
  interval per step.

At most ``max_gaps`` proposals are offered (the first ones in ``PlanResult`` order); a decision
with more reachable gaps is counted in ``metrics.truncated_proposals``. Only a planner
rejection of overlapping bodies is repaired (:func:`sim.sensor.separate`, then planned once
more); any other raises :class:`sim.errors.PlanningError` naming the scenario and seed.

When no gap at all is reachable at a decision, the environment drives the planner's fallback
(stay in lane, brake) in further 1-s intervals, counted in the same step's return and
duration, until a proposal exists again or the episode ends.

Reward of a 1-s interval (paper, "Reward function", speed error normalised by v_des):
``1 - |v - v_des| / v_des + p_ac`` if ``v < v_des`` else ``1 + p_ac``, v = mean ego speed over
the interval's steps, ``p_ac = change_penalty`` (-0.01) in the first interval of a choice
that differs from the previous one (gap identity for options, action for high-level; none
for the first choice of an episode).

The stateless parts live in their own modules (re-exported here): the rules of choice
(:mod:`sim.option_rules`: action indices, interval reward, keep / left / right targets, gap
reached), the observation (:mod:`sim.observation`) and the snapshot record
(:mod:`sim.env_snapshot`). This module keeps :class:`HighwayEnv` whole (about 550 lines): its
decide / run-option / fallback loop shares one episode state, and cutting the class apart
would spread that state over several objects.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, SupportsFloat, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gapplanner import (
    EgoState,
    GapId,
    GapPlan,
    ObjectState,
    Planner,
    PlannerInputError,
    PlanResult,
    Trajectory,
)
from sim.config import HighwayConfig
from sim.env_snapshot import SENSOR_FIELDS, SNAPSHOT_FIELDS, copied_fields, restore_fields
from sim.env_snapshot import EnvSnapshot as EnvSnapshot
from sim.errors import HighwayConfigError, InvalidActionError, PlanningError, SnapshotError
from sim.metrics import MetricsRecorder
from sim.observation import Obs as Obs
from sim.observation import encode_observation, gap_feature_count, observation_space
from sim.option_rules import KEEP as KEEP
from sim.option_rules import LEFT as LEFT
from sim.option_rules import RIGHT as RIGHT
from sim.option_rules import best_in_lane, current_gap, gap_reached
from sim.option_rules import interval_reward as interval_reward
from sim.scenarios import Scenario
from sim.sensor import Sensor, separate
from sim.world import HighwayWorld

_T = TypeVar("_T")


def is_overlap_error(exc: PlannerInputError) -> bool:
    """Whether the planner rejected its input because two bodies overlap (objects or the ego),
    the one rejection :func:`sim.sensor.separate` repairs (noise-sized track overlaps)."""
    return exc.field.startswith("objects") and "overlaps" in exc.message


@dataclass(slots=True)
class _Option:
    """Bookkeeping of the running choice (mutable, private)."""

    gap: GapId | None
    trajectory: Trajectory
    age: float = 0.0
    lost: bool = False


class HighwayEnv(gym.Env[dict[str, Any], np.int64]):
    """SUMO highway with the gap planner in the loop (see the module docs).

    Args:
        config: a :class:`HighwayConfig` or a mapping of its fields.
        scenario: a fixed scenario for every reset (``reset(options={"scenario": ...})``
            overrides it); ``None`` draws random traffic with ``traffic.n_vehicles_min`` ..
            ``n_vehicles_max`` vehicles from the reset seed.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium convention

    def __init__(
        self, config: HighwayConfig | Mapping[str, Any] | None = None, scenario: Scenario | None = None
    ) -> None:
        if config is None:
            config = HighwayConfig()
        elif isinstance(config, Mapping):
            config = HighwayConfig.from_dict(config)
        elif not isinstance(config, HighwayConfig):
            raise HighwayConfigError(
                "config", f"must be a HighwayConfig or a mapping, got {type(config).__name__}"
            )
        self.config: HighwayConfig = config
        self.fixed_scenario = scenario
        c = config
        self.world = HighwayWorld(c)
        self.road = self.world.road
        self.planner = Planner(c.planner_config(), self.road)
        self.sensor = Sensor(c.sensor, c.step_length, self.road)
        self.metrics = MetricsRecorder(self.road)
        n_actions = {"options": c.max_gaps, "high_level": 3, "sumo": 1}[c.mode]
        self.action_space = spaces.Discrete(n_actions)
        self.gap_dim = gap_feature_count(c)
        """Features per gap row of the observation (5: the paper's; 6 with the speed feature)."""
        self.observation_space = observation_space(c, n_actions)
        self._steps_per_interval = c.steps_per_decision
        self._objects: tuple[ObjectState, ...] = ()
        self._result: PlanResult | None = None
        self._check_result: PlanResult | None = None
        self._proposals: tuple[GapPlan, ...] = ()
        self._targets: tuple[GapPlan | None, ...] = ()
        self._mask = np.zeros(n_actions, dtype=np.int8)
        self._previous_gap: GapId | None = None
        self._previous_action: int | None = None
        self._lane_change: tuple[int, int] | None = None
        self._episode_limit = c.episode_duration
        self._goal_s: float | None = None
        self._done = True
        self._closed = False
        self._trace: dict[str, list[float]] = {"t": [], "s": [], "d": [], "speed": []}
        self.scenario: Scenario | None = None

    # ------------------------------------------------------------------ gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        """Start an episode; ``options={"scenario": Scenario}`` picks the scenario.

        The same seed (and scenario) gives the same episode.
        """
        super().reset(seed=seed)
        c = self.config
        scenario = (options or {}).get("scenario", self.fixed_scenario)
        if scenario is None:
            sc_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
            n = int(
                np.random.default_rng(sc_seed).integers(
                    c.traffic.n_vehicles_min, c.traffic.n_vehicles_max + 1
                )
            )
            scenario = Scenario(name=f"random_n{n}_s{sc_seed}", seed=sc_seed, n_vehicles=n)
        elif not isinstance(scenario, Scenario):
            raise HighwayConfigError("options.scenario", f"must be a Scenario, got {type(scenario).__name__}")
        self.scenario = scenario
        self.world.reset(scenario, ego_mode="sumo" if c.mode == "sumo" else "planner")
        self._closed = False
        self._episode_limit = scenario.episode_duration or c.episode_duration
        self._goal_s = (
            self.world.ego.s + scenario.goal_distance if scenario.goal_distance is not None else None
        )
        self._objects = self.sensor.reset(scenario.seed, self.world.ego, self.world.objects, 0.0)
        self.metrics.reset(scenario.name, scenario.seed, c.mode, self.world.ego)
        self._previous_gap, self._previous_action = None, None
        self._lane_change = None
        self._check_result = None
        self._done = False
        reward, k, end = 0.0, 0, ""
        self._trace = {"t": [], "s": [], "d": [], "speed": []}
        self._decide_prepare()
        if c.mode != "sumo" and not self._mask.any():
            # Nothing reachable at the start: drive the fallback until something is.
            reward, k, end = self._run_fallback(0.0, 0)
        obs = self._observation()
        info = self._info(duration=k, reward=reward, option_end=end or "start")
        return obs, info

    def step(self, action: np.int64 | int) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Run one option (options mode) or one interval (high-level, SUMO modes)."""
        if self._done:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        c = self.config
        a = int(action)
        if not 0 <= a < self._mask.shape[0] or not self._mask[a]:
            if c.invalid_action == "raise":
                raise InvalidActionError(a, int(self._mask.sum()))
            self.metrics.invalid_actions += 1
            a = self._substitute_action()
        self.metrics.decisions += 1
        self._trace = {"t": [], "s": [], "d": [], "speed": []}
        if c.mode == "sumo":
            reward, k, end, chosen, traj = self._run_sumo_interval()
        elif c.mode == "high_level":
            reward, k, end, chosen, traj = self._run_high_level(a)
        else:
            reward, k, end, chosen, traj = self._run_option(a)
        if self.metrics.end_reason != "collision":
            self._decide_prepare()
            if not self._done and not self._mask.any():
                reward, k, end2 = self._run_fallback(reward, k)
                end = end2 or end
        else:
            self._proposals, self._mask = (), np.zeros_like(self._mask)
        obs = self._observation()
        terminated = self.metrics.end_reason == "collision"
        truncated = self._done and not terminated
        info = self._info(duration=k, reward=reward, option_end=end, chosen=chosen, trajectory=traj)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Close SUMO (the environment may be reset again afterwards)."""
        self.world.close()
        self._closed = True
        self._done = True

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        with contextlib.suppress(Exception):
            self.world.cleanup()

    # ------------------------------------------------------------------ branching

    @property
    def can_snapshot(self) -> bool:
        """Whether :meth:`snapshot` is possible now (an episode is running)."""
        return not self._done

    def snapshot(self) -> EnvSnapshot:
        """Save the current decision state, so that :meth:`restore` can go back to it and
        another action be tried (counterfactual branches for training data).

        An environment keeps one snapshot: taking a new one makes the previous one stale.

        Raises:
            SnapshotError: the episode is finished (:attr:`can_snapshot`).
        """
        if self._done:
            raise SnapshotError("snapshot() on a finished episode: call reset() first")
        world = self.world.save_state()
        return EnvSnapshot(
            world=world,
            env_fields=copied_fields(self, SNAPSHOT_FIELDS),
            sensor_fields=copied_fields(self.sensor, SENSOR_FIELDS),
            metrics_fields=copied_fields(self.metrics, tuple(k for k in vars(self.metrics) if k != "_road")),
        )

    def restore(self, snapshot: EnvSnapshot) -> Obs:
        """Go back to ``snapshot`` (this episode's latest) and return its observation.

        The surrounding traffic continues as a new random sample from the saved lanes,
        positions and speeds, the same sample at every restore of one snapshot
        (:meth:`sim.world.HighwayWorld.load_state`).

        Raises:
            SnapshotError: the snapshot is stale (a later snapshot or a reset came after it).
        """
        self.world.load_state(snapshot.world)
        for target, fields in (
            (self, snapshot.env_fields),
            (self.sensor, snapshot.sensor_fields),
            (self.metrics, snapshot.metrics_fields),
        ):
            restore_fields(target, fields)
        self._closed = False
        self._trace = {"t": [], "s": [], "d": [], "speed": []}
        return self._observation()

    # ------------------------------------------------------------------ decisions

    def _perceive(self) -> None:
        self._objects = self.sensor.perceive(self.world.ego, self.world.objects, self.world.time)

    def _plan(self, previous_gap: GapId | None) -> PlanResult:
        return self._call_planner(self.planner.plan, previous_gap)

    def _plan_gap(self, gap: GapId) -> GapPlan | None:
        return self._call_planner(self.planner.plan_gap, gap)

    def _call_planner(self, fn: Callable[[EgoState, tuple[ObjectState, ...], Any], _T], arg: Any) -> _T:
        """``fn(ego, objects, arg)``; an overlap of bodies (noise-sized, from the tracker) is
        repaired by :func:`separate` and planned once more, any other rejection raises
        :class:`PlanningError` naming the scenario and seed.

        Raises:
            PlanningError: the planner rejected the input (not an overlap, or still after
                separating).
        """
        ego = self.world.ego
        try:
            return fn(ego, self._objects, arg)
        except PlannerInputError as exc:
            if not is_overlap_error(exc):
                raise self._planning_error(exc, "") from exc
        self._objects = separate(ego, self._objects, self.road)
        try:
            return fn(ego, self._objects, arg)
        except PlannerInputError as exc:
            raise self._planning_error(exc, " (after separating overlapping bodies)") from exc

    def _planning_error(self, exc: PlannerInputError, note: str) -> PlanningError:
        sc = self.scenario
        name, seed = (sc.name, sc.seed) if sc is not None else ("-", -1)
        return PlanningError(name, seed, self.world.time, exc.field, exc.message + note)

    def _decide_prepare(self) -> None:
        """Full planning cycle at a decision point: proposals, targets and the mask.

        Reuses the full plan of the option's last check when it was made for this very state.
        """
        c = self.config
        if c.mode == "sumo":
            self._result = None
            self._proposals = ()
            self._mask = np.ones(1, dtype=np.int8)
            return
        fresh, self._check_result = self._check_result, None
        result = fresh if fresh is not None else self._plan(self._previous_gap)
        self._result = result
        # The observation holds max_gaps proposals; further ones are dropped (PlanResult order
        # kept) and the decision is counted.
        if len(result.reachable) > c.max_gaps:
            self.metrics.truncated_proposals += 1
        self._proposals = result.reachable[: c.max_gaps]
        if c.mode == "options":
            mask = np.zeros(c.max_gaps, dtype=np.int8)
            mask[: len(self._proposals)] = 1
        else:
            left_lane, right_lane = self._high_level_lanes(result.ego_lane)
            current = current_gap(result, self.world.ego)
            left = best_in_lane(result, left_lane)
            right = best_in_lane(result, right_lane)
            self._targets = (current, left, right)
            mask = np.array([1, left is not None, right is not None], dtype=np.int8)
        self._mask = mask

    def _high_level_lanes(self, lane: int) -> tuple[int, int]:
        """Target lanes of *left* and *right* for the ego's centre in ``lane``.

        Normally ``lane + 1`` and ``lane - 1``. While a lane change is unfinished (the ego's
        centre is not yet within ``reach_lateral_tolerance`` of a lane centre line), the action
        that started it targets the same lane again, so that repeating it continues the change
        instead of aiming one lane further once the centre has crossed the boundary.
        """
        change = self._lane_change
        if change is not None:
            ego = self.world.ego
            own = self.road.lane_of(ego.d)
            if own >= 0 and abs(ego.d - self.road.lane_center(own)) <= self.config.reach_lateral_tolerance:
                change = self._lane_change = None
        left, right = lane + 1, lane - 1
        if change is not None:
            target, action = change
            if action == LEFT:
                left = target
            else:
                right = target
        return left, right

    def _substitute_action(self) -> int:
        if self.config.mode != "options":
            return KEEP
        cur = current_gap(self._result, self.world.ego) if self._result is not None else None
        for i, g in enumerate(self._proposals):
            if cur is not None and g.gap.id == cur.gap.id:
                return i
        return 0

    # ------------------------------------------------------------------ running

    def _drive_step(self, opt: _Option | None) -> bool:
        """One SUMO step on ``opt``'s trajectory (``None``: SUMO drives); True when done."""
        w = self.world
        fallback = False
        if opt is not None:
            w.drive(opt.trajectory, opt.age)
            fallback = opt.trajectory.is_fallback
        outcome = w.step()
        if opt is not None:
            opt.age += self.config.step_length
        tr = self._trace
        tr["t"].append(w.time)
        tr["s"].append(w.ego.s)
        tr["d"].append(w.ego.d)
        tr["speed"].append(w.ego.speed)
        self.metrics.step(w.time, w.ego, w.objects, fallback)
        if outcome.collision:
            self.metrics.collisions += 1
            return self._finish("collision")
        if self._goal_s is not None and w.ego.s >= self._goal_s:
            self.metrics.goal_reached = True
            return self._finish("goal")
        if w.ego.s >= self.config.road_length - self.config.road_end_margin:
            return self._finish("road_end")
        if w.time >= self._episode_limit - 1e-9:
            return self._finish("time_limit")
        self._perceive()
        return False

    def _finish(self, reason: str) -> bool:
        self.metrics.end_reason = reason
        self._done = True
        return True

    def _replan(self, opt: _Option) -> GapPlan | None:
        """Replan ``opt``'s gap; adopt the trajectory when reachable.

        When the gap cannot be replanned (it vanished, e.g. split by a vehicle cutting in, or
        became unreachable) the last trajectory is kept only while the planner's collision check
        finds it clear (:meth:`gapplanner.Planner.conflicts`); otherwise the ego takes its own
        gap's plan, or the planner's fallback when that is unreachable too, until the option's
        next 1-s check (counted in ``metrics.safety_overrides``).
        """
        assert opt.gap is not None
        plan = self._plan_gap(opt.gap)
        if plan is not None and plan.reachable and plan.trajectory is not None:
            opt.trajectory, opt.age, opt.lost = plan.trajectory, 0.0, False
            return plan
        opt.lost = True
        age = min(opt.age, float(opt.trajectory.t[-1]))
        if self._call_planner(lambda e, o, tr: self.planner.conflicts(e, o, tr, age), opt.trajectory):
            result = self._plan(self._previous_gap)
            own = current_gap(result, self.world.ego)
            safe = own.trajectory if own is not None and own.reachable else None
            opt.trajectory, opt.age = (safe if safe is not None else result.fallback), 0.0
            self.metrics.safety_overrides += 1
        return plan

    def _interval(self, opt: _Option | None, first_fresh: bool) -> tuple[float, bool]:
        """Run one decision interval; returns (mean speed, done). ``first_fresh``: the
        option's trajectory was just planned for the current state."""
        speeds: list[float] = []
        for k in range(self._steps_per_interval):
            if opt is not None and not (k == 0 and first_fresh):
                if opt.gap is not None:
                    self._replan(opt)
                else:
                    opt.trajectory, opt.age = self._plan(self._previous_gap).fallback, 0.0
            done = self._drive_step(opt)
            speeds.append(self.world.ego.speed)
            if done:
                return float(np.mean(speeds)), True
        return float(np.mean(speeds)), False

    def _run_option(self, action: int) -> tuple[float, int, str, GapId | None, Trajectory | None]:
        c = self.config
        chosen = self._proposals[action]
        gap = chosen.gap.id
        assert chosen.trajectory is not None
        opt = _Option(gap=gap, trajectory=chosen.trajectory)
        # A gap switch (the chosen proposal's association flag 1) is what the change penalty pays.
        switched = self._previous_gap is not None and gap != self._previous_gap
        penalty = c.change_penalty if switched else 0.0
        self.metrics.gap_switches += switched
        self._previous_gap = gap
        total, k, end = 0.0, 0, ""
        fresh = True
        while True:
            v, done = self._interval(opt, fresh)
            r = interval_reward(v, c.desired_speed, penalty if k == 0 else 0.0)
            self.metrics.total_reward += r
            total += c.gamma**k * r
            k += 1
            if done:
                end = "episode_end"
                break
            # The 1-s check: a full plan (it doubles as the next decision's plan when the option
            # ends here, which most options do; previous_gap = this gap, as that decision needs).
            check = self._plan(gap)
            self._check_result = check
            plan = check.plan_for(gap)
            if plan is None:
                end = "unavailable"
                break
            if gap_reached(self.road, self.world.ego, plan.gap, c.reach_lateral_tolerance):
                end = "reached"
                break
            if not plan.reachable or plan.trajectory is None:
                end = "unavailable"
                break
            if k * c.decision_interval >= c.max_option_duration - 1e-9:
                end = "timeout"
                break
            opt.trajectory, opt.age, opt.lost = plan.trajectory, 0.0, False
            self._check_result = None
            fresh = True
        return total, k, end, gap, chosen.trajectory

    def _run_high_level(self, action: int) -> tuple[float, int, str, GapId | None, Trajectory | None]:
        c = self.config
        assert self._result is not None
        target = self._targets[action]
        if action != KEEP and target is not None:
            self._lane_change = (target.gap.lane, action)
        if target is not None and target.reachable and target.trajectory is not None:
            opt = _Option(gap=target.gap.id, trajectory=target.trajectory)
        else:  # keep with an unreachable own gap: the fallback, replanned toward the gap
            opt = _Option(gap=None if target is None else target.gap.id, trajectory=self._result.fallback)
        penalty = (
            c.change_penalty if self._previous_action is not None and action != self._previous_action else 0.0
        )
        self._previous_action = action
        if self._previous_gap is not None and opt.gap != self._previous_gap:
            self.metrics.gap_switches += 1  # the target gap is not the previous decision's
        self._previous_gap = opt.gap
        v, done = self._interval(opt, True)
        r = interval_reward(v, c.desired_speed, penalty)
        self.metrics.total_reward += r
        return r, 1, "episode_end" if done else "interval", opt.gap, opt.trajectory

    def _run_sumo_interval(self) -> tuple[float, int, str, GapId | None, Trajectory | None]:
        c = self.config
        v, done = self._interval(None, True)
        r = interval_reward(v, c.desired_speed, 0.0)
        self.metrics.total_reward += r
        return r, 1, "episode_end" if done else "interval", None, None

    def _run_fallback(self, total: float, k: int) -> tuple[float, int, str]:
        """Drive the fallback in 1-s intervals until a proposal exists (or the episode ends)."""
        c = self.config
        assert self._result is not None
        end = ""
        while not self._mask.any():
            opt = _Option(gap=None, trajectory=self._result.fallback)
            v, done = self._interval(opt, True)
            r = interval_reward(v, c.desired_speed, 0.0)
            self.metrics.total_reward += r
            total += c.gamma**k * r
            k += 1
            end = "fallback"
            if done:
                end = "episode_end"
                break
            self._decide_prepare()
        return total, k, end

    # ------------------------------------------------------------------ observation

    def _observation(self) -> Obs:
        return encode_observation(
            self.config, self.road, self.world.ego, self._objects, self._proposals, self._mask
        )

    def _info(
        self,
        duration: int,
        reward: float,
        option_end: str,
        chosen: GapId | None = None,
        trajectory: Trajectory | None = None,
    ) -> dict[str, Any]:
        w = self.world
        info: dict[str, Any] = {
            "action_mask": self._mask.copy(),
            "proposals": self._proposals,
            "trajectory": trajectory,
            "speed": w.ego.speed,
            "collision": self.metrics.end_reason == "collision",
            "duration": duration,
            "chosen_gap": chosen,
            "option_end": option_end,
            "time": w.time,
            "ego_lane": self.road.lane_of(w.ego.d),
            "scenario": self.scenario.name if self.scenario is not None else "",
        }
        if duration > 0:
            info["trace"] = {key: np.array(v) for key, v in self._trace.items()}
        if self._done:
            info["metrics"] = self.metrics.summary().as_dict()
            info["final_s"] = self.world.final_positions()
        return info
