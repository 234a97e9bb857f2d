"""Per-episode driving metrics, the same for every agent (planner-driven or SUMO-driven).

Time-to-collision and time headway are measured every step on the ground truth against every
vehicle whose body overlaps the ego's laterally (i.e. in its path, on whichever lanes it
occupies), with the bumper-to-bumper distance: thw = gap / follower speed, ttc = gap /
(follower speed - leader speed) when closing (the paper's definitions, with bumper gaps
instead of centre distances).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from gapplanner import EgoState, ObjectState, StraightRoad


@dataclass(frozen=True, slots=True)
class EpisodeMetrics:
    """Summary of one episode."""

    scenario: str
    """Scenario name."""
    seed: int
    """Scenario seed."""
    mode: str
    """"options", "high_level" or "sumo"."""
    duration: float
    """Simulated time [s]."""
    distance: float
    """Distance driven by the ego [m]."""
    average_speed: float
    """distance / duration [m/s]."""
    lane_changes: int
    """Number of lane boundaries the ego's centre crossed."""
    collisions: int
    """Collisions of the ego (0 or 1: a collision ends the episode)."""
    min_ttc: float
    """Minimum time-to-collision against vehicles in the ego's path [s] (inf if never closing)."""
    min_thw: float
    """Minimum time headway against vehicles in the ego's path [s] (inf if none)."""
    planner_fallbacks: int
    """SUMO steps the ego drove on the planner's fallback (no reachable gap)."""
    safety_overrides: int
    """Steps at which a followed trajectory whose gap could not be replanned was no longer
    clear of the vehicles ahead and was replaced (own gap's plan or fallback)."""
    decisions: int
    """Times the agent was asked (env steps)."""
    invalid_actions: int
    """Masked actions replaced under ``invalid_action="keep"``."""
    truncated_proposals: int
    """Decision points (the reset's included) at which more than ``max_gaps`` gaps were
    reachable, so the proposals were cut to the first ``max_gaps`` in ``PlanResult`` order."""
    gap_switches: int
    """Decisions whose target gap is not the continuation of the previous decision's: options,
    a chosen proposal whose association flag is 1 (not the gap chosen before) at a decision
    after the first; high-level, a target gap (keep's own gap, left's / right's cheapest)
    other than the previous decision's target, when that one had a gap; SUMO, always 0."""
    total_reward: float
    """Undiscounted sum of the 1-s rewards."""
    goal_reached: bool
    """The scenario's goal distance was reached."""
    end_reason: str
    """"collision", "time_limit", "road_end", "goal" or "running"."""

    def as_dict(self) -> dict[str, float | int | str | bool]:
        """The metrics as a plain dict (JSON-friendly)."""
        return asdict(self)


class MetricsRecorder:
    """Accumulates :class:`EpisodeMetrics` step by step."""

    def __init__(self, road: StraightRoad) -> None:
        self._road = road
        self.reset("-", -1, "options", EgoState(s=0.0, d=0.0, speed=0.0))

    def reset(self, scenario: str, seed: int, mode: str, ego: EgoState) -> None:
        """Start a new episode at ``ego``."""
        self.scenario, self.seed, self.mode = scenario, seed, mode
        self.s0 = ego.s
        self.s = ego.s
        self.time = 0.0
        self.lane = self._road.lane_of(ego.d)
        self.lane_changes = 0
        self.collisions = 0
        self.min_ttc = math.inf
        self.min_thw = math.inf
        self.fallbacks = 0
        self.safety_overrides = 0
        self.decisions = 0
        self.invalid_actions = 0
        self.truncated_proposals = 0
        self.gap_switches = 0
        self.total_reward = 0.0
        self.goal_reached = False
        self.end_reason = "running"

    def step(self, time: float, ego: EgoState, truth: Sequence[ObjectState], fallback: bool) -> None:
        """Record the state after one SUMO step."""
        self.time = time
        self.s = ego.s
        lane = self._road.lane_of(ego.d)
        if lane >= 0 and self.lane >= 0 and lane != self.lane:
            self.lane_changes += abs(lane - self.lane)
        if lane >= 0:
            self.lane = lane
        if fallback:
            self.fallbacks += 1
        ttc, thw = path_ttc_thw(ego, truth)
        self.min_ttc = min(self.min_ttc, ttc)
        self.min_thw = min(self.min_thw, thw)

    def summary(self) -> EpisodeMetrics:
        """The metrics so far."""
        distance = self.s - self.s0
        return EpisodeMetrics(
            scenario=self.scenario,
            seed=self.seed,
            mode=self.mode,
            duration=self.time,
            distance=distance,
            average_speed=distance / self.time if self.time > 0 else 0.0,
            lane_changes=self.lane_changes,
            collisions=self.collisions,
            min_ttc=self.min_ttc,
            min_thw=self.min_thw,
            planner_fallbacks=self.fallbacks,
            safety_overrides=self.safety_overrides,
            decisions=self.decisions,
            invalid_actions=self.invalid_actions,
            truncated_proposals=self.truncated_proposals,
            gap_switches=self.gap_switches,
            total_reward=self.total_reward,
            goal_reached=self.goal_reached,
            end_reason=self.end_reason,
        )


def path_ttc_thw(ego: EgoState, truth: Sequence[ObjectState]) -> tuple[float, float]:
    """(min ttc [s], min thw [s]) of the ego against the vehicles in its path (see module)."""
    ttc = thw = math.inf
    ve = ego.speed
    for o in truth:
        if o.d is None or abs(o.d - ego.d) >= 0.5 * (o.width + ego.width):
            continue
        ds = o.s - ego.s
        gap = abs(ds) - 0.5 * (o.length + ego.length)
        if gap < 0.0:
            gap = 0.0
        if ds >= 0.0:  # o leads
            v_f, v_l = ve, o.speed
        else:
            v_f, v_l = o.speed, ve
        if v_f > 0.1:
            thw = min(thw, gap / v_f)
        if v_f > v_l:
            ttc = min(ttc, gap / (v_f - v_l))
    return ttc, thw
