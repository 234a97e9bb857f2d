"""Snapshots of a :class:`sim.env.HighwayEnv` decision state, to try several actions from one state.

:meth:`sim.env.HighwayEnv.snapshot` copies the fields below into an :class:`EnvSnapshot`;
:meth:`sim.env.HighwayEnv.restore` writes copies of them back (branched collection,
``docs/environment.md``, "Snapshots").
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from sim.world import WorldState

SNAPSHOT_FIELDS: tuple[str, ...] = (
    "_objects",
    "_result",
    "_check_result",
    "_proposals",
    "_targets",
    "_mask",
    "_previous_gap",
    "_previous_action",
    "_lane_change",
    "_episode_limit",
    "_goal_s",
    "_done",
    "scenario",
    "_np_random",
)
"""The environment's own per-episode fields that a snapshot copies."""

SENSOR_FIELDS: tuple[str, ...] = ("_rng", "_tracker")
"""The sensor's fields that a snapshot copies: its noise stream and tracks."""


@dataclass(frozen=True, slots=True)
class EnvSnapshot:
    """A decision state of a :class:`sim.env.HighwayEnv`, to try several actions from it
    (:meth:`sim.env.HighwayEnv.snapshot`, :meth:`sim.env.HighwayEnv.restore`)."""

    world: WorldState
    """SUMO's state and the world's ground truth."""
    env_fields: Mapping[str, Any]
    """Copies of the environment's decision state (proposals, mask, previous choice)."""
    sensor_fields: Mapping[str, Any]
    """Copies of the sensor's noise stream and tracks."""
    metrics_fields: Mapping[str, Any]
    """Copies of the episode metrics so far."""

    @property
    def time(self) -> float:
        """Simulation time of the decision [s]."""
        return self.world.time


def copied_fields(obj: object, names: tuple[str, ...]) -> Mapping[str, Any]:
    """Deep copies of ``obj``'s attributes ``names`` (read-only mapping)."""
    return MappingProxyType({name: copy.deepcopy(getattr(obj, name)) for name in names})


def restore_fields(target: object, fields: Mapping[str, Any]) -> None:
    """Set ``target``'s attributes to deep copies of ``fields`` (the snapshot stays reusable)."""
    for name, value in fields.items():
        setattr(target, name, copy.deepcopy(value))
