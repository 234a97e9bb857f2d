"""Typed errors of the simulation package."""

from __future__ import annotations


class HighwayConfigError(ValueError):
    """A configuration value of the environment is invalid.

    ``field`` names the offending attribute, e.g. ``"step_length"`` or ``"sensor.dropout_prob"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class ScenarioError(ValueError):
    """A scenario cannot be built (e.g. more vehicles than fit into the placement window)."""

    def __init__(self, scenario: str, seed: int, message: str) -> None:
        super().__init__(f"scenario {scenario!r} (seed {seed}): {message}")
        self.scenario = scenario
        self.seed = seed
        self.message = message


class SumoError(RuntimeError):
    """SUMO failed to start, load or step; names the scenario and seed that were running."""

    def __init__(self, scenario: str, seed: int, message: str) -> None:
        super().__init__(f"SUMO failed in scenario {scenario!r} (seed {seed}): {message}")
        self.scenario = scenario
        self.seed = seed
        self.message = message


class EgoLostError(SumoError):
    """The planner-driven ego is no longer on the road in SUMO (off-road or removed).

    Names the scenario, seed and simulation ``time`` [s]; ``s``, ``d`` [m] are the ego centre
    last commanded in the road frame.
    """

    def __init__(self, scenario: str, seed: int, time: float, s: float, d: float, message: str) -> None:
        where = f"t={time:.1f} s, last commanded centre s={s:.2f} m, d={d:.2f} m"
        super().__init__(scenario, seed, f"{where}: {message}")
        self.time = time
        self.s = s
        self.d = d


class PlanningError(RuntimeError):
    """The planner rejected the environment's input for a reason other than overlapping
    (noise-sized) bodies; names the scenario, seed and the planner's field and message."""

    def __init__(self, scenario: str, seed: int, time: float, field: str, message: str) -> None:
        super().__init__(
            f"planner failed in scenario {scenario!r} (seed {seed}) at t={time:.1f} s: {field}: {message}"
        )
        self.scenario = scenario
        self.seed = seed
        self.time = time
        self.field = field
        self.message = message


class InvalidActionError(ValueError):
    """The action passed to ``step`` is not allowed by the current action mask."""

    def __init__(self, action: int, n_valid: int) -> None:
        super().__init__(
            f"action {action} is masked out (the mask allows {n_valid} action(s)); "
            "pick an index whose action_mask entry is 1"
        )
        self.action = action
        self.n_valid = n_valid


class SnapshotError(RuntimeError):
    """A simulation snapshot cannot be taken or restored (``HighwayEnv.snapshot`` /
    ``restore``): the episode is finished, or the snapshot is stale."""
