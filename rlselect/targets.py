"""Bellman targets of the trainer: the paper's max (double-Q) and greedy-policy evaluation.

Two target policies, ``TrainConfig.target_policy``:

``"max"`` (the paper, Algorithm 1), double-Q as in van Hasselt et al. 2016::

    a*  = argmax_{g in proposals(s')} Q(s', g; theta)          (online network chooses)
    y   = r + gamma**k * (1 - done) * Q'(s', a*; theta')         (target network evaluates)

``"greedy"`` (an extension, not in the paper): fitted Q evaluation of the *greedy agent*
(``rlselect.agents.GreedyAgent``, the proposal with the fastest planned trajectory)::

    a_g = greedy(s')                                             (from the planned-speed feature)
    y   = r + gamma**k * (1 - done) * Q'(s', a_g; theta')

The network then estimates ``Q^greedy(s, g)``: drive into gap g now, then follow greedy.
Acting with ``argmax_g Q^greedy(s, g)`` is one step of policy improvement over greedy
(policy improvement theorem; "one-step" offline RL, Brandfonbrener et al. 2021): exact values
would give a policy at least as good as greedy. The target has no max over noisy estimates, so
none of the max operator's over-estimation. It needs the sixth gap feature, the planned mean
speed (``sim.HighwayConfig.gap_speed_feature``), to know greedy's choice in s'.

``done`` is ``terminal`` or "s' proposes no action at all" (nothing to bootstrap from).
"""

from __future__ import annotations

import torch

from gapplanner.records import GAP_FEATURE_NAMES
from rlselect.agent_kinds import GREEDY_TIE_TOLERANCE_MPS
from rlselect.batch import ObsTensors, TransitionTensors
from rlselect.network import PLANNED_SPEED_COLUMN, QNetwork

TARGET_POLICIES: tuple[str, ...] = ("max", "greedy")
"""Values of ``TrainConfig.target_policy``."""

FEATURE_SPEED_SCALE = 30.0
"""Speed [m/s] that the planned-speed feature is divided by: ``sim.HighwayConfig.desired_speed``
(its default; ``rlselect`` reads no sim config here, a test checks that they agree)."""

GREEDY_TIE_TOLERANCE = GREEDY_TIE_TOLERANCE_MPS / FEATURE_SPEED_SCALE
"""The greedy agent's tie tolerance in planned-speed feature units."""

_ASSOCIATION = GAP_FEATURE_NAMES.index("association")
_REL_LANE = GAP_FEATURE_NAMES.index("rel_lane")


def greedy_actions(obs: ObsTensors, tie_tolerance: float = GREEDY_TIE_TOLERANCE) -> torch.Tensor:
    """The greedy agent's gap per observation, int64 (B,), from the planned-speed feature.

    Same rule as :meth:`rlselect.agents.GreedyAgent.act`: the proposal of highest planned mean
    speed; scores within ``tie_tolerance`` (feature units, i.e. [v_des]) of the best are ties,
    broken by (the previous gap, the own lane, the lowest index). 0 where nothing is proposed.
    Needs ``obs.gaps`` with the sixth column (``PLANNED_SPEED_COLUMN``).
    """
    gaps = obs.gaps
    if gaps.shape[-1] <= PLANNED_SPEED_COLUMN:
        raise ValueError(
            f"greedy_actions: needs the planned-speed gap feature (column {PLANNED_SPEED_COLUMN}), "
            f"the observation has {gaps.shape[-1]} features per gap"
        )
    mask = obs.action_mask  # (B, G) bool
    score = gaps[..., PLANNED_SPEED_COLUMN].masked_fill(~mask, float("-inf"))  # (B, G)
    best = score.max(dim=-1, keepdim=True).values  # (B, 1)
    ties = mask & (score >= best - tie_tolerance)
    n_gaps = gaps.shape[1]
    other_gap = (gaps[..., _ASSOCIATION] >= 0.5).to(torch.int64)  # 0: the previous gap
    other_lane = (gaps[..., _REL_LANE].abs() >= 0.5).to(torch.int64)  # 0: the own lane
    index = torch.arange(n_gaps, dtype=torch.int64).expand_as(other_gap)
    rank = (other_gap * 2 + other_lane) * n_gaps + index  # lexicographic (gap, lane, index)
    rank = rank.masked_fill(~ties, 4 * n_gaps)
    return rank.argmin(dim=-1)


def _bootstrapped(
    target: QNetwork, batch: TransitionTensors, next_action: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``r + gamma**k * Q'(s', next_action)`` where s' can be bootstrapped, else ``r``; (B,)."""
    q_next_target = target.q_of(batch.next_obs, next_action)  # (B,)
    has_next = batch.next_obs.action_mask.any(dim=-1)
    bootstrap = has_next & ~batch.terminal
    discount = torch.pow(torch.full_like(batch.duration, gamma), batch.duration)
    future = torch.where(bootstrap, discount * q_next_target, torch.zeros_like(batch.reward))
    return batch.reward + future


def double_q_targets(
    online: QNetwork,
    target: QNetwork,
    batch: TransitionTensors,
    gamma: float,
) -> torch.Tensor:
    """Double-Q targets y (B,): the online net picks a* in s', the target net evaluates it.

    ``y = r + gamma**k * Q'(s', a*)`` unless ``terminal`` or s' proposes no action (then y = r).
    """
    with torch.no_grad():
        a_star = online(batch.next_obs).argmax(dim=-1)  # (B,), masked -inf
        return _bootstrapped(target, batch, a_star, gamma)


def greedy_policy_targets(target: QNetwork, batch: TransitionTensors, gamma: float) -> torch.Tensor:
    """Greedy-evaluation targets y (B,): ``r + gamma**k * Q'(s', greedy(s'))`` (module docstring)."""
    with torch.no_grad():
        return _bootstrapped(target, batch, greedy_actions(batch.next_obs), gamma)


def bellman_targets(
    policy: str,
    online: QNetwork,
    target: QNetwork,
    batch: TransitionTensors,
    gamma: float,
) -> torch.Tensor:
    """The targets y (B,) of ``policy`` (one of :data:`TARGET_POLICIES`)."""
    if policy == "max":
        return double_q_targets(online, target, batch, gamma)
    if policy == "greedy":
        return greedy_policy_targets(target, batch, gamma)
    raise ValueError(f"bellman_targets: unknown target policy {policy!r}, expected one of {TARGET_POLICIES}")
