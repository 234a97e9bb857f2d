"""Input validation: turns user records into checked arrays or raises one typed error.

Every check names the offending field (``ego.speed``, ``objects[3].s``, ...), so a caller
never sees a numpy or solver traceback for bad input.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from operator import countOf

import numpy as np
from numpy.typing import NDArray

from gapplanner._checks import is_int, is_real, plain
from gapplanner._front_kernels import check_objects
from gapplanner.config import MAX_ACCEL, MAX_OBJECT_LENGTH, MAX_SPEED, MAX_VEHICLE_SIZE
from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, FloatArray, ObjectState
from gapplanner.road import Road, StraightRoad, lane_of_many, overlap_matrix

_EGO_FIELDS = ("s", "d", "speed", "accel", "lat_speed", "lat_accel", "length", "width")
_EGO_GETTER = operator.attrgetter(*_EGO_FIELDS)
_OBJECT_FIELDS = ("s", "speed", "length", "width")
_OBJECT_GETTER = operator.attrgetter(*_OBJECT_FIELDS, "d", "lane", "id", "lat_speed")
"""One object's (s, speed, length, width, d, lane, id, lat_speed)."""
_NUMERIC_OBJECT_FIELDS = (*_OBJECT_FIELDS, "lat_speed")
_PLAIN_NUMBERS = frozenset({float, int})
_NONE_TYPE = type(None)
_PLAIN_OPTIONAL = frozenset({float, int, _NONE_TYPE})

MAX_ABS_S = 1.0e9
"""Largest accepted ``|s|`` of the ego and the objects [m]. float64 still resolves ~1e-7 m there
(the checks need millimetres); verdicts were measured to agree with the same scene at s ~ 0 up
to 1e10 m and to differ from 1e12 m on."""
LANE_SLACK = 1e-6
"""An object given both ``lane`` and ``d`` must overlap that lane: ``|d - lane centre| <=
(lane width + its width) / 2`` plus this rounding slack [m]. So a vehicle in the middle of a
lane change (centre up to half its width beyond the lane boundary) keeps its lane; one whose
body lies wholly in another lane is rejected (it would bound gaps in both)."""
_ABS_LIMITS = np.array([[MAX_ABS_S], [MAX_SPEED], [MAX_OBJECT_LENGTH], [MAX_VEHICLE_SIZE]])
"""Upper limits of |(s, speed, length, width)|, (4, 1): the range of s and the plausibility
limits (:mod:`gapplanner.config`); NaN and inf fail them too."""
_ABS_LIMIT_UNITS = ("m", "m/s", "m", "m")
_EGO_LIMITS = (
    ("speed", MAX_SPEED, "m/s"),
    ("lat_speed", MAX_SPEED, "m/s"),
    ("accel", MAX_ACCEL, "m/s^2"),
    ("lat_accel", MAX_ACCEL, "m/s^2"),
    ("length", MAX_VEHICLE_SIZE, "m"),
    ("width", MAX_VEHICLE_SIZE, "m"),
)
"""Plausibility limits of the ego's |field|: (name, limit, unit)."""
_ABS_LIMITS.setflags(write=False)
_LIMITS = np.array([MAX_ABS_S, MAX_SPEED, MAX_OBJECT_LENGTH, MAX_VEHICLE_SIZE])
"""The limits of :func:`~gapplanner._front_kernels.check_objects`, (4,): ``|s|`` [m], ``|speed|``
and ``|lat_speed|`` [m/s], length [m], width [m]."""
_LIMITS.setflags(write=False)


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


