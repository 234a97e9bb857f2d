"""The five agents of the paper's evaluation behind one protocol.

Every agent sees the environment's observation dictionary (``docs/architecture.md``) and its
``info`` and returns one action index. Which environment mode an agent needs is part of its
:class:`AgentKind`:

=============  ==============  ==============================================================
agent          env mode        decision rule
=============  ==============  ==============================================================
``random``     ``options``     a uniformly random proposed gap (seeded)
``greedy``     ``options``     the proposed gap whose best trajectory is fastest (see below)
``sumo``       ``sumo``        none: SUMO's IDM / LC2013 drive the ego (sim's SUMO-ego mode)
``highlevel``  ``high_level``  argmax-q of the high-level DeepSet DQN over keep / left / right
``options``    ``options``     AQL-MAP: argmax-q of the DeepSets Q-network over proposed gaps
``stay``       ``options``     reference, not a paper agent: the ego's own gap (keeps its lane)
=============  ==============  ==============================================================

Every agent returns only actions whose ``action_mask`` entry is 1. When the mask is all
zero (nothing reachable; the environment then drives its flagged fallback) the agents
return 0, the only index the environment accepts in that state.

Greedy score: the mean speed of the gap's best planned trajectory over the planning horizon
(``mean(trajectory.speed)`` [m/s], i.e. distance travelled over the horizon divided by its
length). Scores within ``tie_tolerance`` [m/s] of the best count as ties, broken in favour
of the gap chosen at the previous decision (gap association 0), then the ego's own lane,
then the lowest index. This mirrors the paper's greedy agent, which, with equal speeds,
stays in its gap because a change costs the reward's action-change penalty.

Stay rule (:class:`StayAgent`): the proposal of the ego's own gap, the gap of the ego's lane
whose rear and front bounds enclose the ego's centre; when that gap is not offered (not
reachable), the offered gap of the ego's lane whose centre is nearest, then the gap chosen at
the previous decision, then index 0 (what the environment substitutes for an invalid action).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from gapplanner.records import GAP_FEATURE_NAMES, GapPlan
from rlselect.agent_kinds import (
    AGENT_KINDS,
    AGENT_LABELS,
    ALL_AGENT_KINDS,
    GREEDY_TIE_TOLERANCE_MPS,
    REFERENCE_KINDS,
    AgentKind,
)

__all__ = [
    "AGENT_KINDS",
    "AGENT_LABELS",
    "ALL_AGENT_KINDS",
    "GREEDY_TIE_TOLERANCE_MPS",
    "REFERENCE_KINDS",
    "Agent",
    "AgentKind",
    "GreedyAgent",
    "QAgent",
    "RandomAgent",
    "StayAgent",
    "SumoAgent",
    "load_learned_agent",
    "make_agent",
    "masked_argmax",
    "trajectory_speed_score",
    "valid_actions",
]

Obs = Mapping[str, NDArray[Any]]
"""One (unbatched) observation dictionary."""

_ASSOC = GAP_FEATURE_NAMES.index("association")
_REL_LANE = GAP_FEATURE_NAMES.index("rel_lane")


@runtime_checkable
class Agent(Protocol):
    """An evaluation agent: observation (and info) in, action index out."""

    def reset(self) -> None:
        """Forget any per-episode state; called before every episode."""
        ...

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """The action for ``obs``: an index with ``obs["action_mask"][index] == 1``."""
        ...


def valid_actions(obs: Obs) -> NDArray[np.int64]:
    """Indices with ``action_mask == 1``, shape (k,), ascending."""
    mask = np.asarray(obs["action_mask"]).reshape(-1)
    return np.flatnonzero(mask > 0).astype(np.int64)


def masked_argmax(q: NDArray[Any], mask: NDArray[Any]) -> int:
    """Index of the largest ``q`` among entries with ``mask == 1``; 0 if none is valid.

    ``q`` and ``mask`` have shape (A,). Non-finite q of valid entries count as -inf; ties
    go to the lowest index.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    m = np.asarray(mask).reshape(-1) > 0
    if q.shape != m.shape:
        raise ValueError(f"q has shape {q.shape}, mask {m.shape}")
    if not m.any():
        return 0
    scores = np.where(m & np.isfinite(q), q, -np.inf)
    if not np.isfinite(scores).any():
        return int(np.flatnonzero(m)[0])
    return int(np.argmax(scores))


