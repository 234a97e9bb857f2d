"""Multi-object Kalman tracker in the road frame (filterpy, constant-velocity model).

Every object is one :class:`filterpy.kalman.KalmanFilter` with the state
``x = [s, v_s, d, v_d]`` (longitudinal centre position [m], longitudinal speed [m/s],
lateral offset [m], lateral speed [m/s]; see :mod:`gapplanner.road`). A detection measures
``[s, d]`` or, when it carries a speed, ``[s, v_s, d]``.

One call of :meth:`KalmanTracker.update` predicts every track to the detection time,
associates the detections (by sensor id when given, otherwise by a global nearest-neighbour
assignment on the Mahalanobis distance inside a chi-square gate), updates with the Joseph
form, births tentative tracks, confirms and deletes. See ``docs/tracking.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment
from scipy.special import gammaincinv

from gapplanner._checks import is_real, plain
from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.records import FloatArray, ObjectState

__all__ = ["Detection", "KalmanTracker", "Track", "TrackerConfig"]

_LN_2PI = math.log(2.0 * math.pi)
_BIG = 1.0e12
"""Cost of a gated-out (track, detection) pair in the assignment; never accepted."""

# Measurement matrices: the state is [s, v_s, d, v_d].
_H_POS = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
"""(2, 4): a detection without speed measures [s, d]."""
_H_FULL = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
"""(3, 4): a detection with speed measures [s, v_s, d]."""


@dataclass(frozen=True, slots=True)
class Detection:
    """One measured object in the road frame (not validated here: the tracker rejects bad ones)."""

    s: float
    """Longitudinal position of the centre [m]."""
    d: float
    """Lateral offset of the centre from the right road edge [m]."""
    speed: float | None = None
    """Measured longitudinal speed [m/s]; ``None`` when the sensor gives no speed."""
    sensor_id: str | None = None
    """Identity assigned by the sensor; a known id always updates the track bound to it."""
    length: float = 5.0
    """Object length [m], > 0."""
    width: float = 1.8
    """Object width [m], > 0."""


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Configuration of :class:`KalmanTracker`. All fields have defaults."""

    accel_std: float = 1.0
    """Longitudinal process noise: std of the white-noise acceleration [m/s^2]."""
    lat_accel_std: float = 0.5
    """Lateral process noise: std of the white-noise lateral acceleration [m/s^2]."""
    position_std: float = 0.5
    """Measurement noise std of ``s`` [m]."""
    lateral_std: float = 0.5
    """Measurement noise std of ``d`` [m]."""
    speed_std: float = 0.5
    """Measurement noise std of the speed [m/s]."""
    initial_speed_std: float = 10.0
    """Prior std of ``v_s`` of a track born from a detection without speed [m/s]."""
    initial_lat_speed_std: float = 1.0
    """Prior std of ``v_d`` of a newborn track [m/s]."""
    gate_probability: float = 0.999
    """Chi-square gate: a detection may join a track only if its squared Mahalanobis distance
    is below the ``gate_probability`` quantile of chi2 with dim(z) degrees of freedom [-]."""
    confirmation_hits: int = 3
    """M: a tentative track is confirmed after M consecutive detections (birth included)."""
    deletion_misses: int = 5
    """K: a confirmed track is deleted after K consecutive update calls without a detection."""
    max_coast_time: float = 1.5
    """A confirmed track is also deleted when its last detection is older than this [s]."""
    lat_speed_significance: float = 4.0
    """A track's lateral speed reaches the planner only where ``|v_d|`` exceeds this many
    standard deviations of its estimate (``sqrt(P[3, 3])``), else 0: the estimate's noise on a
    lane-keeping car, projected over the prediction horizon, would be a phantom cut-in. 0
    passes every estimate on [-]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not is_real(value):
                raise PlannerConfigError(f.name, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise PlannerConfigError(f.name, f"must be finite, got {value!r}")
            object.__setattr__(self, f.name, plain(value))
        for name in (
            "accel_std",
            "lat_accel_std",
            "position_std",
            "lateral_std",
            "speed_std",
            "initial_speed_std",
            "initial_lat_speed_std",
            "max_coast_time",
        ):
            if getattr(self, name) <= 0.0:
                raise PlannerConfigError(name, f"must be > 0, got {getattr(self, name)!r}")
        if self.lat_speed_significance < 0.0:
            raise PlannerConfigError(
                "lat_speed_significance", f"must be >= 0, got {self.lat_speed_significance!r}"
            )
        if not 0.0 < self.gate_probability < 1.0:
            raise PlannerConfigError("gate_probability", f"must lie in (0, 1), got {self.gate_probability!r}")
        for name in ("confirmation_hits", "deletion_misses"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise PlannerConfigError(name, f"must be an int >= 1, got {value!r}")

    def gate_threshold(self, dim: int) -> float:
        """Chi-square gate on the squared Mahalanobis distance for a ``dim``-dimensional z [-]."""
        return float(2.0 * gammaincinv(0.5 * dim, self.gate_probability))


@dataclass(frozen=True, slots=True, eq=False)
class Track:
    """Snapshot of one track (tentative or confirmed); arrays are read-only copies."""

    id: str
    """Track id: the sensor id when the track is bound to one, else ``"trk<n>"``."""
    mean: FloatArray
    """State estimate [s, v_s, d, v_d], shape (4,) [m, m/s, m, m/s]."""
    covariance: FloatArray
    """State covariance, shape (4, 4), symmetric positive semi-definite."""
    confirmed: bool
    """True once the track had M hits."""
    hits: int
    """Detections associated so far (birth included)."""
    misses: int
    """Consecutive update calls without a detection."""
    last_update: float
    """Time of the last associated detection [s]."""
    length: float
    """Length of the last associated detection [m]."""
    width: float
    """Width of the last associated detection [m]."""
    sensor_id: str | None
    """Sensor id the track is bound to, ``None`` for a track from anonymous detections."""

    def to_object_state(self, lat_speed_significance: float = 0.0) -> ObjectState:
        """The track as a planner object (speed = v_s clipped at >= 0; the lateral speed gated
        as :attr:`TrackerConfig.lat_speed_significance` says, by default not at all)."""
        return _planner_object(
            self.id, self.mean, float(self.covariance[3, 3]), self.length, self.width, lat_speed_significance
        )


class _TrackState:
    """Mutable internals of one track (owned by one tracker instance)."""

    __slots__ = ("confirmed", "hits", "id", "kf", "last_update", "length", "misses", "sensor_id", "width")

    def __init__(
        self, track_id: str, sensor_id: str | None, kf: Any, t: float, length: float, width: float
    ) -> None:
        self.id = track_id
        self.sensor_id = sensor_id
        self.kf = kf
        self.hits = 1
        self.misses = 0
        self.confirmed = False
        self.last_update = t
        self.length = length
        self.width = width


def _valid(det: Detection) -> bool:
    """Whether every number of ``det`` is a finite real (not a bool or str) and its size positive."""
    values = [det.s, det.d, det.length, det.width]
    if det.speed is not None:
        values.append(det.speed)
    if not all(is_real(v) and math.isfinite(v) for v in values):
        return False
    return det.length > 0.0 and det.width > 0.0


def _symmetrise(P: FloatArray) -> FloatArray:
    """(P + P^T) / 2: exactly symmetric in floating point."""
    return 0.5 * (P + P.T)


class KalmanTracker:
    """Tracks objects from noisy detections; one instance per sensor stream.

    Deterministic: the same calls give the same tracks and ids. Not thread-safe.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        if config is not None and not isinstance(config, TrackerConfig):
            raise PlannerConfigError(
                "config", f"must be a TrackerConfig or None, got {type(config).__name__}"
            )
        self.config = config if config is not None else TrackerConfig()
        c = self.config
        self._R_full = np.diag([c.position_std**2, c.speed_std**2, c.lateral_std**2])
        self._R_pos = np.diag([c.position_std**2, c.lateral_std**2])
        self._gate = {2: c.gate_threshold(2), 3: c.gate_threshold(3)}
        self.reset()

    def reset(self) -> None:
        """Forget every track, the clock and the counters."""
        self._tracks: list[_TrackState] = []
        self._by_sensor: dict[str, _TrackState] = {}
        self._time: float | None = None
        self._next_id = 0
        self._rejected = 0

    @property
    def rejected(self) -> int:
        """Detections rejected so far (non-finite or non-positive size, duplicate sensor id)."""
        return self._rejected

    @property
    def time(self) -> float | None:
        """Time of the last update [s], ``None`` before the first."""
        return self._time

    @property
    def tracks(self) -> tuple[Track, ...]:
        """Every live track (tentative and confirmed) in birth order, with its covariance."""
        return tuple(self._snapshot(tr) for tr in self._tracks)

    @property
    def confirmed_tracks(self) -> tuple[Track, ...]:
        """The confirmed tracks in birth order."""
        return tuple(self._snapshot(tr) for tr in self._tracks if tr.confirmed)

    def objects(self) -> tuple[ObjectState, ...]:
        """The confirmed tracks as planner objects, as the last :meth:`update` returned them."""
        k = self.config.lat_speed_significance
        return tuple(self._object(tr, k) for tr in self._tracks if tr.confirmed)

    def update(self, detections: Sequence[Detection], t: float) -> tuple[ObjectState, ...]:
        """Predict every track to ``t`` [s], associate and fuse ``detections``, manage tracks.

        Returns the confirmed tracks as :class:`ObjectState` in birth order. A detection with a
        NaN/inf (or a size <= 0, or a sensor id repeated in the same call) is dropped and counted
        in :attr:`rejected`: the result is the same as if it had not been passed.

        Raises:
            PlannerInputError: ``field="t"`` when ``t`` is not a finite number or earlier than
                the last update; ``field="detections"`` (``"detections[i]"``) when
                ``detections`` is not a sequence of :class:`Detection`. Nothing changes then.
        """
        t = self._check_time(t)
        dets = self._check_detections(detections)
        valid: list[Detection] = []
        for det in dets:
            if _valid(det):
                valid.append(det)
            else:
                self._rejected += 1

        self._predict(t)

        # 1. sensor ids: a known id updates its track; an unknown id gives a new bound track.
        assigned: dict[int, Detection] = {}  # id(track state) -> detection
        seen_ids: set[str] = set()
        anonymous: list[Detection] = []
        births: list[Detection] = []
        for det in valid:
            if det.sensor_id is None:
                anonymous.append(det)
                continue
            if det.sensor_id in seen_ids:
                self._rejected += 1
                continue
            seen_ids.add(det.sensor_id)
            bound = self._by_sensor.get(det.sensor_id)
            if bound is None:
                births.append(det)
            else:
                assigned[id(bound)] = det

        # 2. anonymous detections: global nearest neighbour inside the gate.
        free = [tr for tr in self._tracks if id(tr) not in assigned]
        if anonymous and free:
            rows, cols = self._associate(free, anonymous)
            taken = set(cols.tolist())
            for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
                assigned[id(free[r])] = anonymous[c]
            births.extend(det for j, det in enumerate(anonymous) if j not in taken)
        else:
            births.extend(anonymous)

        # 3. update associated tracks, count misses, delete.
        c = self.config
        survivors: list[_TrackState] = []
        for tr in self._tracks:
            hit = assigned.get(id(tr))
            if hit is not None:
                self._fuse(tr, hit, t)
                survivors.append(tr)
                continue
            tr.misses += 1
            dead = (not tr.confirmed) or tr.misses >= c.deletion_misses
            dead = dead or (t - tr.last_update) > c.max_coast_time
            if dead:
                if tr.sensor_id is not None:
                    self._by_sensor.pop(tr.sensor_id, None)
            else:
                survivors.append(tr)
        self._tracks = survivors

        # 4. births (tentative unless M == 1).
        for det in births:
            self._birth(det, t)
        return self.objects()

    # -- internals -------------------------------------------------------------------------

    @staticmethod
    def _check_detections(detections: Sequence[Detection]) -> tuple[Detection, ...]:
        if isinstance(detections, str | bytes | Detection):
            raise PlannerInputError("detections", f"must be a sequence of Detection, got {detections!r}")
        try:
            dets = tuple(detections)
        except TypeError:
            raise PlannerInputError(
                "detections", f"must be a sequence of Detection, got {type(detections).__name__}"
            ) from None
        for i, det in enumerate(dets):
            if not isinstance(det, Detection):
                raise PlannerInputError(f"detections[{i}]", f"must be a Detection, got {type(det).__name__}")
        return dets

    def _check_time(self, t: float) -> float:
        if not is_real(t):
            raise PlannerInputError("t", f"must be a number, got {t!r}")
        t = float(t)
        if not math.isfinite(t):
            raise PlannerInputError("t", f"must be finite, got {t!r}")
        if self._time is not None and t < self._time:
            raise PlannerInputError("t", f"time went backwards: {t!r} s < last update {self._time!r} s")
        return t

    def _predict(self, t: float) -> None:
        """Constant-velocity prediction of every track from the last update time to ``t``."""
        last, self._time = self._time, t
        if last is None or t == last or not self._tracks:
            return
        dt = t - last
        F = np.eye(4)
        F[0, 1] = F[2, 3] = dt
        q = Q_discrete_white_noise(dim=2, dt=dt, var=1.0)
        Q = np.zeros((4, 4))
        Q[:2, :2] = q * self.config.accel_std**2
        Q[2:, 2:] = q * self.config.lat_accel_std**2
        for tr in self._tracks:
            tr.kf.predict(F=F, Q=Q)
            tr.kf.P = _symmetrise(tr.kf.P)

    def _associate(
        self, tracks: list[_TrackState], dets: list[Detection]
    ) -> tuple[np.ndarray[Any, np.dtype[np.intp]], np.ndarray[Any, np.dtype[np.intp]]]:
        """Gated global nearest neighbour: (track rows, detection columns) of accepted pairs.

        Cost of a pair = negative log-likelihood of the innovation, d^2 + ln det S + m ln 2 pi,
        so detections with and without speed compete fairly; pairs with d^2 above the chi2 gate
        are never accepted. Vectorised over the (n_tracks, n_dets) matrix.
        """
        X = np.stack([tr.kf.x for tr in tracks])  # (n, 4)
        P = np.stack([tr.kf.P for tr in tracks])  # (n, 4, 4)
        has_speed = np.array([det.speed is not None for det in dets])  # (m,)
        Z = np.array([[det.s, det.speed if det.speed is not None else 0.0, det.d] for det in dets])  # (m, 3)

        Y = Z[None, :, :] - X[:, None, :3]  # (n, m, 3) innovations [s, v_s, d]
        S3 = P[:, :3, :3] + self._R_full  # (n, 3, 3)
        idx = np.array([0, 2])
        S2 = P[:, idx[:, None], idx[None, :]] + self._R_pos  # (n, 2, 2)
        d2_3 = np.einsum("nmi,nij,nmj->nm", Y, np.linalg.inv(S3), Y)
        Y2 = Y[:, :, idx]
        d2_2 = np.einsum("nmi,nij,nmj->nm", Y2, np.linalg.inv(S2), Y2)
        logdet3 = np.linalg.slogdet(S3)[1]  # (n,)
        logdet2 = np.linalg.slogdet(S2)[1]
        d2 = np.where(has_speed[None, :], d2_3, d2_2)
        cost = np.where(
            has_speed[None, :],
            d2_3 + logdet3[:, None] + 3.0 * _LN_2PI,
            d2_2 + logdet2[:, None] + 2.0 * _LN_2PI,
        )
        gate = np.where(has_speed, self._gate[3], self._gate[2])  # (m,)
        inside = d2 <= gate[None, :]
        if not inside.any():
            empty = np.zeros(0, dtype=np.intp)
            return empty, empty
        rows, cols = linear_sum_assignment(np.where(inside, cost, _BIG))
        keep = inside[rows, cols]
        return rows[keep].astype(np.intp), cols[keep].astype(np.intp)

    def _fuse(self, tr: _TrackState, det: Detection, t: float) -> None:
        """Kalman update of ``tr`` with ``det`` (Joseph form in filterpy, then symmetrised)."""
        if det.speed is None:
            z = np.array([det.s, det.d], dtype=np.float64)
            tr.kf.update(z, R=self._R_pos, H=_H_POS)
        else:
            z = np.array([det.s, det.speed, det.d], dtype=np.float64)
            tr.kf.update(z, R=self._R_full, H=_H_FULL)
        tr.kf.P = _symmetrise(tr.kf.P)
        tr.hits += 1
        tr.misses = 0
        tr.last_update = t
        tr.length = float(det.length)
        tr.width = float(det.width)
        if tr.hits >= self.config.confirmation_hits:
            tr.confirmed = True

    def _birth(self, det: Detection, t: float) -> None:
        c = self.config
        kf = KalmanFilter(dim_x=4, dim_z=3)
        speed = 0.0 if det.speed is None else float(det.speed)
        speed_var = c.initial_speed_std**2 if det.speed is None else c.speed_std**2
        kf.x = np.array([float(det.s), speed, float(det.d), 0.0])
        kf.P = np.diag([c.position_std**2, speed_var, c.lateral_std**2, c.initial_lat_speed_std**2])
        if det.sensor_id is not None:
            track_id = det.sensor_id
        else:
            track_id = f"trk{self._next_id}"
            self._next_id += 1
        tr = _TrackState(track_id, det.sensor_id, kf, t, float(det.length), float(det.width))
        tr.confirmed = c.confirmation_hits <= 1
        self._tracks.append(tr)
        if det.sensor_id is not None:
            self._by_sensor[det.sensor_id] = tr

    @staticmethod
    def _snapshot(tr: _TrackState) -> Track:
        mean = np.array(tr.kf.x, dtype=np.float64).reshape(4)
        cov = np.array(tr.kf.P, dtype=np.float64).reshape(4, 4)
        mean.setflags(write=False)
        cov.setflags(write=False)
        return Track(
            id=tr.id,
            mean=mean,
            covariance=cov,
            confirmed=tr.confirmed,
            hits=tr.hits,
            misses=tr.misses,
            last_update=tr.last_update,
            length=tr.length,
            width=tr.width,
            sensor_id=tr.sensor_id,
        )

    @staticmethod
    def _object(tr: _TrackState, significance: float) -> ObjectState:
        """The planner object of a confirmed track (:func:`_planner_object`)."""
        return _planner_object(tr.id, tr.kf.x, float(tr.kf.P[3, 3]), tr.length, tr.width, significance)


def _planner_object(
    track_id: str, x: FloatArray, lat_speed_var: float, length: float, width: float, significance: float
) -> ObjectState:
    """The planner object of a track state ``x`` = [s, v_s, d, v_d] (4,): speed clipped at >= 0,
    the lateral speed passed on only where ``|v_d|`` exceeds ``significance`` standard deviations
    (``sqrt(lat_speed_var)``) of its estimate, else 0."""
    lat_speed = float(x[3])
    if abs(lat_speed) <= significance * math.sqrt(max(lat_speed_var, 0.0)):
        lat_speed = 0.0
    return ObjectState(
        id=track_id,
        s=float(x[0]),
        speed=max(float(x[1]), 0.0),
        length=length,
        width=width,
        d=float(x[2]),
        lat_speed=lat_speed,
    )
