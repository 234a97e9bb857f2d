"""Layouts of the tactical scene family (``docs/tactical.md``): five patterns and their controls.

A pattern is a hand-designed arrangement of "steady" vehicles (constant speed, no lane changes)
around the ego on the 3-lane road, written for the unmirrored case (lane 0 = rightmost) in
centre offsets ``ds`` [m] from the ego and parameterised by :class:`TacticalParams`. Its
escape (the lane change sequence a long-term planner should find) is described by a
:class:`Escape`; its no-escape control (``TacticalParams.control``) is the same layout in which
every other lane is walled off next to the ego's leader and every vehicle ahead drives the
common speed, so no alternative beats staying (:func:`close_escapes`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from sim.config import STEADY_TYPE

N_LANES = 3
"""The family is defined on the default 3-lane road."""
DESIRED_SPEED = 30.0
"""The ego's desired speed (``HighwayConfig.desired_speed``) [m/s]."""
VEHICLE_LENGTH = 5.0
"""Length of every steady vehicle and of the ego [m]."""
LANE_SPACING = 13.0
"""Least centre distance of two vehicles in one lane (5 m bodies, 8 m clearance) [m]."""
DISTRACTOR_SLOTS: tuple[float, ...] = (-52.0, -66.0, -80.0)
"""Centre offsets [m] at which distractors may sit (behind the ego, within sensor range)."""
MAX_DISTRACTORS = 4
"""Most distractors a scene may have."""
CLOSING_PLATOON = 6
"""Vehicles of the fast platoon of ``closing_gap``."""
CLOSING_DV = 5.0
"""Speed of the fast platoon above the common speed in ``closing_gap`` [m/s]."""
TRAP_PLATOON = 8
"""Vehicles of the dense middle-lane platoon of ``trap_lane``."""
PLATOON_TIME_GAP = 1.0
"""Time gap within the fast platoon of ``closing_gap`` and the dense one of ``trap_lane`` [s]
(:func:`platoon_spacing`): the steady type's own headway, too short for the planner to cut in."""
TRAP_ESCAPE_GAIN = 4.0
"""The leader of the true escape lane of ``trap_lane`` is this much faster [m/s]."""


