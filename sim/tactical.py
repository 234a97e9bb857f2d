"""Tactical scene family: seeded structured scenes with a machine-checkable success (issue 23).

``generate(pattern, params)`` gives the :class:`sim.scenarios.Scenario` that evaluation runs
unchanged; :func:`make_scene` wraps it in a :class:`TacticalScene` record with the pattern,
parameters, split and the success predicate over an :class:`EpisodeOutcome`. The layouts live
in :mod:`sim.tactical_patterns`, the train / held-out split and the sampler in
:mod:`sim.tactical_split`. ``docs/tactical.md`` sketches every pattern.

Parameters are quantised (speed and timing to 0.01, shift to 0.1) so that a scene's name
encodes them exactly: :func:`parse_name` recovers the pattern and parameters of any scenario
this module made, which lets the held-out guard check plain scenarios too.
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from sim.config import STEADY_TYPE, HighwayConfig
from sim.errors import ScenarioError
from sim.scenarios import CRITICAL_EGO_S, Scenario, materialize
from sim.tactical_patterns import (
    LANE_SPACING,
    N_LANES,
    PATTERNS,
    TacticalParams,
    TacticalParamsError,
    build_layout,
    mirror_lane,
)
from sim.traffic import EgoPlacement, VehiclePlacement

Split = Literal["train", "held-out"]
"""The two parts of the family: training data may only ever contain ``"train"`` scenes."""
NAME_PREFIX = "tac"
"""Every tactical scenario name starts with ``tac__``."""
CONTROL_SPEED_TOLERANCE = 0.01
"""Controls: the mean speed may fall at most this fraction below the stay-in-lane run's [-]."""
CONTROL_EXTRA_CHANGES = 1
"""Controls: at most this many lane changes more than the greedy agent's run."""

_NAME_RE = re.compile(
    r"^tac__(?P<pattern>[a-z_]+?)__v(?P<speed>\d+\.\d{2})_s(?P<shift>-?\d+\.\d)_t(?P<timing>\d+\.\d{2})"
    r"_d(?P<distractors>\d)_m(?P<mirrored>[01])_c(?P<control>[01])$"
)


def quantize(params: TacticalParams) -> TacticalParams:
    """``params`` on the family's grid (speed and timing to 0.01, shift to 0.1)."""
    return TacticalParams(
        speed=round(float(params.speed), 2),
        shift=round(float(params.shift), 1) + 0.0,  # + 0.0: no negative zero in names
        timing=round(float(params.timing), 2),
        distractors=params.distractors,
        mirrored=params.mirrored,
        control=params.control,
    )


def scene_name(pattern: str, params: TacticalParams) -> str:
    """The scenario name that encodes ``pattern`` and the quantised ``params`` exactly."""
    q = quantize(params)
    return (
        f"{NAME_PREFIX}__{pattern}__v{q.speed:.2f}_s{q.shift:.1f}_t{q.timing:.2f}"
        f"_d{q.distractors}_m{int(q.mirrored)}_c{int(q.control)}"
    )


def parse_name(name: str) -> tuple[str, TacticalParams] | None:
    """(pattern, params) of a name made by :func:`scene_name`; ``None`` for any other name.

    Raises:
        TacticalParamsError: for a ``tac__`` name that is malformed or names an unknown pattern.
    """
    if not name.startswith(NAME_PREFIX + "__"):
        return None
    m = _NAME_RE.match(name)
    if m is None or m["pattern"] not in PATTERNS:
        raise TacticalParamsError("name", f"{name!r} is not a tactical scene name")
    params = TacticalParams(
        speed=float(m["speed"]),
        shift=float(m["shift"]) + 0.0,
        timing=float(m["timing"]),
        distractors=int(m["distractors"]),
        mirrored=m["mirrored"] == "1",
        control=m["control"] == "1",
    )
    return m["pattern"], params


def scene_seed(name: str) -> int:
    """The scenario seed of a tactical scene: CRC-32 of its name (31 bits) [-]."""
    return zlib.crc32(name.encode("utf-8")) & 0x7FFF_FFFF


