"""Frenet <-> Cartesian transforms to second order (Werling et al. 2010, "Optimal trajectory
generation for dynamic street scenarios in a Frenet frame"; the Frenet-Serret formulas).

A point at arc length ``s`` and offset ``d`` of a :class:`~gapplanner.reference_path.ReferencePath`
is ``p = r(s) + d n(s)``. With ``dt/ds = kappa n`` and ``dn/ds = -kappa t`` its velocity and
acceleration, in the path's frame ``(t, n)`` at ``s``, are

    v_t = s_dot (1 - kappa d)                                  v_n = d_dot
    a_t = s_ddot (1 - kappa d) - kappa' s_dot^2 d - 2 kappa s_dot d_dot
    a_n = kappa s_dot^2 (1 - kappa d) + d_ddot

(dots: time derivatives; ``kappa' = dkappa/ds``). The Cartesian speed is ``v = |(v_t, v_n)|``,
the heading ``theta_r + atan2(v_n, v_t)``, the tangential acceleration ``(v . a) / v`` and the
path curvature ``(v_t a_n - v_n a_t) / v^3``. These are Werling's transforms (his appendix) with
time instead of ``s`` as the variable: ``d' = d_dot / s_dot = (1 - kappa d) tan(dtheta)``. The
inverse solves the same equations for ``(s_dot, s_ddot, d_dot, d_ddot)``, so round trips are
exact to rounding. Both need ``1 - kappa d > 0`` (the point lies before the centre of curvature).

Below :data:`STOPPED_SPEED` the direction of motion is undefined: the heading is then the
path's (the vehicle points along the road), the curvature that of the lane line through the
point, ``kappa / (1 - kappa d)``, and the acceleration the along-path one ``a_t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gapplanner._checks import is_real
from gapplanner.errors import PlannerInputError
from gapplanner.records import Trajectory, check_trajectory

if TYPE_CHECKING:
    from gapplanner.reference_path import PathPoints, ReferencePath

FloatArray = NDArray[np.float64]

STOPPED_SPEED = 1e-3
"""Below this Cartesian speed [m/s] heading and curvature come from the road, not the motion."""
MIN_CLEARANCE = 1e-6
"""Smallest accepted ``1 - kappa d`` [-]: the point must lie before the centre of curvature."""


@dataclass(frozen=True, slots=True)
class FrenetState:
    """A state in the road frame; the dotted quantities are time derivatives (the planner's
    ``speed``/``accel`` and ``lat_speed``/``lat_accel``)."""

    s: float
    """Arc length along the reference [m]."""
    s_dot: float
    """ds/dt [m/s]."""
    s_ddot: float
    """d^2s/dt^2 [m/s^2]."""
    d: float
    """Lateral offset from the reference, positive left [m]."""
    d_dot: float
    """dd/dt [m/s]."""
    d_ddot: float
    """d^2d/dt^2 [m/s^2]."""


@dataclass(frozen=True, slots=True)
class CartesianState:
    """A vehicle state in the plane."""

    x: float
    """Position [m]."""
    y: float
    """Position [m]."""
    heading: float
    """Direction of motion [rad], counter-clockwise from +x."""
    speed: float
    """Speed [m/s]."""
    accel: float = 0.0
    """Tangential acceleration dv/dt [m/s^2]."""
    curvature: float = 0.0
    """Curvature of the driven path [1/m], positive turning left."""


@dataclass(frozen=True, slots=True, eq=False)
class CartesianTrajectory:
    """A planned trajectory in the plane, on the planning time grid (``N + 1`` knots)."""

    t: FloatArray
    """Time since the start of the plan, shape (N+1,) [s]."""
    x: FloatArray
    """Position, shape (N+1,) [m]."""
    y: FloatArray
    """Position, shape (N+1,) [m]."""
    heading: FloatArray
    """Direction of motion, shape (N+1,) [rad]; unwrapped along the trajectory (no 2 pi jumps)."""
    curvature: FloatArray
    """Curvature of the driven path, shape (N+1,) [1/m], positive turning left."""
    speed: FloatArray
    """Speed, shape (N+1,) [m/s]."""
    accel: FloatArray
    """Tangential acceleration, shape (N+1,) [m/s^2]."""

    def as_array(self) -> FloatArray:
        """The columns (t, x, y, heading, curvature, speed, accel) as one (N+1, 7) array."""
        return np.stack([getattr(self, f.name) for f in fields(self)], axis=-1)

    @property
    def lateral_accel(self) -> FloatArray:
        """Centripetal acceleration ``speed^2 curvature``, shape (N+1,) [m/s^2]."""
        return np.asarray(self.speed**2 * self.curvature)


CARTESIAN_COLUMNS: tuple[str, ...] = ("t", "x", "y", "heading", "curvature", "speed", "accel")
"""Column order of :meth:`CartesianTrajectory.as_array`."""


class FrameMotion(NamedTuple):
    """Velocity and acceleration of Frenet motions in the path frame at ``s`` (all shape ``S``)."""

    path: PathPoints
    """The path's geometry at ``s``."""
    d: FloatArray
    """Lateral offsets [m]."""
    clearance: FloatArray
    """``1 - kappa d`` [-]."""
    v_t: FloatArray
    """Velocity along the path tangent [m/s]."""
    v_n: FloatArray
    """Velocity along the path normal [m/s]."""
    a_t: FloatArray
    """Acceleration along the path tangent [m/s^2]."""
    a_n: FloatArray
    """Acceleration along the path normal [m/s^2]: ``kappa s_dot^2 (1 - kappa d) + d_ddot``."""

    @property
    def position(self) -> FloatArray:
        """Cartesian points ``r(s) + d n(s)``, shape ``S + (2,)`` [m]."""
        return np.asarray(self.path.position + self.d[..., None] * self.path.normal)

    @property
    def speed(self) -> FloatArray:
        """Cartesian speed [m/s]."""
        return np.asarray(np.hypot(self.v_t, self.v_n))

    def heading(self) -> FloatArray:
        """Direction of motion [rad] in [-pi, pi); the path's below ``STOPPED_SPEED``."""
        moving = self.speed >= STOPPED_SPEED
        relative = np.where(moving, np.arctan2(self.v_n, self.v_t), 0.0)
        return np.asarray(np.remainder(self.path.heading + relative + np.pi, 2.0 * np.pi) - np.pi)

    def curvature(self) -> FloatArray:
        """Curvature of the driven path ``(v_t a_n - v_n a_t) / v^3`` [1/m]; the lane line's
        ``kappa / (1 - kappa d)`` below ``STOPPED_SPEED``."""
        speed = self.speed
        moving = speed >= STOPPED_SPEED
        v = np.where(moving, speed, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):  # clearance 0 is rejected by callers
            lane_line = self.path.curvature / self.clearance
        return np.asarray(np.where(moving, (self.v_t * self.a_n - self.v_n * self.a_t) / v**3, lane_line))

    def accel(self) -> FloatArray:
        """Tangential acceleration ``(v . a) / v`` [m/s^2]; ``a_t`` below ``STOPPED_SPEED``."""
        speed = self.speed
        moving = speed >= STOPPED_SPEED
        v = np.where(moving, speed, 1.0)
        return np.asarray(np.where(moving, (self.v_t * self.a_t + self.v_n * self.a_n) / v, self.a_t))


