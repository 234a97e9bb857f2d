"""The lanelet network along the ego's route as the planner's road, and what the planner
perceives of a CommonRoad scenario at one time step.

Road (an approximation): the route is the chain of lanelets from the ego's lanelet along
successors towards the goal (one predecessor chain behind it); its centre line, as a
:class:`~gapplanner.reference_path.ReferencePath` smoothed over :data:`CENTRE_SMOOTHING` (the
recorded maps' polylines wiggle by centimetres, which would read as curvature), moved right by
``(k + 1/2) w`` (``k`` same-direction lanelets to the right of the ego's lanelet, ``w`` the
median lanelet width of the chain), is the reference path: the right edge of lane 0 of a
:class:`~gapplanner.curved_road.CurvedRoad`. So the planner's curvature check (lateral
acceleration ``kappa s_dot^2 (1 - kappa d) + d_ddot`` and path curvature,
:mod:`gapplanner.curvature`) applies on a curved route. Lane ``j`` exists along a chain lanelet
when that lanelet has a same-direction neighbour ``j - k`` lanes to its side; the road's
``lane_extents`` are each lane's first to last such ``s`` (unbounded where the lane runs to an
end of the route: no wall where the map ends), and :func:`perceive` adds the road's
``lane_boundary_obstacles`` (trimmed clear of the ego and the vehicles) before and after them,
and a standing obstacle over any stretch inside them where the lane is missing. Lanes right of
the ego lanelet's rightmost neighbour (a ramp that starts later) are not represented.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gapplanner.curved_road import CurvedRoad
from gapplanner.errors import PlannerInputError
from gapplanner.integrations.commonroad_projection import RouteProjection
from gapplanner.integrations.commonroad_vehicle import VehicleParameters
from gapplanner.records import EgoState, ObjectState
from gapplanner.reference_path import ReferencePath

FloatArray = NDArray[np.float64]

BEHIND = 100.0
"""Route length kept behind the ego's lanelet, so vehicles behind it are seen [m]."""
AHEAD = 400.0
"""Route length added past the goal lanelet (or past the ego without a goal position) [m]."""
CENTRE_SMOOTHING = 80.0
"""Smoothing wavelength of the route's centre line [m] (``ReferencePath.from_polyline``'s
``smoothing``): on the exiD routes it moves the line by at most 0.1 m and turns the polylines'
curvature noise (up to 3.8e-3 1/m, i.e. 3.8 m/s^2 at 32 m/s) into the road's (below 6e-4 1/m)."""


class CommonRoadInputError(PlannerInputError):
    """A CommonRoad scenario or planning problem the adapter cannot drive (``field`` names it)."""


