"""The ego's object sensor: ground truth within range, optional noise, dropouts and tracking.

Without noise the sensor returns the ground truth of every vehicle whose centre lies within
``range`` ahead or behind. With noise (Gaussian on s, d and speed) or dropouts (each object
missed independently per frame) the detections go through gapplanner's
:class:`~gapplanner.tracking.KalmanTracker` and the planner sees its confirmed tracks. The
tracker needs a few frames to confirm a track; at a reset it is primed with two synthetic
earlier frames (the first frame extrapolated backwards at constant velocity, with fresh noise)
so the first observation already holds confirmed tracks.

With ``SensorConfig.tracker = False`` the planner sees the raw detections of the current frame
instead (the same noise stream; a dropped object is simply missing; no lateral speed, which
only the tracker estimates): the baseline that shows what the tracker buys.

Tracks (or raw detections) may overlap each other or the ego by a noise-sized amount;
:func:`separate` pushes them apart (the planner rejects overlapping inputs).

An object given only by its lane (``d is None``) is taken at that lane's centre line
(:func:`lateral_offset`), as the planner does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from gapplanner.records import EgoState, ObjectState
from gapplanner.road import Road
from gapplanner.tracking import Detection, KalmanTracker, TrackerConfig
from sim.config import SensorConfig


def lateral_offset(obj: ObjectState, road: Road) -> float:
    """Lateral offset d [m] of ``obj``'s centre: its ``d``, else the centre line of its ``lane``.

    Raises:
        ValueError: the object has neither (the planner rejects such an object too).
    """
    if obj.d is not None:
        return float(obj.d)
    if obj.lane is not None:
        return road.lane_center(int(obj.lane))
    raise ValueError(f"object {obj.id!r} has neither d nor lane")


class Sensor:
    """Range-limited, optionally noisy object sensor (one per world).

    Args:
        config: the sensor's range, noise and dropouts.
        step_length: time between two frames [s].
        road: the road (lane centres of objects given only by their lane).
    """

    def __init__(self, config: SensorConfig, step_length: float, road: Road) -> None:
        self.config = config
        self._dt = step_length
        self._road = road
        self._rng = np.random.default_rng(0)
        self._tracker: KalmanTracker | None = None
        if config.noisy and config.tracker:
            eps = 0.05
            self._tracker = KalmanTracker(
                TrackerConfig(
                    position_std=max(config.position_std, eps),
                    lateral_std=max(config.lateral_std, eps),
                    speed_std=max(config.speed_std, eps),
                )
            )

    @property
    def tracker(self) -> KalmanTracker | None:
        """The Kalman tracker (``None`` for the noiseless sensor and the raw one)."""
        return self._tracker

    @property
    def raw(self) -> bool:
        """True when the planner gets the raw noisy detections (noise on, tracker off)."""
        return self.config.noisy and self._tracker is None

    def visible(self, ego: EgoState, truth: Sequence[ObjectState]) -> list[ObjectState]:
        """Ground-truth objects whose centre is within range ahead or behind."""
        r = self.config.range
        return [o for o in truth if abs(o.s - ego.s) <= r]

    def reset(
        self, seed: int, ego: EgoState, truth: Sequence[ObjectState], t: float
    ) -> tuple[ObjectState, ...]:
        """Start a new episode (noise stream from ``seed``) and perceive the first frame."""
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E45]))
        if self._tracker is None:
            return self.perceive(ego, truth, t)
        self._tracker.reset()
        seen = self.visible(ego, truth)
        for back in (2, 1):
            dt = back * self._dt
            earlier = [
                ObjectState(
                    id=o.id,
                    s=o.s - o.speed * dt,
                    speed=o.speed,
                    length=o.length,
                    width=o.width,
                    d=o.d,
                    lane=o.lane,
                )
                for o in seen
            ]
            self._tracker.update(self._detections(earlier), t - dt)
        return self._track(ego, seen, t)

    def perceive(self, ego: EgoState, truth: Sequence[ObjectState], t: float) -> tuple[ObjectState, ...]:
        """Objects the planner works on at time ``t`` [s]: ground truth, confirmed tracks or
        (tracker off) the raw detections."""
        seen = self.visible(ego, truth)
        if self._tracker is None:
            return self._raw_frame(ego, seen) if self.config.noisy else tuple(seen)
        return self._track(ego, seen, t)

    def _raw_frame(self, ego: EgoState, seen: Sequence[ObjectState]) -> tuple[ObjectState, ...]:
        """This frame's detections as objects (sensor ids, measured s, d, speed; lateral speed 0),
        within range by their measured position and separated."""
        r = self.config.range
        objects = [
            ObjectState(
                id=str(det.sensor_id),
                s=det.s,
                speed=float(det.speed or 0.0),
                length=det.length,
                width=det.width,
                d=det.d,
            )
            for det in self._detections(seen)
            if abs(det.s - ego.s) <= r
        ]
        return separate(ego, objects, self._road)

    def _track(self, ego: EgoState, seen: Sequence[ObjectState], t: float) -> tuple[ObjectState, ...]:
        assert self._tracker is not None
        tracks = self._tracker.update(self._detections(seen), t)
        r = self.config.range
        on_road = [self._on_road(o) for o in tracks if abs(o.s - ego.s) <= r]
        return separate(ego, on_road, self._road)

    def _on_road(self, obj: ObjectState) -> ObjectState:
        """``obj`` with its estimated ``d`` clipped to the road (:func:`on_road_offset`)."""
        if obj.d is None:
            return obj
        d = on_road_offset(obj.d, obj.width, self._road)
        return obj if d == obj.d else dataclasses.replace(obj, d=d)

    def _detections(self, seen: Sequence[ObjectState]) -> list[Detection]:
        c = self.config
        n = len(seen)
        if n == 0:
            return []
        noise = self._rng.standard_normal((n, 3)) * np.array([c.position_std, c.lateral_std, c.speed_std])
        keep = self._rng.random(n) >= c.dropout_prob
        out = []
        for k, o in enumerate(seen):
            if not keep[k]:
                continue
            d = lateral_offset(o, self._road) + float(noise[k, 1])
            out.append(
                Detection(
                    s=o.s + float(noise[k, 0]),
                    d=on_road_offset(d, o.width, self._road),
                    speed=max(o.speed + float(noise[k, 2]), 0.0),
                    sensor_id=o.id,
                    length=o.length,
                    width=o.width,
                )
            )
        return out


def on_road_offset(d: float, width: float, road: Road) -> float:
    """``d`` [m] clipped so that a body ``width`` [m] wide lies within the road's edges: the
    sensor knows the map, and a measured or tracked centre off the paved width is noise (the
    planner rejects it as off the road)."""
    road_width = road.n_lanes * road.lane_width
    half = 0.5 * min(width, road_width)
    return min(max(d, half), road_width - half)


def separate(
    ego: EgoState, objects: Sequence[ObjectState], road: Road, clearance: float = 0.05
) -> tuple[ObjectState, ...]:
    """``objects`` with overlapping bodies pushed apart longitudinally.

    A body overlapping the ego, or a body nearer the ego, is moved away from the ego until
    the two are ``clearance`` [m] apart. Positions of non-overlapping objects are unchanged.
    Objects given only by their lane count at its centre line (:func:`lateral_offset`).
    """
    n = len(objects)
    if n == 0:
        return ()
    s = np.array([o.s for o in objects])
    d = np.array([lateral_offset(o, road) for o in objects])
    length = np.array([o.length for o in objects])
    width = np.array([o.width for o in objects])
    all_s, all_d = np.append(s, ego.s), np.append(d, ego.d)
    all_l, all_w = np.append(length, ego.length), np.append(width, ego.width)
    ds = np.abs(all_s[:, None] - all_s[None, :]) < 0.5 * (all_l[:, None] + all_l[None, :])
    dd = np.abs(all_d[:, None] - all_d[None, :]) < 0.5 * (all_w[:, None] + all_w[None, :])
    if not np.triu(ds & dd, k=1).any():
        return tuple(objects)
    # Resolve outward from the ego: bodies sorted by distance, each pushed clear of the
    # already-fixed ones (the ego first).
    order = np.argsort(np.abs(s - ego.s), kind="stable")
    fixed_s, fixed_d, fixed_l, fixed_w = [ego.s], [ego.d], [ego.length], [ego.width]
    new_s = s.copy()
    for i in order:
        si = new_s[i]
        ahead = si >= ego.s
        for _ in range(len(fixed_s) + 1):
            moved = False
            for fs, fd, fl, fw in zip(fixed_s, fixed_d, fixed_l, fixed_w, strict=True):
                if abs(si - fs) < 0.5 * (length[i] + fl) and abs(d[i] - fd) < 0.5 * (width[i] + fw):
                    si = fs + (1.0 if ahead else -1.0) * (0.5 * (length[i] + fl) + clearance)
                    moved = True
            if not moved:
                break
        new_s[i] = si
        fixed_s.append(si)
        fixed_d.append(d[i])
        fixed_l.append(length[i])
        fixed_w.append(width[i])
    return tuple(
        o if new_s[k] == o.s else dataclasses.replace(o, s=float(new_s[k])) for k, o in enumerate(objects)
    )