def checked_ego(ego: EgoState) -> EgoState:
    """Check the ego's numbers (no road needed); return it with numpy scalars made floats.

    Raises:
        PlannerInputError: naming the field: not a finite real number (bools and strings are
            not numbers), ``speed < 0``, ``length``/``width <= 0``, ``|s| > MAX_ABS_S``, a
            magnitude beyond its plausibility limit (``|speed|``, ``|lat_speed|`` >
            ``MAX_SPEED``; ``|accel|``, ``|lat_accel|`` > ``MAX_ACCEL``; ``length``, ``width`` >
            ``MAX_VEHICLE_SIZE``).
    """
    if type(ego) is EgoState:
        values = _EGO_GETTER(ego)
        if countOf(map(type, values), float) == 8:  # plain floats: one test of every limit
            s, d, speed, accel, lat_speed, lat_accel, length, width = values
            if (
                abs(s) <= MAX_ABS_S
                and math.isfinite(d)
                and 0.0 <= speed <= MAX_SPEED
                and abs(lat_speed) <= MAX_SPEED
                and abs(accel) <= MAX_ACCEL
                and abs(lat_accel) <= MAX_ACCEL
                and 0.0 < length <= MAX_VEHICLE_SIZE
                and 0.0 < width <= MAX_VEHICLE_SIZE
            ):
                return ego
    if not isinstance(ego, EgoState):
        raise PlannerInputError("ego", f"must be an EgoState, got {type(ego).__name__}")
    exotic = False
    for name in _EGO_FIELDS:
        value = getattr(ego, name)
        kind = type(value)
        if kind is not float and kind is not int:
            if not is_real(value):
                raise PlannerInputError(f"ego.{name}", f"must be a finite number, got {value!r}")
            exotic = True
        if not math.isfinite(value):
            raise PlannerInputError(f"ego.{name}", f"must be a finite number, got {value!r}")
    if ego.speed < 0.0:
        raise PlannerInputError("ego.speed", f"must be >= 0, got {ego.speed!r}")
    if ego.length <= 0.0 or ego.width <= 0.0:
        raise PlannerInputError("ego.length" if ego.length <= 0 else "ego.width", "must be > 0")
    if abs(ego.s) > MAX_ABS_S:
        raise PlannerInputError("ego.s", f"{ego.s!r} m is outside the coordinate range +-{MAX_ABS_S:g} m")
    for name, limit, unit in _EGO_LIMITS:
        if abs(getattr(ego, name)) > limit:
            raise PlannerInputError(
                f"ego.{name}", f"{getattr(ego, name)!r} {unit} is beyond the plausible +-{limit:g} {unit}"
            )
    if exotic:  # numpy scalars: plain floats, so no float32 arithmetic leaks into the plan
        ego = dataclasses.replace(ego, **{name: float(getattr(ego, name)) for name in _EGO_FIELDS})
    return ego


def validate_ego(ego: EgoState, road: Road) -> int:
    """Check the ego state (:func:`checked_ego`); return the lane containing its centre."""
    return _ego_lane(checked_ego(ego), road)


def _ego_lane(ego: EgoState, road: Road) -> int:
    lane = road.lane_of(ego.d)
    if lane < 0:
        raise PlannerInputError("ego.d", f"{ego.d!r} m lies off the road")
    return lane


def _object_lane(i: int, obj: ObjectState, road: Road) -> tuple[int, float]:
    """Primary lane and lateral offset of one object (validated; its width already is)."""
    if obj.lane is not None:
        if not is_int(obj.lane) or not 0 <= int(obj.lane) < road.n_lanes:
            raise PlannerInputError(f"objects[{i}].lane", f"unknown lane {obj.lane!r}")
        lane = int(obj.lane)
        if obj.d is None:
            return lane, road.lane_center(lane)
    if obj.d is None:
        raise PlannerInputError(f"objects[{i}]", "needs d or lane")
    if not is_real(obj.d) or not math.isfinite(obj.d):
        raise PlannerInputError(f"objects[{i}].d", f"must be a finite number, got {obj.d!r}")
    d = float(obj.d)
    lane_of_d = road.lane_of(d)
    if lane_of_d < 0:
        raise PlannerInputError(f"objects[{i}].d", f"{obj.d!r} m lies off the road")
    if obj.lane is None:
        return lane_of_d, d
    centre, reach = road.lane_center(lane), 0.5 * (road.lane_width + float(obj.width)) + LANE_SLACK
    if not abs(d - centre) <= reach:
        raise PlannerInputError(
            f"objects[{i}].lane",
            f"lane {lane} contradicts d = {d!r} m: a body {float(obj.width)!r} m wide there does not "
            f"overlap lane {lane} (|d - {centre!r}| must be <= {reach!r} m)",
        )
    return lane, d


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
    # ndarray methods and ufunc reductions: numpy's Python wrappers cost more than the work here.
    order = s.argsort(kind="stable")
    ss = s.take(order)
    stop = ss.searchsorted(ss + np.maximum.reduce(length), side="left")
    counts = stop - np.arange(1, n + 1)  # sorted successors of each body within the window
    total = int(np.add.reduce(counts))
    if total == 0:
        return None
    first = np.arange(n).repeat(counts)
    second = first + 1 + np.arange(total) - (counts.cumsum() - counts).repeat(counts)
    a, b = order.take(first), order.take(second)
    hit = (np.abs(s.take(a) - s.take(b)) < 0.5 * (length.take(a) + length.take(b))) & (
        np.abs(d.take(a) - d.take(b)) < 0.5 * (width.take(a) + width.take(b))
    )
    if not np.logical_or.reduce(hit):
        return None
    lo, hi = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
    k = int(np.argmin(lo * n + hi))
    return int(lo[k]), int(hi[k])