def _proposals(info: Mapping[str, Any]) -> Sequence[GapPlan | None]:
    props = info.get("proposals")
    if props is None:
        raise KeyError("info['proposals'] is missing: the greedy agent needs the planned gaps")
    return list(props)


class RandomAgent:
    """Uniformly random among the proposed actions; seeded, reproducible per ``reset``."""

    def __init__(self, seed: int = 0) -> None:
        self._seed = int(seed)
        self._episode = 0
        self._rng = np.random.default_rng(self._seed)

    def reset(self) -> None:
        """Re-seed from (seed, episode count) so each episode's draws are reproducible."""
        self._rng = np.random.default_rng([self._seed, self._episode])
        self._episode += 1

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """A uniformly drawn valid index (0 when none is valid)."""
        valid = valid_actions(obs)
        if valid.size == 0:
            return 0
        return int(self._rng.choice(valid))


def trajectory_speed_score(plan: GapPlan) -> float:
    """Mean speed of ``plan``'s best trajectory over the horizon [m/s]; -inf if it has none."""
    if not plan.reachable or plan.trajectory is None:
        return -np.inf
    return float(np.mean(plan.trajectory.speed))


class GreedyAgent:
    """The proposed gap whose best trajectory has the highest mean speed (module docstring)."""

    def __init__(self, tie_tolerance: float = GREEDY_TIE_TOLERANCE_MPS) -> None:
        """``tie_tolerance``: mean speeds closer than this to the best are ties [m/s]."""
        if tie_tolerance < 0:
            raise ValueError("tie_tolerance must be >= 0")
        self.tie_tolerance = float(tie_tolerance)

    def reset(self) -> None:
        """Stateless."""

    def scores(self, obs: Obs, info: Mapping[str, Any]) -> NDArray[np.float64]:
        """Greedy score per action index, shape (A,) [m/s]; -inf where masked out."""
        mask = np.asarray(obs["action_mask"]).reshape(-1) > 0
        props = _proposals(info)
        out = np.full(mask.shape, -np.inf)
        for i in (int(j) for j in np.flatnonzero(mask)):
            plan = props[i] if i < len(props) else None
            if plan is not None:
                out[i] = trajectory_speed_score(plan)
        return out

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """Fastest valid gap, ties broken by (previous gap, own lane, lowest index)."""
        valid = valid_actions(obs)
        if valid.size == 0:
            return 0
        scores = self.scores(obs, info)
        finite = valid[np.isfinite(scores[valid])]
        if finite.size == 0:
            return int(valid[0])
        best = float(scores[finite].max())
        ties = [int(i) for i in finite if scores[i] >= best - self.tie_tolerance]
        gaps = np.asarray(obs["gaps"])

        def key(i: int) -> tuple[int, int, int]:
            same_gap = 0 if gaps[i, _ASSOC] < 0.5 else 1
            own_lane = 0 if abs(gaps[i, _REL_LANE]) < 0.5 else 1
            return (same_gap, own_lane, i)

        return min(ties, key=key)


