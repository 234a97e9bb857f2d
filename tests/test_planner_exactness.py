"""Exactness guard of :class:`gapplanner.Planner`: the same results as a recorded reference.

``tests/data/planner_reference/reference.npz`` holds scenes (the benchmark's random scenes and
seeded random scenes with 10..80 vehicles, every ego lane, varied speeds and lateral states,
with and without ``previous_gap``) and what ``plan()`` answered on them: every gap's identity,
verdict, reason and features, for each reachable gap its best trajectory (all arrays), cost
terms, min ttc/thw and manoeuvre, and the fallback. The test replays every scene and asserts
the same reachable set and reasons, trajectories to 1e-9 (absolute), costs to 1e-9 (relative),
and that ``plan_gap`` toward one recorded gap per scene gives that gap's plan.

Regenerate (only when a change of the results is intended, and say why in the commit)::

    .venv/bin/python tests/test_planner_exactness.py --write

The replay reads the scenes from the reference alone; ``--write`` makes them anew, the
benchmark's with ``random_scene`` of ``benchmarks/bench_planner.py`` (at 2fd9a85 they equal the
recorded ones to the bit).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from gapplanner import EgoState, GapId, ObjectState, Planner, PlannerConfig, StraightRoad
from gapplanner.records import GapPlan, PlanResult, Trajectory

REFERENCE = Path(__file__).parent / "data" / "planner_reference" / "reference.npz"
TRAJ_FIELDS = ("t", "s", "d", "speed", "accel", "jerk", "lat_speed", "lat_accel", "lat_jerk")
COST_FIELDS = ("lon_jerk", "lat_jerk", "speed", "lane_center", "gap_fit")
ATOL = 1e-9
"""Absolute tolerance of every trajectory array and ttc/thw [SI units]."""
RTOL = 1e-9
"""Relative tolerance of the cost terms."""
BENCH_SIZES = (10, 40, 80)
BENCH_SCENES_PER_SIZE = 40
N_RANDOM = 300
EGO_FIELDS = ("s", "d", "speed", "accel", "lat_speed", "lat_accel", "length", "width")
OBJ_FIELDS = ("s", "d", "speed", "length", "width", "lat_speed")

FloatArray = NDArray[np.float64]
Scene = tuple[EgoState, list[ObjectState], GapId | None]


def _road() -> StraightRoad:
    return StraightRoad(n_lanes=3, lane_width=3.2)


def benchmark_scene_generator() -> Callable[[int, int, StraightRoad], tuple[EgoState, list[ObjectState]]]:
    """``random_scene`` of ``benchmarks/bench_planner.py`` (``n_vehicles``, ``seed``, ``road``; 1 km
    stretch): the benchmark's scenes, which the reference records as they were when written."""
    script = Path(__file__).parents[1] / "benchmarks" / "bench_planner.py"
    spec = importlib.util.spec_from_file_location("bench_planner", script)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load the planner benchmark from {script}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    generator: Callable[[int, int, StraightRoad], tuple[EgoState, list[ObjectState]]] = module.random_scene
    return generator


def random_scene(seed: int, road: StraightRoad) -> tuple[EgoState, list[ObjectState]]:
    """A denser, more varied scene: 10..80 vehicles over 400-1200 m, speeds 6..34 m/s, varied
    sizes, some lateral motion; the ego on any lane, a quarter of them at rest on the centre."""
    rng = np.random.default_rng(10_000 + seed)
    n_vehicles = int(rng.integers(10, 81))
    stretch = float(rng.uniform(400.0, 1200.0))
    ego_lane = int(rng.integers(road.n_lanes))
    at_rest = rng.uniform() < 0.25
    ego = EgoState(
        s=float(rng.uniform(-50.0, 50.0)),
        d=road.lane_center(ego_lane) + (0.0 if at_rest else float(rng.uniform(-0.6, 0.6))),
        speed=float(rng.uniform(6.0, 34.0)),
        accel=float(rng.uniform(-3.0, 1.5)),
        lat_speed=0.0 if at_rest else float(rng.uniform(-0.8, 0.8)),
        lat_accel=0.0 if at_rest else float(rng.uniform(-0.5, 0.5)),
    )
    placed: dict[int, list[tuple[float, float]]] = {lane: [] for lane in range(road.n_lanes)}
    placed[ego_lane].append((ego.s, ego.length))
    objects: list[ObjectState] = []
    attempts = 0
    while len(objects) < n_vehicles and attempts < 100 * n_vehicles:
        attempts += 1
        lane = int(rng.integers(road.n_lanes))
        s = ego.s + float(rng.uniform(-0.5 * stretch, 0.5 * stretch))
        length = float(rng.choice([4.5, 5.0, 12.0]))
        if any(abs(s - other) < 0.5 * (length + other_len) + 1.0 for other, other_len in placed[lane]):
            continue
        placed[lane].append((s, length))
        moving = rng.uniform() < 0.15
        objects.append(
            ObjectState(
                id=f"v{len(objects)}",
                s=s,
                d=road.lane_center(lane) + (float(rng.uniform(-0.2, 0.2)) if moving else 0.0),
                speed=float(rng.uniform(10.0, 34.0)),
                length=length,
                width=2.5 if length > 10.0 else 1.8,
                lat_speed=float(rng.uniform(-1.0, 1.0)) if moving else 0.0,
            )
        )
    return ego, objects


