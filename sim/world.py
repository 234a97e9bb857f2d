"""One SUMO highway world: traffic, the ego's actuation, ground truth and collisions.

The ego is either

* **planner-driven** (``ego_mode="planner"``): speed mode 32 and lane-change mode 0 switch
  off everything SUMO would do for it; every step it is placed with
  ``vehicle.moveToXY(..., keepRoute=2)`` at the planned state one step ahead (exact
  longitudinal and lateral position, heading from the planned velocities) and its speed is
  set with ``vehicle.setSpeed``. SUMO applies the move after the other vehicles' own moves, so
  they see and react to the ego as to any vehicle on the sublanes it occupies. The commanded
  offset is clamped to the road, and the lane handed to moveToXY is that of the front bumper
  (the point SUMO places), so that SUMO never puts the ego off-road (see
  :meth:`HighwayWorld._front_pose`); an ego that still vanishes raises
  :class:`sim.errors.EgoLostError`; or
* **SUMO-driven** (``ego_mode="sumo"``, the IDM baseline): the vType ``ego_idm`` (IDM car
  following, SL2015 lane changing with lcKeepRight 0, lcCooperative 0, eager and assertive
  speed-gain changes; overtaking on the right allowed by --lanechange.overtake-right).

Ground truth comes from one context subscription around the ego (positions, speeds and
headings of every vehicle within ``sensor.range`` + margin) per step, evaluated by SUMO inside
the step and fetched with one call; a vehicle's length and width are read once, when it first
enters the context range, and cached for the episode: no per-vehicle calls in the steady state.
Collisions are detected by SUMO (``--collision.action warn``: nothing is teleported or
removed, ``--time-to-teleport -1``) and, as a second check, by the overlap of the ego's and
each vehicle's footprint; either ends the episode.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import libsumo
import numpy as np
from libsumo import constants as tc

from gapplanner.records import EgoState, ObjectState, Trajectory
from gapplanner.road import StraightRoad
from sim.config import EGO_IDM_TYPE_ID, EGO_TYPE_ID, STEADY_TYPE, HighwayConfig
from sim.errors import EgoLostError, SnapshotError
from sim.network import EDGE_ID, ROUTE_ID, ensure_network, ensure_vtypes
from sim.scenarios import Scenario, materialize
from sim.sumo_runtime import SumoRuntime
from sim.traffic import EGO_ID, EgoPlacement, VehiclePlacement, insert_vehicles

EgoMode = Literal["planner", "sumo"]

_VARS = (tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ANGLE)
"""Per-step variables of the context subscription (sizes are read once per vehicle)."""
_EGO_VARS = (tc.VAR_ACCELERATION, tc.VAR_SPEED_LAT)
EGO_LENGTH = 5.0
"""Ego length [m]."""
EGO_WIDTH = 1.8
"""Ego width [m]."""
_SAVED_FIELDS = (
    "scenario",
    "ego_mode",
    "initial_ego",
    "initial_vehicles",
    "time",
    "_ego",
    "_objects",
    "_prev_d",
)


@dataclass(frozen=True, slots=True)
class WorldState:
    """A saved state of a :class:`HighwayWorld` (see :meth:`HighwayWorld.save_state`)."""

    serial: int
    """Number of the save within this world; only the latest one can be loaded."""
    time: float
    """Simulation time of the state [s]."""
    vehicles: tuple[VehiclePlacement, ...]
    """Every surrounding vehicle in SUMO."""
    fields: Mapping[str, Any]
    """Copies of the world's Python-side fields (ego, ground truth, scenario)."""


@dataclass(frozen=True, slots=True)
class StepOutcome:
    """What one SUMO step produced."""

    time: float
    """Simulation time after the step [s]."""
    collision: bool
    """The ego collided in this step."""
    collision_with: str | None
    """Id of the other vehicle of the collision."""
    other_collisions: int
    """Collisions between surrounding vehicles in this step (they do not end the episode)."""


