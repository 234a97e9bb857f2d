"""The environment's observation: its gymnasium space and its encoding from the ego, the
perceived objects and the proposals (contract: ``docs/architecture.md``, "sim")."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from gapplanner import EgoState, GapPlan, ObjectState
from gapplanner.road import Road
from sim.config import HighwayConfig
from sim.sensor import lateral_offset

Obs = dict[str, NDArray[Any]]
"""An observation: ``ego`` (3,), ``vehicles`` (V, 3), ``vehicles_mask`` (V,), ``gaps`` (G, F),
``action_mask`` (A,)."""


def gap_feature_count(config: HighwayConfig) -> int:
    """Features per gap row of the observation (5: the paper's; 6 with the speed feature)."""
    return 6 if config.gap_speed_feature else 5


def observation_space(config: HighwayConfig, n_actions: int) -> spaces.Dict:
    """The observation's space for ``config`` with an action mask of ``n_actions`` entries."""
    f32 = np.float32
    return spaces.Dict(
        {
            "ego": spaces.Box(-np.inf, np.inf, (3,), f32),
            "vehicles": spaces.Box(-np.inf, np.inf, (config.max_vehicles, 3), f32),
            "vehicles_mask": spaces.Box(0, 1, (config.max_vehicles,), np.int8),
            "gaps": spaces.Box(-np.inf, np.inf, (config.max_gaps, gap_feature_count(config)), f32),
            "action_mask": spaces.Box(0, 1, (n_actions,), np.int8),
        }
    )


def encode_observation(
    config: HighwayConfig,
    road: Road,
    ego: EgoState,
    objects: Sequence[ObjectState],
    proposals: Sequence[GapPlan],
    mask: NDArray[np.int8],
) -> Obs:
    """The observation of ``ego`` among the perceived ``objects`` with the offered ``proposals``.

    Vehicles: the ``max_vehicles`` nearest in ``s``, each ((s_j - s_ego) / sensor range,
    (v_j - v_ego) / desired speed, lane_j - lane_ego); gaps: the first ``max_gaps`` proposals'
    five features (and, with ``gap_speed_feature``, the mean planned speed minus the ego's over
    the desired speed); ``action_mask``: a copy of ``mask``.
    """
    c = config
    lane = road.lane_of(ego.d)
    ego_feat = np.array(
        [ego.speed / c.desired_speed, float(0 <= lane < c.n_lanes - 1), float(lane > 0)],
        dtype=np.float32,
    )
    veh = np.zeros((c.max_vehicles, 3), dtype=np.float32)
    vmask = np.zeros(c.max_vehicles, dtype=np.int8)
    objs = sorted(objects, key=lambda o: abs(o.s - ego.s))[: c.max_vehicles]
    sr = c.sensor.range
    for i, o in enumerate(objs):
        o_lane = o.lane if o.lane is not None else road.lane_of(lateral_offset(o, road))
        veh[i] = ((o.s - ego.s) / sr, (o.speed - ego.speed) / c.desired_speed, float(o_lane - lane))
        vmask[i] = 1
    gaps = np.zeros((c.max_gaps, gap_feature_count(c)), dtype=np.float32)
    for i, g in enumerate(proposals[: c.max_gaps]):
        gaps[i, :5] = g.gap.features.as_array()
        if c.gap_speed_feature and g.trajectory is not None:
            gaps[i, 5] = (float(np.mean(g.trajectory.speed)) - ego.speed) / c.desired_speed
    return {
        "ego": ego_feat,
        "vehicles": veh,
        "vehicles_mask": vmask,
        "gaps": gaps,
        "action_mask": mask.copy(),
    }
