"""Input validation: turns user records into checked arrays or raises one typed error.

Every check names the offending field (``ego.speed``, ``objects[3].s``, ...), so a caller
never sees a numpy or solver traceback for bad input.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, FloatArray, ObjectState
from gapplanner.road import Road, lane_of_many, overlap_matrix

_EGO_FIELDS = ("s", "d", "speed", "accel", "lat_speed", "lat_accel", "length", "width")
_OBJECT_FIELDS = ("s", "speed", "length", "width")
_OBJECT_GETTER = operator.attrgetter(*_OBJECT_FIELDS, "d", "lane", "id", "lat_speed")
"""One object's (s, speed, length, width, d, lane, id, lat_speed)."""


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
    lat_speed: FloatArray
    """Lateral speeds, shape (n,) [m/s], positive to the left."""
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


_SMALLEST_SUBNORMAL = 5e-324
_POSITIVE_LIMITS = np.array([[0.0], [_SMALLEST_SUBNORMAL], [_SMALLEST_SUBNORMAL]])
"""Lower limits of (speed, length, width), (3, 1): x >= 0, and x > 0 written as x >= 5e-324."""
_POSITIVE_LIMITS.setflags(write=False)


def _check_signs(speed: FloatArray, length: FloatArray, width: FloatArray) -> None:
    """Raise for the first object with a negative speed or a non-positive length/width (n,)."""
    for name, arr, lower_ok in (("speed", speed, True), ("length", length, False), ("width", width, False)):
        bad = arr < 0.0 if lower_ok else arr <= 0.0
        if bad.any():
            i = int(np.argmax(bad))
            raise PlannerInputError(f"objects[{i}].{name}", f"must be {'>=' if lower_ok else '>'} 0")


def _first_overlap(
    s: FloatArray, d: FloatArray, length: FloatArray, width: FloatArray
) -> tuple[int, int] | None:
    """Indices (i, j), i < j, of the first pair (by i, then j) of overlapping bodies, else ``None``.

    Bodies overlap when ``|s_i - s_j| < (L_i + L_j) / 2`` and ``|d_i - d_j| < (W_i + W_j) / 2``.
    Only pairs closer than the longest body along ``s`` can overlap: they are found on the
    sorted positions with one ``searchsorted`` and checked exactly.
    """
    n = s.shape[0]
    if n < 2:
        return None
    order = np.argsort(s, kind="stable")
    ss = s[order]
    stop = np.searchsorted(ss, ss + length.max(), side="left")
    counts = stop - np.arange(1, n + 1)  # sorted successors of each body within the window
    total = int(counts.sum())
    if total == 0:
        return None
    first = np.repeat(np.arange(n), counts)
    second = first + 1 + np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    a, b = order[first], order[second]
    hit = (np.abs(s[a] - s[b]) < 0.5 * (length[a] + length[b])) & (
        np.abs(d[a] - d[b]) < 0.5 * (width[a] + width[b])
    )
    if not hit.any():
        return None
    lo, hi = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
    k = int(np.argmin(lo * n + hi))
    return int(lo[k]), int(hi[k])


