"""The per-gap quadratic programs, formulated once with CasADi and exported to numpy.

Paper, section "Trajectory Planning": minimise the cumulative longitudinal and lateral jerk,
the deviation from the desired speed, the distance to the target lane centre and how far the
end point lies from the gap, subject to acceleration/speed limits and safe distances to the
constant-velocity predictions of the relevant vehicles. Following Werling et al. (2010) the
longitudinal and lateral motions are planned separately, each a jerk-controlled triple
integrator on the knots ``t_k = k dt``, ``k = 0..N``.

Both problems are written symbolically in CasADi, parametric in the initial state and the
targets. Because every expression is affine (dynamics, constraints) or quadratic (cost) in the
decision variables, the Hessian ``H``, the constraint matrix ``A`` and the maps from the
parameters to the linear term and the row offsets are *constant*; they are evaluated once
and kept as numpy arrays, so no CasADi function is ever called per gap or per cycle::

    minimise    0.5 u' H u + (G p)' u
    subject to  lower - B x0  <=  A u  <=  upper - B x0

Longitudinal rows (knots k = 1..N, ``h`` = time headway, ``T`` = minimum ttc)::

    A = [Ma; Mv; Ms + h Mv; Ms; Ms + T Mv]
        acceleration, speed, leader safe distance, follower safe distance, ttc (both sides)

With constant-velocity predictions ``ttc >= T`` is linear: behind a leader it reads
``gap_k >= T (v_k - v_lead)``, i.e. ``s_k + T v_k <= s_lead_k - half_lengths + T v_lead``, and
ahead of a follower ``s_k + T v_k >= s_fol_k + half_lengths + T v_fol``.

Lateral rows::

    A = [Ma; Ms; Mv; I]            lateral acceleration, offset, lateral speed, jerk
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from gapplanner._kernels_lateral import outside_reach
from gapplanner.config import PlannerConfig
from gapplanner.records import FloatArray

LON_PARAMS: tuple[str, ...] = ("s0", "v0", "a0", "v_des", "s_target")
"""Order of the longitudinal parameter vector ``p``."""
LAT_PARAMS: tuple[str, ...] = ("d0", "dv0", "da0", "d_target")
"""Order of the lateral parameter vector ``p``."""

_REGULARISATION = 1e-8
"""Added to the Hessian diagonal only if it is not numerically positive definite."""


@dataclass(frozen=True, slots=True, eq=False)
class IntegratorMaps:
    """Affine maps of a jerk-controlled triple integrator over ``N`` intervals of ``dt``.

    With piecewise-constant jerk ``u`` (shape (N,)) and initial state ``x0 = (p, v, a)``, the
    knot values (shape (N+1,)) are exactly ``p = Fp x0 + Mp u``, ``v = Fv x0 + Mv u``,
    ``a = Fa x0 + Ma u``.
    """

    dt: float
    Fp: FloatArray
    """(N+1, 3)."""
    Fv: FloatArray
    """(N+1, 3)."""
    Fa: FloatArray
    """(N+1, 3)."""
    Mp: FloatArray
    """(N+1, N)."""
    Mv: FloatArray
    """(N+1, N)."""
    Ma: FloatArray
    """(N+1, N)."""

    @property
    def n_steps(self) -> int:
        """Number of intervals N."""
        return int(self.Mp.shape[1])


def _rollout(x0: ca.SX, u: ca.SX, n: int, dt: float) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Exact discretisation of p''' = u with u constant on each interval; knots 0..N."""
    p, v, a = x0[0], x0[1], x0[2]
    ps, vs, accs = [p], [v], [a]
    for k in range(n):
        p = p + dt * v + dt**2 / 2.0 * a + dt**3 / 6.0 * u[k]
        v = v + dt * a + dt**2 / 2.0 * u[k]
        a = a + dt * u[k]
        ps.append(p)
        vs.append(v)
        accs.append(a)
    return ca.vertcat(*ps), ca.vertcat(*vs), ca.vertcat(*accs)