class TacticalParamsError(ValueError):
    """A tactical scene parameter is invalid; ``field`` names it (e.g. ``"speed"``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True, slots=True)
class TacticalParams:
    """The parameters of one tactical scene (every pattern reads all of them)."""

    speed: float
    """Common speed of the ego and the slow traffic [m/s]."""
    shift: float = 0.0
    """Longitudinal shift of the pattern's vehicles in the lanes other than the ego's [m]."""
    timing: float = 1.0
    """The pattern's timing parameter [s] (its meaning per pattern: :class:`PatternSpec`)."""
    distractors: int = 0
    """Number of extra steady vehicles behind the ego (:data:`DISTRACTOR_SLOTS`)."""
    mirrored: bool = False
    """Lanes mirrored (lane i -> 2 - i): the pattern's left and right swap."""
    control: bool = False
    """The no-escape control of the pattern (:func:`close_escapes`)."""

    def __post_init__(self) -> None:
        for name in ("speed", "shift", "timing"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise TacticalParamsError(name, f"must be a finite number, got {value!r}")
        if not 0.0 < self.speed < DESIRED_SPEED:
            raise TacticalParamsError("speed", f"must lie in (0, {DESIRED_SPEED}) m/s, got {self.speed!r}")
        if self.timing <= 0.0:
            raise TacticalParamsError("timing", f"must be > 0 s, got {self.timing!r}")
        if isinstance(self.distractors, bool) or not isinstance(self.distractors, int):
            raise TacticalParamsError("distractors", f"must be an int, got {self.distractors!r}")
        if not 0 <= self.distractors <= MAX_DISTRACTORS:
            raise TacticalParamsError(
                "distractors", f"must lie in 0..{MAX_DISTRACTORS}, got {self.distractors!r}"
            )
        for name in ("mirrored", "control"):
            if not isinstance(getattr(self, name), bool):
                raise TacticalParamsError(name, f"must be a bool, got {getattr(self, name)!r}")


@dataclass(frozen=True, slots=True)
class Car:
    """One steady vehicle of a layout (unmirrored lanes, offsets from the ego)."""

    id: str
    lane: int
    """Lane index (0 = rightmost)."""
    ds: float
    """Centre offset from the ego's centre [m]."""
    speed: float
    """Initial and desired speed [m/s]."""


@dataclass(frozen=True, slots=True)
class Escape:
    """What a successful run of the pattern achieves (unmirrored lanes)."""

    lane: int
    """Lane in which the ego must end."""
    ahead_of: tuple[str, ...]
    """Ids of the vehicles the ego must have passed by the end (centre ahead of theirs)."""
    speed_gain: float
    """Least mean speed above the common speed [m/s]."""


@dataclass(frozen=True, slots=True)
class Layout:
    """A pattern's scene before mirroring: the ego's lane, the vehicles and the escape."""

    ego_lane: int
    cars: tuple[Car, ...]
    escape: Escape


@dataclass(frozen=True, slots=True)
class PatternSpec:
    """One pattern: its parameter ranges (the whole family, before the split) and its layout."""

    name: str
    shift_range: tuple[float, float]
    """Shift of the other lanes' vehicles [m]."""
    timing_range: tuple[float, float]
    """The timing parameter [s]."""
    timing_meaning: str
    """What ``timing`` measures in this pattern."""
    build: Callable[[TacticalParams], Layout]
    speed_range: tuple[float, float] = (15.0, 24.0)
    """Common speed [m/s] (the same range for every pattern)."""
    episode_duration: float = 60.0
    """Time limit of the scene [s]; success is judged at its end."""


def platoon_spacing(speed: float, time_gap: float) -> float:
    """Centre distance [m] of consecutive platoon vehicles at ``speed`` [m/s] whose bumper gap
    is SUMO's minGap plus ``time_gap`` [s] of travel. With ``time_gap`` >= the steady type's
    tau (1 s) Krauss holds the speed; closer platoons would brake at the start."""
    return STEADY_TYPE.length + STEADY_TYPE.min_gap + time_gap * speed


def _boxed_in(p: TacticalParams) -> Layout:
    """Paper figure "7 cars" (``sim.scenarios.critical_boxed_in`` at speed 20, shift 0, timing
    46.5 / 20 s): the ego in the left lane, a tight middle-lane gap C/D, the right lane open
    ahead of F."""
    v, sh = p.speed, p.shift
    c = 11.5 + sh
    cars = (
        Car("A", 2, 22.0, v),
        Car("B", 2, -25.0, v),
        Car("C", 1, c, v),
        Car("D", 1, c - v * p.timing, v),
        Car("E", 1, 60.0 + sh, v),
        Car("F", 0, -40.0 + sh, v),
        Car("G", 0, -90.0 + sh, v),
    )
    return Layout(ego_lane=2, cars=cars, escape=Escape(lane=0, ahead_of=("A", "C", "E"), speed_gain=1.0))


def _brake_to_merge(p: TacticalParams) -> Layout:
    """Paper figure "3 cars" (``sim.scenarios.critical_brake_to_merge`` at speed 22, shift 0,
    timing 10 / 22 s): the ego in the right lane behind P, Q just ahead in the middle lane, S
    further ahead; only braking behind Q reaches the middle lane, then the empty left lane."""
    v, sh = p.speed, p.shift
    q = v * p.timing + sh
    s = q + max(30.0, platoon_spacing(v, STEADY_TYPE.tau))  # Q never has to brake behind S
    cars = (Car("P", 0, 25.0, v), Car("Q", 1, q, v), Car("S", 1, s, v))
    return Layout(ego_lane=0, cars=cars, escape=Escape(lane=2, ahead_of=("P", "Q", "S"), speed_gain=1.0))


def _slow_platoon(p: TacticalParams) -> Layout:
    """A slow platoon in the right and middle lanes; the middle lane is open beside the ego but
    its leader M1 is no further ahead than the ego's (no gain), the escape is the empty left
    lane, two lanes over."""
    v, sh, gap = p.speed, p.shift, platoon_spacing(p.speed, p.timing)
    cars = tuple(Car(f"L{i + 1}", 0, 25.0 + i * gap, v) for i in range(3)) + tuple(
        Car(f"M{i + 1}", 1, 22.0 + sh + i * gap, v) for i in range(3)
    )
    cars += (Car("N", 1, -40.0 + sh, v),)
    return Layout(ego_lane=0, cars=cars, escape=Escape(lane=2, ahead_of=("L3", "M3"), speed_gain=1.0))


def _closing_gap(p: TacticalParams) -> Layout:
    """The ego behind a slow leader in the right lane; the middle lane is empty ahead, but a
    fast platoon closes the gap beside the ego in ``timing`` s: take it now or follow the
    platoon later. The left lane is slow."""
    v, sh = p.speed, p.shift
    fast = v + CLOSING_DV
    head = -CLOSING_DV * p.timing
    spacing = platoon_spacing(fast, PLATOON_TIME_GAP)
    platoon = tuple(Car(f"H{i + 1}", 1, head - i * spacing, fast) for i in range(CLOSING_PLATOON))
    cars = (Car("L", 0, 25.0, v), *platoon, Car("W1", 2, 15.0 + sh, v), Car("W2", 2, -30.0 + sh, v))
    return Layout(ego_lane=0, cars=cars, escape=Escape(lane=1, ahead_of=("L", "H1"), speed_gain=1.0))


def _trap_lane(p: TacticalParams) -> Layout:
    """The ego in the middle lane at the tail A1 of a dense platoon A1..A8 (no gap to cut into);
    the left lane looks free, but T drives the common speed as far ahead as the ego closes in
    ``timing`` s at its desired speed (the attractive gap is a trap: stuck behind T beside the
    platoon); the right lane's leader R drives faster than the common speed: the true escape."""
    v, sh = p.speed, p.shift
    spacing = platoon_spacing(v, PLATOON_TIME_GAP)
    platoon = tuple(Car(f"A{i + 1}", 1, 25.0 + i * spacing, v) for i in range(TRAP_PLATOON))
    cars = (
        *platoon,
        Car("T", 2, (DESIRED_SPEED - v) * p.timing + sh, v),
        Car("R", 0, 18.0 + sh, v + TRAP_ESCAPE_GAIN),
        Car("R2", 0, -35.0 + sh, v),
    )
    escape = Escape(lane=0, ahead_of=("A1", "T"), speed_gain=2.0)
    return Layout(ego_lane=1, cars=cars, escape=escape)


PATTERNS: dict[str, PatternSpec] = {
    spec.name: spec
    for spec in (
        PatternSpec(
            name="boxed_in",
            shift_range=(-4.0, 4.0),
            timing_range=(2.0, 2.8),
            timing_meaning="length of the middle-lane gap C-D at the common speed",
            build=_boxed_in,
        ),
        PatternSpec(
            name="brake_to_merge",
            shift_range=(-3.0, 3.0),
            timing_range=(0.3, 0.7),
            timing_meaning="lead of Q over the ego at the common speed",
            build=_brake_to_merge,
        ),
        PatternSpec(
            name="slow_platoon",
            shift_range=(-4.0, 3.0),
            timing_range=(1.0, 2.0),
            timing_meaning="time gap within the platoons (platoon_spacing)",
            build=_slow_platoon,
        ),
        PatternSpec(
            name="closing_gap",
            shift_range=(-4.0, 4.0),
            timing_range=(6.0, 11.0),
            timing_meaning="time until the fast platoon's head reaches the ego",
            build=_closing_gap,
        ),
        PatternSpec(
            name="trap_lane",
            shift_range=(-5.0, 5.0),
            timing_range=(5.5, 8.0),
            timing_meaning="time for the ego at its desired speed to close up on the trap vehicle T",
            build=_trap_lane,
        ),
    )
}
"""The patterns by name (read-only by convention: configs, not state)."""


def mirror_lane(lane: int) -> int:
    """Lane ``lane`` seen in the mirror (left <-> right) on the 3-lane road."""
    return N_LANES - 1 - lane


def _own_leader(layout: Layout) -> Car:
    ahead = [c for c in layout.cars if c.lane == layout.ego_lane and c.ds > 0.0]
    return min(ahead, key=lambda c: c.ds)


def close_escapes(layout: Layout, speed: float) -> Layout:
    """The no-escape control of ``layout``: every vehicle ahead of the ego drives ``speed``
    [m/s], and in every other lane a wall vehicle ``X<lane>`` drives ``speed`` side by side
    with the ego's leader (vehicles of that lane closer to it than :func:`platoon_spacing` at
    the steady type's tau are left out, so that neither a wall nor a neighbour brakes). The
    ego can then get no further ahead in any lane than behind its own leader, so staying is
    never beaten (``docs/tactical.md``)."""
    leader = _own_leader(layout)
    clear = platoon_spacing(speed, STEADY_TYPE.tau)
    kept: list[Car] = []
    for car in layout.cars:
        if car.lane != layout.ego_lane and abs(car.ds - leader.ds) < clear:
            continue
        kept.append(replace(car, speed=speed) if car.ds > 0.0 else car)
    walls = [Car(f"X{lane}", lane, leader.ds, speed) for lane in range(N_LANES) if lane != layout.ego_lane]
    return Layout(ego_lane=layout.ego_lane, cars=tuple(kept + walls), escape=layout.escape)


def add_distractors(layout: Layout, count: int, speed: float) -> Layout:
    """``count`` steady vehicles ``Z1..`` at ``speed`` [m/s] behind the ego, in the first free
    (lane, slot) of :data:`DISTRACTOR_SLOTS` (slot-major), never in a lane with a vehicle
    faster than ``speed`` behind the ego (it would close up on them and change the pattern).

    Raises:
        TacticalParamsError: when fewer than ``count`` slots are free.
    """
    cars = list(layout.cars)
    fast_lanes = {c.lane for c in cars if c.ds <= 0.0 and c.speed > speed}
    placed = 0
    for ds in DISTRACTOR_SLOTS:
        for lane in range(N_LANES):
            if placed == count:
                break
            if lane in fast_lanes:
                continue
            if all(c.lane != lane or abs(c.ds - ds) >= LANE_SPACING for c in cars):
                cars.append(Car(f"Z{placed + 1}", lane, ds, speed))
                placed += 1
    if placed < count:
        raise TacticalParamsError("distractors", f"only {placed} free slots for {count} distractors")
    return Layout(ego_lane=layout.ego_lane, cars=tuple(cars), escape=layout.escape)


def build_layout(pattern: str, params: TacticalParams) -> Layout:
    """The unmirrored layout of ``pattern`` under ``params`` (control and distractors applied).

    Raises:
        TacticalParamsError: for an unknown pattern (field ``"pattern"``).
    """
    spec = PATTERNS.get(pattern)
    if spec is None:
        raise TacticalParamsError("pattern", f"unknown pattern {pattern!r}; known: {sorted(PATTERNS)}")
    layout = spec.build(params)
    if params.control:
        layout = close_escapes(layout, params.speed)
    return add_distractors(layout, params.distractors, params.speed)
