"""How close a restored snapshot's run is to the unrestored one (docs/environment.md, "Snapshots").

At every decision of a few random-policy episodes the script takes a snapshot, runs the
behaviour option on the live simulation, restores, runs the same option again, restores once
more and runs it a third time (continuing the episode from there). It prints JSON: the mean
absolute difference of the option's return between the live and the restored run, the mean
returns, the share of decisions whose option length agrees, collisions, and whether the two
restored runs agreed exactly (they must: every restore draws the same sample).

    python experiments/snapshot_fidelity.py --episodes 6 --vehicles 65
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from rlselect.collect import make_sumo_env


def main() -> None:
    """Run the check and print its JSON figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--vehicles", type=int, default=65)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.vehicles < 0:
        parser.error(f"--vehicles must be >= 0, got {args.vehicles}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    env = make_sumo_env("options", {})
    base = env.unwrapped  # type: ignore[attr-defined]
    rows: list[tuple[float, float, float, float]] = []
    collisions = {"live": 0, "restored": 0}
    repeatable = True
    try:
        for episode in range(args.episodes):
            seed = args.seed + episode
            obs, _ = env.reset(seed=seed, options={"n_vehicles": args.vehicles})
            rng = np.random.default_rng(seed)
            while True:
                action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
                snapshot = base.snapshot()
                live = env.step(action)
                base.restore(snapshot)
                restored = env.step(action)
                base.restore(snapshot)
                again = env.step(action)
                repeatable &= bool(restored[1] == again[1])
                durations = (live[4]["duration"], restored[4]["duration"])
                rows.append((float(live[1]), float(restored[1]), *durations))
                collisions["live"] += int(live[2])
                collisions["restored"] += int(restored[2])
                obs = again[0]
                if again[2] or again[3]:
                    break
    finally:
        env.close()
    r = np.array(rows)
    print(
        json.dumps(
            {
                "decisions": len(rows),
                "vehicles": args.vehicles,
                "mean_abs_return_difference": float(np.abs(r[:, 0] - r[:, 1]).mean()),
                "mean_return_live": float(r[:, 0].mean()),
                "mean_return_restored": float(r[:, 1].mean()),
                "same_option_length": float((r[:, 2] == r[:, 3]).mean()),
                "collisions": collisions,
                "restores_repeat_exactly": repeatable,
            }
        )
    )


if __name__ == "__main__":
    main()