def reference_scenes(planner: Planner) -> list[Scene]:
    """The scenes of the reference, with their ``previous_gap`` (every other random scene has
    one: a gap of that scene's own ``plan()``)."""
    road = _road()
    bench_scene = benchmark_scene_generator()
    scenes: list[Scene] = []
    for size in BENCH_SIZES:
        for i in range(BENCH_SCENES_PER_SIZE):
            ego, objects = bench_scene(size, 1000 * size + i, road)
            scenes.append((ego, objects, None))
    for seed in range(N_RANDOM):
        ego, objects = random_scene(seed, road)
        previous: GapId | None = None
        if seed % 2:
            gaps = planner.plan(ego, objects).gaps
            if gaps:
                previous = gaps[seed % len(gaps)].gap.id
        scenes.append((ego, objects, previous))
    return scenes


def _obj_index(oid: str | None) -> int:
    return -1 if oid is None else int(oid[1:])


def _obj_id(index: int) -> str | None:
    return None if index < 0 else f"v{index}"


def _traj_array(traj: Trajectory) -> FloatArray:
    """(9, N+1): the arrays of ``TRAJ_FIELDS``, the jerks padded with NaN."""
    n1 = traj.t.shape[0]
    out = np.full((len(TRAJ_FIELDS), n1), np.nan)
    for i, name in enumerate(TRAJ_FIELDS):
        arr = getattr(traj, name)
        out[i, : arr.shape[0]] = arr
    return out


def _opt(x: float | None) -> float:
    return math.nan if x is None else float(x)


def write_reference(path: Path = REFERENCE) -> None:
    """Plan every reference scene and store the scenes and the results in ``path``."""
    planner = Planner(PlannerConfig(), _road())
    scenes = reference_scenes(planner)
    ego_rows: list[list[float]] = []
    obj_rows: list[list[float]] = []
    obj_offset, prev_rows = [0], []
    gap_rows, gap_int, reasons, fallbacks, chosen = [], [], [], [], []
    trajs: list[FloatArray] = []
    vocab: dict[str, int] = {}
    for k, (ego, objects, previous) in enumerate(scenes):
        ego_rows.append([getattr(ego, f) for f in EGO_FIELDS])
        obj_rows.extend([getattr(o, f) for f in OBJ_FIELDS] for o in objects)
        obj_offset.append(obj_offset[-1] + len(objects))
        prev_rows.append(
            [-2, -1, -1]
            if previous is None
            else [previous.lane, _obj_index(previous.leader), _obj_index(previous.follower)]
        )
        result = planner.plan(ego, objects, previous)
        fallbacks.append(_traj_array(result.fallback))
        for plan in result.gaps:
            traj_index = -1
            if plan.reachable:
                assert plan.trajectory is not None and plan.cost is not None
                traj_index = len(trajs)
                trajs.append(_traj_array(plan.trajectory))
            code = vocab.setdefault(plan.reason, len(vocab))
            reasons.append(code)
            gid = plan.gap.id
            gap_int.append(
                [
                    k,
                    gid.lane,
                    _obj_index(gid.leader),
                    _obj_index(gid.follower),
                    int(plan.reachable),
                    traj_index,
                ]
            )
            costs = [getattr(plan.cost, f) for f in COST_FIELDS] if plan.cost else [math.nan] * 5
            gap_rows.append(
                [
                    *plan.gap.features.as_array().tolist(),
                    *costs,
                    plan.min_ttc,
                    plan.min_thw,
                    _opt(plan.lane_change_duration),
                    _opt(plan.lane_change_delay),
                ]
            )
        chosen.append(k * 7919 % len(result.gaps) if result.gaps else -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        ego=np.array(ego_rows),
        objects=np.array(obj_rows),
        obj_offset=np.array(obj_offset, dtype=np.int64),
        previous=np.array(prev_rows, dtype=np.int64),
        gap_int=np.array(gap_int, dtype=np.int64),
        gap_float=np.array(gap_rows),
        reason=np.array(reasons, dtype=np.int64),
        vocab=np.array(list(vocab)),
        traj=np.array(trajs),
        fallback=np.array(fallbacks),
        chosen=np.array(chosen, dtype=np.int64),
    )


