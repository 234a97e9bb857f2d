"""Curvature checks of planned Frenet trajectories: lateral acceleration and steering limit.

On a curved road a trajectory that is comfortable in the Frenet frame may not be in the plane:
following the road adds the centripetal acceleration ``kappa s_dot^2 (1 - kappa d)`` (about
``v^2 kappa``) to the Frenet lateral acceleration ``d_ddot``. A candidate is feasible when, at
every planned knot (1..N; knot 0 is the measured state, which the plan cannot change),

* ``|a_n| = |kappa s_dot^2 (1 - kappa d) + d_ddot| <= max_lat_accel`` (the acceleration normal
  to the road; on a straight road exactly the planner's ``|lat_accel| <= max_lat_accel``), and
* ``|kappa_path| <= max_curvature``, the curvature of the driven path (the steering limit,
  ``PlannerConfig.max_curvature``), and
* the point lies before the road's centre of curvature (``1 - kappa d > 0``).

The transforms are those of :mod:`gapplanner.frenet`. Below ``frenet.STOPPED_SPEED`` the path
curvature is the lane line's, ``kappa / (1 - kappa d)``. Note that a lateral motion at a crawl
has a large path curvature (a car cannot move sideways): such a candidate fails the steering
limit on a straight road too.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gapplanner.frenet import MIN_CLEARANCE, frame_motion, reference_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class CurvatureProfile(NamedTuple):
    """Curvature quantities of Frenet motions, each of the motions' shape ``S`` (e.g. (C, N+1))."""

    lateral_accel: FloatArray
    """Acceleration normal to the road ``kappa s_dot^2 (1 - kappa d) + d_ddot`` [m/s^2]."""
    path_curvature: FloatArray
    """Curvature of the driven path [1/m] (meaningless where ``clearance <= 0``)."""
    clearance: FloatArray
    """``1 - kappa d`` [-]."""


def curvature_profile(
    road: object,
    s: ArrayLike,
    s_dot: ArrayLike,
    s_ddot: ArrayLike,
    d: ArrayLike,
    d_dot: ArrayLike,
    d_ddot: ArrayLike,
) -> CurvatureProfile:
    """Lateral acceleration, path curvature and clearance of Frenet motions (arrays of one shape
    ``S``: ``s`` [m], ``s_dot`` [m/s], ``s_ddot`` [m/s^2], ``d`` [m], ``d_dot`` [m/s], ``d_ddot``
    [m/s^2]) on ``road`` (a road with a ``reference`` path, or a path); no input checks."""
    arrays = [np.asarray(a, dtype=np.float64) for a in (s, s_dot, s_ddot, d, d_dot, d_ddot)]
    motion = frame_motion(reference_of(road), *arrays)
    return CurvatureProfile(motion.a_n, motion.curvature(), motion.clearance)


def curvature_feasible(
    road: object,
    s: ArrayLike,
    s_dot: ArrayLike,
    s_ddot: ArrayLike,
    d: ArrayLike,
    d_dot: ArrayLike,
    d_ddot: ArrayLike,
    max_lat_accel: float,
    max_curvature: float,
    tolerance: float = 0.0,
) -> BoolArray:
    """Which candidates respect the lateral-acceleration and steering limits at knots 1..N.

    Args:
        road: a road with a ``reference`` path (:class:`~gapplanner.curved_road.CurvedRoad`,
            :class:`~gapplanner.road.StraightRoad`) or a ``ReferencePath``.
        s, s_dot, s_ddot, d, d_dot, d_ddot: Frenet profiles, each (C, N+1) [m, m/s, m/s^2].
        max_lat_accel: bound of ``|a_n|`` [m/s^2].
        max_curvature: bound of the path's ``|kappa|`` [1/m].
        tolerance: added to ``max_lat_accel`` [m/s^2] (as the planner's feasibility tolerance).

    Returns:
        (C,) booleans (shape ``S[:-1]`` for profiles of shape ``S``); non-finite entries fail.
    """
    profile = curvature_profile(road, s, s_dot, s_ddot, d, d_dot, d_ddot)
    planned = (Ellipsis, slice(1, None))
    ok = (
        (np.abs(profile.lateral_accel[planned]) <= max_lat_accel + tolerance)
        & (np.abs(profile.path_curvature[planned]) <= max_curvature)
        & (profile.clearance[planned] >= MIN_CLEARANCE)
    )
    return np.asarray(ok.all(axis=-1), dtype=np.bool_)
