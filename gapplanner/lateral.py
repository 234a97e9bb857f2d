"""Stage 2 of a planning cycle: the lateral manoeuvres (paper, "Trajectory Planning").

Keep lane, and a lane change of every configured (delay, duration) to each neighbour lane (a
delayed one holds the current lane centre first), each the jerk-optimal lateral QP of
:func:`gapplanner.qp.build_lateral_qp` with a fixed end knot. Closed-form minimisers decide
almost every profile; a profile whose minimiser violates the lateral acceleration limit is
certified infeasible in closed form or solved as the QP reduced to the null space of its
equalities. From each profile follows, knot by knot, which lanes the ego's body occupies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gapplanner import _kernels_lateral as lat_kernels
from gapplanner._numerics import (
    SHORTCUT_TOLERANCE,
    BoolArray,
    IntArray,
    filled_int,
    is_zero,
    safe_solve,
)
from gapplanner.config import PlannerConfig
from gapplanner.qp import LateralQP, build_lateral_qp, lane_change_end_knot, lateral_infeasible
from gapplanner.records import EgoState, FloatArray
from gapplanner.road import Road
from gapplanner.solvers import QPSolver, SolverFactory


@dataclass(frozen=True, slots=True, eq=False)
class LateralProfile:
    """One lateral manoeuvre of a cycle (keep lane or a lane change of one duration)."""

    target_lane: int
    duration: float | None
    """Lane-change duration [s]; ``None`` for keep lane."""
    delay: float | None
    """Start delay of the lane change [s] (the ego holds its lane centre until then);
    ``None`` for keep lane."""
    ok: bool
    """The profile exists and satisfies the lateral limits."""
    d: FloatArray
    """Lateral offset, (N+1,) [m]."""
    lat_speed: FloatArray
    """(N+1,) [m/s]."""
    lat_accel: FloatArray
    """(N+1,) [m/s^2]."""
    lat_jerk: FloatArray
    """(N,) [m/s^3]."""
    cost_jerk: float
    """Weighted lateral jerk term."""
    cost_lane: float
    """Weighted lane-centre term."""
    occupies: BoolArray
    """(n_lanes, N+1): the ego body overlaps lane j at knot k by more than the margin."""
    n_solves: int
    """QPs this profile handed to the solver this cycle (0 when the closed form was optimal; a
    hold shared by several delayed profiles is counted on the first)."""


@dataclass(frozen=True, slots=True)
class LaneChangeTiming:
    """One lane-change timing: start after ``delay`` [s] (knot ``k_delay``), take ``duration``."""

    k_delay: int
    delay: float
    k_duration: int
    duration: float


class _Rows(NamedTuple):
    """What each of ``P`` lateral profiles does (:class:`LateralProfiles` fields of one name)."""

    lanes_of: tuple[int, ...]
    """Target lane of each profile."""
    durations: tuple[float | None, ...]
    """Lane-change durations [s]; ``None`` for keep lane."""
    delays: tuple[float | None, ...]
    """Start delays [s]; ``None`` for keep lane."""


@dataclass(frozen=True, slots=True, eq=False)
class _LatLayout:
    """The constant structure of one set of lateral profiles (``P`` profiles, ``N`` knots);
    see :meth:`LateralPlanner._lat_layout`. Arrays are read-only."""

    keys: tuple[int | None, ...]
    """Manoeuvre of each row solved from the measured state."""
    targets: FloatArray
    """Target offset of each of those rows [m]."""
    src: IntArray
    """(P,) the solved row each profile starts from."""
    take: BoolArray
    """(P, N) the jerk of knot k comes from that row (else from ``template``)."""
    template: FloatArray
    """(P, N) the lane changes from rest after the delay knot [m/s^3], zeros elsewhere."""
    rest_ok: BoolArray
    """(P,) the lane change from rest exists (True where there is none)."""
    count: BoolArray
    """(P,) the profile counts its row's solver calls (a shared hold counts once)."""
    tgt: FloatArray
    """(P,) target lane centre [m]."""
    end_knot: IntArray
    """(P,) knot at which the manoeuvre ends (N+1 for keep lane)."""
    after_end: BoolArray
    """(P, N+1) knot k is at or after the end knot."""
    lanes_of: tuple[int, ...]
    durations: tuple[float | None, ...]
    delays: tuple[float | None, ...]


