"""Input validation: turns user records into checked arrays or raises one typed error.

Every check names the offending field (``ego.speed``, ``objects[3].s``, ...), so a caller
never sees a numpy or solver traceback for bad input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, FloatArray, ObjectState
from gapplanner.road import Road

_EGO_FIELDS = ("s", "d", "speed", "accel", "lat_speed", "lat_accel", "length", "width")
_OBJECT_FIELDS = ("s", "speed", "length", "width")


@dataclass(frozen=True, slots=True, eq=False)
class Scene:
    """A validated planning input: the ego and the objects as arrays (``n`` objects)."""

    ego: EgoState
    ego_lane: int
    """Lane containing the ego's centre."""
    objects: tuple[ObjectState, ...]
    ids: tuple[str, ...]
    s: FloatArray
    """Centre positions, shape (n,) [m]."""
    d: FloatArray
    """Lateral offsets, shape (n,) [m] (the lane centre when only the lane was given)."""
    speed: FloatArray
    """Speeds, shape (n,) [m/s]."""
    length: FloatArray
    """Lengths, shape (n,) [m]."""
    width: FloatArray
    """Widths, shape (n,) [m]."""
    lane: NDArray[np.int64]
    """Primary lane of each object, shape (n,)."""
    in_lane: NDArray[np.bool_]
    """Lane occupancy, shape (n, n_lanes): the primary lane, plus a neighbour lane the body
    overlaps by more than the occupancy margin (a vehicle in the middle of a lane change)."""

    @property
    def n(self) -> int:
        """Number of objects."""
        return len(self.ids)


def validate_ego(ego: EgoState, road: Road) -> int:
    """Check the ego state; return the lane containing its centre."""
    if not isinstance(ego, EgoState):
        raise PlannerInputError("ego", f"must be an EgoState, got {type(ego).__name__}")
    for name in _EGO_FIELDS:
        value = getattr(ego, name)
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise PlannerInputError(f"ego.{name}", f"must be a finite number, got {value!r}")
    if ego.speed < 0.0:
        raise PlannerInputError("ego.speed", f"must be >= 0, got {ego.speed!r}")
    if ego.length <= 0.0 or ego.width <= 0.0:
        raise PlannerInputError("ego.length" if ego.length <= 0 else "ego.width", "must be > 0")
    lane = road.lane_of(ego.d)
    if lane < 0:
        raise PlannerInputError("ego.d", f"{ego.d!r} m lies off the road")
    return lane


def _object_lane(i: int, obj: ObjectState, road: Road) -> tuple[int, float]:
    """Primary lane and lateral offset of one object (validated)."""
    if obj.lane is not None:
        if not isinstance(obj.lane, int | np.integer) or not 0 <= int(obj.lane) < road.n_lanes:
            raise PlannerInputError(f"objects[{i}].lane", f"unknown lane {obj.lane!r}")
        lane = int(obj.lane)
        if obj.d is None:
            return lane, road.lane_center(lane)
    if obj.d is None:
        raise PlannerInputError(f"objects[{i}]", "needs d or lane")
    if not isinstance(obj.d, int | float) or not math.isfinite(obj.d):
        raise PlannerInputError(f"objects[{i}].d", f"must be a finite number, got {obj.d!r}")
    lane_of_d = road.lane_of(obj.d)
    if lane_of_d < 0:
        raise PlannerInputError(f"objects[{i}].d", f"{obj.d!r} m lies off the road")
    return (int(obj.lane) if obj.lane is not None else lane_of_d), float(obj.d)


def _first_overlap(
    s: FloatArray, d: FloatArray, length: FloatArray, width: FloatArray
) -> tuple[int, int] | None:
    """Indices (i, j), i < j, of the first pair of overlapping bodies, else ``None``."""
    n = s.shape[0]
    if n < 2:
        return None
    ds = np.abs(s[:, None] - s[None, :]) < 0.5 * (length[:, None] + length[None, :])
    dd = np.abs(d[:, None] - d[None, :]) < 0.5 * (width[:, None] + width[None, :])
    hit = np.triu(ds & dd, k=1)
    if not hit.any():
        return None
    i, j = np.argwhere(hit)[0]
    return int(i), int(j)