def reference_of(road_or_path: object) -> ReferencePath:
    """The :class:`ReferencePath` of a road (its ``reference``) or the path itself.

    Raises:
        PlannerInputError: ``field="road"`` when it is neither.
    """
    from gapplanner.reference_path import ReferencePath  # scipy.interpolate only when needed

    if isinstance(road_or_path, ReferencePath):
        return road_or_path
    reference = getattr(road_or_path, "reference", None)
    if isinstance(reference, ReferencePath):
        return reference
    raise PlannerInputError(
        "road", f"must be a ReferencePath or a road with a reference path, got {type(road_or_path).__name__}"
    )


def frame_motion(
    path: ReferencePath,
    s: FloatArray,
    s_dot: FloatArray,
    s_ddot: FloatArray,
    d: FloatArray,
    d_dot: FloatArray,
    d_ddot: FloatArray,
) -> FrameMotion:
    """Path-frame velocity and acceleration of Frenet motions (arrays of one shape ``S``; no
    checks: ``clearance <= 0`` entries are meaningless and for the caller to reject)."""
    pts = path.points(s)
    kappa, kappa_rate = pts.curvature, pts.curvature_rate
    clearance = 1.0 - kappa * d
    v_t = s_dot * clearance
    a_t = s_ddot * clearance - kappa_rate * s_dot**2 * d - 2.0 * kappa * s_dot * d_dot
    a_n = kappa * s_dot**2 * clearance + d_ddot
    return FrameMotion(pts, d, clearance, v_t, np.asarray(d_dot), a_t, a_n)


def frenet_to_cartesian(
    road_or_path: object,
    t: ArrayLike,
    s: ArrayLike,
    s_dot: ArrayLike,
    s_ddot: ArrayLike,
    d: ArrayLike,
    d_dot: ArrayLike,
    d_ddot: ArrayLike,
) -> CartesianTrajectory:
    """Cartesian trajectory of Frenet profiles (each (N+1,), or any one shape): ``t`` [s], ``s``
    [m], ``s_dot`` [m/s], ``s_ddot`` [m/s^2], ``d`` [m], ``d_dot`` [m/s], ``d_ddot`` [m/s^2].

    Raises:
        PlannerInputError: naming the argument that is not a finite numeric array of ``t``'s
            shape, or ``d`` where a point lies at or beyond the centre of curvature.
    """
    path = reference_of(road_or_path)
    names = ("t", "s", "s_dot", "s_ddot", "d", "d_dot", "d_ddot")
    arrays = _checked_arrays(names, (t, s, s_dot, s_ddot, d, d_dot, d_ddot))
    motion = frame_motion(path, *arrays[1:])
    if not (motion.clearance >= MIN_CLEARANCE).all():
        raise PlannerInputError(
            "d", f"lies at or beyond the centre of curvature (1 - kappa d < {MIN_CLEARANCE:g})"
        )
    heading = motion.heading()
    position = motion.position
    return CartesianTrajectory(
        t=arrays[0],
        x=np.ascontiguousarray(position[..., 0]),
        y=np.ascontiguousarray(position[..., 1]),
        heading=np.unwrap(heading, axis=-1) if heading.ndim else heading,
        curvature=motion.curvature(),
        speed=motion.speed,
        accel=motion.accel(),
    )


