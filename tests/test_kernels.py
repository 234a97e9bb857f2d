"""The compiled kernels of the planner (``gapplanner._kernels*``) against the numpy formulations
they replaced, on the inputs of real cycles (hypothesis-drawn traffic) and on edge cases.

Element-wise results (bounds, masks, predictions, ttc/thw, verdicts, occupancy from given
states) must be equal bit for bit; products and sums that numpy hands to BLAS or einsum are
compared to 1e-12 relative (the kernels sum left to right), numpy's pairwise sum exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from gapplanner import EgoState, ObjectState, Planner, PlannerConfig, StraightRoad
from gapplanner import _kernels as kd
from gapplanner import _kernels_build as kb
from gapplanner import _kernels_decide as kdd
from gapplanner import _kernels_lateral as kl
from gapplanner._numerics import SHORTCUT_TOLERANCE
from gapplanner.candidates import ROW_MARGIN, Cycle, own_gap
from gapplanner.checks import OK, Obstacles, collision_obstacles
from gapplanner.gaps import enumerate_gaps
from gapplanner.prediction import predict_constant_velocity
from gapplanner.validation import Scene, validate_inputs

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
CONFIG = PlannerConfig()
PLANNER = Planner(CONFIG, ROAD)
FloatArray = NDArray[np.float64]
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def traffic(seed: int, n_vehicles: int) -> tuple[EgoState, list[ObjectState]]:
    """Random 3-lane traffic within +-150 m, some vehicles off their lane centre or drifting."""
    rng = np.random.default_rng(seed)
    lane = int(rng.integers(3))
    ego = EgoState(
        s=0.0,
        d=ROAD.lane_center(lane) + float(rng.choice([0.0, rng.uniform(-0.5, 0.5)])),
        speed=float(rng.uniform(0.0, 34.0)),
        accel=float(rng.uniform(-3.0, 1.5)),
        lat_speed=float(rng.choice([0.0, rng.uniform(-0.6, 0.6)])),
    )
    bodies = [(0.0, ego.d)]
    objects: list[ObjectState] = []
    for _ in range(40 * max(n_vehicles, 1)):
        if len(objects) >= n_vehicles:
            break
        s = float(rng.uniform(-150.0, 150.0))
        d = ROAD.lane_center(int(rng.integers(3))) + float(rng.choice([0.0, rng.uniform(-1.2, 1.2)]))
        if all(abs(s - s2) > 5.5 or abs(d - d2) > 1.9 for s2, d2 in bodies):
            bodies.append((s, d))
            objects.append(
                ObjectState(
                    id=f"o{len(objects)}",
                    s=s,
                    d=d,
                    speed=float(rng.uniform(0.0, 34.0)),
                    lat_speed=float(rng.choice([0.0, rng.uniform(-1.0, 1.0)])),
                )
            )
    return ego, objects


def cycle_of(seed: int, n_vehicles: int) -> Cycle:
    """The cycle ``plan()`` decides for this traffic."""
    ego, objects = traffic(seed, n_vehicles)
    scene = validate_inputs(ego, objects, ROAD, CONFIG.lane_occupancy_margin)
    gaps = enumerate_gaps(scene, ROAD, CONFIG, None)
    return PLANNER._builder.build(scene, gaps, own_gap(scene, gaps))


def prepared(cyc: Cycle) -> tuple[NDArray[np.int64], FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
    dec = PLANNER._decider
    pr = cyc.problems
    return kd.prepare(
        pr.x0,
        pr.s_target,
        pr.lead_upper,
        pr.follow_lower,
        pr.ttc_upper,
        pr.ttc_lower,
        pr.profile_index,
        pr.gap_index,
        len(cyc.gaps),
        cyc.prof_ok,
        cyc.lat_cost,
        cyc.open_below,
        dec._t1,
        dec._x_unc,
        dec._par,
    )


# ---------------------------------------------------------------------------- stage 4: decide


def numpy_prechecks(cyc: Cycle) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """The verdicts after the pre-checks and the pre-checked infeasible candidates, as
    :meth:`CandidateDecider.decide` computed them with numpy."""
    cfg, pr = CONFIG, cyc.problems
    x0 = pr.x0
    t1 = PLANNER._decider._t1
    verdict = np.full(pr.s_target.shape[0], kd.OK, dtype=np.int64)
    verdict[~cyc.prof_ok.take(pr.profile_index)] = kd.LATERAL
    a_hi, a_lo = max(x0[2], cfg.max_accel), min(x0[2], -cfg.max_decel)
    s_min = x0[0] + x0[1] * t1 + a_lo * (0.5 * t1**2)
    s_max = x0[0] + x0[1] * t1 + a_hi * (0.5 * t1**2)
    lower, upper = pr.follow_lower, pr.lead_upper
    impossible = (
        (lower > upper).any(axis=1)
        | (pr.ttc_lower > pr.ttc_upper).any(axis=1)
        | (lower > s_max[None]).any(axis=1)
        | (upper < s_min[None]).any(axis=1)
    )
    verdict[(verdict == kd.OK) & impossible] = kd.INFEASIBLE
    open_rows = (verdict == kd.OK).nonzero()[0]
    if open_rows.size:
        certified = PLANNER._checks.certified_infeasible(x0, pr, open_rows)
        verdict[open_rows[certified]] = kd.INFEASIBLE
        impossible[open_rows[certified]] = True
    return verdict, impossible


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(0, 40))
def test_prepare_matches_the_numpy_formulation(seed: int, n_vehicles: int) -> None:
    cyc = cycle_of(seed, n_vehicles)
    pr, checks, lon = cyc.problems, PLANNER._checks, PLANNER._lon
    C = pr.s_target.shape[0]
    ints, sva, aux, order, provisional = prepared(cyc)
    verdict = ints[:C]
    want_verdict, impossible = numpy_prechecks(cyc)
    np.testing.assert_array_equal(verdict, want_verdict)
    np.testing.assert_array_equal(ints[C : 2 * C].astype(np.bool_), impossible)
    assert int(ints[3 * C + 2]) == np.count_nonzero(impossible & (verdict != kd.LATERAL))
    rows = (verdict == kd.OK).nonzero()[0]
    L = rows.shape[0]
    assert int(ints[3 * C]) == L
    np.testing.assert_array_equal(ints[2 * C : 2 * C + L], rows)
    # The unconstrained minimisers, their states, violations and cost terms.
    p = np.array([*pr.x0, pr.v_des, 0.0])
    U = (lon.x_unc @ p)[None] + pr.s_target[rows, None] * lon.x_unc[None, :, 4]
    np.testing.assert_allclose(sva[:, : CONFIG.n_steps], U, rtol=1e-12, atol=1e-12)
    s, v, a = checks.states(sva[:, : CONFIG.n_steps], pr.x0)
    n = CONFIG.n_steps
    for got, want in ((sva[:, n : 2 * n], s), (sva[:, 2 * n : 3 * n], v), (sva[:, 3 * n :], a)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    s, v, a = sva[:, n : 2 * n], sva[:, 2 * n : 3 * n], sva[:, 3 * n :]
    np.testing.assert_array_equal(aux[kd.AUX_VIOL], checks.violation(s, v, a, pr, rows, cyc.open_below))
    terms = checks.lon_cost(sva[:, :n], v, s, pr.s_target[rows])
    np.testing.assert_allclose(aux[: kd.AUX_FIT + 1], terms, rtol=1e-12, atol=1e-12)
    bound = cyc.lat_cost[pr.profile_index[rows]] + aux[: kd.AUX_FIT + 1].sum(axis=0)
    np.testing.assert_array_equal(aux[kd.AUX_BOUND], bound)
    # The shortcut rows first, then the others by bound; the provisional bound per gap.
    shortcut = aux[kd.AUX_VIOL] <= PLANNER._decider._par[kd.P_SHORTCUT]
    n_short = int(np.count_nonzero(shortcut))
    assert int(ints[3 * C + 1]) == n_short
    rest = (~shortcut).nonzero()[0]
    np.testing.assert_array_equal(
        order, np.concatenate([shortcut.nonzero()[0], rest[np.argsort(bound[rest], kind="stable")]])
    )
    want = np.full(len(cyc.gaps), np.inf)
    np.minimum.at(want, pr.gap_index[rows[shortcut]], bound[shortcut])
    np.testing.assert_array_equal(provisional, want)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(0, 40))
def test_evaluate_matches_the_numpy_checks(seed: int, n_vehicles: int) -> None:
    cyc = cycle_of(seed, n_vehicles)
    pr, checks = cyc.problems, PLANNER._checks
    dec = PLANNER._decider
    C = pr.s_target.shape[0]
    ints, sva, aux, _, _ = prepared(cyc)
    L = int(ints[3 * C])
    rows = ints[2 * C : 2 * C + L].copy()
    verdict = ints[:C].copy()
    n_gaps = len(cyc.gaps)
    best, best_cost = np.full(n_gaps, -1), np.full(n_gaps, np.inf)
    local = np.arange(L)[::-1].copy()  # any order: the first of equal costs wins
    roles, obs = cyc.roles, cyc.obstacles
    kdd.evaluate(
        local[:0],
        local,
        pr.x0,
        sva,
        aux,
        rows,
        pr.profile_index,
        pr.gap_index,
        cyc.lat_cost,
        pr.s_target,
        pr.lead_upper,
        pr.follow_lower,
        pr.ttc_upper,
        pr.ttc_lower,
        cyc.open_below,
        dec._par,
        roles.pred,
        roles.speed,
        roles.length,
        roles.index,
        roles.mask,
        obs.pred,
        obs.d,
        obs.length,
        obs.width,
        cyc.prof_d,
        float(cyc.scene.ego.length),
        float(cyc.scene.ego.width),
        verdict,
        best,
        best_cost,
        True,
    )
    n = CONFIG.n_steps
    s, v = sva[:, n : 2 * n], sva[:, 2 * n : 3 * n]
    ttc, thw = checks.safety(roles, cyc.scene.ego.length, rows, s, v)
    np.testing.assert_array_equal(aux[kd.AUX_TTC], ttc)
    np.testing.assert_array_equal(aux[kd.AUX_THW], thw)
    cost = cyc.lat_cost[pr.profile_index[rows]] + aux[: kd.AUX_FIT + 1].sum(axis=0)
    np.testing.assert_array_equal(aux[kd.AUX_COST], cost)
    code = np.where(
        aux[kd.AUX_VIOL] > CONFIG.feasibility_tolerance,
        kd.CONSTRAINT,
        np.where(ttc < CONFIG.min_ttc, kd.TTC, np.where(thw < CONFIG.min_thw, kd.THW, kd.OK)),
    )
    if obs.index.shape[0]:
        hit = checks.collides(cyc.scene, obs, s, cyc.prof_d[pr.profile_index[rows]])
        code = np.where((code == kd.OK) & hit, kd.COLLISION, code)
    np.testing.assert_array_equal(verdict[rows], code)
    for g in range(n_gaps):
        mine = [
            j for j in local.tolist() if pr.gap_index[rows[j]] == g and code[j] == OK and cost[j] < np.inf
        ]
        if not mine:
            assert best[g] == -1
            continue
        first = min(mine, key=lambda j: (cost[j], mine.index(j)))
        assert best[g] == first and best_cost[g] == cost[first]


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(1, 40), jerk=st.floats(-3.0, 3.0))
def test_refreshed_rows_equal_fresh_ones(seed: int, n_vehicles: int, jerk: float) -> None:
    """New jerks of a row (a solve) give the states, violation and cost terms of the numpy checks."""
    cyc = cycle_of(seed, n_vehicles)
    pr, checks, dec = cyc.problems, PLANNER._checks, PLANNER._decider
    C = pr.s_target.shape[0]
    ints, sva, aux, _, _ = prepared(cyc)
    L = int(ints[3 * C])
    if L == 0:
        return
    rows = ints[2 * C : 2 * C + L].copy()
    n = CONFIG.n_steps
    sva[:, :n] += jerk * np.sin(np.arange(n))[None]
    refresh = np.arange(L)
    roles, obs = cyc.roles, cyc.obstacles
    kdd.evaluate(
        refresh,
        refresh[:0],
        pr.x0,
        sva,
        aux,
        rows,
        pr.profile_index,
        pr.gap_index,
        cyc.lat_cost,
        pr.s_target,
        pr.lead_upper,
        pr.follow_lower,
        pr.ttc_upper,
        pr.ttc_lower,
        cyc.open_below,
        dec._par,
        roles.pred,
        roles.speed,
        roles.length,
        roles.index,
        roles.mask,
        obs.pred,
        obs.d,
        obs.length,
        obs.width,
        cyc.prof_d,
        5.0,
        1.8,
        ints[:C].copy(),
        np.full(1, -1),
        np.full(1, np.inf),
        True,
    )
    s, v, a = checks.states(sva[:, :n], pr.x0)
    np.testing.assert_allclose(sva[:, n : 2 * n], s, rtol=1e-12, atol=1e-9)
    s, v, a = sva[:, n : 2 * n], sva[:, 2 * n : 3 * n], sva[:, 3 * n :]
    np.testing.assert_array_equal(aux[kd.AUX_VIOL], checks.violation(s, v, a, pr, rows, cyc.open_below))
    terms = checks.lon_cost(sva[:, :n], v, s, pr.s_target[rows])
    np.testing.assert_allclose(aux[: kd.AUX_FIT + 1], terms, rtol=1e-12, atol=1e-12)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(1, 40))
def test_qp_vectors_match_the_numpy_formulation(seed: int, n_vehicles: int) -> None:
    cyc = cycle_of(seed, n_vehicles)
    pr, lon, dec = cyc.problems, PLANNER._lon, PLANNER._decider
    n = CONFIG.n_steps
    x0 = pr.x0
    p = np.array([*x0, pr.v_des, 0.0])
    off = lon.B @ x0
    for c in range(pr.s_target.shape[0]):
        vec = kdd.qp_vectors(
            c,
            x0,
            pr.s_target,
            pr.lead_upper,
            pr.follow_lower,
            pr.ttc_upper,
            pr.ttc_lower,
            dec._lon_lower,
            dec._lon_upper,
            dec._G,
            dec._B,
            dec._par,
        )
        lo, up = dec._lon_lower - off, dec._lon_upper - off
        up[2 * n : 3 * n] = pr.lead_upper[c] - off[2 * n : 3 * n]
        lo[3 * n : 4 * n] = pr.follow_lower[c] - off[3 * n : 4 * n]
        up[4 * n :] = pr.ttc_upper[c] - off[4 * n :]
        lo[4 * n :] = pr.ttc_lower[c] - off[4 * n :]
        q = lon.G @ p + pr.s_target[c] * lon.G[:, 4]
        np.testing.assert_allclose(vec[:n], q, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(vec[n : 6 * n], lo, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(vec[6 * n :], up, rtol=1e-12, atol=1e-9)


def test_decide_kernels_with_no_candidate() -> None:
    """An empty cycle (no candidate, e.g. every lane change without a lateral profile)."""
    cyc = cycle_of(3, 10)
    pr = cyc.problems
    dec = PLANNER._decider
    empty = np.zeros((0, CONFIG.n_steps))
    none = np.zeros(0, dtype=np.int64)
    ints, sva, aux, order, provisional = kd.prepare(
        pr.x0,
        np.zeros(0),
        empty,
        empty,
        empty,
        empty,
        none,
        none,
        2,
        cyc.prof_ok,
        cyc.lat_cost,
        False,
        dec._t1,
        dec._x_unc,
        dec._par,
    )
    assert (
        ints.tolist() == [0, 0, 0] and sva.shape == (0, 4 * CONFIG.n_steps) and aux.shape == (kd.AUX_ROWS, 0)
    )
    assert order.shape == (0,) and provisional.tolist() == [np.inf, np.inf]
    assert kdd.gap_summary(none, none, 3).tolist() == [[0, 0, 0], [0, 0, 0]]


def test_gap_summary_and_trajectory_rows() -> None:
    verdict = np.array([kd.OK, kd.TTC, kd.LATERAL, kd.COLLISION, kd.INFEASIBLE])
    gap_index = np.array([0, 0, 2, 2, 3])
    out = kdd.gap_summary(verdict, gap_index, 5)
    want = np.zeros(5, dtype=np.int64)
    np.maximum.at(want, gap_index, verdict)
    np.testing.assert_array_equal(out[0], want)
    np.testing.assert_array_equal(out[1], [1, 0, 1, 1, 0])
    n = 4
    sva = np.arange(2 * 4 * n, dtype=np.float64).reshape(2, 4 * n)
    x0 = np.array([-1.0, -2.0, -3.0])
    knots = kdd.trajectory_rows(x0, sva, 1)
    np.testing.assert_array_equal(knots[0], [-1.0, *sva[1, n : 2 * n]])
    np.testing.assert_array_equal(knots[1], [-2.0, *sva[1, 2 * n : 3 * n]])
    np.testing.assert_array_equal(knots[2], [-3.0, *sva[1, 3 * n :]])
    np.testing.assert_array_equal(knots[3, :n], sva[1, :n])


# ---------------------------------------------------------------------------- stage 3: build


def numpy_obstacles(scene: Scene, t: FloatArray) -> Obstacles:
    """:func:`collision_obstacles` as it was computed with numpy."""
    cfg, ego = CONFIG, scene.ego
    if not scene.objects:
        return Obstacles.none(t.shape[0])
    half_l = 0.5 * (scene.length + ego.length) + cfg.clearance_lon
    half_w = 0.5 * (scene.width + ego.width) + cfg.clearance_lat
    lat_now = np.abs(scene.d - ego.d)
    lon_now = np.abs(scene.s - ego.s)
    follower = (scene.s < ego.s) & (lat_now < 0.5 * (scene.width + ego.width))
    inside = (lon_now < half_l) & (lat_now < half_w)
    s_lo = ego.s + np.maximum(ego.speed * t - 0.5 * cfg.max_decel * t * t, 0.0)
    s_hi = ego.s + np.minimum(ego.speed * t + 0.5 * cfg.max_accel * t * t, cfg.max_speed * t)
    reach_all = half_l + 1.0
    maybe = (
        (scene.s + scene.speed * t[-1] > np.minimum.reduce(s_lo) - reach_all)
        & (scene.s + scene.speed * t[0] < np.maximum.reduce(s_hi) + reach_all)
        & ~follower
        & ~inside
    )
    cand = maybe.nonzero()[0]
    pred = predict_constant_velocity(scene.s[cand], scene.speed[cand], t)
    reach = half_l[cand, None]
    near = np.logical_or.reduce((pred > s_lo[None, :] - reach) & (pred < s_hi[None, :] + reach), axis=1)
    idx = cand[near]
    t_lat = np.minimum(t, cfg.lateral_prediction_horizon)
    d_free = scene.d.take(idx)[:, None] + scene.lat_speed.take(idx)[:, None] * t_lat[None, :]
    d_pred = np.minimum(np.maximum(d_free, 0.0), ROAD.n_lanes * ROAD.lane_width)
    return Obstacles(idx, pred[near], d_pred, scene.length.take(idx), scene.width.take(idx))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(0, 40), late=st.booleans())
def test_obstacles_match_the_numpy_formulation(seed: int, n_vehicles: int, late: bool) -> None:
    ego, objects = traffic(seed, n_vehicles)
    scene = validate_inputs(ego, objects, ROAD, CONFIG.lane_occupancy_margin)
    t = PLANNER._builder._t1[7:] - 1.4 if late else PLANNER._builder._t1  # also a trajectory's tail
    got, want = collision_obstacles(scene, t, CONFIG, ROAD), numpy_obstacles(scene, t)
    for name in ("index", "pred", "d", "length", "width"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def numpy_bounds(
    cyc: Cycle,
    used: NDArray[np.int64],
    g_lead: NDArray[np.int64],
    g_fol: NDArray[np.int64],
    cur_leader: int,
    tgt_lane: NDArray[np.int64],
) -> dict[str, FloatArray]:
    """The candidates' rows as :meth:`CandidateBuilder.build` computed them with numpy."""
    cfg, scene, pr = CONFIG, cyc.scene, cyc.problems
    ego = scene.ego
    n, n_obj = CONFIG.n_steps, used.shape[0]
    t1 = PLANNER._builder._t1
    h, d0, L, T_ttc = cfg.time_headway, cfg.min_distance, ego.length, cfg.min_ttc
    pred = np.zeros((n_obj + 1, n))
    speed = np.zeros(n_obj + 1)
    speed[:n_obj] = scene.speed.take(used)
    pred[:n_obj] = predict_constant_velocity(scene.s.take(used), speed[:n_obj], t1)
    length = np.zeros(n_obj + 1)
    length[:n_obj] = scene.length.take(used)
    half_len = (0.5 * (length + L))[:, None]
    bounds = np.empty((4, n_obj + 1, n))
    bounds[0] = pred - half_len - d0
    bounds[1] = pred + half_len + d0 + h * speed[:, None]
    bounds[2] = pred - half_len + (T_ttc * speed - ROW_MARGIN)[:, None]
    bounds[3] = pred + half_len + (T_ttc * speed + ROW_MARGIN)[:, None]
    bounds[0::2, n_obj] = np.inf
    bounds[1::2, n_obj] = -np.inf
    p_base = np.array([ego.s, ego.speed, ego.accel, cfg.desired_speed, 0.0])
    lo_T = bounds[1, :, -1].take(g_fol)
    hi_T = bounds[0, :, -1].take(g_lead) - h * speed.take(g_lead)
    g_target = np.minimum(np.maximum(float(PLANNER._lon.free_end @ p_base), lo_T), hi_T)
    squeezed = lo_T > hi_T
    g_target[squeezed] = 0.5 * (lo_T[squeezed] + hi_T[squeezed])
    c_gap, c_prof = pr.gap_index, pr.profile_index
    occ = cyc.profiles.occupies[:, :, 1:]
    keep = (c_prof == 0)[:, None]
    mask_tgt = keep | occ[c_prof, tgt_lane]
    mask_tfol = ~keep & mask_tgt
    mask_cur = ~keep & occ[c_prof, scene.ego_lane]
    lead_idx, fol_idx = g_lead.take(c_gap), g_fol.take(c_gap)
    lead_b = bounds[0::2].take(lead_idx, axis=1)
    cur_b = bounds[0::2, cur_leader, None, :]
    fol_b = bounds[1::2].take(fol_idx, axis=1)
    upper2 = np.minimum(np.where(mask_cur, cur_b, np.inf), np.where(mask_tgt, lead_b, np.inf))
    lower2 = np.where(mask_tfol, fol_b, -np.inf)
    cur_idx = np.full(c_gap.shape[0], cur_leader)
    roles = [
        (idx, mask)
        for idx, mask in (
            (cur_idx, mask_cur & (cur_idx != n_obj)[:, None]),
            (lead_idx, mask_tgt & (lead_idx != n_obj)[:, None]),
            (fol_idx, mask_tfol & (fol_idx != n_obj)[:, None]),
        )
        if mask.any()
    ]
    return {
        "pred": pred,
        "speed": speed,
        "length": length,
        "lead_upper": upper2[0],
        "ttc_upper": upper2[1],
        "follow_lower": lower2[0],
        "ttc_lower": lower2[1],
        "s_target": g_target.take(c_gap),
        "role_index": np.array([i for i, _ in roles], dtype=np.int64).reshape(len(roles), c_gap.shape[0]),
        "role_mask": np.array([m for _, m in roles], dtype=np.bool_).reshape(len(roles), c_gap.shape[0], n),
    }


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_vehicles=st.integers(0, 40))
def test_candidate_bounds_match_the_numpy_formulation(seed: int, n_vehicles: int) -> None:
    cyc = cycle_of(seed, n_vehicles)
    scene, pr = cyc.scene, cyc.problems
    # Recover build's bookkeeping from its records: the relevant rows and each gap's leader/follower.
    own = own_gap(scene, cyc.gaps)
    slot: dict[str, int] = {}

    def row(obj: ObjectState | None) -> int:
        return -1 if obj is None else slot.setdefault(obj.id, len(slot))

    cur = row(None if own is None else own.leader)
    pairs = [(row(g.leader), row(None if g is own else g.follower)) for g in cyc.gaps]  # build's order
    g_lead = [lead for lead, _ in pairs]
    g_fol = [fol for _, fol in pairs]
    m = len(slot)
    fix = np.vectorize(lambda r: m if r < 0 else r, otypes=[np.int64])
    used = np.array([scene.ids.index(oid) for oid in slot], dtype=np.int64)
    tgt_lane = np.array([cyc.gaps[g].lane for g in pr.gap_index.tolist()], dtype=np.int64)
    g_lead_a = fix(np.array(g_lead, dtype=np.int64)) if g_lead else np.zeros(0, dtype=np.int64)
    g_fol_a = fix(np.array(g_fol, dtype=np.int64)) if g_fol else np.zeros(0, dtype=np.int64)
    want = numpy_bounds(cyc, used, g_lead_a, g_fol_a, m if cur < 0 else cur, tgt_lane)
    got = {
        "pred": cyc.roles.pred,
        "speed": cyc.roles.speed,
        "length": cyc.roles.length,
        "lead_upper": pr.lead_upper,
        "ttc_upper": pr.ttc_upper,
        "follow_lower": pr.follow_lower,
        "ttc_lower": pr.ttc_lower,
        "s_target": pr.s_target,
        "role_index": cyc.roles.index,
        "role_mask": cyc.roles.mask,
    }
    for name, value in want.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    assert cyc.open_below == bool(np.isneginf(pr.follow_lower).all() and np.isneginf(pr.ttc_lower).all())


