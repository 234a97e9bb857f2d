"""Random transition tensors with the shapes of real data (benchmarks, shape tests)."""

from __future__ import annotations

import torch

from rlselect.batch import ObsTensors, TransitionTensors


def random_obs(n: int, max_vehicles: int, max_gaps: int, mode: str, generator: torch.Generator) -> ObsTensors:
    """``n`` random observations: 0..max_vehicles vehicles, 1..max_gaps proposed gaps."""
    n_veh = torch.randint(0, max_vehicles + 1, (n, 1), generator=generator)
    vehicles_mask = torch.arange(max_vehicles).unsqueeze(0) < n_veh
    vehicles = torch.rand(n, max_vehicles, 3, generator=generator) * 2 - 1
    vehicles = vehicles * vehicles_mask.unsqueeze(-1)
    n_gaps = torch.randint(1, max_gaps + 1, (n, 1), generator=generator)
    gap_mask = torch.arange(max_gaps).unsqueeze(0) < n_gaps
    gaps = (torch.rand(n, max_gaps, 5, generator=generator) * 2 - 1) * gap_mask.unsqueeze(-1)
    if mode == "highlevel":
        action_mask = torch.rand(n, 3, generator=generator) < 0.7
        action_mask[:, 0] = True
    else:
        action_mask = gap_mask
    ego = torch.rand(n, 3, generator=generator)
    return ObsTensors(ego, vehicles, vehicles_mask, gaps, action_mask)


def random_transitions(
    n: int, max_vehicles: int = 80, max_gaps: int = 12, mode: str = "options", seed: int = 0
) -> TransitionTensors:
    """``n`` random transitions; actions are valid, durations 1..5 intervals, 2% terminal."""
    gen = torch.Generator().manual_seed(seed)
    obs = random_obs(n, max_vehicles, max_gaps, mode, gen)
    next_obs = random_obs(n, max_vehicles, max_gaps, mode, gen)
    weights = obs.action_mask.to(torch.float32)
    action = torch.multinomial(weights, 1, generator=gen).squeeze(1)
    return TransitionTensors(
        obs=obs,
        action=action,
        reward=torch.rand(n, generator=gen),
        next_obs=next_obs,
        duration=torch.randint(1, 6, (n,), generator=gen).to(torch.float32),
        terminal=torch.rand(n, generator=gen) < 0.02,
    )