@dataclass(frozen=True, slots=True, eq=False)
class LateralProfiles:
    """The ``P`` lateral profiles of a cycle as arrays (:meth:`LateralPlanner.profiles`); row
    ``i`` is :meth:`profile` ``(i)``, made only where a record needs it."""

    target_lane: tuple[int, ...]
    duration: tuple[float | None, ...]
    """Lane-change durations [s]; ``None`` for keep lane."""
    delay: tuple[float | None, ...]
    """Start delays [s]; ``None`` for keep lane."""
    ok: BoolArray
    """(P,) the profile exists and satisfies the lateral limits."""
    d: FloatArray
    """(P, N+1) lateral offsets [m]."""
    lat_speed: FloatArray
    """(P, N+1) [m/s]."""
    lat_accel: FloatArray
    """(P, N+1) [m/s^2]."""
    lat_jerk: FloatArray
    """(P, N) [m/s^3]."""
    cost_jerk: FloatArray
    """(P,) weighted lateral jerk terms."""
    cost_lane: FloatArray
    """(P,) weighted lane-centre terms."""
    cost: FloatArray
    """(P,) ``cost_jerk + cost_lane``."""
    occupies: BoolArray
    """(P, n_lanes, N+1): the ego body overlaps lane j at knot k by more than the margin (all
    False for a profile that is not ok)."""
    n_solves: IntArray
    """(P,) QPs each profile handed to the solver this cycle (see :class:`LateralProfile`)."""

    def __len__(self) -> int:
        return len(self.target_lane)

    def profile(self, i: int) -> LateralProfile:
        """Profile ``i`` as a record."""
        return LateralProfile(
            target_lane=self.target_lane[i],
            duration=self.duration[i],
            delay=self.delay[i],
            ok=bool(self.ok[i]),
            d=self.d[i],
            lat_speed=self.lat_speed[i],
            lat_accel=self.lat_accel[i],
            lat_jerk=self.lat_jerk[i],
            cost_jerk=float(self.cost_jerk[i]),
            cost_lane=float(self.cost_lane[i]),
            occupies=self.occupies[i],
            n_solves=int(self.n_solves[i]),
        )

    def records(self) -> tuple[LateralProfile, ...]:
        """Every profile as a record."""
        return tuple(self.profile(i) for i in range(len(self)))


