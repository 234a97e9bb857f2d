"""Seeded episodes replayed against a recorded reference trace (tests/data/env_reference/).

The trace was recorded with the environment before its per-step work was reduced (context
subscription read, cached sizes, fewer per-step objects); replaying the same seeds and the same
policy must give the same observations, rewards, infos, ego traces and ground truth. Floats that
pass through SUMO are compared to 1e-9 (absolute and relative), everything else exactly.

Re-record (only when a behaviour change is intended, and say why in the commit):
``.venv/bin/python tests/test_sim_reference.py`` (see ``tests/data/env_reference/README.md``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import libsumo
import numpy as np
import pytest
from numpy.typing import NDArray

from sim.config import HighwayConfig
from sim.env import HighwayEnv
from sim.scenarios import random

REFERENCE_DIR = Path(__file__).parent / "data" / "env_reference"
"""Where the recorded traces live."""
TOLERANCE = 1e-9
"""Absolute and relative tolerance of float64 values that pass through SUMO."""


@dataclass(frozen=True, slots=True)
class ReferenceEpisode:
    """One recorded episode: scenario, mode and the random policy's seed."""

    name: str
    """File stem under ``REFERENCE_DIR``."""
    mode: str
    """Environment mode ("options" or "sumo")."""
    n_vehicles: int
    """Surrounding vehicles."""
    scenario_seed: int
    """Seed of :func:`sim.scenarios.random`."""
    policy_seed: int
    """Seed of the uniform choice among the unmasked actions."""
    episode_duration: float
    """Time limit [s]."""


EPISODES = (
    ReferenceEpisode("options_n40_s7", "options", 40, 7, 1, 40.0),
    ReferenceEpisode("options_n80_s3", "options", 80, 3, 2, 40.0),
    ReferenceEpisode("sumo_n60_s5", "sumo", 60, 5, 3, 20.0),
)
"""The recorded episodes (two planner-driven ones at 40 and 80 vehicles, one SUMO-driven)."""

_OBS_KEYS = ("ego", "vehicles", "vehicles_mask", "gaps", "action_mask")
_INFO_FLOATS = ("speed", "time")
_INFO_INTS = ("duration", "ego_lane")


def _record_step(
    rows: dict[str, list[Any]], env: HighwayEnv, obs: dict[str, Any], info: dict[str, Any]
) -> None:
    for key in _OBS_KEYS:
        rows[f"obs_{key}"].append(np.asarray(obs[key]))
    for key in _INFO_FLOATS:
        rows[f"info_{key}"].append(float(info[key]))
    for key in _INFO_INTS:
        rows[f"info_{key}"].append(int(info[key]))
    rows["info_option_end"].append(str(info["option_end"]))
    rows["info_chosen_gap"].append(repr(info.get("chosen_gap")))
    rows["info_collision"].append(bool(info["collision"]))
    rows["proposals"].append(repr([p.gap.id for p in info["proposals"]]))
    trace = info.get("trace", {"t": [], "s": [], "d": [], "speed": []})
    rows["trace_len"].append(len(trace["t"]))
    for key in ("t", "s", "d", "speed"):
        rows[f"trace_{key}"].extend(float(v) for v in trace[key])
    ego = env.world.ego
    rows["ego_state"].append(
        [ego.s, ego.d, ego.speed, ego.accel, ego.lat_speed, ego.lat_accel, ego.length, ego.width]
    )
    truth = env.world.objects
    rows["truth_len"].append(len(truth))
    rows["truth_ids"].extend(o.id for o in truth)
    rows["truth_values"].extend(
        [o.s, float("nan") if o.d is None else o.d, o.speed, o.length, o.width, o.lat_speed] for o in truth
    )