class HighwayWorld:
    """A SUMO highway with one ego; owns this process's libsumo simulation.

    ``reset(scenario)`` (re)loads SUMO and places the traffic; ``drive(trajectory)`` or
    ``place_ego(...)`` commands the planner-driven ego; ``step()`` advances SUMO by one step;
    ``ego`` and ``objects`` give the current ground truth in the road frame.
    """

    def __init__(self, config: HighwayConfig) -> None:
        self.config = config
        self.network = ensure_network(config)
        self.vtypes_file = ensure_vtypes(config)
        self.road = StraightRoad(n_lanes=config.n_lanes, lane_width=config.lane_width)
        self.runtime = SumoRuntime()
        self.scenario: Scenario | None = None
        self.ego_mode: EgoMode = "planner"
        self.initial_ego: EgoPlacement | None = None
        self.initial_vehicles: tuple[VehiclePlacement, ...] = ()
        self.time = 0.0
        self._ego = EgoState(s=0.0, d=0.0, speed=0.0)
        self._objects: tuple[ObjectState, ...] = ()
        self._prev_d: dict[str, float] = {}
        """Lateral offsets of the last read, for the objects' lateral speeds [m]."""
        self._sizes: dict[str, tuple[float, float]] = {}
        """(length, width) [m] of every vehicle seen in this SUMO run, by id."""
        self._ctx_range = config.sensor.range + 20.0
        self._saves = 0
        self._dt = config.step_length

    # -- lifecycle ---------------------------------------------------------------------------

    def sumo_args(self, seed: int, begin: float = 0.0) -> list[str]:
        """SUMO options of an episode with ``seed``, starting at time ``begin`` [s]."""
        c = self.config
        return [
            "-n",
            str(self.network.net_file),
            "-a",
            str(self.vtypes_file),
            "--step-length",
            f"{c.step_length}",
            "--lateral-resolution",
            f"{c.lateral_resolution}",
            "--collision.action",
            "warn",
            "--collision.mingap-factor",
            "0",
            "--time-to-teleport",
            "-1",
            "--seed",
            str(seed + c.sumo_seed_offset),
            "--lanechange.overtake-right",
            "true" if c.overtake_right else "false",
            "--default.speeddev",
            "0",
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--begin",
            f"{begin:.3f}",
        ]

    def reset(self, scenario: Scenario, ego_mode: EgoMode = "planner") -> None:
        """Start ``scenario``: (re)load SUMO, insert traffic and ego, read the first state.

        Raises:
            ScenarioError: the scenario cannot be placed.
            SumoError: SUMO failed (names the scenario and seed).
        """
        ego, vehicles = materialize(scenario, self.config)
        self.scenario, self.ego_mode = scenario, ego_mode
        self._saves += 1  # a state saved in an earlier episode is stale now
        self._prev_d = {}
        self.initial_ego, self.initial_vehicles = ego, vehicles
        self._start_sumo(vehicles, ego, 0.0)
        self.time = 0.0
        d = self.road.lane_center(ego.lane)
        self._ego = EgoState(s=ego.s, d=d, speed=ego.speed, length=EGO_LENGTH, width=EGO_WIDTH)
        self._initial_read()

    def save_state(self) -> WorldState:
        """The current state: every vehicle in SUMO (lane, position, speed, desired speed, type)
        and a copy of the world's Python-side fields; :meth:`load_state` goes back to it.

        A world keeps one saved state: a new save (or a reset) makes the previous one stale.
        """
        self._saves += 1
        rt = self.runtime
        vehicles = []
        for vid in rt.call(libsumo.vehicle.getIDList):
            if vid == EGO_ID:
                continue
            length = float(rt.call(libsumo.vehicle.getLength, vid))
            vehicles.append(
                VehiclePlacement(
                    id=vid,
                    lane=int(rt.call(libsumo.vehicle.getLaneIndex, vid)),
                    s=float(rt.call(libsumo.vehicle.getLanePosition, vid)) - 0.5 * length,
                    speed=float(rt.call(libsumo.vehicle.getSpeed, vid)),
                    desired_speed=float(rt.call(libsumo.vehicle.getMaxSpeed, vid)),
                    type_id=str(rt.call(libsumo.vehicle.getTypeID, vid)).split("@", 1)[0],
                    length=length,
                )
            )
        fields = {name: copy.deepcopy(getattr(self, name)) for name in _SAVED_FIELDS}
        return WorldState(
            serial=self._saves, time=self.time, vehicles=tuple(vehicles), fields=MappingProxyType(fields)
        )

    def load_state(self, state: WorldState) -> None:
        """Go back to ``state`` (the latest :meth:`save_state` of this episode).

        SUMO is reloaded with ``--begin`` at the state's time and the vehicles are inserted as
        at a reset (:meth:`reset`), each at the centre line of the lane its centre was in. The
        vehicles' lane-change and car-following models restart without memory and SUMO's
        random numbers restart from the episode seed, so a restored run is a fresh sample of
        the traffic from the same lanes, positions and speeds, not a replay; every restore of
        the same state draws the same sample. (SUMO's own ``saveState``/``loadState`` was
        tried first: with the sublane model it leaves vehicles stuck after a lane change and
        crashes SUMO, docs/decisions.md.)

        Raises:
            SnapshotError: ``state`` is not this world's latest save.
        """
        if state.serial != self._saves:
            raise SnapshotError(
                f"world state {state.serial} is stale: only the latest save ({self._saves}) can be loaded"
            )
        for name, value in state.fields.items():
            setattr(self, name, copy.deepcopy(value))
        ego = self._ego
        lane = max(0, self.road.lane_of(ego.d))
        self._start_sumo(state.vehicles, EgoPlacement(lane=lane, s=ego.s, speed=ego.speed), state.time)

    def _start_sumo(self, vehicles: Sequence[VehiclePlacement], ego: EgoPlacement, begin: float) -> None:
        """(Re)load SUMO at time ``begin`` [s] with ``vehicles`` and the ego; subscribe."""
        assert self.scenario is not None
        rt = self.runtime
        rt.start(self.sumo_args(self.scenario.seed, begin), self.scenario.name, self.scenario.seed)
        self._sizes = {}
        insert_vehicles(rt, self.network, vehicles)
        front = ego.s + 0.5 * EGO_LENGTH
        vtype = EGO_TYPE_ID if self.ego_mode == "planner" else EGO_IDM_TYPE_ID
        rt.call(
            libsumo.vehicle.add,
            EGO_ID,
            ROUTE_ID,
            vtype,
            "now",
            str(ego.lane),
            f"{front:.3f}",
            f"{ego.speed:.3f}",
        )
        rt.call(libsumo.vehicle.moveTo, EGO_ID, self.network.lane_id(ego.lane), front)
        if self.ego_mode == "planner":
            rt.call(libsumo.vehicle.setSpeedMode, EGO_ID, 32)
            rt.call(libsumo.vehicle.setLaneChangeMode, EGO_ID, 0)
            rt.call(libsumo.vehicle.setSpeed, EGO_ID, ego.speed)
        rt.call(
            libsumo.vehicle.subscribeContext,
            EGO_ID,
            tc.CMD_GET_VEHICLE_VARIABLE,
            self._ctx_range,
            list(_VARS),
        )
        rt.call(libsumo.vehicle.subscribe, EGO_ID, list(_EGO_VARS))

    def close(self) -> None:
        """End the simulation (idempotent; the world can be reset again afterwards)."""
        self.runtime.close()

    def cleanup(self) -> None:
        """Close and remove temporary files."""
        self.runtime.cleanup()

    # -- state -------------------------------------------------------------------------------

    def final_positions(self) -> dict[str, float]:
        """Centre s [m] of the ego (key :data:`sim.traffic.EGO_ID`) and of every vehicle in SUMO
        or placed at the start, e.g. to judge a tactical scene at an episode's end. A placed
        vehicle no longer in SUMO has left the road at its end (SUMO teleports and removes
        nothing), so it is reported at ``road_length``."""
        rt = self.runtime
        out = {o.id: self.config.road_length for o in self.initial_vehicles}
        if rt.running:
            for vid in rt.call(libsumo.vehicle.getIDList):
                if vid != EGO_ID:
                    front = float(rt.call(libsumo.vehicle.getLanePosition, vid))
                    out[vid] = front - 0.5 * float(rt.call(libsumo.vehicle.getLength, vid))
        out[EGO_ID] = float(self.ego.s)
        return out

    @property
    def ego(self) -> EgoState:
        """The ego in the road frame (planner mode: measured position, commanded derivatives)."""
        return self._ego

    @property
    def objects(self) -> tuple[ObjectState, ...]:
        """Ground truth of every surrounding vehicle within sensor range + 20 m (Euclidean)."""
        return self._objects

    @property
    def ego_lane(self) -> int:
        """Lane of the ego's centre (-1 if off the road)."""
        return self.road.lane_of(self._ego.d)

    def _initial_read(self) -> None:
        """State right after a reset, from the placements themselves.

        (libsumo keeps context-subscription results across ``libsumo.load`` until the first
        step, so the subscription cannot be trusted before it.)
        """
        assert self.initial_ego is not None
        ego = self.initial_ego
        widths = {t.id: t.width for t in (*self.config.traffic.types, STEADY_TYPE)}
        self._objects = tuple(
            ObjectState(
                id=p.id,
                s=p.s,
                speed=p.speed,
                length=p.length,
                width=widths.get(p.type_id, 1.8),
                d=self.road.lane_center(p.lane),
            )
            for p in self.initial_vehicles
            if abs(p.s - ego.s) <= self._ctx_range
        )
        self._prev_d = {o.id: float(o.d) for o in self._objects if o.d is not None}

    def _read(self) -> None:
        """Ground truth after a step, from the context subscription's results."""
        rt = self.runtime
        res = rt.call(libsumo.vehicle.getContextSubscriptionResults, EGO_ID)
        if EGO_ID not in res:
            raise self._ego_lost()
        y0 = self.network.y_right_edge
        sizes, prev_d = self._sizes, self._prev_d
        new_d: dict[str, float] = {}
        objects: list[ObjectState] = []
        ego_vals = None
        pos_var, speed_var, angle_var = tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ANGLE
        for vid, vals in res.items():
            (x, y), speed, angle = vals[pos_var], vals[speed_var], vals[angle_var]
            size = sizes.get(vid)
            if size is None:
                size = sizes[vid] = (
                    float(rt.call(libsumo.vehicle.getLength, vid)),
                    float(rt.call(libsumo.vehicle.getWidth, vid)),
                )
            length, width = size
            # position = front bumper centre; heading from the navigational angle (90 = +x).
            theta = math.radians(90.0 - angle)
            half = 0.5 * length
            s, d = x - half * math.cos(theta), y - half * math.sin(theta) - y0
            if vid == EGO_ID:
                ego_vals = (s, d, speed)
                continue
            # Lateral speed from the last read (0 for a vehicle seen for the first time).
            prev = prev_d.get(vid)
            lat_speed = 0.0 if prev is None else (d - prev) / self._dt
            new_d[vid] = d
            objects.append(
                ObjectState(
                    id=vid, s=s, speed=max(speed, 0.0), length=length, width=width, d=d, lat_speed=lat_speed
                )
            )
        assert ego_vals is not None
        self._objects = tuple(objects)
        self._prev_d = new_d
        s, d, speed = ego_vals
        e = self._ego
        if self.ego_mode == "planner":
            self._ego = EgoState(
                s=s,
                d=d,
                speed=speed,
                accel=e.accel,
                lat_speed=e.lat_speed,
                lat_accel=e.lat_accel,
                length=EGO_LENGTH,
                width=EGO_WIDTH,
            )
        else:
            sub = rt.call(libsumo.vehicle.getSubscriptionResults, EGO_ID)
            accel = float(sub.get(tc.VAR_ACCELERATION, 0.0))
            lat_speed = float(sub.get(tc.VAR_SPEED_LAT, 0.0))
            self._ego = EgoState(
                s=s, d=d, speed=speed, accel=accel, lat_speed=lat_speed, length=EGO_LENGTH, width=EGO_WIDTH
            )

    # -- actuation ---------------------------------------------------------------------------

    def place_ego(
        self,
        s: float,
        d: float,
        speed: float,
        accel: float = 0.0,
        lat_speed: float = 0.0,
        lat_accel: float = 0.0,
    ) -> None:
        """Command the planner-driven ego to be at centre ``(s, d)`` [m] with ``speed`` [m/s]
        after the next step; the derivatives are kept as its state for the next plan.

        ``d`` is clamped to [w/2, road width - w/2] (w = ego width: the body stays on the
        road; an outward lateral speed and acceleration are zeroed there). See
        :meth:`_front_pose` for the lane handed to SUMO.
        """
        if self.ego_mode != "planner":
            raise self.runtime.fail("place_ego needs the planner-driven ego")
        speed = max(speed, 0.0)
        # The body stays on the road: d within [w/2, road width - w/2]; an outward lateral
        # motion is stopped there.
        lo, hi = 0.5 * EGO_WIDTH, self.road.width - 0.5 * EGO_WIDTH
        if d < lo or d > hi:
            d = min(max(d, lo), hi)
            if (d == lo and lat_speed < 0.0) or (d == hi and lat_speed > 0.0):
                lat_speed, lat_accel = 0.0, 0.0
        x, y, angle, lane = self._front_pose(s, d, speed, lat_speed)
        rt = self.runtime
        rt.call(libsumo.vehicle.moveToXY, EGO_ID, EDGE_ID, lane, x, y, angle, 2)
        rt.call(libsumo.vehicle.setSpeed, EGO_ID, speed)
        self._ego = EgoState(
            s=s,
            d=d,
            speed=speed,
            accel=accel,
            lat_speed=lat_speed,
            lat_accel=lat_accel,
            length=EGO_LENGTH,
            width=EGO_WIDTH,
        )

    def _front_pose(
        self, s: float, d: float, speed: float, lat_speed: float
    ) -> tuple[float, float, float, int]:
        """SUMO pose of the ego centred at ``(s, d)`` [m] moving at ``(speed, lat_speed)`` [m/s]:
        front-bumper ``x``, ``y`` [m], navigational angle [deg] and the lane index to hand to
        ``moveToXY``.

        SUMO places the *front bumper* and measures its lateral offset from the centre line of
        the lane passed (keepRoute=2 prefers that lane); when the offset reaches half the lane
        width plus half the vehicle width (2.5 m here) the vehicle is put off-road: it drops
        out of every lane, of the context subscription and of the others' perception. At low
        speed and high lateral speed the heading is large (30-50 deg at 1-3 m/s during a 3 s
        lane change), so the front bumper can lie 1-2.5 m beside the centre. The lane passed is
        therefore the lane of the front bumper itself, and the heading is limited so that the
        front bumper stays on the road.
        """
        theta = math.atan2(lat_speed, speed) if speed > 0.1 else 0.0
        half = 0.5 * EGO_LENGTH
        width = self.road.width
        d_front = d + half * math.sin(theta)
        if d_front > width:
            theta = math.asin(min((width - d) / half, 1.0))
        elif d_front < 0.0:
            theta = -math.asin(min(d / half, 1.0))
        d_front = d + half * math.sin(theta)
        x = s + half * math.cos(theta)
        y = self.network.y_of(d_front)
        angle = 90.0 - math.degrees(theta)
        lane = min(max(self.road.lane_of(d_front), 0), self.config.n_lanes - 1)
        return x, y, angle, lane

    def _ego_lost(self) -> EgoLostError:
        """The typed error for an ego that vanished from its own context subscription."""
        rt = self.runtime
        sc = self.scenario
        name, seed = (sc.name, sc.seed) if sc is not None else ("-", -1)
        e = self._ego
        if EGO_ID in rt.call(libsumo.vehicle.getIDList):
            lane_id = rt.call(libsumo.vehicle.getLaneID, EGO_ID)
            x, y = rt.call(libsumo.vehicle.getPosition, EGO_ID)
            what = (
                f"the ego went off the road in SUMO (lane {lane_id!r}, front bumper at x={x:.2f} m, "
                f"d={y - self.network.y_right_edge:.2f} m)"
            )
        else:
            what = "the ego vehicle left the simulation"
        return EgoLostError(name, seed, self.time, e.s, e.d, what)

    def drive(self, trajectory: Trajectory, elapsed: float = 0.0) -> None:
        """Command the ego to the state of ``trajectory`` at ``elapsed + step_length`` [s]
        (``elapsed`` > 0 when following a plan made ``elapsed`` seconds ago)."""
        t = elapsed + self._dt
        tr = trajectory
        s, d, speed, accel = tr.state_at(t)
        lat_speed = float(np.interp(t, tr.t, tr.lat_speed))
        lat_accel = float(np.interp(t, tr.t, tr.lat_accel))
        self.place_ego(s, d, speed, accel, lat_speed, lat_accel)

    def step(self) -> StepOutcome:
        """Advance SUMO by one step and read the new state."""
        rt = self.runtime
        rt.call(libsumo.simulationStep)
        self.time = rt.call(libsumo.simulation.getTime)
        collision_with: str | None = None
        others = 0
        for col in rt.call(libsumo.simulation.getCollisions):
            if col.collider == EGO_ID:
                collision_with = col.victim
            elif col.victim == EGO_ID:
                collision_with = col.collider
            else:
                others += 1
        self._read()
        if collision_with is None:
            collision_with = self._overlap()
        return StepOutcome(
            time=self.time,
            collision=collision_with is not None,
            collision_with=collision_with,
            other_collisions=others,
        )

    def _overlap(self) -> str | None:
        """Id of a vehicle whose footprint overlaps the ego's (None if none)."""
        e = self._ego
        for o in self._objects:
            assert o.d is not None
            if abs(o.s - e.s) < 0.5 * (o.length + e.length) and abs(o.d - e.d) < 0.5 * (o.width + e.width):
                return o.id
        return None