def _object_lanes(
    objs: tuple[ObjectState, ...],
    lanes: Sequence[object],
    ds: Sequence[object],
    lane_types: set[type],
    d_types: set[type],
    width: FloatArray,
    road: Road,
) -> tuple[NDArray[np.int64], FloatArray]:
    """Primary lanes (n,) and lateral offsets (n,) [m] of all objects (widths ``width`` (n,) [m];
    ``lane_types``/``d_types``: the types found in ``lanes``/``ds``), vectorised.

    Same verdicts as :func:`_object_lane` per object: when any object is invalid, the first
    one is handed to it, which raises the error naming its field.
    """
    n = len(objs)
    plain = all(
        t is type(None) or (issubclass(t, int | np.integer) and t is not bool) for t in lane_types
    ) and all(t is type(None) or (issubclass(t, int | float) and t is not bool) for t in d_types)
    if not plain:  # exotic types: the scalar path decides (and raises)
        pairs = [_object_lane(i, o, road) for i, o in enumerate(objs)]
        return np.array([p[0] for p in pairs], dtype=np.int64), np.array([p[1] for p in pairs])
    if lane_types <= {type(None)} and d_types <= {float}:  # the common case: only d, as floats
        d = np.array(ds, dtype=np.float64)
        lane_of_d = lane_of_many(road, np.where(np.isfinite(d), d, -1.0))
        bad = lane_of_d < 0
        if np.logical_or.reduce(bad):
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
    lane_idx = np.where(lane_given & lane_ok, lane_in, 0).astype(np.int64)
    centres = np.array([road.lane_center(j) for j in range(road.n_lanes)], dtype=np.float64)
    # Both given: the body must overlap the given lane (see _object_lane).
    off_lane = ~(np.abs(d - centres[lane_idx]) <= 0.5 * (road.lane_width + width) + LANE_SLACK)
    bad = np.where(lane_given, ~lane_ok | (d_given & (~d_ok | off_lane)), ~d_given | ~d_ok)
    if bad.any():
        i = int(np.argmax(bad))
        _object_lane(i, objs[i], road)  # raises the error of object i
        raise PlannerInputError(f"objects[{i}]", "invalid lane or d")  # not reached
    d_out = np.where(d_given, d, centres[lane_idx]) if n else d
    lane_out = np.where(lane_given, lane_idx, lane_of_d).astype(np.int64)
    return lane_out, d_out


def validate_inputs(
    ego: EgoState, objects: Sequence[ObjectState], road: Road, occupancy_margin: float = 0.1
) -> Scene:
    """Validate the planning input and return it as a :class:`Scene`.

    Raises :class:`PlannerInputError` naming the field for values that are not finite real
    numbers (bools and strings are not numbers; numpy scalars are), negative speeds,
    non-positive sizes, ``|s| > MAX_ABS_S``, magnitudes beyond the plausibility limits of
    :mod:`gapplanner.config` (speeds ``MAX_SPEED``, object lengths ``MAX_OBJECT_LENGTH``, widths
    ``MAX_VEHICLE_SIZE``; the ego as :func:`checked_ego`), unknown lanes, a ``lane`` that the body at ``d``
    does not overlap (when both are given), duplicate ids and overlapping vehicles (ego
    included), and for a ``road`` that is not a :class:`Road` or a ``occupancy_margin`` [m]
    that is not a finite number >= 0.
    """
    if type(road) is not StraightRoad and not isinstance(road, Road):
        raise PlannerInputError("road", f"must implement the Road protocol, got {type(road).__name__}")
    if not (is_real(occupancy_margin) and math.isfinite(occupancy_margin) and occupancy_margin >= 0.0):
        raise PlannerInputError(
            "occupancy_margin", f"must be a finite number >= 0 [m], got {occupancy_margin!r}"
        )
    ego = checked_ego(ego)
    ego_lane = _ego_lane(ego, road)
    if isinstance(objects, ObjectState) or not isinstance(objects, Sequence):
        raise PlannerInputError("objects", "must be a sequence of ObjectState")
    objs = tuple(objects)
    scene = _checked_plain_scene(ego, ego_lane, objs, road, float(occupancy_margin))
    if scene is not None:
        return scene
    return _checked_scene(ego, ego_lane, objs, road, occupancy_margin)


