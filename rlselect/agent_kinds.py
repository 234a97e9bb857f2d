"""The names of the paper's five agents, the evaluation's reference agents, and what every layer
needs to know about them.

The bottom of rlselect's import graph (it imports nothing from the project): the agents
(:mod:`rlselect.agents`), the trainer's greedy target (:mod:`rlselect.targets`), the
evaluation and its tables and figures all read these constants from here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

GREEDY_TIE_TOLERANCE_MPS = 0.05
"""Default tie tolerance of ``rlselect.agents.GreedyAgent`` [m/s]: planned mean speeds closer
than this to the best count as ties."""


@dataclass(frozen=True, slots=True)
class AgentKind:
    """What the harness needs to know about an agent type."""

    name: str
    env_mode: str
    """``options``, ``high_level`` or ``sumo``: the environment mode it is evaluated in."""
    learned: bool
    """True for agents loaded from a trained checkpoint (one per model seed)."""
    stochastic: bool
    """True when repeated runs differ (the random agent): evaluated for several run seeds."""


AGENT_KINDS: Mapping[str, AgentKind] = MappingProxyType(
    {
        "random": AgentKind("random", "options", learned=False, stochastic=True),
        "greedy": AgentKind("greedy", "options", learned=False, stochastic=False),
        "sumo": AgentKind("sumo", "sumo", learned=False, stochastic=False),
        "highlevel": AgentKind("highlevel", "high_level", learned=True, stochastic=False),
        "options": AgentKind("options", "options", learned=True, stochastic=False),
    }
)
"""The five agents of the paper, in the order of its figures (the default agents of every plan)."""

REFERENCE_KINDS: Mapping[str, AgentKind] = MappingProxyType(
    {"stay": AgentKind("stay", "options", learned=False, stochastic=False)}
)
"""Reference agents the evaluation adds on its own where a judgement needs them (not among the
paper's agents): ``stay`` always takes the ego's own gap, i.e. keeps its lane; its mean speed is
what a tactical control scene must not fall below (``rlselect.eval_plan.EvalPlan.units``)."""

ALL_AGENT_KINDS: Mapping[str, AgentKind] = MappingProxyType({**AGENT_KINDS, **REFERENCE_KINDS})
"""Every agent an evaluation unit can name: the paper's five, then the reference agents."""

AGENT_LABELS: Mapping[str, str] = MappingProxyType(
    {
        "random": "Random",
        "greedy": "Greedy",
        "sumo": "SUMO (IDM)",
        "highlevel": "High-level DQN",
        "options": "AQL-MAP options",
        "stay": "Stay in lane",
    }
)
"""Human-readable names for tables and plots (the reference agents' too)."""