def _dense(expr: ca.SX, *wrt: ca.SX) -> FloatArray:
    """Evaluate a constant CasADi expression (a Jacobian of an affine map) to numpy."""
    fn = ca.Function("const", list(wrt), [expr])
    zeros = [np.zeros(w.shape) for w in wrt]
    return np.array(fn(*zeros), dtype=np.float64).reshape(expr.shape)


def build_integrator_maps(n_steps: int, dt: float) -> IntegratorMaps:
    """Triple-integrator maps for ``n_steps`` intervals of ``dt`` [s], built with CasADi."""
    x0 = ca.SX.sym("x0", 3)
    u = ca.SX.sym("u", n_steps)
    p, v, a = _rollout(x0, u, n_steps, dt)
    return IntegratorMaps(
        dt=dt,
        Fp=_dense(ca.jacobian(p, x0), x0, u),
        Fv=_dense(ca.jacobian(v, x0), x0, u),
        Fa=_dense(ca.jacobian(a, x0), x0, u),
        Mp=_dense(ca.jacobian(p, u), x0, u),
        Mv=_dense(ca.jacobian(v, u), x0, u),
        Ma=_dense(ca.jacobian(a, u), x0, u),
    )


def _positive_definite(H: FloatArray) -> FloatArray:
    """H itself when its Cholesky factorisation succeeds, else H + eps I."""
    try:
        np.linalg.cholesky(H)
        return H
    except np.linalg.LinAlgError:
        return H + _REGULARISATION * np.eye(H.shape[0])


@dataclass(frozen=True, slots=True, eq=False)
class LongitudinalQP:
    """Longitudinal jerk QP of one candidate (constant data; vectors come from the planner).

    Cost (weights from :class:`~gapplanner.config.CostWeights`)::

        J(u) = w_jerk sum_k u_k^2 + w_speed sum_{k=1..N} (v_k - v_des)^2
               + w_fit (s_N - s_target)^2  =  0.5 u' H u + (G p)' u + const

    Row blocks of ``A`` (each N rows, knots 1..N): ``acc`` = a_k, ``vel`` = v_k,
    ``lead`` = s_k + h v_k, ``fol`` = s_k, ``ttc`` = s_k + T v_k (T = config.min_ttc).
    """

    maps: IntegratorMaps
    time_headway: float
    H: FloatArray
    """Hessian, (N, N), positive definite."""
    H_inv: FloatArray
    """Inverse Hessian, (N, N)."""
    G: FloatArray
    """Linear term per parameter, (N, 5): ``q = G @ p`` with ``p`` ordered as LON_PARAMS."""
    A: FloatArray
    """Constraint matrix, (5N, N)."""
    B: FloatArray
    """Row offsets from the initial state, (5N, 3): row value = A u + B x0."""
    x_unc: FloatArray
    """Unconstrained minimiser per parameter, (N, 5): ``u* = x_unc @ p`` (= -H^-1 G)."""
    free_end: FloatArray
    """(5,) map to the free-driving end position ``s_N`` [m]: the end point of the unconstrained
    minimiser of jerk + speed tracking alone (no gap-fit term); its s_target entry is 0."""

    @property
    def n_steps(self) -> int:
        """Number of intervals N."""
        return self.maps.n_steps