def _checked_plain_scene(
    ego: EgoState, ego_lane: int, objs: tuple[ObjectState, ...], road: Road, occupancy_margin: float
) -> Scene | None:
    """:func:`validate_inputs` of the common input in one compiled pass, or ``None`` when the
    input is not that or is not valid (then :func:`_checked_scene` judges it and names the error).

    The common input: a :class:`~gapplanner.road.StraightRoad`, every object an
    :class:`ObjectState` with plain ``float`` numbers and a ``d`` (no ``lane``), non-empty string
    ids all different. Its checks (:func:`~gapplanner._front_kernels.check_objects`) are those of
    :func:`_checked_scene`, so a scene is returned exactly when that one would return the same.
    """
    n = len(objs)
    if type(road) is not StraightRoad or countOf(map(type, objs), ObjectState) != n:
        return None
    ids = [o.id for o in objs]
    values = [
        *[o.s for o in objs],
        *[o.speed for o in objs],
        *[o.length for o in objs],
        *[o.width for o in objs],
        *[o.d for o in objs],
        *[o.lat_speed for o in objs],
    ]
    if not (
        countOf(map(type, values), float) == 6 * n
        and countOf(map(type, ids), str) == n
        and countOf(map(type, [o.lane for o in objs]), _NONE_TYPE) == n
        and len(id_set := set(ids)) == n
        and "" not in id_set
    ):
        return None
    cols = np.array(values, dtype=np.float64).reshape(6, n)
    body = (float(ego.s), float(ego.d), float(ego.length), float(ego.width))
    lanes = (road.n_lanes, float(road.lane_width))
    order = cols[0].argsort(kind="stable")  # read only once every s passed its range check
    ok, lane, in_lane = check_objects(cols, order, *body, *lanes, occupancy_margin, _LIMITS)
    if not ok:
        return None
    return Scene(
        ego=ego,
        ego_lane=ego_lane,
        objects=objs,
        ids=tuple(ids),
        s=cols[0],
        d=cols[4],
        speed=cols[1],
        length=cols[2],
        width=cols[3],
        lat_speed=cols[5],
        lane=lane,
        in_lane=in_lane,
    )


def _checked_scene(
    ego: EgoState, ego_lane: int, objs: tuple[ObjectState, ...], road: Road, occupancy_margin: float
) -> Scene:
    """:func:`validate_inputs` of any input, object by object where one is exotic or invalid:
    raises the error naming the first bad field."""
    n = len(objs)
    if set(map(type, objs)) - {ObjectState}:
        for i, obj in enumerate(objs):
            if not isinstance(obj, ObjectState):
                raise PlannerInputError(f"objects[{i}]", f"must be an ObjectState, got {type(obj).__name__}")
    columns = list(zip(*map(_OBJECT_GETTER, objs), strict=True)) if n else [()] * 8
    lane_types, d_types = set(map(type, columns[5])), set(map(type, columns[4]))
    numeric = (*columns[:4], columns[7])  # s, speed, length, width, lat_speed
    if not (
        (
            sum(countOf(map(type, col), float) for col in numeric) == 5 * n  # all floats: the usual
            or set(map(type, chain(*numeric))) <= _PLAIN_NUMBERS
        )
        and lane_types <= _PLAIN_OPTIONAL
        and d_types <= _PLAIN_OPTIONAL
    ):
        # Bools, strings, None... raise; numpy scalars become Python numbers.
        objs = _plain_objects(objs)
        columns = list(zip(*map(_OBJECT_GETTER, objs), strict=True))
        lane_types, d_types = set(map(type, columns[5])), set(map(type, columns[4]))
    # (4, n + 1): the fields of _OBJECT_FIELDS, the (validated) ego as the last body.
    full = np.array([(*columns[k], getattr(ego, f)) for k, f in enumerate(_OBJECT_FIELDS)], dtype=np.float64)
    # Finite (|x| <= the largest float; NaN fails), and |s| within the coordinate range.
    in_range = np.abs(full[:, :n]) <= _ABS_LIMITS
    if not np.logical_and.reduce(in_range, axis=None):
        i, k = np.argwhere(~in_range.T)[0]
        where = f"objects[{i}].{_OBJECT_FIELDS[k]}"
        value = float(full[k, i])
        if not math.isfinite(value):
            raise PlannerInputError(where, "must be finite")
        if k == 0:
            raise PlannerInputError(where, f"{value!r} m is outside the coordinate range +-{MAX_ABS_S:g} m")
        limit, unit = float(_ABS_LIMITS[k, 0]), _ABS_LIMIT_UNITS[k]
        raise PlannerInputError(where, f"{value!r} {unit} is beyond the plausible {limit:g} {unit}")
    s, speed, length, width = full[0, :n], full[1, :n], full[2, :n], full[3, :n]
    # One pass for speed >= 0, length > 0, width > 0 (x > 0 iff x >= the smallest subnormal);
    # on a failure, the per-field loop names the first bad object of the first bad field.
    if np.logical_or.reduce(full[1:, :n] < _POSITIVE_LIMITS, axis=None):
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
    lane, d = _object_lanes(objs, columns[5], columns[4], lane_types, d_types, width, road)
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