class LateralPlanner:
    """The lateral profiles of a cycle; every constant (closed-form maps, layouts, the lane
    changes from rest, the keep-lane profiles at rest) is made in ``__init__``.

    Args:
        config: the planner parameters.
        road: lane numbering and widths.
        factory: builds the solver of each reduced lateral QP.
    """

    def __init__(self, config: PlannerConfig, road: Road, factory: SolverFactory) -> None:
        cfg = self.config = config
        self.road = road
        self.qp: LateralQP = build_lateral_qp(cfg)
        """The lateral QPs (maps, closed forms, reduced problems)."""
        self.solvers: dict[int | None, QPSolver] = {
            k: factory(red.H, red.A) for k, red in self.qp.reduced.items() if red.H.size
        }
        """Solver of each reduced lateral QP, by manoeuvre key."""
        n = self._n = cfg.n_steps
        # Lane changes: unique (delay knot, duration knot) pairs that fit into the horizon
        # (several values may round to the same knot; the first configured one is reported).
        durations: dict[int, float] = {}
        for T in cfg.lane_change_durations:
            durations.setdefault(lane_change_end_knot(T, cfg.dt), T)
        delays: dict[int, float] = {}
        for D in cfg.lane_change_delays:
            delays.setdefault(lane_change_end_knot(D, cfg.dt), D)
        self._pairs: tuple[LaneChangeTiming, ...] = tuple(
            LaneChangeTiming(k_d, D, k_t, T)
            for k_d, D in sorted(delays.items())
            for k_t, T in sorted(durations.items())
            if k_d + k_t <= n
        )
        self._holds: tuple[int, ...] = tuple(sorted({p.k_delay for p in self._pairs if p.k_delay > 0}))
        lm = self.qp.maps
        self._lat_Fa = np.ascontiguousarray(lm.Fa)  # (N+1, 3)
        self._lat_Ma = np.ascontiguousarray(lm.Ma)  # (N+1, N)
        self._lat_limit = cfg.max_lat_accel + SHORTCUT_TOLERANCE
        """Acceleration bound of a closed-form minimiser [m/s^2]."""
        w = cfg.weights
        self._lat_par = np.array(
            [
                cfg.max_lat_accel,
                cfg.feasibility_tolerance,
                w.lat_jerk,
                w.lane_center,
                0.0,
                cfg.lane_occupancy_margin,
                cfg.dt,
            ]
        )
        """Parameters of :func:`gapplanner._kernels_lateral.profile_rows` (the width is set per call)."""
        # Closed-form minimisers of every manoeuvre key (None = keep lane, k = ends at knot k),
        # stacked (K, N, 4); keys without a closed form (fewer than 3 intervals) get zeros and
        # are invalid.
        keys: list[int | None] = [None, *sorted({p.k_duration for p in self._pairs} | set(self._holds))]
        self._key_row: dict[int | None, int] = {k: r for r, k in enumerate(keys)}
        self._lat_X = np.stack(
            [self.qp.x_keep if k is None else self.qp.x_change.get(k, np.zeros((n, 4))) for k in keys]
        )
        # The key batches of _lateral_profiles for 0, 1 and 2 neighbour lanes (read-only).
        self._lat_batches: dict[tuple[int | None, ...], tuple[FloatArray, BoolArray]] = {}
        for n_side in (0, 1, 2):
            direct = [p.k_duration for p in self._pairs if p.k_delay == 0] * n_side
            batch_keys = (None, *direct, *(self._holds if n_side else ()))
            X_b, valid_b = self._gather_lat_batch(batch_keys)
            self._lat_batches[batch_keys] = (X_b, valid_b)
        centres = np.array([self.road.lane_center(j) for j in range(self.road.n_lanes)])
        self._lane_left = centres - 0.5 * self.road.lane_width
        self._lane_right = centres + 0.5 * self.road.lane_width
        # The lane-change part of a delayed manoeuvre starts at rest on the current lane centre,
        # so it depends only on (current lane, target lane, duration): solved once here.
        self._from_rest: dict[tuple[int, int, int], tuple[FloatArray, bool]] = {}
        if self._holds:
            rest_keys = [
                (j, j + side, p.k_duration)
                for j in range(self.road.n_lanes)
                for side in (-1, 1)
                if 0 <= j + side < self.road.n_lanes
                for p in self._pairs
                if p.k_delay > 0
            ]
            rest_keys = list(dict.fromkeys(rest_keys))
            x_rest = np.zeros((len(rest_keys), 3))
            x_rest[:, 0] = [centres[j] for j, _, _ in rest_keys]
            u_rest, _, ok_rest = self.lateral_jerks(
                x_rest, centres[[lane for _, lane, _ in rest_keys]], [k for _, _, k in rest_keys]
            )
            for i, key in enumerate(rest_keys):
                self._from_rest[key] = (u_rest[i], bool(ok_rest[i]))
        # The profile layouts of every ego lane with each set of neighbour lanes.
        self._lat_layouts: dict[tuple[int, tuple[int, ...]], _LatLayout] = {}
        for j in range(self.road.n_lanes):
            side = [lane for lane in (j - 1, j + 1) if 0 <= lane < self.road.n_lanes]
            for subset in ((), *((lane,) for lane in side), tuple(side)):
                self._lat_layouts.setdefault((j, subset), self._lat_layout(j, subset))
        # Keep lane at rest on a lane centre (lateral state zero, the common case while
        # following the own gap): the profile depends only on (lane, ego width), so it is
        # planned once here for the default ego width, by the same code as any other cycle.
        self._rest_width: float = EgoState(s=0.0, d=0.0, speed=0.0).width
        self._keep_at_rest: tuple[LateralProfiles, ...] = tuple(
            self._plan_lateral(np.array([centres[j], 0.0, 0.0]), j, (), float(self._rest_width))
            for j in range(self.road.n_lanes)
        )

    def _lat_batch(self, keys: tuple[int | None, ...]) -> tuple[FloatArray, BoolArray]:
        """The closed-form maps (P, N, 4) and the existence (P,) of manoeuvres ``keys``; the
        batches a cycle uses (keep lane, then the lane changes of 0, 1 or 2 lanes) come from
        ``__init__``, others are gathered."""
        batch = self._lat_batches.get(keys)
        if batch is None:
            batch = self._gather_lat_batch(keys)
        return batch

    def _gather_lat_batch(self, keys: tuple[int | None, ...]) -> tuple[FloatArray, BoolArray]:
        """:meth:`_lat_batch` by gathering the rows of ``self._lat_X``."""
        X = self._lat_X[[self._key_row[k] for k in keys]]  # (P, N, 4)
        valid = np.array([k is None or k in self.qp.x_change for k in keys], dtype=np.bool_)
        X.setflags(write=False)  # read-only like the batches of __init__ (one kernel signature)
        valid.setflags(write=False)
        return X, valid

    def lateral_jerks(
        self, x0: FloatArray, targets: FloatArray, keys: Sequence[int | None]
    ) -> tuple[FloatArray, IntArray, BoolArray]:
        """Optimal lateral jerks of manoeuvres ``keys`` (None = keep lane, k = ends at knot k).

        Args:
            x0: initial lateral states (d, d', d''), (P, 3) [m, m/s, m/s^2], or one (3,) for all.
            targets: target offsets, (P,) [m].
            keys: manoeuvre of each row.

        Returns:
            Jerks (P, N) [m/s^3], solver calls (P,), and whether each exists (P,).

        The closed-form minimisers come from one batched product; a row that violates the
        lateral acceleration limit is either certified infeasible in closed form
        (:func:`~gapplanner.qp.lateral_infeasible`) or handed to the solver, as the QP reduced
        to the null space of its equalities.
        """
        lat = self.qp
        X, valid_keys = self._lat_batch(tuple(keys))
        x0_rows = x0.reshape(-1, 3)
        U, A_all, valid, over = lat_kernels.closed_form(
            X, x0_rows, targets, self._lat_Fa, self._lat_Ma, valid_keys, self._lat_limit
        )
        n_solves = np.zeros(len(keys), dtype=np.int64)
        amax = self.config.max_lat_accel
        for i in over.tolist():
            red = lat.reduced[keys[i]]
            x0_i = x0 if x0.ndim == 1 else x0[i]
            if lateral_infeasible(red, x0_i, float(targets[i])):  # exact, no solver needed
                valid[i] = False
                continue
            # Reduced QP in the null space of the manoeuvre's equalities (no linear term).
            a_p = A_all[i, 1 : red.n_rows + 1]
            solver = self.solvers.get(keys[i])
            n_solves[i] = 1
            sol = (
                safe_solve(solver, np.zeros(red.H.shape[0]), -amax - a_p, amax - a_p)
                if solver is not None
                else None
            )
            if sol is not None and sol.solved and sol.x is not None:
                U[i] = U[i] + red.Z @ sol.x
            else:
                valid[i] = False
        return U, n_solves, valid

    def profiles(self, ego: EgoState, ego_lane: int, lanes: Sequence[int]) -> LateralProfiles:
        """Keep lane (index 0), then every (delay, duration) lane change to each of ``lanes``.

        Immediate lane changes start from the measured lateral state. A delayed one is the hold
        (the jerk-optimal return to the current-lane centre at rest by the delay knot, under the
        lateral acceleration limit: shared by both neighbour lanes) followed by the lane change
        from rest (precomputed in ``__init__``); the state at the delay knot is fixed, so the two
        parts are solved independently and exactly.
        """
        at_rest = ego.width == self._rest_width and is_zero(ego.lat_speed) and is_zero(ego.lat_accel)
        if not lanes and at_rest:
            centre = self.road.lane_center(ego_lane)
            if ego.d == centre and math.copysign(1.0, ego.d) == math.copysign(1.0, centre):
                return self._keep_at_rest[ego_lane]
        x0 = np.array([ego.d, ego.lat_speed, ego.lat_accel], dtype=np.float64)
        return self._plan_lateral(x0, ego_lane, lanes, float(ego.width))

    def _lat_layout(self, ego_lane: int, lanes: tuple[int, ...]) -> _LatLayout:
        """How the profiles of :meth:`_plan_lateral` are put together for an ego on ``ego_lane``
        and lane changes to ``lanes``: keep lane (profile 0), then every (delay, duration) pair
        to each lane. The rows solved from the measured state are keep lane, the immediate lane
        changes and the holds; a delayed profile is its hold up to the delay knot, then the lane
        change from rest (``self._from_rest``), then zeros."""
        road, n = self.road, self._n
        centre = road.lane_center(ego_lane)
        keys: list[int | None] = [None]
        targets = [centre]
        for lane in lanes:
            for pair in self._pairs:
                if pair.k_delay == 0:
                    keys.append(pair.k_duration)
                    targets.append(road.lane_center(lane))
        n_direct = len(keys)
        holds = self._holds if lanes else ()  # keep lane alone needs no hold
        keys.extend(holds)
        targets.extend([centre] * len(holds))
        hold_row = {k: n_direct + i for i, k in enumerate(holds)}
        n_prof = 1 + len(lanes) * len(self._pairs)
        src = np.zeros(n_prof, dtype=np.int64)
        take = np.ones((n_prof, n), dtype=np.bool_)
        template = np.zeros((n_prof, n))
        rest_ok = np.ones(n_prof, dtype=np.bool_)
        count = np.ones(n_prof, dtype=np.bool_)
        tgt = np.empty(n_prof)
        end_knot = filled_int(n_prof, n + 1)
        tgt[0] = centre
        lanes_of = [ego_lane]
        durations: list[float | None] = [None]
        delays: list[float | None] = [None]
        hold_counted: set[int] = set()
        i, r = 1, 1
        for lane in lanes:
            for pair in self._pairs:
                tgt[i] = road.lane_center(lane)
                end_knot[i] = pair.k_delay + pair.k_duration
                lanes_of.append(lane)
                durations.append(pair.duration)
                delays.append(pair.delay)
                if pair.k_delay == 0:
                    src[i] = r
                    r += 1
                else:
                    h = hold_row[pair.k_delay]
                    u_rest, ok_rest = self._from_rest[(ego_lane, lane, pair.k_duration)]
                    src[i] = h
                    take[i, pair.k_delay :] = False
                    template[i, pair.k_delay : end_knot[i]] = u_rest[: pair.k_duration]
                    rest_ok[i] = ok_rest
                    count[i] = h not in hold_counted  # a hold shared by several profiles counts once
                    hold_counted.add(h)
                i += 1
        after_end = np.arange(n + 1)[None, :] >= end_knot[:, None]
        arrays = (src, take, template, rest_ok, count, tgt, end_knot, after_end)
        for arr in arrays:
            arr.setflags(write=False)
        targets_arr = np.array(targets)  # writable, as every caller's targets (one kernel signature)
        return _LatLayout(tuple(keys), targets_arr, *arrays, tuple(lanes_of), tuple(durations), tuple(delays))

    def _plan_lateral(
        self, x0: FloatArray, ego_lane: int, lanes: Sequence[int], width: float
    ) -> LateralProfiles:
        """:meth:`profiles` from the lateral state ``x0`` (3,) of an ego ``width`` [m] wide: the
        rows solved from ``x0`` (:meth:`lateral_jerks`), then the layout's profiles with their
        states, feasibility (lateral acceleration limit; at the target centre from the end knot
        on), cost terms and lane occupancy (:func:`gapplanner._kernels_lateral.profile_rows`)."""
        lay = self._lat_layouts.get((ego_lane, tuple(lanes)))
        if lay is None:
            lay = self._lat_layout(ego_lane, tuple(lanes))
        U_direct, solves_direct, valid_direct = self.lateral_jerks(x0, lay.targets, lay.keys)
        par = self._lat_par.copy()
        par[lat_kernels.L_WIDTH] = width
        U, states, ok, n_solves, cost, occ = lat_kernels.profile_rows(
            U_direct,
            valid_direct,
            solves_direct,
            lay.src,
            lay.take,
            lay.template,
            lay.rest_ok,
            lay.count,
            lay.tgt,
            lay.after_end,
            bool(lanes) or self.config.feasibility_tolerance < 0.0,  # keep lane alone: no end knot
            x0,
            par,
            self._lane_left,
            self._lane_right,
        )
        K = self._n + 1
        return LateralProfiles(
            target_lane=lay.lanes_of,
            duration=lay.durations,
            delay=lay.delays,
            ok=ok,
            d=states[:, :K],
            lat_speed=states[:, K : 2 * K],
            lat_accel=states[:, 2 * K :],
            lat_jerk=U,
            cost_jerk=cost[0],
            cost_lane=cost[1],
            cost=cost[2],
            occupies=occ,
            n_solves=n_solves,
        )
