"""What rollout labels say: how much the best gap of a decision beats greedy's, per scene family.

A dataset collected with ``collect --rollout-horizon H`` stores, at every labelled decision, one
terminal transition per proposal whose reward is that proposal's H-s return ("the gap, then
greedy"). This script groups a dataset's rows into decisions (consecutive rows of one chunk
with the same observation), finds greedy's gap in each (the planned-speed feature, the greedy
agent's own rule: ``rlselect.targets.greedy_actions``) and prints, separately for random-traffic,
steady-traffic and boxed episodes (``collect --steady-fraction / --boxed-fraction``; the family
of an episode is re-derived from its index with ``rlselect.collect.episode_task``), the number
of decisions, how often greedy's gap has the best label, and quantiles of "best label minus
greedy's label" [reward units; one unit over 20 s is about 1.5 m/s of average speed].

    python experiments/label_stats.py runs/rollout-labels/data/options \
        > docs/data/rollout-labels/label_stats.json
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from rlselect.collect import CollectConfig, episode_task, upgrade_identity
from rlselect.dataset import (
    OBS_KEYS,
    DatasetError,
    ObsArrays,
    obs_to_tensors,
    read_chunk,
    read_manifest,
    read_metadata,
)


def decision_gains(root: Path) -> dict[str, list[float]]:
    """Best label minus greedy's label, per labelled decision, keyed by scene family.

    Raises :class:`rlselect.dataset.DatasetError` if ``root`` is not a dataset written by
    ``collect`` or its observations lack the planned-speed gap feature."""
    manifest = read_manifest(root)  # ManifestError (a DatasetError) if there is none
    stored = read_metadata(root).get("collect")
    if stored is None:
        raise DatasetError(f"{root}: metadata.json has no 'collect' identity (not written by collect)")
    from rlselect.network import PLANNED_SPEED_COLUMN  # torch: imported once the input is a dataset
    from rlselect.targets import greedy_actions

    gaps_schema = (manifest.schema or {}).get("obs/gaps")  # ([gaps, features], dtype)
    if gaps_schema is not None and gaps_schema[0][-1] <= PLANNED_SPEED_COLUMN:
        raise DatasetError(
            f"{root}: the dataset lacks the planned-speed gap feature that greedy's gap needs "
            f"({gaps_schema[0][-1]} features per gap; collect with --env gap_speed_feature=true)"
        )
    config = CollectConfig(out=str(root), transitions=1, **upgrade_identity(stored))
    gains: dict[str, list[float]] = {"random": [], "steady": [], "boxed": []}
    for record in manifest.chunks:
        arrays = read_chunk(root, record)
        family = episode_task(config, record.episode).scene
        obs = obs_to_tensors(ObsArrays(*(arrays[f"obs/{key}"] for key in OBS_KEYS)))
        greedy = greedy_actions(obs).tolist()  # greedy's gap in every row's observation
        rows_by_obs = itertools.groupby(range(record.count), key=lambda i: arrays["obs/gaps"][i].tobytes())
        for _, group in rows_by_obs:
            rows = list(group)
            labels = {int(arrays["action"][i]): float(arrays["reward"][i]) for i in rows}
            if greedy[rows[0]] in labels and len(labels) > 1:
                gains[family].append(max(labels.values()) - labels[greedy[rows[0]]])
    return gains


def summary(gains: list[float]) -> dict[str, Any]:
    """Counts and quantiles of one family's gains."""
    if not gains:
        return {"decisions": 0}
    g = np.asarray(gains)
    q = np.quantile(g, [0.5, 0.75, 0.9, 0.99])
    return {
        "decisions": int(g.size),
        "greedy_best_fraction": round(float(np.mean(g <= 0.0)), 3),
        "gain_mean": round(float(g.mean()), 3),
        "gain_q50_q75_q90_q99": [round(float(x), 3) for x in q],
        "gain_over_1_fraction": round(float(np.mean(g > 1.0)), 3),
    }


def main() -> None:
    """CLI: print the JSON summary of one dataset."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="a dataset collected with --rollout-horizon")
    args = parser.parse_args()
    if not args.data.is_dir():
        parser.error(f"{args.data}: not an existing directory")
    try:
        gains = decision_gains(args.data)
    except DatasetError as exc:
        parser.error(str(exc))
    print(json.dumps({family: summary(g) for family, g in gains.items()}, indent=1))


if __name__ == "__main__":
    main()
