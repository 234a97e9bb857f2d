"""A driven run as a CommonRoad solution, judged by CommonRoad's drivability checker.

:func:`solution_from_states` writes the states as a ``Solution`` of the kinematic
single-track model (``VehicleModel.KS``; the vehicle type of the run, ``VehicleType.BMW_320i``
by default; ``CostFunction.SM1``); :func:`check_solution` runs the checks of
``commonroad_dc.feasibility.solution_checker`` one by one and reports each:

* ``collision_free``: the ego's occupancy over the whole run against every recorded obstacle;
* ``road_compliant``: against the road boundary built from the lanelet network (the checker's
  triangulated boundary when the non-free ``triangle`` package is installed, else the checker's
  ``obb_rectangles`` boundary: :func:`boundary_collision`);
* ``feasible``: every state transition reconstructable with the KS model's inputs
  (``trajectory_feasibility``);
* ``goal_reached``: a state in the planning problem's goal region (position, orientation,
  velocity and time intervals);
* ``starts_at_initial_state``: the first state is the planning problem's initial state.

``commonroad-drivability-checker`` 2025.x imports ``commonroad.geometry.shape``, which
``commonroad-io`` 2026.1 no longer has; the project pins ``commonroad-io<2026``, so the checker
imports in the project's environment (with 2026.1 :func:`check_solution` raises
:class:`CheckerUnavailableError`). The command line judges a run's JSON (the format of
``DrivenRun.as_json`` and ``benchmarks/peer_reactive.py``)::

    .venv/bin/python -m gapplanner.integrations.commonroad_check SCENARIO.cr.xml RUN.json
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from gapplanner.errors import PlannerInputError


class CheckerUnavailableError(RuntimeError):
    """The drivability checker cannot be imported next to the installed ``commonroad-io``."""


@dataclass(frozen=True, slots=True)
class CheckReport:
    """The drivability checker's verdict on one solution."""

    collision_free: bool
    road_compliant: bool
    feasible: bool
    goal_reached: bool
    starts_at_initial_state: bool
    messages: tuple[str, ...] = ()
    """Why a check failed (the checker's exception text)."""
    road_boundary: str = "triangulation"
    """How ``road_compliant`` was judged: "triangulation" (``solution_checker.boundary_collision``,
    needs the ``triangle`` package) or "obb_rectangles" (:func:`boundary_collision`)."""

    @property
    def success(self) -> bool:
        """Goal reached, no collision, on the road, feasible, from the initial state."""
        return (
            self.collision_free
            and self.road_compliant
            and self.feasible
            and self.goal_reached
            and self.starts_at_initial_state
        )


def _checker() -> Any:
    try:  # by name: mypy cannot parse the checker's pycrcc stub
        solution_checker = importlib.import_module("commonroad_dc.feasibility.solution_checker")
    except ImportError as error:  # e.g. commonroad-io 2026 without commonroad.geometry.shape
        raise CheckerUnavailableError(
            f"commonroad-drivability-checker does not import next to this commonroad-io ({error}); "
            "use commonroad-io<2026 (as pyproject pins it)"
        ) from error
    return solution_checker


def triangle_available() -> bool:
    """Whether the ``triangle`` package (non-free licence) imports: the checker's own road
    boundary check triangulates the road with it."""
    try:
        importlib.import_module("triangle")
    except ImportError:
        return False
    return True


def boundary_collision(scenario: Any, planning_problem_set: Any, solution: Any) -> bool:
    """Whether an ego of ``solution`` leaves the road: its occupancy over the run against the
    road boundary of ``commonroad_dc.boundary.boundary.create_road_boundary_obstacle`` with
    ``method="obb_rectangles"`` (oriented rectangles over the contours of the union of all
    lanelets; no ``triangle`` needed). The drivability checker's own
    ``solution_checker.boundary_collision`` triangulates the area outside the road instead."""
    sc = _checker()
    boundary_module = importlib.import_module("commonroad_dc.boundary.boundary")
    _, boundary = boundary_module.create_road_boundary_obstacle(scenario, method="obb_rectangles")
    for pp_solution in solution.planning_problem_solutions:
        ego = sc._create_pp_solution_collision_object(planning_problem_set, pp_solution, scenario.dt)
        if boundary.collide(ego):
            return True
    return False