def build_longitudinal_qp(config: PlannerConfig) -> LongitudinalQP:
    """Formulate the longitudinal QP once with CasADi and export its constant matrices."""
    n, dt, w = config.n_steps, config.dt, config.weights
    h = config.time_headway
    x0 = ca.SX.sym("x0", 3)
    u = ca.SX.sym("u", n)
    par = ca.SX.sym("p", len(LON_PARAMS))
    s, v, a = _rollout(x0, u, n, dt)
    # The rollout is parametrised by x0; substitute the state part of p for the cost.
    v_des, s_target = par[3], par[4]
    cost = w.lon_jerk * ca.sumsqr(u) + w.speed * ca.sumsqr(v[1:] - v_des) + w.gap_fit * (s[n] - s_target) ** 2
    cost = ca.substitute(cost, x0, par[:3])
    H = _dense(ca.hessian(cost, u)[0], u, par)
    G = _dense(ca.jacobian(ca.gradient(cost, u), par), u, par)
    T_ttc = config.min_ttc
    rows = ca.vertcat(a[1:], v[1:], s[1:] + h * v[1:], s[1:], s[1:] + T_ttc * v[1:])
    A = _dense(ca.jacobian(rows, u), x0, u)
    B = _dense(ca.jacobian(rows, x0), x0, u)
    H = _positive_definite(0.5 * (H + H.T))
    H_inv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(H), np.eye(n))
    # Free driving: the same cost without the gap-fit term.
    free_cost = ca.substitute(w.lon_jerk * ca.sumsqr(u) + w.speed * ca.sumsqr(v[1:] - v_des), x0, par[:3])
    H0 = _positive_definite(_dense(ca.hessian(free_cost, u)[0], u, par))
    G0 = _dense(ca.jacobian(ca.gradient(free_cost, u), par), u, par)
    maps = build_integrator_maps(n, dt)
    u_free = -np.linalg.solve(H0, G0)  # (N, 5)
    free_end = maps.Mp[n] @ u_free + np.concatenate([maps.Fp[n], np.zeros(2)])
    return LongitudinalQP(
        maps=maps,
        time_headway=h,
        H=H,
        H_inv=H_inv,
        G=G,
        A=A,
        B=B,
        x_unc=-H_inv @ G,
        free_end=free_end,
    )


@dataclass(frozen=True, slots=True, eq=False)
class ReducedLateral:
    """A lateral manoeuvre's QP reduced to its inequalities.

    Every feasible jerk sequence is ``u = X p + Z w`` (``X p`` the closed-form minimiser under
    the manoeuvre's equalities, ``Z`` a basis of their null space). Since ``X p`` minimises the
    cost on that affine set, the cost in ``w`` is ``0.5 w' H w`` + const with **no** linear
    term, and only the acceleration rows remain::

        min 0.5 w' H w   s.t.  -a_max - a_p  <=  A w  <=  a_max - a_p

    with ``a_p`` the lateral accelerations of ``X p`` at the rows' knots 1..K.
    """

    X: FloatArray
    """(N, 4) closed-form minimiser per parameter."""
    Z: FloatArray
    """(N, r) null-space basis (identity for keep lane)."""
    H: FloatArray
    """(r, r) reduced Hessian ``Z' H Z``."""
    A: FloatArray
    """(K, r) lateral accelerations at knots 1..K per unit of ``w``."""
    n_rows: int
    """K: knots 1..K carry an acceleration row (later knots are fixed by the equalities)."""
    reach_offset: FloatArray
    """(2, 3): with ``x0 = (d0, d0', d0'')``, the end (speed, offset) when every free knot
    acceleration is 0 is ``reach_offset @ x0`` (see :func:`lateral_infeasible`)."""
    reach_dirs: FloatArray
    """(R, 2) unit directions: the normals and directions of the zonogon's generators."""
    reach_support: FloatArray
    """(R,) support of the reachable (end speed, end offset) set in each direction."""


