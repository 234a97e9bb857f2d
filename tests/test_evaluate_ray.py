"""Evaluation units as Ray tasks on a real local Ray with two workers (one Ray for the module)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_evaluate import _plan, fake_runner

from rlselect.agent_kinds import AGENT_KINDS
from rlselect.evaluate import (
    EpisodeRecord,
    EvalPlan,
    EvalUnit,
    UnitStore,
    batch_units,
    run_evaluation,
)

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """A local Ray with 2 CPUs whose workers import this directory's modules (the fake runners);
    ``run_evaluation`` uses it as it is (``rlselect.execution.ray_session``)."""
    ray = pytest.importorskip("ray")
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(
        address="local",  # a new local Ray, not one that another process on this machine started
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        logging_level="ERROR",
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    yield ray
    ray.shutdown()


def failing_runner(unit: EvalUnit, plan: EvalPlan, cache: dict[str, Any]) -> EpisodeRecord:
    """``fake_runner``, except that the greedy agent always raises."""
    if unit.agent == "greedy":
        raise RuntimeError(f"no episode for {unit.key}")
    return fake_runner(unit, plan, cache)


def _comparable(records: tuple[EpisodeRecord, ...]) -> list[dict[str, Any]]:
    return sorted(({**r.to_json(), "wall_s": 0.0} for r in records), key=lambda d: str(sorted(d.items())))


def test_batches_keep_one_mode_and_cover_every_unit_once() -> None:
    units = _plan().units()
    batches = batch_units(units, workers=2)
    assert sorted(u.key for b in batches for u in b) == sorted(u.key for u in units)
    assert all(len({AGENT_KINDS[u.agent].env_mode for u in b}) == 1 for b in batches)
    assert len(batches) >= 8 and max(len(b) for b in batches) <= 8
    assert batches[0][0].scenario.n_vehicles == 40, "the densest scenes go first"
    assert [len(b) for b in batch_units(units[:3], workers=2)] == [1, 1, 1]


def test_ray_evaluation_survives_a_dead_worker_resumes_and_matches_in_process(
    local_ray: Any, tmp_path: Path
) -> None:
    plan = _plan(env_overrides=(("crash_marker", str(tmp_path / "crashed")),))
    out = tmp_path / "ray"
    report = run_evaluation(plan, out, workers=2, runner=fake_runner, progress=False)
    assert report.failed == ()
    assert (tmp_path / "crashed").exists(), "the scripted worker crash did happen"
    assert len(report.records) == len(plan.units()) == report.ran
    store = UnitStore(out)
    for unit in plan.units()[:3]:
        store.path(unit).unlink()
    store.path(plan.units()[3]).write_text("{ torn")  # a corrupt unit is rerun, not trusted
    again = run_evaluation(plan, out, workers=2, runner=fake_runner, progress=False)
    assert again.ran == 4 and len(again.records) == len(plan.units())
    one = run_evaluation(plan, tmp_path / "one", workers=1, runner=fake_runner, progress=False)
    here = run_evaluation(plan, tmp_path / "here", workers=0, runner=fake_runner, progress=False)
    assert _comparable(again.records) == _comparable(here.records) == _comparable(one.records)


def test_a_unit_that_keeps_raising_fails_alone_on_ray(local_ray: Any, tmp_path: Path) -> None:
    plan = _plan(agents=("random", "greedy"), random_runs=1, critical=())
    report = run_evaluation(plan, tmp_path / "eval", workers=2, runner=failing_runner, progress=False)
    greedy = [u.key for u in plan.units() if u.agent == "greedy"]
    assert [key for key, _ in report.failed] == sorted(greedy)
    assert all("RuntimeError: no episode for" in text for _, text in report.failed)
    assert report.ran == len(report.records) == len(plan.units()) - len(greedy)
    assert not any(UnitStore(tmp_path / "eval").path(u).exists() for u in plan.units() if u.agent == "greedy")


@pytest.mark.sumo
def test_real_sumo_units_on_ray_match_the_in_process_ones(local_ray: Any, tmp_path: Path) -> None:
    plan = EvalPlan(
        agents=("random", "greedy"), n_values=(10,), scenarios_per_n=1, random_runs=1, critical=(),
        episode_seconds=4.0, tactical_train=0, tactical_held_out=0,
    )  # fmt: skip
    on_ray = run_evaluation(plan, tmp_path / "ray", workers=2, progress=False)
    here = run_evaluation(plan, tmp_path / "here", workers=0, progress=False)
    assert on_ray.failed == () and len(on_ray.records) == 2
    assert _comparable(on_ray.records) == _comparable(here.records)