def _object_lanes(
    objs: tuple[ObjectState, ...], lanes: Sequence[object], ds: Sequence[object], road: Road
) -> tuple[NDArray[np.int64], FloatArray]:
    """Primary lanes (n,) and lateral offsets (n,) [m] of all objects, vectorised.

    Same verdicts as :func:`_object_lane` per object: when any object is invalid, the first
    one is handed to it, which raises the error naming its field.
    """
    n = len(objs)
    lane_types, d_types = set(map(type, lanes)), set(map(type, ds))
    plain = all(t is type(None) or (issubclass(t, int | np.integer)) for t in lane_types) and all(
        t is type(None) or issubclass(t, int | float) for t in d_types
    )
    if not plain:  # exotic types: the scalar path decides (and raises)
        pairs = [_object_lane(i, o, road) for i, o in enumerate(objs)]
        return np.array([p[0] for p in pairs], dtype=np.int64), np.array([p[1] for p in pairs])
    if lane_types <= {type(None)} and d_types <= {float}:  # the common case: only d, as floats
        d = np.array(ds, dtype=np.float64)
        lane_of_d = lane_of_many(road, np.where(np.isfinite(d), d, -1.0))
        bad = lane_of_d < 0
        if bad.any():
            i = int(np.argmax(bad))
            _object_lane(i, objs[i], road)  # raises the error of object i
        return lane_of_d, d
    lane_given = np.array([x is not None for x in lanes], dtype=np.bool_)
    d_given = np.array([x is not None for x in ds], dtype=np.bool_)
    lane_in = np.array([x if x is not None else 0 for x in lanes], dtype=np.float64)
    d = np.array([x if x is not None else 0.0 for x in ds], dtype=np.float64)
    lane_ok = (lane_in >= 0) & (lane_in < road.n_lanes)
    lane_of_d = lane_of_many(road, np.where(np.isfinite(d), d, -1.0))
    d_ok = np.isfinite(d) & (lane_of_d >= 0)
    bad = np.where(lane_given, ~lane_ok | (d_given & ~d_ok), ~d_given | ~d_ok)
    if bad.any():
        i = int(np.argmax(bad))
        _object_lane(i, objs[i], road)  # raises the error of object i
        raise PlannerInputError(f"objects[{i}]", "invalid lane or d")  # not reached
    lane_idx = np.where(lane_given, lane_in, 0).astype(np.int64)
    centres = np.array([road.lane_center(j) for j in range(road.n_lanes)], dtype=np.float64)
    d_out = np.where(d_given, d, centres[lane_idx]) if n else d
    lane_out = np.where(lane_given, lane_idx, lane_of_d).astype(np.int64)
    return lane_out, d_out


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
    if set(map(type, objs)) - {ObjectState}:
        for i, obj in enumerate(objs):
            if not isinstance(obj, ObjectState):
                raise PlannerInputError(f"objects[{i}]", f"must be an ObjectState, got {type(obj).__name__}")
    columns = list(zip(*map(_OBJECT_GETTER, objs), strict=True)) if n else [()] * 8
    try:
        # (4, n + 1): the fields of _OBJECT_FIELDS, the (validated) ego as the last body.
        full = np.array(
            [(*columns[k], getattr(ego, f)) for k, f in enumerate(_OBJECT_FIELDS)], dtype=np.float64
        )
    except (TypeError, ValueError) as exc:
        where = next(
            (i, f)
            for i, o in enumerate(objs)
            for f in _OBJECT_FIELDS
            if not isinstance(getattr(o, f), int | float)
        )
        raise PlannerInputError(f"objects[{where[0]}].{where[1]}", "must be a number") from exc
    finite = np.isfinite(full[:, :n])
    if not finite.all():
        i, k = np.argwhere(~finite.T)[0]
        raise PlannerInputError(f"objects[{i}].{_OBJECT_FIELDS[k]}", "must be finite")
    s, speed, length, width = full[0, :n], full[1, :n], full[2, :n], full[3, :n]
    # One pass for speed >= 0, length > 0, width > 0 (x > 0 iff x >= the smallest subnormal);
    # on a failure, the per-field loop names the first bad object of the first bad field.
    if (full[1:, :n] < _POSITIVE_LIMITS).any():
        _check_signs(speed, length, width)
    ids = tuple(columns[6])
    if set(map(type, ids)) - {str} or len(id_set := set(ids)) != n or "" in id_set:
        seen: dict[str, int] = {}
        for i, oid in enumerate(ids):
            if not isinstance(oid, str) or not oid:
                raise PlannerInputError(f"objects[{i}].id", "must be a non-empty string")
            if oid in seen:
                raise PlannerInputError(
                    f"objects[{i}].id", f"duplicate id {oid!r} (also objects[{seen[oid]}])"
                )
            seen[oid] = i
    lane, d = _object_lanes(objs, columns[5], columns[4], road)
    lat_speed = _lateral_speeds(columns[7])

    # Overlaps, ego included as the last body.
    d_all = np.append(d, ego.d)
    pair = _first_overlap(full[0], d_all, full[2], full[3])
    if pair is not None:
        i, j = pair
        other = "the ego" if j == n else f"objects[{j}] ({ids[j]!r})"
        raise PlannerInputError(f"objects[{i}]", f"{ids[i]!r} overlaps {other}")

    in_lane = overlap_matrix(road, d, width, occupancy_margin)
    if n:
        in_lane[np.arange(n), lane] = True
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
        lat_speed=lat_speed,
        lane=lane,
        in_lane=in_lane,
    )


def _lateral_speeds(values: Sequence[object]) -> FloatArray:
    """The objects' ``lat_speed`` as an array (n,) [m/s]; names the first non-finite one."""
    try:
        lat_speed = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        i = next(i for i, v in enumerate(values) if not isinstance(v, int | float))
        raise PlannerInputError(f"objects[{i}].lat_speed", "must be a number") from exc
    if not np.isfinite(lat_speed).all():
        i = int(np.flatnonzero(~np.isfinite(lat_speed))[0])
        raise PlannerInputError(f"objects[{i}].lat_speed", "must be finite")
    return lat_speed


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
