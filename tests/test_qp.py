"""The CasADi-exported QP matrices: dynamics, minimisers, and Werling et al.'s quintic."""

from __future__ import annotations

import numpy as np
import pytest

from gapplanner import PlannerConfig
from gapplanner.config import CostWeights
from gapplanner.qp import build_integrator_maps, build_lateral_qp, build_longitudinal_qp


def quintic(x0: np.ndarray, xe: np.ndarray, T: float, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Werling et al. (2010): the jerk-optimal connection of two (p, v, a) states in time T."""
    c0, c1, c2 = x0[0], x0[1], x0[2] / 2
    M = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    rhs = xe - np.array([c0 + c1 * T + c2 * T**2, c1 + 2 * c2 * T, 2 * c2])
    c3, c4, c5 = np.linalg.solve(M, rhs)
    p = c0 + c1 * t + c2 * t**2 + c3 * t**3 + c4 * t**4 + c5 * t**5
    v = c1 + 2 * c2 * t + 3 * c3 * t**2 + 4 * c4 * t**3 + 5 * c5 * t**4
    return p, v


def min_jerk_fixed_ends(dt: float, T: float, x0: np.ndarray, xe: np.ndarray) -> tuple[np.ndarray, ...]:
    n = round(T / dt)
    m = build_integrator_maps(n, dt)
    E = np.vstack([m.Mp[n], m.Mv[n], m.Ma[n]])
    F = np.vstack([m.Fp[n], m.Fv[n], m.Fa[n]])
    u = E.T @ np.linalg.solve(E @ E.T, xe - F @ x0)  # min sum u^2 s.t. end state
    return np.arange(n + 1) * dt, m.Fp @ x0 + m.Mp @ u, m.Fv @ x0 + m.Mv @ u


def test_integrator_maps_match_forward_simulation() -> None:
    rng = np.random.default_rng(1)
    m = build_integrator_maps(30, 0.2)
    x0, u = rng.normal(size=3), rng.normal(size=30)
    p, v, a = [x0[0]], [x0[1]], [x0[2]]
    for j in u:
        p.append(p[-1] + 0.2 * v[-1] + 0.02 * a[-1] + 0.2**3 / 6 * j)
        v.append(v[-1] + 0.2 * a[-1] + 0.02 * j)
        a.append(a[-1] + 0.2 * j)
    np.testing.assert_allclose(m.Fp @ x0 + m.Mp @ u, p, atol=1e-12)
    np.testing.assert_allclose(m.Fv @ x0 + m.Mv @ u, v, atol=1e-12)
    np.testing.assert_allclose(m.Fa @ x0 + m.Ma @ u, a, atol=1e-12)


def test_minimum_jerk_with_fixed_end_states_matches_werlings_quintic() -> None:
    """Tolerance: 2e-5 m and 2e-5 m/s at dt = 0.01 s (the error shrinks as dt^2)."""
    x0, xe, T = np.array([0.0, 20.0, 0.5]), np.array([120.0, 26.0, 0.0]), 5.0
    t, p, v = min_jerk_fixed_ends(0.01, T, x0, xe)
    pq, vq = quintic(x0, xe, T, t)
    assert np.abs(p - pq).max() < 2e-5
    assert np.abs(v - vq).max() < 2e-5
    # Second order convergence: 5x smaller steps, ~25x smaller error.
    t5, p5, _ = min_jerk_fixed_ends(0.05, T, x0, xe)
    err5 = np.abs(p5 - quintic(x0, xe, T, t5)[0]).max()
    assert 15.0 < err5 / np.abs(p - pq).max() < 40.0


def test_planner_lane_change_without_lane_term_is_werlings_quintic() -> None:
    """The lateral QP's closed form (w_lane = 0, fixed end at T) is the quintic, within 5e-4 m
    at dt = 0.02 s."""
    cfg = PlannerConfig(dt=0.02, lane_change_durations=(4.0,), weights=CostWeights(lane_center=0.0))
    lat = build_lateral_qp(cfg)
    k_end = 200
    p = np.array([1.6, 0.0, 0.0, 4.8])
    u = lat.x_change[k_end] @ p
    d = lat.maps.Fp @ p[:3] + lat.maps.Mp @ u
    t = np.arange(cfg.n_steps + 1) * cfg.dt
    dq, _ = quintic(p[:3], np.array([4.8, 0.0, 0.0]), 4.0, t[: k_end + 1])
    assert np.abs(d[: k_end + 1] - dq).max() < 5e-4
    assert np.abs(d[k_end:] - 4.8).max() < 1e-9


def test_unconstrained_longitudinal_minimiser_has_zero_gradient() -> None:
    lon = build_longitudinal_qp(PlannerConfig())
    p = np.array([3.0, 22.0, -0.4, 30.0, 160.0])
    u = lon.x_unc @ p
    np.testing.assert_allclose(lon.H @ u + lon.G @ p, 0.0, atol=1e-9)
    # H is the Hessian of the documented cost: compare with a finite-difference cost.
    cfg = PlannerConfig()
    m, w = lon.maps, cfg.weights

    def cost(x: np.ndarray) -> float:
        v = m.Fv @ p[:3] + m.Mv @ x
        s = m.Fp @ p[:3] + m.Mp @ x
        return float(
            w.lon_jerk * x @ x + w.speed * np.sum((v[1:] - p[3]) ** 2) + w.gap_fit * (s[-1] - p[4]) ** 2
        )

    rng = np.random.default_rng(0)
    for _ in range(3):
        dx = rng.normal(size=u.shape)
        assert cost(u + dx) - cost(u) == pytest.approx(0.5 * dx @ lon.H @ dx, rel=1e-8)


def test_matrices_depend_only_on_the_configuration() -> None:
    a, b = build_longitudinal_qp(PlannerConfig()), build_longitudinal_qp(PlannerConfig())
    np.testing.assert_array_equal(a.H, b.H)
    np.testing.assert_array_equal(a.A, b.A)
    assert a.A.shape == (5 * 30, 30)


def test_reduced_lateral_problem_keeps_the_end_conditions() -> None:
    lat = build_lateral_qp(PlannerConfig())
    rng = np.random.default_rng(3)
    p = np.array([1.6, 0.1, 0.0, 4.8])
    for k_end, red in lat.reduced.items():
        if k_end is None:
            continue
        u = red.X @ p + red.Z @ rng.normal(size=red.Z.shape[1])
        d = lat.maps.Fp @ p[:3] + lat.maps.Mp @ u
        assert np.abs(d[k_end:] - 4.8).max() < 1e-9


def test_lateral_infeasibility_certificate_agrees_with_the_solver() -> None:
    """The closed-form reachability test (zonogon of the end speed and offset) certifies
    infeasible exactly the lateral manoeuvres the solver finds infeasible, never a feasible one."""
    from gapplanner import Planner, StraightRoad
    from gapplanner.qp import lateral_infeasible

    planner = Planner(PlannerConfig(lane_change_delays=(0.0, 1.0, 2.0)), StraightRoad(3, 3.2))
    lat = planner._lateral.qp
    rng = np.random.default_rng(5)
    keys = [k for k in lat.reduced if k is not None]
    certified = 0
    for _ in range(400):
        x0 = np.array([4.8 + rng.uniform(-1.0, 1.0), rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)])
        k = keys[int(rng.integers(len(keys)))]
        target = float(rng.choice([1.6, 4.8, 8.0]))
        U, _, valid = planner._lateral.lateral_jerks(x0[None], np.array([target]), [k])
        accel = lat.maps.Fa @ x0 + lat.maps.Ma @ U[0]
        # lateral_jerks itself uses the certificate: re-solve without it for the reference.
        red = lat.reduced[k]
        a_p = (lat.maps.Fa @ x0 + lat.maps.Ma @ (red.X @ np.append(x0, target)))[1 : red.n_rows + 1]
        amax = planner.config.max_lat_accel
        sol = planner._lateral.solvers[k].solve(np.zeros(red.H.shape[0]), -amax - a_p, amax - a_p)
        feasible = sol.solved or np.abs(a_p).max() <= amax
        infeasible = lateral_infeasible(red, x0, target)
        certified += infeasible
        assert infeasible == (not feasible), (x0, k, target)
        if valid[0]:
            assert np.abs(accel[1:]).max() <= amax + 1e-6
    assert certified > 50