def trajectory_to_cartesian(road: object, trajectory: Trajectory) -> CartesianTrajectory:
    """The Cartesian form of a planned :class:`~gapplanner.records.Trajectory` on ``road``
    (``speed``/``accel`` are ``s_dot``/``s_ddot``, ``lat_speed``/``lat_accel`` are
    ``d_dot``/``d_ddot``).

    Raises:
        PlannerInputError: naming the trajectory's array that is inconsistent, or ``road``.
    """
    tr = check_trajectory("trajectory", trajectory)
    return frenet_to_cartesian(road, tr.t, tr.s, tr.speed, tr.accel, tr.d, tr.lat_speed, tr.lat_accel)


def cartesian_to_frenet(road_or_path: object, state: CartesianState) -> FrenetState:
    """The road-frame state of a Cartesian one (the inverse of :func:`frenet_to_cartesian`).

    Raises:
        PlannerInputError: naming ``state`` (not a :class:`CartesianState`), the field that is not
            a finite number (``state.speed``...), or ``state`` when it lies at or beyond the
            centre of curvature of the reference.
    """
    path = reference_of(road_or_path)
    if not isinstance(state, CartesianState):
        raise PlannerInputError("state", f"must be a CartesianState, got {type(state).__name__}")
    values = []
    for f in fields(state):
        value = getattr(state, f.name)
        if not (is_real(value) and math.isfinite(value)):
            raise PlannerInputError(f"state.{f.name}", f"must be a finite number, got {value!r}")
        values.append(float(value))
    x, y, heading, speed, accel, curvature = values
    out = cartesian_to_frenet_arrays(
        path, np.array([x]), np.array([y]), np.array([heading]), np.array([speed]), np.array([accel]),
        np.array([curvature]),
    )  # fmt: skip
    return FrenetState(*(float(a[0]) for a in out))


def cartesian_to_frenet_arrays(
    path: ReferencePath,
    x: FloatArray,
    y: FloatArray,
    heading: FloatArray,
    speed: FloatArray,
    accel: FloatArray,
    curvature: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Vectorised :func:`cartesian_to_frenet`: arrays of one shape ``S`` (x, y [m], heading
    [rad], speed [m/s], accel [m/s^2], curvature [1/m]) -> ``(s, s_dot, s_ddot, d, d_dot,
    d_ddot)``, each of shape ``S``.

    Raises:
        PlannerInputError: naming the argument that is not a finite numeric array of ``x``'s
            shape, or ``state`` when a point lies at or beyond the centre of curvature.
    """
    names = ("x", "y", "heading", "speed", "accel", "curvature")
    x, y, heading, speed, accel, curvature = _checked_arrays(names, (x, y, heading, speed, accel, curvature))
    s, d = path.project(np.stack((x, y), axis=-1))
    pts = path.points(s)
    kappa, kappa_rate = pts.curvature, pts.curvature_rate
    clearance = 1.0 - kappa * d
    if not (clearance >= MIN_CLEARANCE).all():
        raise PlannerInputError(
            "state", f"lies at or beyond the centre of curvature (1 - kappa d < {MIN_CLEARANCE:g})"
        )
    relative = heading - pts.heading
    cos, sin = np.cos(relative), np.sin(relative)
    v_t, v_n = speed * cos, speed * sin
    centripetal = speed**2 * curvature
    a_t = accel * cos - centripetal * sin
    a_n = accel * sin + centripetal * cos
    s_dot = v_t / clearance
    s_ddot = (a_t + kappa_rate * s_dot**2 * d + 2.0 * kappa * s_dot * v_n) / clearance
    d_ddot = a_n - kappa * s_dot**2 * clearance
    return s, s_dot, s_ddot, d, v_n, d_ddot


def _checked_arrays(names: tuple[str, ...], values: tuple[ArrayLike, ...]) -> list[FloatArray]:
    """The values as float arrays of one shape; raises naming the first that is not."""
    out: list[FloatArray] = []
    for name, value in zip(names, values, strict=True):
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":
            raise PlannerInputError(name, f"must be an array of numbers, got dtype {raw.dtype}")
        arr = raw.astype(np.float64)
        if out and arr.shape != out[0].shape:
            raise PlannerInputError(name, f"must have shape {out[0].shape} like {names[0]}, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise PlannerInputError(name, "must be finite")
        out.append(arr)
    return out