def run_episode(spec: ReferenceEpisode) -> dict[str, NDArray[Any]]:
    """Run ``spec`` and return its trace as arrays (K decision points incl. the reset)."""
    env = HighwayEnv(HighwayConfig(mode=spec.mode, episode_duration=spec.episode_duration))  # type: ignore[arg-type]
    rows: dict[str, list[Any]] = {
        key: []
        for key in (
            *(f"obs_{k}" for k in _OBS_KEYS),
            *(f"info_{k}" for k in (*_INFO_FLOATS, *_INFO_INTS)),
            "info_option_end",
            "info_chosen_gap",
            "info_collision",
            "proposals",
            "trace_len",
            "trace_t",
            "trace_s",
            "trace_d",
            "trace_speed",
            "ego_state",
            "truth_len",
            "truth_ids",
            "truth_values",
            "action",
            "reward",
            "terminated",
            "truncated",
        )
    }
    try:
        rng = np.random.default_rng(spec.policy_seed)
        obs, info = env.reset(options={"scenario": random(spec.n_vehicles, spec.scenario_seed)})
        _record_step(rows, env, obs, info)
        done = False
        while not done:
            action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
            obs, reward, terminated, truncated, info = env.step(action)
            rows["action"].append(action)
            rows["reward"].append(float(reward))
            rows["terminated"].append(bool(terminated))
            rows["truncated"].append(bool(truncated))
            _record_step(rows, env, obs, info)
            done = terminated or truncated
        metrics = json.dumps(info["metrics"], sort_keys=True)
    finally:
        env.close()
        env.world.cleanup()
    out: dict[str, NDArray[Any]] = {}
    for key, values in rows.items():
        if key == "truth_values":
            out[key] = np.asarray(values, dtype=np.float64).reshape(-1, 6)
        elif key in ("info_option_end", "info_chosen_gap", "proposals", "truth_ids"):
            out[key] = np.asarray(values, dtype=np.str_)
        else:
            out[key] = np.asarray(values)
    out["metrics"] = np.asarray(metrics, dtype=np.str_)
    return out


METRICS_ADDED_SINCE_REFERENCE = frozenset({"gap_switches"})
"""Episode metrics the recorded reference predates (new keys, no change to the others)."""


def _load(spec: ReferenceEpisode) -> dict[str, NDArray[Any]]:
    with np.load(REFERENCE_DIR / f"{spec.name}.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.fixture
def no_open_simulation() -> Iterator[None]:
    if libsumo.simulation.isLoaded():  # a test elsewhere left its simulation open
        libsumo.close()
    yield


@pytest.mark.sumo
@pytest.mark.parametrize("spec", EPISODES, ids=[e.name for e in EPISODES])
def test_seeded_episode_replays_the_reference_trace(no_open_simulation: None, spec: ReferenceEpisode) -> None:
    expected = _load(spec)
    got = run_episode(spec)
    assert sorted(got) == sorted(expected)
    assert got["obs_ego"].shape[0] == expected["obs_ego"].shape[0], "number of decision points"
    for key, want in expected.items():
        have = got[key]
        assert have.shape == want.shape, key
        if key == "metrics":
            have_m, want_m = json.loads(str(have)), json.loads(str(want))
            assert have_m.keys() == want_m.keys() | METRICS_ADDED_SINCE_REFERENCE
            for name, value in want_m.items():
                if isinstance(value, float):
                    assert have_m[name] == pytest.approx(value, rel=TOLERANCE, abs=TOLERANCE), name
                else:
                    assert have_m[name] == value, name
        elif want.dtype.kind == "f" and want.dtype.itemsize == 8:
            np.testing.assert_allclose(have, want, rtol=TOLERANCE, atol=TOLERANCE, err_msg=key)
        else:
            np.testing.assert_array_equal(have, want, err_msg=key)


def test_reference_episodes_are_recorded_and_nontrivial() -> None:
    for spec in EPISODES:
        data = _load(spec)
        assert data["action"].shape[0] >= 5, spec.name  # several decisions
        assert data["truth_len"].max() >= 10, spec.name  # real traffic around the ego
        assert data["trace_len"].sum() == round(float(data["info_time"][-1]) / 0.2), spec.name


def record() -> None:
    """Write the reference traces of :data:`EPISODES` (run with the code to be kept)."""
    REFERENCE_DIR.mkdir(parents=True, exist_ok=True)
    for spec in EPISODES:
        data = run_episode(spec)
        np.savez_compressed(REFERENCE_DIR / f"{spec.name}.npz", **data)  # type: ignore[arg-type]
        print(spec.name, "decisions", data["action"].shape[0], "steps", int(data["trace_len"].sum()))


if __name__ == "__main__":
    if sys.argv[1:]:
        sys.exit("usage: python tests/test_sim_reference.py   (records the reference traces)")
    record()
