"""Typed, frozen, validated configuration of the highway environment.

Every field has a default; a wrong value raises :class:`sim.errors.HighwayConfigError` naming
the field (``"traffic.speed_mean"``, ``"sensor.dropout_prob"``, ...). Units are given in the
field docs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Literal, get_args

from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from sim.errors import HighwayConfigError

Mode = Literal["options", "high_level", "sumo"]
"""Who chooses: the options agent (gap index), the high-level agent (keep/left/right) or SUMO."""

MODES: tuple[str, ...] = get_args(Mode)


def _number(prefix: str, name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise HighwayConfigError(prefix + name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise HighwayConfigError(prefix + name, f"must be finite, got {value!r}")
    return float(value)


def _check(obj: object, prefix: str, positive: tuple[str, ...] = (), nonneg: tuple[str, ...] = ()) -> None:
    """Type-check every numeric field of a dataclass and the sign constraints given."""
    assert is_dataclass(obj)
    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.type in ("float", "int"):
            _number(prefix, f.name, value)
            if f.type == "int" and not isinstance(value, int):
                raise HighwayConfigError(prefix + f.name, f"must be an int, got {value!r}")
    for name in positive:
        if getattr(obj, name) <= 0:
            raise HighwayConfigError(prefix + name, f"must be > 0, got {getattr(obj, name)!r}")
    for name in nonneg:
        if getattr(obj, name) < 0:
            raise HighwayConfigError(prefix + name, f"must be >= 0, got {getattr(obj, name)!r}")


@dataclass(frozen=True, slots=True)
class VehicleTypeSpec:
    """One driver behaviour of the surrounding traffic (a SUMO vType).

    Lane-change attributes are those of SUMO's SL2015 model (the sublane model is always on).
    """

    id: str
    """SUMO vType id."""
    weight: float = 1.0
    """Relative frequency in random traffic [-]."""
    car_follow_model: str = "Krauss"
    """SUMO car-following model ("Krauss", "IDM", ...)."""
    length: float = 5.0
    """Vehicle length [m]."""
    width: float = 1.8
    """Vehicle width [m]."""
    min_gap: float = 2.5
    """Standstill gap to the leader [m]."""
    accel: float = 2.6
    """Maximum acceleration [m/s^2]."""
    decel: float = 4.5
    """Comfortable deceleration [m/s^2]."""
    emergency_decel: float = 9.0
    """Maximum (emergency) deceleration [m/s^2]."""
    tau: float = 1.0
    """Desired time headway [s]."""
    sigma: float = 0.0
    """Driver imperfection (Krauss dawdling) [0, 1]."""
    lc_speed_gain: float = 1.0
    """lcSpeedGain: eagerness to change lanes for speed [-]."""
    lc_keep_right: float = 1.0
    """lcKeepRight: eagerness to keep right [-]."""
    lc_cooperative: float = 1.0
    """lcCooperative: willingness to cooperate with lane changers [0, 1]."""
    lc_assertive: float = 1.0
    """lcAssertive: required gaps on the target lane are divided by this [-]."""
    lc_speed_gain_right: float = 0.1
    """lcSpeedGainRight: asymmetry of speed-gain changes to the right [-]."""
    max_speed_lat: float = 1.5
    """Maximum lateral speed [m/s]."""

    def __post_init__(self) -> None:
        p = f"types[{self.id}]."
        if not isinstance(self.id, str) or not self.id or any(c in self.id for c in " <>&\"'"):
            raise HighwayConfigError("types.id", f"must be a plain non-empty string, got {self.id!r}")
        if self.car_follow_model not in ("Krauss", "IDM", "KraussPS", "EIDM", "ACC", "CACC", "W99"):
            raise HighwayConfigError(p + "car_follow_model", f"unknown model {self.car_follow_model!r}")
        _check(
            self,
            p,
            positive=(
                "weight",
                "length",
                "width",
                "accel",
                "decel",
                "emergency_decel",
                "tau",
                "lc_assertive",
                "lc_speed_gain_right",
                "max_speed_lat",
            ),
            nonneg=("min_gap", "sigma", "lc_speed_gain", "lc_keep_right", "lc_cooperative"),
        )
        if self.sigma > 1.0:
            raise HighwayConfigError(p + "sigma", f"must be <= 1, got {self.sigma!r}")
        if self.lc_cooperative > 1.0:
            raise HighwayConfigError(p + "lc_cooperative", f"must be <= 1, got {self.lc_cooperative!r}")
        if self.emergency_decel < self.decel:
            raise HighwayConfigError(p + "emergency_decel", "must be >= decel")


DEFAULT_TYPES: tuple[VehicleTypeSpec, ...] = (
    VehicleTypeSpec(
        id="cautious",
        weight=0.3,
        length=4.5,
        accel=1.8,
        decel=4.0,
        tau=1.4,
        sigma=0.2,
        lc_speed_gain=0.5,
        lc_keep_right=1.5,
        lc_cooperative=1.0,
        lc_assertive=0.8,
    ),
    VehicleTypeSpec(
        id="normal",
        weight=0.5,
        length=4.8,
        accel=2.6,
        decel=4.5,
        tau=1.0,
        sigma=0.3,
        lc_speed_gain=1.0,
        lc_keep_right=1.0,
        lc_cooperative=0.7,
    ),
    VehicleTypeSpec(
        id="sporty",
        weight=0.2,
        car_follow_model="IDM",
        length=4.6,
        accel=3.0,
        decel=5.0,
        tau=0.8,
        lc_speed_gain=2.5,
        lc_keep_right=0.3,
        lc_cooperative=0.2,
        lc_assertive=1.5,
        lc_speed_gain_right=0.5,
    ),
)
"""Driver behaviours of random traffic: cautious (Krauss, long headway, keeps right),
normal (Krauss) and sporty (IDM, short headway, eager to overtake, little cooperation)."""

STEADY_TYPE = VehicleTypeSpec(
    id="steady",
    weight=1.0,
    length=5.0,
    accel=2.6,
    decel=4.5,
    tau=1.0,
    sigma=0.0,
    lc_speed_gain=0.0,
    lc_keep_right=0.0,
    lc_cooperative=1.0,
)
"""Vehicles of the critical scenarios: drive at their desired speed, never change lanes."""

EGO_TYPE_ID = "ego"
"""vType of the planner-driven ego (5 m x 1.8 m, the planner's EgoState defaults)."""

EGO_IDM_TYPE_ID = "ego_idm"
"""vType of the SUMO-driven ego of the IDM baseline."""


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """The ego's object sensor: ground truth within range, optional noise and dropouts."""

    range: float = 80.0
    """Objects whose centre lies within this distance ahead or behind are seen [m]."""
    position_std: float = 0.0
    """Std of the Gaussian noise on the longitudinal position s [m]."""
    lateral_std: float = 0.0
    """Std of the Gaussian noise on the lateral offset d [m]."""
    speed_std: float = 0.0
    """Std of the Gaussian noise on the speed [m/s]."""
    dropout_prob: float = 0.0
    """Probability that an object is missed in one sensor frame [0, 1)."""
    tracker: bool = True
    """With noise or dropouts: the planner works on the Kalman tracker's confirmed tracks
    (True) or on the raw noisy detections of the current frame (False; dropped objects are
    missing). Without noise it changes nothing."""

    def __post_init__(self) -> None:
        _check(
            self,
            "sensor.",
            positive=("range",),
            nonneg=("position_std", "lateral_std", "speed_std", "dropout_prob"),
        )
        if self.dropout_prob >= 1.0:
            raise HighwayConfigError("sensor.dropout_prob", f"must be < 1, got {self.dropout_prob!r}")
        if not isinstance(self.tracker, bool):
            raise HighwayConfigError("sensor.tracker", f"must be a bool, got {self.tracker!r}")

    @property
    def noisy(self) -> bool:
        """True when any noise or dropout is on (the planner then runs on the Kalman tracker,
        or on the raw detections with ``tracker=False``)."""
        return (
            self.position_std > 0.0
            or self.lateral_std > 0.0
            or self.speed_std > 0.0
            or self.dropout_prob > 0.0
        )


@dataclass(frozen=True, slots=True)
class TrafficConfig:
    """Random surrounding traffic (paper, "Training data details")."""

    spawn_behind: float = 250.0
    """Vehicles are placed from this far behind the ego ... [m]."""
    spawn_ahead: float = 550.0
    """... to this far ahead of it (centre positions) [m]."""
    min_clearance: float = 8.0
    """Minimum bumper-to-bumper distance between placed vehicles (and to the ego) [m]."""
    ego_clearance: float = 20.0
    """Minimum bumper-to-bumper distance between the ego and vehicles on its lane at the start [m]."""
    start_headway: float = 1.2
    """A placed vehicle starts no faster than it can while keeping this time gap to its leader [s]."""
    speed_mean: float = 25.0
    """Mean of the normal distribution of desired speeds [m/s]."""
    speed_std: float = 4.0
    """Std of the desired speeds [m/s]."""
    speed_min: float = 15.0
    """Desired speeds are clipped to [speed_min, speed_max] [m/s]."""
    speed_max: float = 34.0
    """Upper clip of the desired speeds [m/s]."""
    ego_speed_min: float = 18.0
    """The ego's initial speed is drawn uniformly from [ego_speed_min, ego_speed_max] [m/s]."""
    ego_speed_max: float = 28.0
    """Upper bound of the ego's initial speed [m/s]."""
    types: tuple[VehicleTypeSpec, ...] = DEFAULT_TYPES
    """Driver behaviours, drawn by their weights."""
    n_vehicles_min: int = 0
    """Random episodes without a scenario draw their vehicle count from
    [n_vehicles_min, n_vehicles_max] (paper, training data: 0 to 70)."""
    n_vehicles_max: int = 70
    """Upper bound of the random vehicle count."""

    def __post_init__(self) -> None:
        _check(
            self,
            "traffic.",
            positive=("spawn_behind", "spawn_ahead", "start_headway", "speed_max", "ego_speed_max"),
            nonneg=(
                "min_clearance",
                "ego_clearance",
                "speed_std",
                "speed_min",
                "ego_speed_min",
                "n_vehicles_min",
                "n_vehicles_max",
            ),
        )
        if self.speed_min > self.speed_max:
            raise HighwayConfigError("traffic.speed_min", "must be <= speed_max")
        if self.n_vehicles_min > self.n_vehicles_max:
            raise HighwayConfigError("traffic.n_vehicles_min", "must be <= n_vehicles_max")
        if self.ego_speed_min > self.ego_speed_max:
            raise HighwayConfigError("traffic.ego_speed_min", "must be <= ego_speed_max")
        if not isinstance(self.types, tuple) or not self.types:
            raise HighwayConfigError("traffic.types", "must be a non-empty tuple of VehicleTypeSpec")
        ids = set()
        for t in self.types:
            if not isinstance(t, VehicleTypeSpec):
                raise HighwayConfigError("traffic.types", f"not a VehicleTypeSpec: {t!r}")
            if t.id in ids or t.id in (EGO_TYPE_ID, EGO_IDM_TYPE_ID, STEADY_TYPE.id):
                raise HighwayConfigError("traffic.types", f"duplicate or reserved type id {t.id!r}")
            ids.add(t.id)


@dataclass(frozen=True, slots=True)
class HighwayConfig:
    """Configuration of :class:`sim.env.HighwayEnv` and :class:`sim.world.HighwayWorld`."""

    mode: Mode = "options"
    """"options": action = index of a proposed gap (semi-MDP); "high_level": keep/left/right
    every decision with 3 s lane changes; "sumo": the ego is driven by SUMO (IDM baseline)."""
    step_length: float = 0.2
    """SUMO step and replanning period [s]."""
    decision_interval: float = 1.0
    """Options are checked and high-level actions taken every this many seconds [s];
    a whole multiple of ``step_length``."""
    episode_duration: float = 60.0
    """Time limit of an episode [s] (truncation)."""
    max_option_duration: float = 20.0
    """An option still running after this long ends anyway [s]."""
    n_lanes: int = 3
    """Lanes of the highway."""
    lane_width: float = 3.2
    """Lane width [m] (matches ``gapplanner.StraightRoad``)."""
    road_length: float = 3000.0
    """Length of the straight highway [m]."""
    road_end_margin: float = 150.0
    """The episode is truncated when the ego's centre passes road_length - this [m]."""
    speed_limit: float = 40.0
    """Lane speed limit in SUMO [m/s]; above every desired speed so it never binds."""
    ego_start_s: float = 300.0
    """Centre position of the ego at the start of random scenarios [m]."""
    desired_speed: float = 30.0
    """The ego's desired speed v_des [m/s]."""
    gamma: float = 0.99
    """Discount inside an option: its return is sum_i gamma^i r_i over its 1-s intervals."""
    change_penalty: float = -0.01
    """p_ac: added to the first interval's reward when the choice differs from the previous one."""
    max_vehicles: int = 40
    """Rows of the ``vehicles`` observation (nearest first; further ones are dropped)."""
    max_gaps: int = 16
    """Rows of the ``gaps`` observation = size of the options action space."""
    gap_speed_feature: bool = False
    """Extension, not in the paper: append a sixth gap feature, the proposal's planned mean
    speed relative to the ego, ``(mean(trajectory.speed) - v_ego) / v_des`` (the number the
    greedy baseline ranks by). Off by default: the paper's five features."""
    reach_lateral_tolerance: float = 0.4
    """A gap is reached when the ego is this close to its lane centre (and inside it) [m]."""
    invalid_action: Literal["raise", "keep"] = "raise"
    """A masked action raises :class:`sim.errors.InvalidActionError` ("raise") or is replaced
    by the first proposal / keep lane ("keep", counted in the metrics)."""
    lateral_resolution: float = 0.8
    """SUMO sublane resolution [m] (sublane model always on)."""
    overtake_right: bool = True
    """SUMO --lanechange.overtake-right: overtaking on the right is allowed for everyone."""
    sumo_seed_offset: int = 0
    """Added to the scenario seed to form SUMO's --seed."""
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    """Random surrounding traffic."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """The ego's sensor."""
    planner: PlannerConfig | None = None
    """Planner configuration; ``None`` derives it from this config (dt = step_length,
    desired speed, sensor range, max_lat_accel 2.5 m/s^2 so that a 3 s lane change (peak
    2.05 m/s^2) is possible; in high-level mode lane_change_durations = (3.0,) and
    lane_change_delays = (0.0,): the fixed, immediate 3 s lane change)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise HighwayConfigError("mode", f"must be one of {MODES}, got {self.mode!r}")
        if self.invalid_action not in ("raise", "keep"):
            raise HighwayConfigError(
                "invalid_action", f"must be 'raise' or 'keep', got {self.invalid_action!r}"
            )
        if not isinstance(self.overtake_right, bool):
            raise HighwayConfigError("overtake_right", f"must be a bool, got {self.overtake_right!r}")
        _check(
            self,
            "",
            positive=(
                "step_length",
                "decision_interval",
                "episode_duration",
                "max_option_duration",
                "n_lanes",
                "lane_width",
                "road_length",
                "speed_limit",
                "ego_start_s",
                "desired_speed",
                "gamma",
                "max_vehicles",
                "max_gaps",
                "reach_lateral_tolerance",
                "lateral_resolution",
            ),
            nonneg=("road_end_margin",),
        )
        ratio = self.decision_interval / self.step_length
        if abs(ratio - round(ratio)) > 1e-9:
            raise HighwayConfigError(
                "decision_interval",
                f"{self.decision_interval} s is not a whole multiple of step_length {self.step_length} s",
            )
        if self.gamma > 1.0:
            raise HighwayConfigError("gamma", f"must be <= 1, got {self.gamma!r}")
        if self.change_penalty > 0.0:
            raise HighwayConfigError("change_penalty", f"must be <= 0, got {self.change_penalty!r}")
        if self.n_lanes < 2:
            raise HighwayConfigError("n_lanes", f"must be >= 2, got {self.n_lanes!r}")
        if self.desired_speed > self.speed_limit:
            raise HighwayConfigError("desired_speed", "must not exceed speed_limit")
        if self.ego_start_s - self.traffic.spawn_behind < 10.0:
            raise HighwayConfigError("ego_start_s", "must exceed traffic.spawn_behind + 10 m")
        if self.ego_start_s + self.traffic.spawn_ahead > self.road_length - 10.0:
            raise HighwayConfigError("road_length", "too short for ego_start_s + traffic.spawn_ahead")
        if self.lateral_resolution > self.lane_width:
            raise HighwayConfigError("lateral_resolution", "must not exceed lane_width")
        if not isinstance(self.traffic, TrafficConfig):
            raise HighwayConfigError("traffic", f"must be a TrafficConfig, got {type(self.traffic).__name__}")
        if not isinstance(self.sensor, SensorConfig):
            raise HighwayConfigError("sensor", f"must be a SensorConfig, got {type(self.sensor).__name__}")
        if self.planner is not None:
            if not isinstance(self.planner, PlannerConfig):
                raise HighwayConfigError(
                    "planner", f"must be a PlannerConfig, got {type(self.planner).__name__}"
                )
            if abs(self.planner.dt - self.step_length) > 1e-9:
                raise HighwayConfigError("planner.dt", "must equal step_length")

    @property
    def steps_per_decision(self) -> int:
        """SUMO steps in one decision interval."""
        return round(self.decision_interval / self.step_length)

    def planner_config(self) -> PlannerConfig:
        """The planner configuration actually used (see :attr:`planner`)."""
        if self.planner is not None:
            base = self.planner
        else:
            base = PlannerConfig(
                dt=self.step_length,
                desired_speed=self.desired_speed,
                max_speed=max(36.0, self.desired_speed),
                sensor_range=self.sensor.range,
                max_lat_accel=2.5,
            )
        if self.mode == "high_level":
            base = replace(base, lane_change_durations=(3.0,), lane_change_delays=(0.0,))
        return base

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> HighwayConfig:
        """Build a config from a (possibly nested) mapping; unknown keys raise a typed error."""
        return _from_mapping(cls, values, "")


def _from_mapping(cls: Any, values: Mapping[str, Any], prefix: str) -> Any:
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in known:
            raise HighwayConfigError(prefix + key, "unknown field")
        if key == "traffic" and isinstance(value, Mapping):
            value = _from_mapping(TrafficConfig, value, "traffic.")
        elif key == "sensor" and isinstance(value, Mapping):
            value = _from_mapping(SensorConfig, value, "sensor.")
        elif key == "planner" and isinstance(value, Mapping):
            try:
                value = PlannerConfig(**value)
            except PlannerInputError as exc:
                raise HighwayConfigError("planner." + exc.field, exc.message) from exc
            except TypeError as exc:
                raise HighwayConfigError("planner", str(exc)) from exc
        kwargs[key] = value
    return cls(**kwargs)