@dataclass(frozen=True, slots=True)
class RouteRoad:
    """The planner's road along the ego's route."""

    reference: ReferencePath
    """Right edge of lane 0: ``s`` runs along it, ``d`` is the offset to its left [m]."""
    road: CurvedRoad
    """Lanes of equal width in the (s, d) frame along ``reference``, 0 the rightmost."""
    lane_extents: tuple[tuple[tuple[float, float], ...], ...]
    """Per lane, the ``s`` intervals where it exists [m]."""
    lanelet_ids: tuple[int, ...]
    """The route's lanelet chain (the ego's lane), in driving order."""
    ego_lane: int
    """Lane of the ego lanelet."""
    goal_lanes: tuple[int, ...]
    """Lanes of the goal position; empty without one."""
    goal_s: float | None
    """``s`` of the goal position's centre [m]; ``None`` without one."""
    goal_length: float = math.inf
    """Extent of the goal position along ``s`` [m] (its vertices' ``s`` range; inf without one)."""
    projection: RouteProjection | None = None
    """The fast projection of ``reference`` (``build_route_road`` always makes it; ``None``:
    ``reference.project``)."""

    def project(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(s, d, heading)`` of the points ``xy`` (n, 2) [m] on ``reference``, each (n,):
        tabulated (exact on a straight reference, within 1e-5 m of ``reference.project`` on
        the exiD routes; :mod:`~gapplanner.integrations.commonroad_projection`)."""
        if self.projection is not None:
            return self.projection.project(xy)
        s, d = self.reference.project(xy)
        return s, d, self.reference.heading(s)

    def lane_exists(self, lane: int, s: float) -> bool:
        """Whether ``lane`` exists at ``s`` [m]."""
        return any(a <= s <= b for a, b in self.lane_extents[lane])


def only_problem(problems: Any) -> Any:
    if hasattr(problems, "planning_problem_dict"):
        values = list(problems.planning_problem_dict.values())
        if not values:
            raise CommonRoadInputError("planning_problem", "the planning problem set is empty")
        return values[0]
    if problems is None or not hasattr(problems, "initial_state"):
        raise CommonRoadInputError("planning_problem", f"must be a PlanningProblem(Set), got {problems!r}")
    return problems


def _shape_centre(shape: Any) -> FloatArray | None:
    """Centre of a goal shape (polygon, rectangle, circle or group), ``None`` without one."""
    if shape is None:
        return None
    if hasattr(shape, "shapes"):
        centres = [c for c in (_shape_centre(s) for s in shape.shapes) if c is not None]
        return np.mean(centres, axis=0) if centres else None
    if hasattr(shape, "vertices"):
        v = np.asarray(shape.vertices, dtype=np.float64)
        if v.shape[0] > 1 and np.allclose(v[0], v[-1]):
            v = v[:-1]
        return np.asarray(v.mean(axis=0))
    centre = shape.center
    if hasattr(centre, "x"):
        return np.array([float(centre.x), float(centre.y)])
    return np.asarray(centre, dtype=np.float64)


def _goal_centre(problem: Any) -> FloatArray | None:
    for state in problem.goal.state_list:
        if getattr(state, "position", None) is not None:
            return _shape_centre(state.position)
    return None


def _goal_vertices(problem: Any) -> FloatArray | None:
    """Vertices (n, 2) of the goal position's polygon(s), ``None`` without any."""
    for state in problem.goal.state_list:
        shape = getattr(state, "position", None)
        if shape is None:
            continue
        shapes = list(shape.shapes) if hasattr(shape, "shapes") else [shape]
        points = [np.asarray(sh.vertices, dtype=np.float64) for sh in shapes if hasattr(sh, "vertices")]
        return np.concatenate(points) if points else None
    return None


def _neighbours(network: Any, lanelet: Any, side: str) -> list[Any]:
    """Same-direction lanelets to ``side`` ("left"/"right") of ``lanelet``, nearest first."""
    out: list[Any] = []
    current = lanelet
    while True:
        adj = getattr(current, f"adj_{side}")
        if adj is None or not getattr(current, f"adj_{side}_same_direction"):
            return out
        current = network.find_lanelet_by_id(adj)
        if current is None:
            return out
        out.append(current)


def _route_ids(network: Any, start: Any, goal_xy: FloatArray | None) -> list[int]:
    """The lanelet chain from ``start`` along successors: towards the goal's lane (or one of its
    neighbours) when one is reachable, then on for :data:`AHEAD` m; behind it one predecessor
    chain of :data:`BEHIND` m."""
    targets: set[int] = set()
    if goal_xy is not None:
        for lid in network.find_lanelet_by_position([goal_xy])[0]:
            lanelet = network.find_lanelet_by_id(lid)
            targets.add(lid)
            targets.update(
                n.lanelet_id for side in ("left", "right") for n in _neighbours(network, lanelet, side)
            )

    def search(lid: int, depth: int, seen: frozenset[int]) -> list[int] | None:
        if lid in targets:
            return [lid]
        if depth > 40:
            return None
        for nxt in network.find_lanelet_by_id(lid).successor:
            if nxt not in seen:
                path = search(nxt, depth + 1, seen | {nxt})
                if path is not None:
                    return [lid, *path]
        return None

    chain = search(start.lanelet_id, 0, frozenset({start.lanelet_id})) if targets else None
    chain = chain or [start.lanelet_id]
    run = 0.0
    while network.find_lanelet_by_id(chain[-1]).successor and run < AHEAD:
        nxt = network.find_lanelet_by_id(chain[-1]).successor[0]
        if nxt in chain:
            break
        chain.append(nxt)
        run += _polyline_length(network.find_lanelet_by_id(nxt).center_vertices)
    back = 0.0
    while network.find_lanelet_by_id(chain[0]).predecessor and back < BEHIND:
        prev = network.find_lanelet_by_id(chain[0]).predecessor[0]
        if prev in chain:
            break
        chain.insert(0, prev)
        back += _polyline_length(network.find_lanelet_by_id(prev).center_vertices)
    return chain


def _polyline_length(xy: Any) -> float:
    p = np.asarray(xy, dtype=np.float64)
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def _start_lanelet(network: Any, position: FloatArray, orientation: float) -> Any:
    found = network.find_lanelet_by_position([position])[0]
    if not found:
        raise CommonRoadInputError(
            "planning_problem.initial_state.position", f"{position.tolist()} lies on no lanelet"
        )
    for lid in found:
        lanelet = network.find_lanelet_by_id(lid)
        c = np.asarray(lanelet.center_vertices, dtype=np.float64)
        i = int(np.argmin(np.sum((c - position) ** 2, axis=1)))
        j = min(i + 1, c.shape[0] - 1)
        i = j - 1
        direction = math.atan2(float(c[j, 1] - c[i, 1]), float(c[j, 0] - c[i, 0]))
        if math.cos(direction - orientation) > 0.0:
            return lanelet
    raise CommonRoadInputError(
        "lanelet_network",
        f"no lanelet at the ego position {position.tolist()} runs along its heading {orientation:.3f} rad",
    )


def build_route_road(scenario: Any, planning_problem: Any) -> RouteRoad:
    """The planner's road along the ego's route (module docstring).

    Raises:
        CommonRoadInputError: no planning problem, the ego on no lanelet, no lanelet along the
            ego's heading.
    """
    problem = only_problem(planning_problem)
    network = scenario.lanelet_network
    init = problem.initial_state
    position = np.asarray(init.position, dtype=np.float64)
    start = _start_lanelet(network, position, float(init.orientation))
    goal_xy = _goal_centre(problem)
    chain = _route_ids(network, start, goal_xy)
    lanelets = [network.find_lanelet_by_id(lid) for lid in chain]
    widths = [
        float(np.median(np.hypot(*(np.asarray(ll.left_vertices) - np.asarray(ll.right_vertices)).T)))
        for ll in lanelets
    ]
    lane_width = float(np.median(widths))
    right_of_ego = len(_neighbours(network, start, "right"))
    centre = np.concatenate(
        [np.asarray(ll.center_vertices, dtype=np.float64)[(1 if i else 0) :] for i, ll in enumerate(lanelets)]
    )
    keep = np.concatenate([[True], np.hypot(*np.diff(centre, axis=0).T) > 1e-6])
    centre = centre[keep]
    centre_path = ReferencePath.from_polyline(centre, resample_step=1.0, smoothing=CENTRE_SMOOTHING)
    offset = (right_of_ego + 0.5) * lane_width
    knots = np.linspace(0.0, centre_path.length, max(2, math.ceil(centre_path.length) + 1))
    reference = ReferencePath.from_polyline(centre_path.to_cartesian(knots, -offset), resample_step=1.0)
    # Lane extents along the chain.
    n_lanes = right_of_ego + 1
    per_lanelet: list[tuple[float, float, set[int]]] = []
    s0 = 0.0
    for ll in lanelets:
        length = _polyline_length(ll.center_vertices)
        rights, lefts = len(_neighbours(network, ll, "right")), len(_neighbours(network, ll, "left"))
        lanes = {j for j in range(right_of_ego - rights, right_of_ego + lefts + 1) if j >= 0}
        n_lanes = max(n_lanes, right_of_ego + lefts + 1)
        per_lanelet.append((s0, s0 + length, lanes))
        s0 += length
    scale = reference.length / max(s0, 1e-9)  # lanelet lengths vs the offset line's arc length
    extents: list[tuple[tuple[float, float], ...]] = []
    for lane in range(n_lanes):
        intervals: list[list[float]] = []
        for a, b, lanes in per_lanelet:
            if lane not in lanes:
                continue
            if intervals and abs(intervals[-1][1] - a * scale) < 1e-6:
                intervals[-1][1] = b * scale
            else:
                intervals.append([a * scale, b * scale])
        extents.append(tuple((a, b) for a, b in intervals))
    road = CurvedRoad(reference, lane_width, tuple(_hull(e, reference.length) for e in extents))
    goal_lanes: tuple[int, ...] = ()
    goal_s: float | None = None
    if goal_xy is not None:
        gs, gd = reference.project(goal_xy[None, :])
        goal_s = float(gs[0])
        lane = road.lane_of(float(gd[0]))
        goal_lanes = (lane,) if lane >= 0 else ()
    goal_length = math.inf
    vertices = _goal_vertices(problem)
    if vertices is not None:
        vs, _ = reference.project(vertices)
        goal_length = float(vs.max() - vs.min())
    return RouteRoad(
        reference=reference,
        road=road,
        lane_extents=tuple(extents),
        lanelet_ids=tuple(chain),
        ego_lane=right_of_ego,
        goal_lanes=goal_lanes,
        goal_s=goal_s,
        goal_length=goal_length,
        projection=RouteProjection.of(reference),
    )


def _hull(intervals: tuple[tuple[float, float], ...], length: float) -> tuple[float, float]:
    """First to last ``s`` of a lane's intervals [m], unbounded at an end of the route (0 or
    ``length``): the map ends there, not the lane."""
    a, b = min(i[0] for i in intervals), max(i[1] for i in intervals)
    return (-math.inf if a <= 1e-6 else a, math.inf if b >= length - 1e-6 else b)


@dataclass(frozen=True, slots=True, eq=False)
class ObstacleTable:
    """The scenario's obstacles as arrays indexed by time step, read once per run so that
    perception at one step is a few array lookups. :func:`perceive` reads rows ``k`` and
    ``k - 1`` only; nothing else of the recording reaches the planner."""

    ids: tuple[str, ...]
    """Obstacle ids, shape (m,)."""
    length: FloatArray
    """Body lengths, shape (m,) [m]."""
    width: FloatArray
    """Body widths, shape (m,) [m]."""
    first_step: int
    """Time step of row 0."""
    position: FloatArray
    """Centre positions, shape (T, m, 2) [m]; NaN where an obstacle is not recorded."""
    velocity: FloatArray
    """Recorded speeds, shape (T, m) [m/s]; NaN where not recorded."""
    orientation: FloatArray
    """Recorded yaw, shape (T, m) [rad]; NaN where not recorded."""
    dt: float
    """Scenario time step [s]."""

    @classmethod
    def from_scenario(cls, scenario: Any) -> ObstacleTable:
        """Every dynamic and static obstacle of ``scenario``.

        Raises:
            CommonRoadInputError: an obstacle without a rectangular shape (``length``/``width``).
        """
        obstacles = [*scenario.dynamic_obstacles, *scenario.static_obstacles]
        for obstacle in obstacles:
            shape = obstacle.obstacle_shape
            if shape is None or not (hasattr(shape, "length") and hasattr(shape, "width")):
                raise CommonRoadInputError(
                    f"obstacle {obstacle.obstacle_id}.obstacle_shape", f"must be a rectangle, got {shape!r}"
                )
        rows: dict[int, list[tuple[int, Any]]] = {}
        for j, obstacle in enumerate(obstacles):
            states = [obstacle.initial_state]
            prediction = getattr(obstacle, "prediction", None)
            if prediction is not None and hasattr(prediction, "trajectory"):
                states += list(prediction.trajectory.state_list)
            for state in states:
                if getattr(state, "position", None) is not None:
                    rows.setdefault(int(state.time_step), []).append((j, state))
        first = min(rows) if rows else 0
        last = max(rows) if rows else 0
        m, steps = len(obstacles), last - first + 1
        position = np.full((steps, m, 2), np.nan)
        velocity = np.full((steps, m), np.nan)
        orientation = np.full((steps, m), np.nan)
        for k, entries in rows.items():
            for j, state in entries:
                position[k - first, j] = np.asarray(state.position, dtype=np.float64)
                velocity[k - first, j] = float(getattr(state, "velocity", 0.0) or 0.0)
                orientation[k - first, j] = float(getattr(state, "orientation", 0.0) or 0.0)
        # a static obstacle stands at its place at every step
        for j, obstacle in enumerate(obstacles):
            if getattr(obstacle, "prediction", None) is None and steps:
                position[:, j] = np.asarray(obstacle.initial_state.position, dtype=np.float64)
                velocity[:, j] = 0.0
                orientation[:, j] = float(getattr(obstacle.initial_state, "orientation", 0.0) or 0.0)
        return cls(
            ids=tuple(str(o.obstacle_id) for o in obstacles),
            length=np.array([float(o.obstacle_shape.length) for o in obstacles]),
            width=np.array([float(o.obstacle_shape.width) for o in obstacles]),
            first_step=first,
            position=position,
            velocity=velocity,
            orientation=orientation,
            dt=float(scenario.dt),
        )

    def row(self, time_step: int) -> int | None:
        """Row of ``time_step``, ``None`` outside the recording."""
        r = time_step - self.first_step
        return r if 0 <= r < self.position.shape[0] else None


def perceive(
    table: ObstacleTable,
    route: RouteRoad,
    time_step: int,
    ego_xy: FloatArray,
    ego_s: float,
    sensor_range: float,
) -> list[ObjectState]:
    """The obstacles the planner sees at ``time_step``: their state at that step only (never
    their recorded future; speed and heading from the displacement since the previous step, as a
    tracker estimates them, the recorded velocity and yaw at an obstacle's first step), within
    ``sensor_range`` [m] of the ego (at ``ego_xy`` (2,), ``ego_s`` along the road), on the
    route's lanes and moving along it, projected onto the road frame; plus virtual standing
    obstacles closing the lanes where they do not exist.
    """
    centre = np.asarray(ego_xy, dtype=np.float64)
    _, objects = _perceived(table, route, time_step, centre, ego_s, sensor_range)
    return objects + _closures(route, ego_s, sensor_range, objects)


def observe(
    table: ObstacleTable,
    route: RouteRoad,
    time_step: int,
    ego: tuple[FloatArray, float, float, float, float],
    params: VehicleParameters,
    sensor_range: float,
) -> tuple[EgoState, list[ObjectState]]:
    """:func:`ego_state` and :func:`perceive` in one compiled pass over the ego and the
    obstacles (``RouteProjection.perceive_row``). ``ego`` is (centre (2,) [m], orientation
    [rad], speed [m/s], acceleration [m/s^2], lateral acceleration [m/s^2])."""
    projected, objects = _perceived(table, route, time_step, ego[0], math.nan, sensor_range)
    state = _ego(route, float(projected[0]), float(projected[1]), float(projected[2]), ego, params)
    around: list[EgoState | ObjectState] = [state, *objects]
    return state, objects + _closures(route, state.s, sensor_range, around)


def _perceived(
    table: ObstacleTable,
    route: RouteRoad,
    time_step: int,
    centre: FloatArray,
    ego_s: float,
    sensor_range: float,
) -> tuple[FloatArray, list[ObjectState]]:
    """The ego centre's ``(s, d, heading)`` (3,) and the obstacles perceived at ``time_step``
    (``RouteProjection.perceive_row``; ``ego_s`` NaN: the centre's projection decides the
    sensor window)."""
    projection = route.projection or RouteProjection.of(route.reference)
    r = table.row(time_step)
    m = len(table.ids) if r is not None else 0
    if m == 0 or r is None:
        now = previous = np.zeros((0, 2))
        recorded = (np.zeros(0), np.zeros(0))
    else:
        now = table.position[r]
        previous = table.position[r - 1] if r > 0 else np.full((m, 2), np.nan)
        recorded = (table.velocity[r], table.orientation[r])
    road = route.road
    projected, columns, values = projection.perceive_row(
        now, previous, recorded, centre, ego_s, sensor_range, table.dt, (road.lane_width, road.n_lanes)
    )
    ids, length, width = table.ids, table.length.tolist(), table.width.tolist()
    objects = [
        ObjectState(id=ids[j], s=s, d=d, speed=u, lat_speed=lat, length=length[j], width=width[j])
        for j, (s, d, u, lat) in zip(columns.tolist(), values.tolist(), strict=True)
    ]
    return projected, objects


def _closures(
    route: RouteRoad, ego_s: float, sensor_range: float, around: Sequence[EgoState | ObjectState]
) -> list[ObjectState]:
    """Standing virtual obstacles closing every lane where it does not exist within the sensor
    window: the road's ``lane_boundary_obstacles`` before a lane starts and after it ends
    (trimmed clear of the bodies in ``around``), and one over every stretch between two of a
    lane's intervals (a lane that ends and starts again along the route)."""
    lo, hi = ego_s - sensor_range, ego_s + sensor_range
    near = _near_closed(route, lo, hi, around)
    out = [] if near is None else route.road.lane_boundary_obstacles(lo, hi, around=near)
    for lane, intervals in enumerate(route.lane_extents):
        ordered = sorted(intervals)
        for i, ((_, a), (b, _)) in enumerate(itertools.pairwise(ordered)):
            a, b = max(a, lo), min(b, hi)
            if b - a < 0.5:
                continue
            out.append(
                ObjectState(
                    id=f"closed-lane-{lane}-{i}",
                    s=0.5 * (a + b),
                    d=route.road.lane_center(lane),
                    speed=0.0,
                    length=b - a,
                    width=0.9 * route.road.lane_width,
                )
            )
    return out


def _near_closed(
    route: RouteRoad, lo: float, hi: float, around: Sequence[EgoState | ObjectState]
) -> list[EgoState | ObjectState] | None:
    """The bodies of ``around`` whose extent along ``s`` overlaps a stretch of the window
    ``[lo, hi]`` [m] where a lane does not exist (before its start, after its end): the only
    ones ``CurvedRoad.lane_boundary_obstacles`` trims its obstacles against, so it gives the
    same obstacles for them as for all of ``around``, without reading every body. ``None``
    when every lane exists over the whole window (it gives no obstacle then)."""
    stretches = []
    for start, end in route.road.lane_extents:
        if start > lo:
            stretches.append((lo, min(start, hi)))
        if end < hi:
            stretches.append((max(end, lo), hi))
    if not stretches:
        return None
    return [
        body
        for body in around
        if any(body.s - 0.5 * body.length < b and body.s + 0.5 * body.length > a for a, b in stretches)
    ]


def ego_state(
    route: RouteRoad,
    centre_xy: FloatArray,
    orientation: float,
    velocity: float,
    accel: float,
    params: VehicleParameters,
    lat_accel: float = 0.0,
) -> EgoState:
    """The ego in the road frame from its Cartesian centre state; ``lat_accel`` [m/s^2] is the
    lateral acceleration it is executing (the plan's at this time: a receding-horizon loop that
    restarted every plan at 0 would never stop a lateral motion)."""
    centre = np.asarray(centre_xy, dtype=np.float64)
    s, d, heading = route.project(centre[None, :])
    return _ego(
        route,
        float(s[0]),
        float(d[0]),
        float(heading[0]),
        (centre, orientation, velocity, accel, lat_accel),
        params,
    )


def _ego(
    route: RouteRoad,
    s: float,
    d: float,
    road_heading: float,
    ego: tuple[FloatArray, float, float, float, float],
    params: VehicleParameters,
) -> EgoState:
    """The ego's road-frame state from its projection (``s``, ``d``, the road's heading there)."""
    _, orientation, velocity, accel, lat_accel = ego
    rel = orientation - road_heading
    edge = route.road.n_lanes * route.road.lane_width
    return EgoState(
        s=s,
        d=min(max(d, 0.01), edge - 0.01),  # the road model is narrower than the lanelets
        speed=max(0.0, velocity * math.cos(rel)),
        lat_speed=velocity * math.sin(rel),
        accel=accel * math.cos(rel),
        lat_accel=lat_accel,
        length=params.length,
        width=params.width,
    )
