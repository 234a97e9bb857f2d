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

from gapplanner.records import FloatArray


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
        host_s, host_v: host centre positions [m] and speeds [m/s].
        host_length: host length(s) [m].
        ref_s, ref_v: reference centre positions [m] and speeds [m/s].
        ref_length: reference length(s) [m].

    Returns:
        ``(ttc, thw)`` with the broadcast shape of the inputs.
    """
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


def masked_min(values: FloatArray, mask: FloatArray, axis: int = -1) -> FloatArray:
    """Minimum of ``values`` over ``axis`` where ``mask`` is true; ``inf`` where nothing is."""
    return np.min(np.where(mask, values, np.inf), axis=axis)