def _plain_objects(objs: tuple[ObjectState, ...]) -> tuple[ObjectState, ...]:
    """``objs`` with numpy scalars replaced by Python numbers (objects without any kept as they
    are); raises for the first numeric field (s, speed, length, width, lat_speed) of the first
    object that is not a real number (a bool or str is not). ``d`` and ``lane`` are converted
    only; :func:`_object_lane` judges them."""
    out = []
    for i, obj in enumerate(objs):
        changes: dict[str, object] = {}
        for name in _NUMERIC_OBJECT_FIELDS:
            value = getattr(obj, name)
            if not is_real(value):
                raise PlannerInputError(f"objects[{i}].{name}", f"must be a number, got {value!r}")
            if type(value) is not float and type(value) is not int:
                changes[name] = float(value)
        for name in ("d", "lane"):
            value = getattr(obj, name)
            if isinstance(value, np.generic) and plain(value) is not value:
                changes[name] = plain(value)
        out.append(dataclasses.replace(obj, **changes) if changes else obj)  # type: ignore[arg-type]
    return tuple(out)


def _lateral_speeds(values: Sequence[object]) -> FloatArray:
    """The objects' ``lat_speed`` (real numbers) as an array (n,) [m/s]; names the first
    non-finite one or the first beyond ``+-MAX_SPEED``."""
    lat_speed = np.array(values, dtype=np.float64)
    if not (np.abs(lat_speed) <= MAX_SPEED).all():
        i = int(np.flatnonzero(~(np.abs(lat_speed) <= MAX_SPEED))[0])
        if not math.isfinite(lat_speed[i]):
            raise PlannerInputError(f"objects[{i}].lat_speed", "must be finite")
        raise PlannerInputError(
            f"objects[{i}].lat_speed", f"{lat_speed[i]!r} m/s is beyond the plausible +-{MAX_SPEED:g} m/s"
        )
    return lat_speed


def objects_from_arrays(
    ids: Sequence[str],
    s: FloatArray,
    d: FloatArray,
    speed: FloatArray,
    length: FloatArray | float = 5.0,
    width: FloatArray | float = 1.8,
) -> tuple[ObjectState, ...]:
    """Build objects from column arrays of shape (n,), checking the shapes agree.

    ``ids`` is a sequence (or 1-D array) of n ids, each made a ``str``; the columns hold real
    numbers (a scalar ``length``/``width`` applies to all). Their values are judged when the
    objects are planned with (:func:`validate_inputs`).

    Raises:
        PlannerInputError: naming ``ids`` or the column that is not numeric or has the wrong shape.
    """
    if isinstance(ids, str | bytes) or not (isinstance(ids, Sequence) or np.ndim(ids) == 1):
        raise PlannerInputError("ids", f"must be a sequence of object ids, got {type(ids).__name__}")
    n = len(ids)
    cols: dict[str, FloatArray] = {}
    for name, value in (("s", s), ("d", d), ("speed", speed), ("length", length), ("width", width)):
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":
            raise PlannerInputError(name, f"must hold real numbers, got dtype {raw.dtype}")
        arr = np.broadcast_to(raw.astype(np.float64), (n,)) if raw.ndim == 0 else raw.astype(np.float64)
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
