"""Time-to-collision and time headway (paper, section "Trajectory Planning").

For a host vehicle h and a reference vehicle r the paper defines::

    ttc = |x_h - x_r| / (v_f - v_l)        thw = |x_h - x_r| / v_f

where f / l is whichever of the two is following / leading at the time of the calculation.
We use the *bumper-to-bumper* distance for ``|x_h - x_r|`` (centre distance minus half of both
lengths), so that ttc is the time until the bodies touch. ``ttc = inf`` when the follower is
not faster than the leader; ``thw = inf`` when the follower stands still with a free gap. Both
are 0 when the bodies overlap.
"""

from __future__ import annotations

import numpy as np

from gapplanner._checks import real_array
from gapplanner._front_kernels import body_conflicts as compiled_body_conflicts
from gapplanner.errors import PlannerInputError
from gapplanner.road import BoolArray, FloatArray


def ttc_thw(
    host_s: FloatArray,
    host_v: FloatArray,
    host_length: float | FloatArray,
    ref_s: FloatArray,
    ref_v: FloatArray,
    ref_length: float | FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Element-wise ttc [s] and thw [s] of host against reference (arrays broadcast).

    Args:
        host_s, host_v: host centre positions [m] and speeds [m/s] (>= 0).
        host_length: host length(s) [m] (> 0).
        ref_s, ref_v: reference centre positions [m] and speeds [m/s] (>= 0).
        ref_length: reference length(s) [m] (> 0).

    Returns:
        ``(ttc, thw)`` with the broadcast shape of the inputs.

    Raises:
        PlannerInputError: naming the argument that is not numeric, not finite, out of its
            range, or whose shape does not broadcast with the arguments before it.
    """
    args = {
        "host_s": host_s,
        "host_v": host_v,
        "host_length": host_length,
        "ref_s": ref_s,
        "ref_v": ref_v,
        "ref_length": ref_length,
    }
    arrays: dict[str, FloatArray] = {}
    shape: tuple[int, ...] = ()
    for name, value in args.items():
        arr = real_array(name, value)
        try:
            shape = np.broadcast_shapes(shape, arr.shape)
        except ValueError:
            raise PlannerInputError(
                name, f"shape {arr.shape} does not broadcast with the arguments before it ({shape})"
            ) from None
        arrays[name] = arr
    for name in ("host_v", "ref_v"):
        if (arrays[name] < 0.0).any():
            raise PlannerInputError(name, "speeds must be >= 0")
    for name in ("host_length", "ref_length"):
        if (arrays[name] <= 0.0).any():
            raise PlannerInputError(name, "lengths must be > 0")
    return unchecked_ttc_thw(*arrays.values())


def unchecked_ttc_thw(
    host_s: FloatArray,
    host_v: FloatArray,
    host_length: float | FloatArray,
    ref_s: FloatArray,
    ref_v: FloatArray,
    ref_length: float | FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """:func:`ttc_thw` without the input checks, for the planner's own (valid) arrays."""
    delta = np.asarray(ref_s) - np.asarray(host_s)
    gap = np.abs(delta) - 0.5 * (np.asarray(host_length) + np.asarray(ref_length))
    host_behind = delta > 0.0
    v_f = np.where(host_behind, host_v, ref_v)
    v_l = np.where(host_behind, ref_v, host_v)
    closing = v_f - v_l
    free = gap > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where(closing > 0.0, gap / closing, np.inf)
        thw = np.where(v_f > 0.0, gap / v_f, np.inf)
    ttc = np.where(free, ttc, 0.0)
    thw = np.where(free, thw, 0.0)
    return ttc, thw


def unchecked_masked_min_ttc_thw(
    host_s: FloatArray,
    host_v: FloatArray,
    host_length: float,
    ref_s: FloatArray,
    ref_v: FloatArray,
    ref_length: FloatArray,
    mask: BoolArray,
    axis: int | tuple[int, ...],
) -> tuple[FloatArray, FloatArray]:
    """The minima over ``axis`` of :func:`unchecked_ttc_thw` where ``mask`` (the broadcast shape)
    is true, ``inf`` where it is nowhere: the same values (the same operations on the entries
    that count), without a floating-point error state to switch (no division by zero is done)."""
    delta = ref_s - host_s
    gap = np.abs(delta) - 0.5 * (host_length + ref_length)
    host_behind = delta > 0.0
    v_f = np.where(host_behind, host_v, ref_v)
    v_l = np.where(host_behind, ref_v, host_v)
    free = gap > 0.0
    counted = mask & free
    start = np.where(mask & ~free, 0.0, np.inf)  # no gap: 0; masked out or nothing closing: inf
    closing = v_f - v_l
    ttc = np.divide(gap, closing, out=start.copy(), where=counted & (closing > 0.0))
    thw = np.divide(gap, v_f, out=start, where=counted & (v_f > 0.0))
    return np.minimum.reduce(ttc, axis=axis), np.minimum.reduce(thw, axis=axis)


def masked_min(values: FloatArray, mask: FloatArray, axis: int = -1) -> FloatArray:
    """Minimum of ``values`` over ``axis`` where ``mask`` is true; ``inf`` where nothing is."""
    return np.min(np.where(mask, values, np.inf), axis=axis)


def body_conflicts(
    ego_s: FloatArray,
    ego_d: FloatArray,
    ego_length: float,
    ego_width: float,
    obj_s: FloatArray,
    obj_d: FloatArray,
    obj_length: FloatArray,
    obj_width: FloatArray,
    clearance_lon: float,
    clearance_lat: float,
) -> BoolArray:
    """Which planned ego path comes within the clearance box of which predicted object, (C, m).

    The collision check of the planner (paper, "Trajectory Planning": "the collision checking
    module"): path c conflicts with object j at knot k when both
    ``|s_c,k - s_j,k| < (L_ego + L_j) / 2 + clearance_lon`` and
    ``|d_c,k - d_j| < (W_ego + W_j) / 2 + clearance_lat``.

    Args:
        ego_s, ego_d: ego centre positions and lateral offsets, shape (C, K) [m].
        ego_length, ego_width: ego body [m].
        obj_s: predicted object centres, shape (m, K) [m].
        obj_d: predicted object lateral offsets, shape (m, K) [m].
        obj_length, obj_width: object bodies, shape (m,) [m].
        clearance_lon, clearance_lat: margins added to the bodies [m].

    One compiled pass (:func:`gapplanner._front_kernels.body_conflicts`) that stops at a path's
    first conflicting knot of each object.
    """
    if obj_s.shape[0] == 0:
        return np.zeros((ego_s.shape[0], 0), dtype=np.bool_)
    reach_s = 0.5 * (np.asarray(obj_length, dtype=np.float64) + ego_length) + clearance_lon
    reach_d = 0.5 * (np.asarray(obj_width, dtype=np.float64) + ego_width) + clearance_lat
    as_float = np.float64
    conflicts: BoolArray = compiled_body_conflicts(
        np.asarray(ego_s, dtype=as_float),
        np.asarray(ego_d, dtype=as_float),
        reach_s,
        reach_d,
        np.asarray(obj_s, dtype=as_float),
        np.asarray(obj_d, dtype=as_float),
    )
    return conflicts