def validate_inputs(
    ego: EgoState, objects: Sequence[ObjectState], road: Road, occupancy_margin: float = 0.1
) -> Scene:
    """Validate the planning input and return it as a :class:`Scene`.

    Raises :class:`PlannerInputError` naming the field for NaN/inf values, negative speeds,
    non-positive sizes, unknown lanes, duplicate ids and overlapping vehicles (ego included).
    """
    ego_lane = validate_ego(ego, road)
    if isinstance(objects, ObjectState) or not isinstance(objects, Sequence):
        raise PlannerInputError("objects", "must be a sequence of ObjectState")
    objs = tuple(objects)
    n = len(objs)
    for i, obj in enumerate(objs):
        if not isinstance(obj, ObjectState):
            raise PlannerInputError(f"objects[{i}]", f"must be an ObjectState, got {type(obj).__name__}")
    try:
        table = np.array([[getattr(o, f) for f in _OBJECT_FIELDS] for o in objs], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        where = next(
            (i, f)
            for i, o in enumerate(objs)
            for f in _OBJECT_FIELDS
            if not isinstance(getattr(o, f), int | float)
        )
        raise PlannerInputError(f"objects[{where[0]}].{where[1]}", "must be a number") from exc
    table = table.reshape(n, len(_OBJECT_FIELDS))
    if not np.isfinite(table).all():
        i, k = np.argwhere(~np.isfinite(table))[0]
        raise PlannerInputError(f"objects[{i}].{_OBJECT_FIELDS[k]}", "must be finite")
    s, speed, length, width = (table[:, k].copy() for k in range(len(_OBJECT_FIELDS)))
    for name, arr, lower_ok in (
        ("speed", speed, True),
        ("length", length, False),
        ("width", width, False),
    ):
        bad = arr < 0.0 if lower_ok else arr <= 0.0
        if bad.any():
            i = int(np.argmax(bad))
            raise PlannerInputError(f"objects[{i}].{name}", f"must be {'>=' if lower_ok else '>'} 0")
    ids = tuple(o.id for o in objs)
    seen: dict[str, int] = {}
    for i, oid in enumerate(ids):
        if not isinstance(oid, str) or not oid:
            raise PlannerInputError(f"objects[{i}].id", "must be a non-empty string")
        if oid in seen:
            raise PlannerInputError(f"objects[{i}].id", f"duplicate id {oid!r} (also objects[{seen[oid]}])")
        seen[oid] = i
    lanes_and_d = [_object_lane(i, o, road) for i, o in enumerate(objs)]
    lane = np.array([ld[0] for ld in lanes_and_d], dtype=np.int64)
    d = np.array([ld[1] for ld in lanes_and_d], dtype=np.float64)

    # Overlaps, ego included as the last body.
    all_s = np.append(s, ego.s)
    all_d = np.append(d, ego.d)
    pair = _first_overlap(all_s, all_d, np.append(length, ego.length), np.append(width, ego.width))
    if pair is not None:
        i, j = pair
        other = "the ego" if j == n else f"objects[{j}] ({ids[j]!r})"
        raise PlannerInputError(f"objects[{i}]", f"{ids[i]!r} overlaps {other}")

    in_lane = np.zeros((n, road.n_lanes), dtype=np.bool_)
    if n:
        in_lane[np.arange(n), lane] = True
        for i in range(n):
            for extra in road.lanes_overlapped(float(d[i]), float(width[i]), occupancy_margin):
                in_lane[i, extra] = True
    return Scene(
        ego=ego,
        ego_lane=ego_lane,
        objects=objs,
        ids=ids,
        s=s,
        d=d,
        speed=speed,
        length=length,
        width=width,
        lane=lane,
        in_lane=in_lane,
    )


def objects_from_arrays(
    ids: Sequence[str],
    s: FloatArray,
    d: FloatArray,
    speed: FloatArray,
    length: FloatArray | float = 5.0,
    width: FloatArray | float = 1.8,
) -> tuple[ObjectState, ...]:
    """Build objects from column arrays of shape (n,), checking the shapes agree."""
    n = len(ids)
    cols: dict[str, FloatArray] = {}
    for name, value in (("s", s), ("d", d), ("speed", speed), ("length", length), ("width", width)):
        arr = (
            np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
            if np.ndim(value) == 0
            else np.asarray(value, dtype=np.float64)
        )
        if arr.shape != (n,):
            raise PlannerInputError(name, f"must have shape ({n},) like ids, got {arr.shape}")
        cols[name] = arr
    return tuple(
        ObjectState(
            id=str(ids[i]),
            s=float(cols["s"][i]),
            d=float(cols["d"][i]),
            speed=float(cols["speed"][i]),
            length=float(cols["length"][i]),
            width=float(cols["width"][i]),
        )
        for i in range(n)
    )
