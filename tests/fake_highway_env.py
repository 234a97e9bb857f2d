"""A tiny deterministic stand-in for ``sim/Highway-v0`` (test double for rlselect's collection).

It follows the observation contract of docs/architecture.md with small paddings, needs no
SUMO, and can crash on purpose: ``kill_episode_seed`` + ``kill_flag`` make the process
SIGKILL itself mid-episode once (the flag file records that it happened), ``hang_episode_seed``
+ ``hang_flag`` make it hang once, ``raise_episode_seed`` raises an exception mid-episode every
time, ``fail_init`` makes the constructor raise, ``step_sleep_s`` slows steps down (and
``slow_episode_seed`` + ``slow_episode_sleep_s`` the steps of one episode),
``gap_speed_feature`` adds the sixth gap feature. ``snapshot``/``restore`` save and restore the
decision state (for branched collection), counted in ``restores``.
"""

from __future__ import annotations

import copy
import os
import signal
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

MAX_VEHICLES = 6
MAX_GAPS = 4


class FakeHighwayEnv:
    """Episodes of 3..8 decisions; option durations 1..3 intervals; a few vehicles and gaps."""

    def __init__(self, mode: str, overrides: Mapping[str, Any]) -> None:
        if overrides.get("fail_init"):
            raise RuntimeError("fake simulator cannot start")
        self.mode = mode
        self.overrides = dict(overrides)
        self.config = {"fake": True, "mode": mode, "gamma": 0.99, **self.overrides}
        self._rng = np.random.default_rng(0)
        self._seed = 0
        self._t = 0
        self._length = 0
        self._n_vehicles = 0
        self._done = True
        self.restores = 0

    def _obs(self) -> dict[str, np.ndarray]:
        rng = self._rng
        n_veh = min(self._n_vehicles, MAX_VEHICLES)
        vehicles = np.zeros((MAX_VEHICLES, 3), np.float32)
        vehicles[:n_veh] = rng.uniform(-1, 1, (n_veh, 3))
        vmask = np.zeros(MAX_VEHICLES, np.int8)
        vmask[:n_veh] = 1
        n_gaps = int(rng.integers(1, MAX_GAPS + 1))
        width = 6 if self.overrides.get("gap_speed_feature") else 5  # sim's optional planned speed
        gaps = np.zeros((MAX_GAPS, width), np.float32)
        gaps[:n_gaps] = rng.uniform(-1, 1, (n_gaps, width))
        if self.mode == "highlevel":
            amask = np.array([1, rng.integers(0, 2), rng.integers(0, 2)], np.int8)
        else:
            amask = np.zeros(MAX_GAPS, np.int8)
            amask[:n_gaps] = 1
        ego = np.array([rng.uniform(0.5, 1.0), 1.0, 0.0], np.float32)
        return {"ego": ego, "vehicles": vehicles, "vehicles_mask": vmask, "gaps": gaps, "action_mask": amask}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self._seed = int(seed or 0)
        self._rng = np.random.default_rng(self._seed)
        self._n_vehicles = int((options or {}).get("n_vehicles", 3))
        self._length = int(self._rng.integers(3, 9))
        self._t = 0
        self._done = False
        self._last = self._obs()
        return self._last, {}

    @property
    def can_snapshot(self) -> bool:
        return not self._done

    def snapshot(self) -> dict[str, Any]:
        return copy.deepcopy({"rng": self._rng, "t": self._t, "last": self._last, "done": self._done})

    def restore(self, snapshot: dict[str, Any]) -> dict[str, np.ndarray]:
        saved = copy.deepcopy(snapshot)
        self._rng, self._t, self._last, self._done = saved["rng"], saved["t"], saved["last"], saved["done"]
        self.restores += 1
        return self._last

    def step(self, action: int) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if not self._last["action_mask"][action]:
            raise ValueError(f"masked action {action}")
        self._t += 1
        sleep = float(self.overrides.get("step_sleep_s", 0.0))
        if self._seed == self.overrides.get("slow_episode_seed"):
            sleep += float(self.overrides.get("slow_episode_sleep_s", 0.0))
        if sleep:
            time.sleep(sleep)
        if self._seed == self.overrides.get("raise_episode_seed") and self._t == 2:
            raise RuntimeError("fake simulator failure")
        flag = self.overrides.get("kill_flag")
        kill_now = self._seed == self.overrides.get("kill_episode_seed") and self._t == 2
        if kill_now and flag and not Path(flag).exists():
            Path(flag).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        hang_flag = self.overrides.get("hang_flag")
        hang_now = self._seed == self.overrides.get("hang_episode_seed") and self._t == 2
        if hang_now and hang_flag and not Path(hang_flag).exists():
            Path(hang_flag).write_text(str(os.getpid()))
            time.sleep(3600)  # a hung simulator
        obs = self._obs()
        self._last = obs
        terminated = self._t >= self._length and self._seed % 2 == 0
        truncated = self._t >= self._length and not terminated
        info = {"duration": int(self._rng.integers(1, 4))}
        self._done = terminated or truncated
        return obs, float(self._rng.uniform(0, 1)), terminated, truncated, info

    def close(self) -> None:
        pass


def make_env(mode: str, overrides: Mapping[str, Any]) -> FakeHighwayEnv:
    """Env factory for ``CollectConfig.env_factory = "fake_highway_env:make_env"``."""
    return FakeHighwayEnv(mode, overrides)