def test_candidate_bounds_with_no_vehicle_and_no_candidate() -> None:
    n = CONFIG.n_steps
    t1 = PLANNER._builder._t1
    none = np.zeros(0, dtype=np.int64)
    par = np.array([1.5, 2.0, 3.0, ROW_MARGIN, 123.0, 5.0])
    occ = np.zeros((3, 3, n + 1), dtype=np.bool_)
    ok = np.array([True, False, True])
    prof_lane = np.array([1, 0, 0])

    def bounds(gap_rows: list[tuple[int, int, int, int]]) -> tuple[Any, ...]:
        rows = np.array(gap_rows, dtype=np.int64).reshape(len(gap_rows), 4)
        out: tuple[Any, ...] = kb.candidate_bounds(
            np.zeros(0), np.zeros(0), np.zeros(0), none, t1, rows, -1, ok, prof_lane, 1, occ, par
        )
        return out

    pred, sl, rows, s_target, roles, mask, open_below, cands, blocked = bounds([])
    assert pred.shape == (1, n) and sl.shape == (2, 1) and rows.shape == (4, 0, n) and s_target.shape == (0,)
    assert roles.shape == (0, 0) and mask.shape == (0, 0, n) and open_below
    assert cands.shape == (2, 0) and blocked.shape == (0,)
    # The own gap without a leader (keep lane: no bound, the free-driving target point), another
    # gap of the ego lane (blocked), a gap on lane 0 (the valid lane change to it, profile 2).
    pred, sl, rows, s_target, roles, mask, open_below, cands, blocked = bounds(
        [(1, 1, -1, -1), (1, 0, -1, -1), (0, 0, -1, -1)]
    )
    assert cands.tolist() == [[0, 2], [0, 2]] and blocked.tolist() == [False, True, False]
    assert (
        np.isposinf(rows[0::2]).all() and np.isneginf(rows[1::2]).all() and s_target.tolist() == [123.0] * 2
    )
    assert roles.shape == (0, 2) and open_below


