"""Surrounding traffic: seeded random placement and insertion into SUMO.

Vehicles are placed on random lanes at random positions around the ego (random sequential
placement with a minimum bumper-to-bumper clearance), with desired speeds from a clipped
normal distribution and driver behaviours drawn from :attr:`TrafficConfig.types`. Each
starts at its desired speed or, when its leader is close, at the Krauss-style safe speed
behind that leader, so nobody has to brake hard in the first second.

SUMO delays an insertion that violates its safe gaps. We do not rely on it: every vehicle is
added and then forced onto its position with ``vehicle.moveTo`` (which skips the insertion
checks), and :func:`insert_vehicles` verifies that every requested vehicle is on the road.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import libsumo
import numpy as np

from sim.config import HighwayConfig, TrafficConfig, VehicleTypeSpec
from sim.errors import ScenarioError
from sim.network import ROUTE_ID, HighwayNetwork
from sim.sumo_runtime import SumoRuntime

EGO_ID = "ego"
"""SUMO id of the ego vehicle."""


@dataclass(frozen=True, slots=True)
class EgoPlacement:
    """Initial state of the ego."""

    lane: int
    """Lane index (0 = rightmost)."""
    s: float
    """Centre position [m]."""
    speed: float
    """Initial speed [m/s]."""


@dataclass(frozen=True, slots=True)
class VehiclePlacement:
    """Initial state of one surrounding vehicle."""

    id: str
    """SUMO vehicle id."""
    lane: int
    """Lane index (0 = rightmost)."""
    s: float
    """Centre position [m]."""
    speed: float
    """Initial speed [m/s]."""
    desired_speed: float
    """Desired (maximum) speed [m/s]."""
    type_id: str
    """SUMO vType id (one of the configured types, or "steady")."""
    length: float = 5.0
    """Vehicle length [m] (must match the vType)."""


def safe_follow_speed(v_leader: float, gap: float, decel: float, headway: float) -> float:
    """Largest speed [m/s] behind a leader at ``v_leader`` [m/s] with bumper ``gap`` [m] from
    which the follower can still stop behind it (Krauss/Gipps): -b tau + sqrt((b tau)^2 +
    v_l^2 + 2 b gap)."""
    bt = decel * headway
    return max(0.0, -bt + math.sqrt(bt * bt + v_leader * v_leader + 2.0 * decel * max(gap, 0.0)))


def random_ego(rng: np.random.Generator, config: HighwayConfig) -> EgoPlacement:
    """A random lane and initial speed for the ego at ``config.ego_start_s``."""
    t = config.traffic
    lane = int(rng.integers(0, config.n_lanes))
    speed = float(rng.uniform(t.ego_speed_min, t.ego_speed_max))
    return EgoPlacement(lane=lane, s=config.ego_start_s, speed=speed)


def _choose_type(rng: np.random.Generator, types: Sequence[VehicleTypeSpec]) -> VehicleTypeSpec:
    w = np.array([t.weight for t in types], dtype=np.float64)
    return types[int(rng.choice(len(types), p=w / w.sum()))]


def random_traffic(
    rng: np.random.Generator,
    n_vehicles: int,
    ego: EgoPlacement,
    config: HighwayConfig,
    scenario: str = "random",
    seed: int = -1,
    ego_length: float = 5.0,
) -> tuple[EgoPlacement, tuple[VehiclePlacement, ...]]:
    """``n_vehicles`` random vehicles around ``ego`` (see the module docs).

    Returns the ego (its speed capped at the safe speed behind its new leader, so that the
    start is never a forced emergency) and the vehicles.

    Raises:
        ScenarioError: when they do not fit into the placement window.
    """
    t: TrafficConfig = config.traffic
    pc = config.planner_config()
    min_distance, time_headway, min_thw = pc.min_distance, pc.time_headway, pc.min_thw
    lo, hi = ego.s - t.spawn_behind, ego.s + t.spawn_ahead
    # Per lane: list of (centre s, length); the ego occupies its lane.
    occupied: list[list[tuple[float, float]]] = [[] for _ in range(config.n_lanes)]
    # The ego occupies its lane with a larger clearance (encoded as a longer body).
    occupied[ego.lane].append((ego.s, ego_length + 2.0 * (t.ego_clearance - t.min_clearance)))
    placed: list[tuple[int, float, VehicleTypeSpec]] = []
    for _ in range(n_vehicles):
        vtype = _choose_type(rng, t.types)
        for _attempt in range(400):
            lane = int(rng.integers(0, config.n_lanes))
            s = float(rng.uniform(lo, hi))
            if all(abs(s - s2) >= 0.5 * (vtype.length + l2) + t.min_clearance for s2, l2 in occupied[lane]):
                occupied[lane].append((s, vtype.length))
                placed.append((lane, s, vtype))
                break
        else:
            raise ScenarioError(
                scenario,
                seed,
                f"cannot place {n_vehicles} vehicles with {t.min_clearance} m clearance in "
                f"[{lo:.0f}, {hi:.0f}] m on {config.n_lanes} lanes",
            )
    desired = np.clip(rng.normal(t.speed_mean, t.speed_std, size=len(placed)), t.speed_min, t.speed_max)

    # Initial speeds, lane by lane from the front: desired speed, or the safe speed behind the leader.
    out: list[VehiclePlacement] = []
    for lane in range(config.n_lanes):
        members = sorted(
            [(s, i) for i, (ln, s, _) in enumerate(placed) if ln == lane]
            + ([(ego.s, -1)] if lane == ego.lane else []),
            reverse=True,
        )
        lead_speed: float | None = None
        lead_rear = math.inf
        lead_is_ego = False
        for s, i in members:
            if i < 0:
                if lead_speed is not None:
                    gap = lead_rear - (ego.s + 0.5 * ego_length) - 2.0
                    capped = min(
                        ego.speed,
                        safe_follow_speed(lead_speed, gap, 4.5, t.start_headway),
                        (gap + 2.0) / (2.0 * min_thw),
                    )
                    ego = EgoPlacement(lane=ego.lane, s=ego.s, speed=capped)
                lead_speed, lead_rear = ego.speed, ego.s - 0.5 * ego_length
                lead_is_ego = True
                continue
            _, _, vtype = placed[i]
            v = float(desired[i])
            if lead_speed is not None:
                gap = lead_rear - (s + 0.5 * vtype.length) - vtype.min_gap
                v = min(v, safe_follow_speed(lead_speed, gap, vtype.decel, t.start_headway))
                if lead_is_ego:
                    # The planner wants its follower d0 + h * v_f behind (plus 2 m of margin).
                    bumper = lead_rear - (s + 0.5 * vtype.length)
                    v = min(v, max(bumper - min_distance - 2.0, 0.0) / time_headway)
            lead_is_ego = False
            out.append(
                VehiclePlacement(
                    id=f"v{i}",
                    lane=lane,
                    s=s,
                    speed=v,
                    desired_speed=float(desired[i]),
                    type_id=vtype.id,
                    length=vtype.length,
                )
            )
            lead_speed, lead_rear = v, s - 0.5 * vtype.length
    out.sort(key=lambda p: int(p.id[1:]))
    return ego, tuple(out)


def insert_vehicles(
    runtime: SumoRuntime,
    network: HighwayNetwork,
    vehicles: Sequence[VehiclePlacement],
) -> None:
    """Add ``vehicles`` to SUMO at their exact positions and speeds (insertion checks skipped).

    Raises:
        SumoError: when SUMO rejects a vehicle or a vehicle is not on the road afterwards.
    """
    for p in vehicles:
        front = p.s + 0.5 * p.length
        runtime.call(
            libsumo.vehicle.add,
            p.id,
            ROUTE_ID,
            p.type_id,
            "now",
            str(p.lane),
            f"{front:.3f}",
            f"{p.speed:.3f}",
        )
        runtime.call(libsumo.vehicle.moveTo, p.id, network.lane_id(p.lane), front)
        runtime.call(libsumo.vehicle.setMaxSpeed, p.id, p.desired_speed)
    on_road = set(runtime.call(libsumo.vehicle.getIDList))
    missing = [p.id for p in vehicles if p.id not in on_road]
    if missing:
        raise runtime.fail(
            f"{len(missing)} of {len(vehicles)} vehicles are not on the road after insertion: {missing[:5]}"
        )
