"""CommonRoad's reactive planner (Werling sampling in a curvilinear frame) driving one scenario.

The peer side of ``benchmarks/bench_commonroad.py``. It runs inside the peer's own virtual
environment (``make peer-venv`` creates ``.venv-peer`` with ``commonroad-reactive-planner``
2025.1, which pins ``commonroad-io<2025`` and ``osqp~=0.6.5``) and prints ONE JSON object:
the driven states at the scenario's time step (vehicle centre, as CommonRoad solutions give
them) and the wall time of every planning cycle. It judges nothing: the benchmark checks the
states with the same checker code as our planner's.

The loop is the package's own example (``run_planner.py``): the route planner's shortest
reference path (continued straight past its ends, smoothed by the package's default
coordinate system), default sampling and cost function, one worker, a replan every
``--replan-period`` s, the ego following the last optimal trajectory in between, until the
goal is reached, the planner finds no trajectory or fails (``status``), or ``--max-seconds``
have been driven::

    .venv-peer/bin/python benchmarks/peer_reactive.py \\
        --scenario ../shared/commonroad/highD/DEU_LocationAUpper26-1_263008_T-3083.cr.xml
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; a user mistake exits 2 with argparse's one line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, help="path of a .cr.xml scenario")
    parser.add_argument("--horizon", type=float, default=3.0, help="planning horizon [s] (default 3.0)")
    parser.add_argument(
        "--replan-period", type=float, default=0.2, help="time between two plans [s] (default 0.2)"
    )
    parser.add_argument("--max-seconds", type=float, default=30.0, help="longest run [s] (default 30)")
    args = parser.parse_args(argv)
    for name in ("horizon", "replan_period", "max_seconds"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    return args


def _extended(reference: Any, ahead: float = 200.0, behind: float = 50.0) -> Any:
    """The route's reference polyline (n, 2) continued straight past both ends [m], so that
    samples near the end of a short route stay in the curvilinear projection domain."""
    import numpy as np

    path = np.asarray(reference, dtype=np.float64)
    head = path[-1] - path[-2]
    tail = path[1] - path[0]
    head, tail = head / np.linalg.norm(head), tail / np.linalg.norm(tail)
    after = path[-1] + np.outer(np.arange(1.0, ahead + 1.0, 1.0), head)
    before = path[0] - np.outer(np.arange(behind, 0.0, -1.0), tail)
    return np.concatenate([before, path, after])


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Drive the scenario with the reactive planner; the record described in the module docstring."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad_rp.reactive_planner import ReactivePlanner  # type: ignore[import-not-found, unused-ignore]
    from commonroad_rp.state import ReactivePlannerState  # type: ignore[import-not-found, unused-ignore]
    from commonroad_rp.utility.config import (  # type: ignore[import-not-found, unused-ignore]
        ReactivePlannerConfiguration,
    )
    from commonroad_rp.utility.utils_coordinate_system import (  # type: ignore[import-not-found, unused-ignore]
        create_coordinate_system,
        create_initial_ref_path,
    )

    scenario, problems = CommonRoadFileReader(args.scenario).open()
    problem = next(iter(problems.planning_problem_dict.values()))
    dt = float(scenario.dt)
    replan_steps = max(1, round(args.replan_period / dt))
    config = ReactivePlannerConfiguration()
    config.planning.dt = dt
    config.planning.time_steps_computation = round(args.horizon / dt)
    config.planning.planning_horizon = config.planning.dt * config.planning.time_steps_computation
    config.planning.replanning_frequency = replan_steps
    config.debug.multiproc = False  # one worker, as our planner
    config.debug.logging_level = "WARNING"
    config.debug.show_plots = False
    config.debug.save_plots = False
    config.update(scenario=scenario, planning_problem=problem)
    config.planning_problem_set = problems
    logging.getLogger("RP_LOGGER").setLevel(logging.WARNING)

    reference = _extended(create_initial_ref_path(scenario.lanelet_network, problem))
    planner = ReactivePlanner(config)
    planner.set_reference_path(coordinate_system=create_coordinate_system(reference))
    planner.record_state_and_input(planner.x_0)
    rear = float(config.vehicle.wb_rear_axle)
    max_steps = round(args.max_seconds / dt)
    cycle_s: list[float] = []
    status = "max_seconds"
    optimal: Any = None
    while True:
        if planner.goal_reached():
            status = "goal"
            break
        count = len(planner.record_state_list) - 1
        if count >= max_steps:
            break
        offset = count % replan_steps
        if offset == 0:
            planner.set_desired_velocity(current_speed=planner.x_0.velocity)
            start = time.perf_counter()
            try:
                optimal = planner.plan()
            except Exception as error:  # e.g. a sample outside the curvilinear projection domain
                cycle_s.append(time.perf_counter() - start)
                status = f"planner_error: {type(error).__name__}"
                break
            cycle_s.append(time.perf_counter() - start)
            if not optimal:
                status = "no_trajectory"
                break
        if offset + 1 >= len(optimal[0].state_list):
            status = "plan_exhausted"
            break
        planner.record_state_and_input(optimal[0].state_list[1 + offset])
        planner.reset(
            initial_state_cart=planner.record_state_list[-1],
            initial_state_curv=(optimal[1][1 + offset], optimal[2][1 + offset]),
            collision_checker=planner.collision_checker,
            coordinate_system=planner.coordinate_system,
        )
    states = []
    for state in planner.record_state_list:
        centre = ReactivePlannerState.shift_state_to_center(state, rear)
        states.append(
            {
                "time_step": int(centre.time_step),
                "x": float(centre.position[0]),
                "y": float(centre.position[1]),
                "orientation": float(centre.orientation),
                "velocity": float(centre.velocity),
                "steering_angle": float(centre.steering_angle),
                "acceleration": float(centre.acceleration or 0.0),
            }
        )
    return {
        "planner": "commonroad-reactive-planner",
        "scenario": str(args.scenario),
        "dt": dt,
        "horizon": config.planning.planning_horizon,
        "replan_period": replan_steps * dt,
        "status": status,
        "cycle_s": cycle_s,
        "states": states,
    }


def main(argv: list[str] | None = None) -> int:
    """Print the run's JSON object on stdout."""
    args = parse_args(argv)
    record = run(args)
    json.dump(record, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