def generate(pattern: str, params: TacticalParams) -> Scenario:
    """The scenario of ``pattern`` under the quantised ``params`` (deterministic).

    All vehicles are "steady" (constant speed, no lane changes), the ego's centre at
    :data:`sim.scenarios.CRITICAL_EGO_S`, no goal distance, the pattern's time limit.

    Raises:
        TacticalParamsError: for an unknown pattern or parameters the layout cannot hold.
    """
    q = quantize(params)
    layout = build_layout(pattern, q)

    def lane(i: int) -> int:
        return mirror_lane(i) if q.mirrored else i

    vehicles = tuple(
        VehiclePlacement(
            id=car.id,
            lane=lane(car.lane),
            s=CRITICAL_EGO_S + car.ds,
            speed=car.speed,
            desired_speed=car.speed,
            type_id=STEADY_TYPE.id,
            length=STEADY_TYPE.length,
        )
        for car in layout.cars
    )
    name = scene_name(pattern, q)
    return Scenario(
        name=name,
        seed=scene_seed(name),
        ego=EgoPlacement(lane=lane(layout.ego_lane), s=CRITICAL_EGO_S, speed=q.speed),
        vehicles=vehicles,
        episode_duration=PATTERNS[pattern].episode_duration,
    )


@dataclass(frozen=True, slots=True)
class EpisodeOutcome:
    """What evaluation must supply to judge a tactical scene.

    ``avg_speed``, ``lane_changes`` and ``collisions`` are ``EpisodeRecord``'s fields; the rest
    is not recorded by today's episodes and must be read from the world at the episode's end
    (``final_ds``) or from reference runs of the same scene (controls only).
    """

    avg_speed: float
    """Mean ego speed over the episode [m/s]."""
    lane_changes: int
    """Lane boundaries crossed by the ego."""
    collisions: int
    """Collisions of the ego."""
    final_ds: Mapping[str, float] = field(default_factory=dict)
    """Ego centre s minus vehicle centre s at the end [m], for every id in
    :attr:`SuccessCriterion.ahead_of` (patterns; controls need none)."""
    stay_speed: float | None = None
    """Controls: mean speed of the stay-in-lane run (keep the own gap throughout) [m/s]."""
    greedy_lane_changes: int | None = None
    """Controls: lane changes of the greedy agent's run of the same scene."""


class OutcomeError(ValueError):
    """An :class:`EpisodeOutcome` lacks what the scene's criterion needs; names the scene."""

    def __init__(self, scene: str, message: str) -> None:
        super().__init__(f"tactical scene {scene!r}: {message}")
        self.scene = scene
        self.message = message


@dataclass(frozen=True, slots=True)
class SuccessCriterion:
    """The machine-checkable success of one scene (lanes as on the road, mirroring applied).

    Pattern: no collision, the ego ends ahead of every vehicle in ``ahead_of`` (the front of
    every slow lane: once past them, every lane is open, so the final lane is not judged), with
    mean speed >= ``min_speed``. Control: no collision, mean speed >=
    (1 - :data:`CONTROL_SPEED_TOLERANCE`) * stay speed, and lane changes <= greedy's +
    :data:`CONTROL_EXTRA_CHANGES`.
    """

    control: bool
    ahead_of: tuple[str, ...] = ()
    """Pattern: ids the ego must have passed."""
    min_speed: float | None = None
    """Pattern: least mean speed [m/s]."""

    def failures(self, scene: str, outcome: EpisodeOutcome) -> tuple[str, ...]:
        """Why ``outcome`` is not a success (empty: success).

        Raises:
            OutcomeError: when ``outcome`` lacks a quantity the criterion needs.
        """
        out: list[str] = []
        if outcome.collisions > 0:
            out.append(f"{outcome.collisions} collision(s)")
        if self.control:
            if outcome.stay_speed is None or outcome.greedy_lane_changes is None:
                raise OutcomeError(scene, "a control needs stay_speed and greedy_lane_changes")
            floor = (1.0 - CONTROL_SPEED_TOLERANCE) * outcome.stay_speed
            if not outcome.avg_speed >= floor:
                out.append(f"mean speed {outcome.avg_speed:.2f} m/s < {floor:.2f} m/s (99 % of staying)")
            allowed = outcome.greedy_lane_changes + CONTROL_EXTRA_CHANGES
            if outcome.lane_changes > allowed:
                out.append(f"{outcome.lane_changes} lane changes > {allowed} (greedy's + 1)")
            return tuple(out)
        assert self.min_speed is not None
        missing = [vid for vid in self.ahead_of if vid not in outcome.final_ds]
        if missing:
            raise OutcomeError(scene, f"final_ds lacks {missing}")
        behind = [vid for vid in self.ahead_of if not outcome.final_ds[vid] > 0.0]
        if behind:
            out.append(f"not ahead of {behind}")
        if not outcome.avg_speed >= self.min_speed:
            out.append(f"mean speed {outcome.avg_speed:.2f} m/s < {self.min_speed:.2f} m/s")
        return tuple(out)