@dataclass(frozen=True, slots=True, eq=False)
class LateralQP:
    """Lateral jerk QP of one manoeuvre (keep lane, or a lane change of duration T).

    Cost::

        J(u) = w_lat_jerk sum_k u_k^2 + w_lane sum_{k=1..N} (d_k - d_target)^2

    Rows of ``A`` (each N rows): lateral acceleration at knots 1..N, ``d_k - d_target``,
    lateral speed at knots 1..N, and the jerk of every interval. A lane change of duration
    ``T`` (``k_T = round(T / dt)``) fixes ``d = d_target``, ``d' = d'' = 0`` at knot ``k_T``
    and zero jerk afterwards, so the ego stays on the target centre line for ``t >= T``.
    """

    maps: IntegratorMaps
    H: FloatArray
    """Hessian, (N, N)."""
    G: FloatArray
    """Linear term per parameter, (N, 4), ``p`` ordered as LAT_PARAMS."""
    A: FloatArray
    """Constraint matrix, (4N, N)."""
    B: FloatArray
    """Row offsets from the parameters, (4N, 4): row value = A u + B p."""
    x_keep: FloatArray
    """Unconstrained keep-lane minimiser per parameter, (N, 4)."""
    x_change: dict[int, FloatArray]
    """Per manoeuvre end knot k_T (every lane-change duration, and every positive delay: the
    hold that brings the ego to its lane centre at rest): minimiser under the end-point
    equalities, (N, 4).

    Exact KKT solution; it is the QP optimum whenever it also respects the acceleration limit.
    """
    reduced: dict[int | None, ReducedLateral]
    """Per manoeuvre (``None`` = keep lane, else k_T): the QP in the null space of its
    equalities, relative to the closed-form minimiser (see :class:`ReducedLateral`)."""

    @property
    def n_steps(self) -> int:
        """Number of intervals N."""
        return self.maps.n_steps

    def equality_rows(self, k_end: int) -> NDArray[np.bool_]:
        """Boolean mask (4N,) of the rows a lane change ending at knot ``k_end`` fixes."""
        return _equality_mask(self.n_steps, k_end, self.A.shape[0])


def lane_change_end_knot(duration: float, dt: float) -> int:
    """Knot index at which a lane change of ``duration`` [s] ends."""
    return round(duration / dt)


def build_lateral_qp(config: PlannerConfig) -> LateralQP:
    """Formulate the lateral QP once with CasADi and export its constant matrices."""
    n, dt, w = config.n_steps, config.dt, config.weights
    x0 = ca.SX.sym("x0", 3)
    u = ca.SX.sym("u", n)
    par = ca.SX.sym("p", len(LAT_PARAMS))
    d, dv, da = _rollout(x0, u, n, dt)
    d_target = par[3]
    cost = w.lat_jerk * ca.sumsqr(u) + w.lane_center * ca.sumsqr(d[1:] - d_target)
    cost = ca.substitute(cost, x0, par[:3])
    H = _dense(ca.hessian(cost, u)[0], u, par)
    G = _dense(ca.jacobian(ca.gradient(cost, u), par), u, par)
    rows = ca.vertcat(da[1:], d[1:] - d_target, dv[1:], u)
    rows = ca.substitute(rows, x0, par[:3])
    A = _dense(ca.jacobian(rows, u), u, par)
    B = _dense(ca.jacobian(rows, par), u, par)
    H = _positive_definite(0.5 * (H + H.T))
    H_inv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(H), np.eye(n))
    maps = build_integrator_maps(n, dt)
    x_change: dict[int, FloatArray] = {}
    n_rows = A.shape[0]
    # Lane changes end at round(T / dt); a delayed lane change first returns to (and holds) the
    # current-lane centre, a manoeuvre of the same kind ending at the delay knot.
    manoeuvre_ends = [*config.lane_change_durations, *(D for D in config.lane_change_delays if D > 0.0)]
    for T in manoeuvre_ends:
        k_end = lane_change_end_knot(T, dt)
        if k_end in x_change or k_end < 3:
            continue  # fewer than 3 intervals cannot meet the 3 end conditions
        eq = _equality_mask(n, k_end, n_rows)
        E, BE = A[eq], B[eq]
        # KKT of  min 0.5 u'Hu + (Gp)'u  s.t.  E u + BE p = 0:
        #   u = -H^-1 (G p + E' lam),   lam = S^-1 (BE - E H^-1 G) p,   S = E H^-1 E'.
        HiE = H_inv @ E.T
        lam_map = np.linalg.solve(E @ HiE, BE - E @ H_inv @ G)
        x_change[k_end] = -H_inv @ G - HiE @ lam_map
    x_keep = -H_inv @ G
    reduced: dict[int | None, ReducedLateral] = {
        None: ReducedLateral(
            X=x_keep,
            Z=np.eye(n),
            H=H,
            A=maps.Ma[1:].copy(),
            n_rows=n,
            reach_offset=np.zeros((2, 3)),
            reach_dirs=np.zeros((0, 2)),
            reach_support=np.zeros(0),
        )
    }
    for k_end, X in x_change.items():
        E = A[_equality_mask(n, k_end, n_rows)]
        Z = scipy.linalg.null_space(E)
        Z[np.abs(Z) < 1e-14] = 0.0
        reach_offset, reach_dirs, reach_support = _end_reach(maps, k_end, config.max_lat_accel)
        reduced[k_end] = ReducedLateral(
            X=X,
            Z=Z,
            H=_positive_definite(Z.T @ H @ Z),
            A=maps.Ma[1:k_end] @ Z,
            n_rows=k_end - 1,
            reach_offset=reach_offset,
            reach_dirs=reach_dirs,
            reach_support=reach_support,
        )
    return LateralQP(maps=maps, H=H, G=G, A=A, B=B, x_keep=x_keep, x_change=x_change, reduced=reduced)


