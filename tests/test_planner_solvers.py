"""Solver back-ends: agreement, status handling, recovery after a failed solve."""

from __future__ import annotations

import numpy as np
import pytest

from gapplanner import EgoState, GapId, ObjectState, Planner, PlannerConfig, StraightRoad
from gapplanner.qp import build_longitudinal_qp
from gapplanner.solvers import DaqpSolver, OsqpSolver, QPSolution, make_solver

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)


def random_scene(seed: int, n: int = 10) -> tuple[EgoState, list[ObjectState]]:
    rng = np.random.default_rng(seed)
    lane = int(rng.integers(3))
    ego = EgoState(
        s=0.0,
        d=ROAD.lane_center(lane) + float(rng.uniform(-0.3, 0.3)),
        speed=float(rng.uniform(10.0, 32.0)),
        accel=float(rng.uniform(-1, 1)),
    )
    taken: dict[int, list[float]] = {0: [], 1: [], 2: []}
    taken[lane].append(0.0)
    objects: list[ObjectState] = []
    while len(objects) < n:
        ln, s = int(rng.integers(3)), float(rng.uniform(-80.0, 80.0))
        if all(abs(s - o) > 7.0 for o in taken[ln]):
            taken[ln].append(s)
            objects.append(
                ObjectState(
                    f"o{len(objects)}", s=s, d=ROAD.lane_center(ln), speed=float(rng.uniform(10.0, 33.0))
                )
            )
    return ego, objects


def brake_back_scene() -> tuple[EgoState, list[ObjectState]]:
    """A scene whose gap (0, A, B) is reachable only through a solver call."""
    return EgoState(s=0.0, d=ROAD.lane_center(1), speed=25.0), [
        ObjectState("A", s=20.0, speed=18.0, lane=0),
        ObjectState("B", s=-30.0, speed=18.0, lane=0),
    ]


def test_osqp_and_daqp_agree_on_reachability_and_cost_on_random_scenes() -> None:
    daqp_planner = Planner(PlannerConfig(solver="daqp"), ROAD)
    osqp_planner = Planner(PlannerConfig(solver="osqp"), ROAD)
    n_solved = 0
    for seed in range(25):
        ego, objects = random_scene(seed)
        a, b = daqp_planner.plan(ego, objects), osqp_planner.plan(ego, objects)
        n_solved += a.n_qp_solves
        assert [g.gap.id for g in a.gaps] == [g.gap.id for g in b.gaps]
        for ga, gb in zip(a.gaps, b.gaps, strict=True):
            assert ga.reachable == gb.reachable, (seed, ga.gap.id, ga.reason, gb.reason)
            if ga.cost is not None and gb.cost is not None:
                assert gb.cost.total == pytest.approx(ga.cost.total, rel=1e-4, abs=1e-4)
    assert n_solved > 20  # the comparison really exercised both solvers


@pytest.mark.parametrize(
    ("name", "rel"),
    [("osqp", 1e-4), ("qpsolvers:daqp", 1e-6), ("qpsolvers:osqp", 1e-2)],  # the last: defaults
)
def test_other_back_ends_agree_with_daqp_on_a_solver_dependent_gap(name: str, rel: float) -> None:
    ego, objects = brake_back_scene()
    gap = GapId(0, "A", "B")
    cfg = PlannerConfig(max_decel=6.0)
    ref = Planner(cfg, ROAD).plan(ego, objects)
    assert ref.n_qp_solves > 0
    other = Planner(PlannerConfig(max_decel=6.0, solver=name), ROAD).plan(ego, objects)
    pa, pb = ref.plan_for(gap), other.plan_for(gap)
    assert pa is not None and pb is not None and pa.reachable and pb.reachable
    assert pa.cost is not None and pb.cost is not None
    assert pb.cost.total == pytest.approx(pa.cost.total, rel=rel)


class StatusLiar:
    """Returns the true minimiser but with a non-solved status (e.g. an iteration limit)."""

    def __init__(self, H: np.ndarray, A: np.ndarray) -> None:
        self.name = "liar"
        self.inner = DaqpSolver(H, A)
        self.calls = 0

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> QPSolution:
        self.calls += 1
        sol = self.inner.solve(q, l, u)
        return QPSolution(sol.x, "iteration_limit", False)


class Crasher:
    def __init__(self, H: np.ndarray, A: np.ndarray) -> None:
        self.name = "crasher"

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> QPSolution:
        raise FloatingPointError("solver blew up")


def test_a_non_solved_status_is_never_reported_as_reachable() -> None:
    ego, objects = brake_back_scene()
    gap = GapId(0, "A", "B")
    honest = Planner(PlannerConfig(max_decel=6.0), ROAD).plan(ego, objects).plan_for(gap)
    assert honest is not None and honest.reachable
    liar = Planner(PlannerConfig(max_decel=6.0), ROAD, solver_factory=StatusLiar)
    plan = liar.plan(ego, objects).plan_for(gap)
    assert plan is not None and not plan.reachable and plan.trajectory is None
    assert plan.reason == "solver"


def test_a_crashing_solver_counts_as_failed_and_nothing_escapes() -> None:
    ego, objects = brake_back_scene()
    planner = Planner(PlannerConfig(max_decel=6.0), ROAD, solver_factory=Crasher)
    result = planner.plan(ego, objects)
    plan = result.plan_for(GapId(0, "A", "B"))
    assert plan is not None and not plan.reachable
    assert result.fallback.is_fallback


@pytest.mark.parametrize("factory", [OsqpSolver, DaqpSolver])
def test_a_failed_solve_does_not_spoil_the_next(factory: type) -> None:
    cfg = PlannerConfig()
    lon = build_longitudinal_qp(cfg)
    n = cfg.n_steps
    x0 = np.array([0.0, 25.0, 0.0])
    p = np.array([0.0, 25.0, 0.0, 30.0, 170.0])
    off = lon.B @ x0
    lo = np.concatenate([np.full(n, -cfg.max_decel), np.zeros(n), np.full(3 * n, -np.inf)]) - off
    up = np.concatenate([np.full(n, cfg.max_accel), np.full(n, cfg.max_speed), np.full(3 * n, np.inf)]) - off
    up_lead = up.copy()
    up_lead[2 * n : 3 * n] = 25.0 * np.arange(1, n + 1) * 0.2 + 40.0 - off[2 * n : 3 * n]
    bad_lo, bad_up = lo.copy(), up_lead.copy()
    bad_up[2 * n : 3 * n] -= 60.0  # a leader inside the ego: infeasible
    solver = factory(lon.H, lon.A)
    first = solver.solve(lon.G @ p, lo, up_lead)
    assert first.solved and first.x is not None
    failed = solver.solve(lon.G @ p, bad_lo, bad_up)
    assert not failed.solved and failed.x is None
    again = solver.solve(lon.G @ p, lo, up_lead)
    assert again.solved and again.x is not None
    np.testing.assert_allclose(again.x, first.x, atol=1e-5)
    exact = make_solver("daqp", lon.H, lon.A).solve(lon.G @ p, lo, up_lead)
    assert exact.x is not None
    np.testing.assert_allclose(again.x, exact.x, atol=1e-4)
