"""Is the learned q biased by the option's length? Two ensembles on one dataset (session 9).

A diagnostic, not part of the packages. While the values are still below their fixed point by
some deficit delta, the target of a k-interval option ``r + gamma**k Q'(s')`` misses
``gamma**k * delta``: the longer the option, the smaller the miss, so long options (lane
changes, drop-backs) look better than the one-interval "stay in my gap" option by about
``delta * (gamma - gamma**k)``. This script compares an ensemble A (e.g. trained without a value
offset, values far below their scale) with an ensemble B (the same training with
``--value-offset auto``, values near their scale) on every transition of a dataset::

    d(s, a) = mean_A q(s, a) - mean_B q(s, a)          (a: the transition's option, k intervals)

and prints, per option length k, the mean of d minus its mean at k = 1, next to the predicted
``delta * (gamma - gamma**k)`` with ``delta = -mean d`` (JSON on stdout)::

    python experiments/duration_bias.py --data runs/s9/data/options_gbranch_feat \
        --a runs/s9/gtarget --b runs/s9/gtarget_off
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from selection_rules import models_dir  # the sibling script

from rlselect.batch import ObsTensors
from rlselect.dataset import DatasetError, load_tensors
from rlselect.network import QNetwork
from rlselect.trained_agent import GapAgent


def load_networks(models: Path) -> tuple[list[QNetwork], float]:
    """The online networks of every ``seed_*/checkpoints/last.pt`` under ``models``, and their
    common discount (each run's ``config.json``)."""
    paths = sorted(models.glob("seed_*/checkpoints/last.pt"))
    if not paths:
        raise SystemExit(f"no seed_*/checkpoints/last.pt under {models}")
    networks = [GapAgent.from_checkpoint(p).network for p in paths]
    gammas = {float(json.loads((p.parents[1] / "config.json").read_text())["gamma"]) for p in paths}
    if len(gammas) != 1:
        raise SystemExit(f"models under {models} use different discounts {sorted(gammas)}")
    return networks, gammas.pop()


def mean_q(
    networks: list[QNetwork], obs: ObsTensors, actions: torch.Tensor, batch: int = 8192
) -> torch.Tensor:
    """Ensemble mean of q(s, a) for every row, (N,)."""
    out = []
    with torch.no_grad():
        for start in range(0, actions.shape[0], batch):
            rows = slice(start, start + batch)
            part = ObsTensors(*(t[rows] for t in obs))
            out.append(torch.stack([n.q_of(part, actions[rows]) for n in networks]).mean(dim=0))
    return torch.cat(out)


def main() -> None:
    """CLI: print the per-length bias as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="dataset directory")
    parser.add_argument("--a", type=models_dir, required=True, help="ensemble A (seed_*/ dirs)")
    parser.add_argument("--b", type=models_dir, required=True, help="ensemble B (seed_*/ dirs)")
    parser.add_argument("--max-k", type=int, default=8, help="longest option length reported")
    args = parser.parse_args()
    if not args.data.is_dir():
        parser.error(f"--data {args.data}: not an existing directory")
    if args.max_k < 1:
        parser.error(f"--max-k must be >= 1, got {args.max_k}")
    torch.set_num_threads(1)
    try:
        data = load_tensors(args.data, verify=False)
    except DatasetError as exc:
        parser.error(f"--data {args.data}: {exc}")
    nets_a, gamma = load_networks(args.a)
    nets_b, gamma_b = load_networks(args.b)
    if gamma_b != gamma:
        raise SystemExit(f"ensembles use different discounts: {gamma} and {gamma_b}")
    d = mean_q(nets_a, data.obs, data.action) - mean_q(nets_b, data.obs, data.action)  # (N,)
    k = data.duration.round().to(torch.int64)
    delta = float(-d.mean())
    base = float(d[k == 1].mean())
    rows = []
    for length in range(1, args.max_k + 1):
        sel = k == length
        if int(sel.sum()) == 0:
            continue
        rows.append(
            {
                "k": length,
                "count": int(sel.sum()),
                "bias_vs_k1": round(float(d[sel].mean()) - base, 3),
                "predicted": round(delta * (gamma - gamma**length), 3),
            }
        )
    print(json.dumps({"gamma": gamma, "delta": round(delta, 2), "by_length": rows}, indent=1))


if __name__ == "__main__":
    main()