def _end_reach(maps: IntegratorMaps, k_end: int, a_max: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The set of (speed, offset) at knot ``k_end`` reachable with ``a = 0`` there.

    The jerk is piecewise constant, so the acceleration is piecewise linear between the knot
    values ``a_1..a_{k-1}`` (free, ``|a_j| <= a_max``), ``a_0`` (given) and ``a_k = 0``; the end
    (speed, offset) is affine in them: ``reach_offset @ x0 + sum_j a_j g_j``. Its set is a zonogon
    ``Z = sum_j [-a_max, a_max] g_j``, and ``p`` lies in ``Z`` iff ``|n . p| <= h_Z(n)`` for
    the normals ``n`` of its generators (``h_Z(n) = a_max sum_j |n . g_j|``); the generators'
    own directions are added for degenerate (flat) zonogons.
    """
    n, dt = maps.n_steps, maps.dt
    k = k_end
    Dm = np.zeros((n, k - 1))  # jerks per free knot acceleration: u_j = (a_{j+1} - a_j) / dt
    for m in range(k - 1):
        Dm[m, m] = 1.0 / dt
        Dm[m + 1, m] = -1.0 / dt
    e0 = np.zeros(n)
    e0[0] = -1.0 / dt  # u_0 = (a_1 - a_0) / dt
    Mk = np.stack([maps.Mv[k], maps.Mp[k]])  # (2, N)
    gens = Mk @ Dm  # (2, k-1)
    reach_offset = np.stack([maps.Fv[k], maps.Fp[k]]) + np.outer(Mk @ e0, [0.0, 0.0, 1.0])
    dirs = np.concatenate([np.stack([-gens[1], gens[0]], axis=1), gens.T])  # (2(k-1), 2)
    norms = np.linalg.norm(dirs, axis=1)
    dirs = dirs[norms > 1e-12] / norms[norms > 1e-12, None]
    support = a_max * np.abs(dirs @ gens).sum(axis=1)
    return reach_offset, dirs, support


def lateral_infeasible(red: ReducedLateral, x0: FloatArray, d_target: float, margin: float = 1e-7) -> bool:
    """Exact certificate that no lateral manoeuvre ``red`` from ``x0 = (d, d', d'')`` reaches
    ``d_target`` at rest within the acceleration limit (False when unsure: within ``margin``)."""
    if red.reach_support.size == 0:
        return False
    return bool(outside_reach(red.reach_offset, red.reach_dirs, red.reach_support, x0, d_target, margin))


def _equality_mask(n: int, k_end: int, n_rows: int) -> NDArray[np.bool_]:
    """Rows (of the 4N lateral rows) that a lane change ending at knot ``k_end`` fixes."""
    mask = np.zeros(n_rows, dtype=np.bool_)
    mask[k_end - 1] = True  # lateral acceleration at k_end
    mask[n + k_end - 1] = True  # d - d_target at k_end
    mask[2 * n + k_end - 1] = True  # lateral speed at k_end
    mask[3 * n + k_end :] = True  # zero jerk on the intervals after k_end
    return mask