@dataclass(frozen=True, slots=True)
class TacticalScene:
    """One scene of the family: what it is, where it belongs, and how it is judged."""

    pattern: str
    params: TacticalParams
    """Quantised parameters (``params.control``: a no-escape control)."""
    split: Split
    scenario: Scenario
    criterion: SuccessCriterion
    escape_lane: int | None
    """The lane the pattern's escape leads into (as on the road; a diagnostic, e.g. for a
    scripted escape run, not part of success); ``None`` for a control."""

    @property
    def name(self) -> str:
        """The scenario's name."""
        return self.scenario.name

    @property
    def is_control(self) -> bool:
        """A no-escape control (success = nothing lost against staying)."""
        return self.params.control

    def failures(self, outcome: EpisodeOutcome) -> tuple[str, ...]:
        """Why ``outcome`` fails this scene (empty: success); see :class:`SuccessCriterion`."""
        return self.criterion.failures(self.name, outcome)

    def success(self, outcome: EpisodeOutcome) -> bool:
        """True when ``outcome`` meets the scene's criterion."""
        return not self.failures(outcome)


def criterion_of(pattern: str, params: TacticalParams) -> SuccessCriterion:
    """The success criterion of ``pattern`` under ``params`` (the same for the mirrored scene)."""
    q = quantize(params)
    if q.control:
        return SuccessCriterion(control=True)
    escape = build_layout(pattern, q).escape
    return SuccessCriterion(
        control=False,
        ahead_of=escape.ahead_of,
        min_speed=round(q.speed + escape.speed_gain, 2),
    )


def make_scene(pattern: str, params: TacticalParams, split: Split) -> TacticalScene:
    """The record of ``pattern`` under ``params``; ``split`` as decided by the caller
    (:func:`sim.tactical_split.scene` decides it from the split config)."""
    q = quantize(params)
    lane = build_layout(pattern, q).escape.lane
    return TacticalScene(
        pattern=pattern,
        params=q,
        split=split,
        scenario=generate(pattern, q),
        criterion=criterion_of(pattern, q),
        escape_lane=None if q.control else (mirror_lane(lane) if q.mirrored else lane),
    )


def validate_scenario(scenario: Scenario, config: HighwayConfig | None = None) -> None:
    """Check that ``scenario`` is valid for sim: sim's own :func:`sim.scenarios.materialize`,
    plus no two bodies in one lane closer than :data:`LANE_SPACING` (centres, the ego's
    included) and every speed in (0, ``config.speed_limit``].

    Raises:
        ScenarioError: naming the scenario and what is wrong.
    """
    cfg = config if config is not None else HighwayConfig()
    if cfg.n_lanes != N_LANES:
        raise ScenarioError(scenario.name, scenario.seed, f"tactical scenes need {N_LANES} lanes")
    ego, vehicles = materialize(scenario, cfg)
    bodies = [("ego", ego.lane, ego.s, ego.speed)] + [(p.id, p.lane, p.s, p.speed) for p in vehicles]
    for vid, _, _, speed in bodies:
        if not (math.isfinite(speed) and 0.0 < speed <= cfg.speed_limit):
            raise ScenarioError(scenario.name, scenario.seed, f"{vid}: speed {speed!r} outside (0, limit]")
    for i, (a, lane_a, s_a, _) in enumerate(bodies):
        for b, lane_b, s_b, _ in bodies[i + 1 :]:
            if lane_a == lane_b and abs(s_a - s_b) < LANE_SPACING - 1e-9:
                raise ScenarioError(
                    scenario.name,
                    scenario.seed,
                    f"{a} and {b} are {abs(s_a - s_b):.1f} m apart in lane {lane_a}",
                )