def solution_from_states(
    scenario: Any, planning_problem_id: int, states: Sequence[Mapping[str, float]], vehicle_type_id: int = 2
) -> Any:
    """A KS ``Solution`` from ``states``: mappings with ``time_step``, ``x``, ``y`` (vehicle
    centre [m]), ``orientation`` [rad], ``velocity`` [m/s], ``steering_angle`` [rad].

    Raises:
        PlannerInputError: ``field="states"`` when there are fewer than two states or a field is missing.
    """
    from commonroad.common.solution import (
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory

    if len(states) < 2:
        raise PlannerInputError("states", f"a solution needs at least two states, got {len(states)}")
    needed = ("time_step", "x", "y", "orientation", "velocity", "steering_angle")
    ks_states = []
    for i, st in enumerate(states):
        missing = [k for k in needed if k not in st]
        if missing:
            raise PlannerInputError(f"states[{i}]", f"lacks {', '.join(missing)}")
        ks_states.append(
            KSState(
                time_step=int(st["time_step"]),
                position=np.array([float(st["x"]), float(st["y"])]),
                orientation=float(st["orientation"]),
                velocity=float(st["velocity"]),
                steering_angle=float(st["steering_angle"]),
            )
        )
    trajectory = Trajectory(initial_time_step=ks_states[0].time_step, state_list=ks_states)
    pp_solution = PlanningProblemSolution(
        planning_problem_id=planning_problem_id,
        vehicle_model=VehicleModel.KS,
        vehicle_type=VehicleType(vehicle_type_id),
        cost_function=CostFunction.SM1,
        trajectory=trajectory,
    )
    return Solution(scenario.scenario_id, [pp_solution])


def write_solution(solution: Any, directory: str, filename: str) -> None:
    """Write ``solution`` as CommonRoad solution XML ``directory/filename`` (overwriting)."""
    from commonroad.common.solution import CommonRoadSolutionWriter

    CommonRoadSolutionWriter(solution).write_to_file(output_path=directory, filename=filename, overwrite=True)


def check_solution(scenario: Any, planning_problem_set: Any, solution: Any) -> CheckReport:
    """Each check of the drivability checker's ``solution_checker`` on ``solution``.

    Raises:
        CheckerUnavailableError: the checker does not import (module docstring).
    """
    sc = _checker()
    messages: list[str] = []

    def passes(check: Any) -> bool:
        try:
            return bool(check())
        except Exception as error:  # the checker reports a failed check by raising
            messages.append(f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}")
            return False

    official = triangle_available()
    road = sc.boundary_collision if official else boundary_collision
    return CheckReport(
        collision_free=passes(lambda: not sc.obstacle_collision(scenario, planning_problem_set, solution)),
        road_compliant=passes(lambda: not road(scenario, planning_problem_set, solution)),
        feasible=passes(
            lambda: all(
                r[0] for r in sc.solution_feasible(solution, scenario.dt, planning_problem_set).values()
            )
        ),
        goal_reached=passes(lambda: sc.goal_reached(scenario, planning_problem_set, solution)),
        starts_at_initial_state=passes(lambda: sc.starts_at_correct_state(solution, planning_problem_set)),
        messages=tuple(messages),
        road_boundary="triangulation" if official else "obb_rectangles",
    )


def check_run(scenario_path: str, run: Mapping[str, Any]) -> CheckReport:
    """Read the scenario at ``scenario_path`` and judge the run record ``run`` (``states``,
    optional ``vehicle_type_id``) against its first planning problem."""
    from commonroad.common.file_reader import CommonRoadFileReader

    scenario, problems = CommonRoadFileReader(scenario_path).open()
    problem_id = next(iter(problems.planning_problem_dict))
    solution = solution_from_states(scenario, problem_id, run["states"], int(run.get("vehicle_type_id", 2)))
    return check_solution(scenario, problems, solution)


def check_reference(scenario_path: str, solution_path: str) -> CheckReport:
    """Judge a shipped solution XML (e.g. a benchmark's reference solution) with the same checks."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import CommonRoadSolutionReader

    scenario, problems = CommonRoadFileReader(scenario_path).open()
    return check_solution(scenario, problems, CommonRoadSolutionReader.open(solution_path))


def main(argv: list[str] | None = None) -> int:
    """Print the check report of a run's JSON file (or ``--reference`` solution XML) as JSON."""
    parser = argparse.ArgumentParser(description="Judge a CommonRoad run with the drivability checker.")
    parser.add_argument("scenario", help="path of the .cr.xml scenario")
    parser.add_argument("run", help="run JSON (states), or a solution XML with --reference")
    parser.add_argument("--reference", action="store_true", help="RUN is a CommonRoad solution XML")
    args = parser.parse_args(argv)
    try:
        if args.reference:
            report = check_reference(args.scenario, args.run)
        else:
            with open(args.run, encoding="utf-8") as handle:
                report = check_run(args.scenario, json.load(handle))
    except CheckerUnavailableError as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    out = asdict(report)
    out["messages"] = list(report.messages)
    out["success"] = report.success
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