class StayAgent:
    """The ego's own gap at every decision: it keeps its lane (module docstring, "Stay rule").

    The reference run of a tactical control scene: its mean speed is what staying gives.
    """

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """Index of the own gap's proposal (the fallbacks of the module docstring); 0 when none is valid."""
        valid = valid_actions(obs)
        if valid.size == 0:
            return 0
        props = _proposals(info)
        own_lane: list[tuple[float, int]] = []
        for i in (int(j) for j in valid):
            plan = props[i] if i < len(props) else None
            if plan is None or plan.trajectory is None or plan.gap.features.rel_lane != 0:
                continue
            ego_s = float(plan.trajectory.s[0])  # every trajectory starts at the ego's state
            if plan.gap.rear_s <= ego_s <= plan.gap.front_s:
                return i
            own_lane.append((abs(plan.gap.center - ego_s), i))
        if own_lane:
            return min(own_lane)[1]
        gaps = np.asarray(obs["gaps"])
        previous = [int(i) for i in valid if gaps[i, _ASSOC] < 0.5]
        return previous[0] if previous else 0


class SumoAgent:
    """The SUMO-controlled ego (IDM car following, LC2013 lane changes, permissive settings).

    The environment in ``sumo`` mode lets SUMO drive and ignores the action; the agent
    returns the first valid index so that the masked-in rule holds for it too.
    """

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """First valid index (ignored by the environment), 0 when none is valid."""
        valid = valid_actions(obs)
        return int(valid[0]) if valid.size else 0


class QAgent:
    """Argmax-q over the valid actions of a trained Q-network (options or high-level).

    ``q_fn`` maps an observation to its q-values, shape (A,); used with helper networks
    loaded by :func:`load_learned_agent`.
    """

    def __init__(self, q_fn: Any, name: str = "q") -> None:
        self._q_fn = q_fn
        self.name = name

    def reset(self) -> None:
        """Stateless."""

    def q_values(self, obs: Obs) -> NDArray[np.float64]:
        """q per action index, shape (A,)."""
        return np.asarray(self._q_fn(obs), dtype=np.float64).reshape(-1)

    def act(self, obs: Obs, info: Mapping[str, Any]) -> int:
        """Argmax-q among the valid actions (Algorithm 2 of the paper)."""
        return masked_argmax(self.q_values(obs), np.asarray(obs["action_mask"]))


def load_learned_agent(checkpoint: str | Path, name: str = "options", mode: str | None = None) -> QAgent:
    """A :class:`QAgent` around ``rlselect.trained_agent.GapAgent.from_checkpoint(checkpoint)``.

    The same loader serves the options network (q of shape (max_gaps,)) and the high-level
    variant (q of shape (3,)); the checkpoint says which it holds. ``mode`` ("options" or
    "highlevel"): the network the checkpoint must hold (``ValueError`` otherwise); None: either.
    A file that is no trainer checkpoint raises ``rlselect.trainer.CheckpointError``.
    """
    from rlselect.trained_agent import GapAgent

    gap_agent = GapAgent.from_checkpoint(Path(checkpoint))
    if mode is not None and gap_agent.network_mode != mode:
        raise ValueError(
            f"{checkpoint}: holds the {gap_agent.network_mode!r} network, agent {name!r} needs {mode!r}"
        )
    return QAgent(gap_agent.q_values, name=name)


def make_agent(kind: str, *, seed: int = 0, checkpoint: str | Path | None = None) -> Agent:
    """Build agent ``kind`` (a key of :data:`ALL_AGENT_KINDS`: the paper's agents and ``stay``).

    ``seed`` seeds the random agent; ``checkpoint`` is required for the learned agents and
    must hold the agent's network (the options agent refuses a high-level checkpoint and
    vice versa).
    """
    if kind not in ALL_AGENT_KINDS:
        raise ValueError(f"unknown agent {kind!r}; choose from {sorted(ALL_AGENT_KINDS)}")
    if kind == "random":
        return RandomAgent(seed)
    if kind == "greedy":
        return GreedyAgent()
    if kind == "sumo":
        return SumoAgent()
    if kind == "stay":
        return StayAgent()
    if checkpoint is None:
        raise ValueError(f"agent {kind!r} needs a checkpoint")
    return load_learned_agent(checkpoint, name=kind, mode=kind)