def test_obstacles_of_one_vehicle_and_of_none() -> None:
    for objects in ([], [ObjectState("a", s=20.0, d=ROAD.lane_center(0), speed=10.0, lat_speed=0.5)]):
        scene = validate_inputs(EgoState(s=0.0, d=ROAD.lane_center(0), speed=15.0), objects, ROAD, 0.1)
        got = collision_obstacles(scene, PLANNER._builder._t1, CONFIG, ROAD)
        want = numpy_obstacles(scene, PLANNER._builder._t1)
        assert got.index.tolist() == want.index.tolist() == list(range(len(objects)))
        np.testing.assert_array_equal(got.pred, want.pred)
        np.testing.assert_array_equal(got.d, want.d)


# ---------------------------------------------------------------------------- stage 2: lateral


@SETTINGS
@given(
    values=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=0, max_size=300),
    scale=st.floats(1e-6, 1e3),
)
def test_pairwise_sum_is_numpys(values: list[float], scale: float) -> None:
    a = np.array(values, dtype=np.float64) * scale
    assert kl.pairwise_sum(a) == np.add.reduce(a)


@SETTINGS
@given(
    d=st.floats(-1.0, 10.0),
    lat_speed=st.floats(-1.5, 1.5),
    lat_accel=st.floats(-2.5, 2.5),
    width=st.floats(1.5, 2.6),
    lane=st.integers(0, 2),
    lanes=st.sampled_from([(), (0,), (2,), (0, 2)]),
)
def test_lateral_profiles_match_the_numpy_formulation(
    d: float, lat_speed: float, lat_accel: float, width: float, lane: int, lanes: tuple[int, ...]
) -> None:
    lp = PLANNER._lateral
    lanes = tuple(j for j in lanes if abs(j - lane) == 1)
    x0 = np.array([d, lat_speed, lat_accel])
    lay = lp._lat_layouts[(lane, lanes)]
    # The closed forms (einsum / BLAS in numpy).
    X, valid = lp._lat_batch(lay.keys)
    P = np.concatenate([np.broadcast_to(x0, (len(lay.keys), 3)), lay.targets[:, None]], axis=1)
    U_np = np.einsum("pij,pj->pi", X, P)
    A_np = (x0 @ lp.qp.maps.Fa.T)[None] + U_np @ lp.qp.maps.Ma.T
    U, A, valid_k, over = kl.closed_form(
        X, x0[None], lay.targets, lp._lat_Fa, lp._lat_Ma, valid, lp._lat_limit
    )
    np.testing.assert_allclose(U, U_np, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(A, A_np, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(valid_k, valid)
    want_over = valid & (
        np.abs(A[:, 1:]).max(axis=1, initial=0.0) > CONFIG.max_lat_accel + SHORTCUT_TOLERANCE
    )
    np.testing.assert_array_equal(over, want_over.nonzero()[0])
    # The profiles from the solved rows.
    U_direct, solves, valid_direct = lp.lateral_jerks(x0, lay.targets, lay.keys)
    profiles = lp._plan_lateral(x0, lane, lanes, width)
    U_lay = np.where(lay.take, U_direct[lay.src], lay.template)
    np.testing.assert_array_equal(profiles.lat_jerk, U_lay)
    np.testing.assert_array_equal(profiles.n_solves, np.where(lay.count, solves[lay.src], 0))
    m = lp.qp.maps
    for got, F, M in (
        (profiles.d, m.Fp, m.Mp),
        (profiles.lat_speed, m.Fv, m.Mv),
        (profiles.lat_accel, m.Fa, m.Ma),
    ):
        np.testing.assert_allclose(got, (x0 @ F.T)[None] + U_lay @ M.T, rtol=1e-12, atol=1e-9)
    # Feasibility, costs and occupancy from the kernel's states, as numpy computed them.
    D, DA, tgt, tol = profiles.d, profiles.lat_accel, lay.tgt, CONFIG.feasibility_tolerance
    ok = valid_direct[lay.src] & lay.rest_ok & (np.abs(DA[:, 1:]).max(axis=1) <= CONFIG.max_lat_accel + tol)
    if lanes:
        ok &= np.where(lay.after_end, np.abs(D - tgt[:, None]), 0.0).max(axis=1) <= tol
    np.testing.assert_array_equal(profiles.ok, ok)
    w = CONFIG.weights
    np.testing.assert_allclose(
        profiles.cost_jerk, w.lat_jerk * np.einsum("ij,ij->i", U_lay, U_lay), rtol=1e-12
    )
    np.testing.assert_array_equal(
        profiles.cost_lane, w.lane_center * np.add.reduce((D[:, 1:] - tgt[:, None]) ** 2, axis=1)
    )
    np.testing.assert_array_equal(profiles.cost, profiles.cost_jerk + profiles.cost_lane)
    overlap = np.minimum((D + 0.5 * width)[:, None, :], lp._lane_right[None, :, None]) - np.maximum(
        (D - 0.5 * width)[:, None, :], lp._lane_left[None, :, None]
    )
    occ = overlap > CONFIG.lane_occupancy_margin
    occ[~ok] = False
    np.testing.assert_array_equal(profiles.occupies, occ)


def test_closed_form_of_no_manoeuvre() -> None:
    lp = PLANNER._lateral
    n = CONFIG.n_steps
    U, A, valid, over = kl.closed_form(
        np.zeros((0, n, 4)), np.zeros((1, 3)), np.zeros(0), lp._lat_Fa, lp._lat_Ma, np.zeros(0, np.bool_), 1.0
    )
    assert U.shape == (0, n) and A.shape == (0, n + 1) and valid.shape == (0,) and over.shape == (0,)


@pytest.mark.parametrize("n_vehicles", [0, 1])
def test_plan_of_an_empty_and_a_one_vehicle_scene_uses_the_kernels(n_vehicles: int) -> None:
    ego, objects = traffic(11, n_vehicles)
    result = PLANNER.plan(ego, objects)
    assert result.gaps and any(g.reachable for g in result.gaps)
    for plan in result.gaps:
        if plan.trajectory is not None:
            assert plan.trajectory.jerk.shape == (CONFIG.n_steps,) and np.isfinite(plan.trajectory.s).all()


@SETTINGS
@given(
    state=st.tuples(st.floats(-2.0, 12.0), st.floats(-2.0, 2.0), st.floats(-3.0, 3.0)),
    target=st.floats(-2.0, 12.0),
    key=st.sampled_from(sorted(k for k in PLANNER._lateral.qp.reduced if k is not None)),
)
def test_outside_reach_matches_the_numpy_certificate(
    state: tuple[float, float, float], target: float, key: int
) -> None:
    red = PLANNER._lateral.qp.reduced[key]
    x0 = np.array(state)
    p = np.array([0.0, target]) - red.reach_offset @ x0
    excess = np.abs(red.reach_dirs @ p) - red.reach_support - 1e-7
    got = kl.outside_reach(red.reach_offset, red.reach_dirs, red.reach_support, x0, target, 1e-7)
    if np.abs(excess).min() > 1e-9:  # away from the edge, where BLAS's rounding could tip it
        assert got == bool((excess > 0.0).any())