@dataclass(frozen=True)
class Reference:
    """The loaded reference (see :func:`write_reference` for the arrays)."""

    data: dict[str, np.ndarray]

    @property
    def n_scenes(self) -> int:
        return int(self.data["ego"].shape[0])

    def scene(self, k: int) -> Scene:
        d = self.data
        ego = EgoState(**{f: float(v) for f, v in zip(EGO_FIELDS, d["ego"][k], strict=True)})
        lo, hi = int(d["obj_offset"][k]), int(d["obj_offset"][k + 1])
        objects = [
            ObjectState(id=f"v{i}", s=s, d=lat, speed=speed, length=length, width=width, lat_speed=lat_speed)
            for i, (s, lat, speed, length, width, lat_speed) in enumerate(d["objects"][lo:hi].tolist())
        ]
        lane, leader, follower = (int(x) for x in d["previous"][k])
        previous = None if lane == -2 else GapId(lane, _obj_id(leader), _obj_id(follower))
        return ego, objects, previous

    def gap_rows(self, k: int) -> NDArray[np.int64]:
        return np.flatnonzero(self.data["gap_int"][:, 0] == k)


@pytest.fixture(scope="module")
def reference() -> Reference:
    with np.load(REFERENCE) as npz:
        return Reference({name: npz[name] for name in npz.files})


def _assert_gap(ref: Reference, row: int, plan: GapPlan, where: str, features: bool = True) -> None:
    d = ref.data
    _, lane, leader, follower, reachable, traj_index = (int(x) for x in d["gap_int"][row])
    assert plan.gap.id == GapId(lane, _obj_id(leader), _obj_id(follower)), where
    assert plan.reachable == bool(reachable), where
    assert plan.reason == str(d["vocab"][d["reason"][row]]), where
    floats = d["gap_float"][row]
    if features:
        np.testing.assert_allclose(plan.gap.features.as_array(), floats[:5], rtol=0, atol=ATOL, err_msg=where)
    if not reachable:
        assert plan.trajectory is None and plan.cost is None, where
        return
    assert plan.trajectory is not None and plan.cost is not None, where
    got = _traj_array(plan.trajectory)
    np.testing.assert_allclose(got, d["traj"][traj_index], rtol=0, atol=ATOL, equal_nan=True, err_msg=where)
    cost = np.array([getattr(plan.cost, f) for f in COST_FIELDS])
    np.testing.assert_allclose(cost, floats[5:10], rtol=RTOL, atol=1e-12, err_msg=where)
    np.testing.assert_allclose(
        [plan.min_ttc, plan.min_thw], floats[10:12], rtol=RTOL, atol=ATOL, err_msg=where
    )
    manoeuvre = [_opt(plan.lane_change_duration), _opt(plan.lane_change_delay)]
    np.testing.assert_array_equal(manoeuvre, floats[12:14], err_msg=where)


def _assert_result(ref: Reference, k: int, result: PlanResult) -> None:
    rows = ref.gap_rows(k)
    assert len(result.gaps) == rows.shape[0], f"scene {k}: number of gaps"
    for row, plan in zip(rows.tolist(), result.gaps, strict=True):
        _assert_gap(ref, row, plan, f"scene {k}, gap {plan.gap.id}")
    np.testing.assert_allclose(
        _traj_array(result.fallback), ref.data["fallback"][k], rtol=0, atol=ATOL, equal_nan=True
    )


def test_reference_covers_the_intended_scenes(reference: Reference) -> None:
    d = reference.data
    assert reference.n_scenes == len(BENCH_SIZES) * BENCH_SCENES_PER_SIZE + N_RANDOM
    n_obj = np.diff(d["obj_offset"])
    assert n_obj.min() >= 10 and n_obj.max() >= 78
    assert set(np.unique(d["gap_int"][:, 1]).tolist()) == {0, 1, 2}
    assert (d["previous"][:, 0] >= 0).sum() > 100  # with previous_gap
    assert d["gap_int"][:, 4].sum() > 500  # reachable gaps with trajectories
    assert np.isfinite(d["gap_float"][:, 13]).sum() > 200  # lane changes among them
    assert (d["gap_float"][:, 13] > 0).sum() > 50  # delayed lane changes among them


def test_plan_reproduces_the_reference(reference: Reference) -> None:
    planner = Planner(PlannerConfig(), _road())
    for k in range(reference.n_scenes):
        ego, objects, previous = reference.scene(k)
        _assert_result(reference, k, planner.plan(ego, objects, previous))


def test_plan_gap_reproduces_the_reference(reference: Reference) -> None:
    planner = Planner(PlannerConfig(), _road())
    checked = 0
    for k in range(reference.n_scenes):
        pick = int(reference.data["chosen"][k])
        if pick < 0:
            continue
        ego, objects, _ = reference.scene(k)
        row = int(reference.gap_rows(k)[pick])
        _, lane, leader, follower, _, _ = (int(x) for x in reference.data["gap_int"][row])
        plan = planner.plan_gap(ego, objects, GapId(lane, _obj_id(leader), _obj_id(follower)))
        assert plan is not None, f"scene {k}"
        _assert_gap(reference, row, plan, f"plan_gap, scene {k}", features=False)
        checked += 1
    assert checked > 300


def main() -> None:
    parser = argparse.ArgumentParser(description="Write the planner's exactness reference.")
    parser.add_argument("--write", action="store_true", help=f"(re)write {REFERENCE}")
    if parser.parse_args().write:
        write_reference()
        print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
