"""Decision rules over an ensemble of trained options models, on the validation suite.

A diagnostic behind ``docs/decisions.md`` (ensembles), not part of the packages: does
the options agent lose to greedy because one model's q is noisy (an ensemble would fix it) or
because every model shares the same bias (it would not)? Each rule sees the q of every model
(shape (M, A)) and the greedy agent's choice:

=================  ============================================================================
rule               action
=================  ============================================================================
``greedy``         the greedy agent's gap (reference)
``m<k>``           argmax-q of model k alone (the evaluated options agent)
``mean``           argmax of the mean q over the models
``anchor:<c>``     greedy's gap g unless some gap a has mean_k A_k - c * std_k A_k > 0,
                   A_k = q_k(a) - q_k(g) (deviate only when the ensemble is confident)
``unanimous:<m>``  greedy's gap unless every model prefers a over g by more than m
``margin:<m>``     greedy's gap unless the mean advantage over g exceeds m
``lanes:<rule>``   ``<rule>`` among at most one gap per lane: the one greedy would take in that
                   lane (fewer candidates, less of the argmax's winner's curse)
=================  ============================================================================

``--models A B ...`` joins the models of several directories into one ensemble (e.g.
models trained on different datasets, whose errors are less alike than those of seeds on one).

Usage (repo root, the project's venv)::

    python experiments/selection_rules.py run --models runs/paper-huber-500k/train/options \
        --out runs/rules/rules.jsonl --rules greedy mean anchor:1 unanimous:0
    python experiments/selection_rules.py summary runs/rules/rules.jsonl

``--anchor-models DIR`` makes the anchor of ``anchor:``, ``unanimous:`` and ``margin:``
the argmax of the mean q of another ensemble (e.g. models trained with another discount) in
place of greedy's gap; the records name the rule ``<rule>|anchor=<DIR name>``.

``--suite test`` runs the rules on the evaluation's test suite (seed 100000, 10 scenarios per
n, both critical) instead of the validation suite; keep its records in their own
file. ``--weights target`` acts with each checkpoint's target network (the soft, Polyak-averaged
copy of the online weights) instead of the online network. ``run`` appends one JSON line per
episode (so an interrupted run keeps what it did and a rerun only adds); ``summary`` prints
the mean speed per density and the critical scenarios.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gapplanner.records import GAP_FEATURE_NAMES
from rlselect.agents import GreedyAgent, masked_argmax, valid_actions
from rlselect.evaluate import EvalPlan, ScenarioRef, make_env, run_episode, sim_scenario

if TYPE_CHECKING:  # torch: imported where a model is loaded, so --help and the CLI checks start fast
    from rlselect.trained_agent import GapAgent


def choose(rule: str, q: NDArray[np.float64], mask: NDArray[Any], greedy: int) -> int:
    """The action of ``rule`` given every model's q (M, A), the action mask (A,) and greedy's gap."""
    valid = np.flatnonzero(np.asarray(mask) > 0)
    if valid.size == 0:
        return 0
    name, _, arg = rule.partition(":")
    c = float(arg) if arg else 0.0
    if name == "greedy":
        return greedy
    if name.startswith("m") and name[1:].isdigit():
        return masked_argmax(q[int(name[1:])], mask)
    if name == "mean":
        return int(valid[np.argmax(q[:, valid].mean(axis=0))])
    advantage = q[:, valid] - q[:, [greedy]]  # (M, k) of every proposal over greedy's gap
    if name == "anchor":
        score = advantage.mean(axis=0) - c * advantage.std(axis=0)
    elif name == "unanimous":
        score = advantage.min(axis=0) - c
    elif name == "margin":
        score = advantage.mean(axis=0) - c
    else:
        raise ValueError(f"unknown rule {rule!r}")
    best = int(np.argmax(score))
    return int(valid[best]) if score[best] > 0 else greedy


def load_agent(checkpoint: Path, weights: str = "model") -> GapAgent:
    """The checkpoint's online network (``model``) or its target network (``target``)."""
    from rlselect.network import build_network
    from rlselect.trained_agent import GapAgent
    from rlselect.trainer import TrainConfig, load_checkpoint

    if weights not in ("model", "target"):
        raise ValueError(f"weights must be 'model' or 'target', got {weights!r}")
    ckpt = load_checkpoint(checkpoint)
    network = build_network(TrainConfig.from_dict(ckpt["config"]).network)
    network.load_state_dict(ckpt[weights])
    return GapAgent(network)


def ensemble_q(models: Sequence[GapAgent], obs: Mapping[str, NDArray[Any]]) -> NDArray[np.float64]:
    """Every model's q of every action, (M, A); masked-out actions are -inf."""
    return np.stack([m.q_values(obs) for m in models]).astype(np.float64)


class EnsembleRuleAgent:
    """An evaluation agent (rlselect.agents.Agent protocol) applying one rule to an ensemble."""

    def __init__(
        self,
        checkpoints: Sequence[Path],
        rule: str,
        weights: str = "model",
        anchor_checkpoints: Sequence[Path] = (),
    ) -> None:
        """``weights``: ``model`` (the online network, as evaluated) or ``target`` (its soft copy).
        ``anchor_checkpoints``: an ensemble whose mean-q argmax replaces greedy's gap as the anchor."""
        self.models = [load_agent(p, weights) for p in checkpoints]
        self.anchor_models = [load_agent(p) for p in anchor_checkpoints]
        self.greedy = GreedyAgent()
        self.rule = rule

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]) -> int:
        """The rule's action among the proposals (0 when nothing is proposed)."""
        if valid_actions(obs).size == 0:
            return 0
        return self.decide(obs, info)[0]

    def decide(
        self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]
    ) -> tuple[int, NDArray[np.float64], int]:
        """(the rule's action, every model's q (M, A), the anchor gap) for an ``obs`` that
        proposes at least one gap."""
        q = ensemble_q(self.models, obs)
        mask = np.asarray(obs["action_mask"])
        if self.anchor_models:
            anchor = choose("mean", ensemble_q(self.anchor_models, obs), mask, 0)
        else:
            anchor = self.greedy.act(obs, info)
        rule = self.rule
        if rule.startswith("lanes:"):
            rule, mask = rule.removeprefix("lanes:"), self.lane_candidates(obs, info)
        return choose(rule, q, mask, anchor), q, anchor

    def lane_candidates(self, obs: Mapping[str, NDArray[Any]], info: Mapping[str, Any]) -> NDArray[np.int8]:
        """Action mask (A,) of greedy's gap within each lane (one candidate per lane)."""
        mask = np.asarray(obs["action_mask"]) > 0
        lanes = np.round(np.asarray(obs["gaps"])[:, GAP_FEATURE_NAMES.index("rel_lane")])
        out = np.zeros(mask.shape, dtype=np.int8)
        for lane in np.unique(lanes[mask]):
            in_lane = {**obs, "action_mask": (mask & (lanes == lane)).astype(np.int8)}
            out[self.greedy.act(in_lane, info)] = 1
        return out


def validation_plan(env_overrides: tuple[tuple[str, Any], ...] = ()) -> EvalPlan:
    """The validation suite: seed 200000, 6 scenarios per n, both critical."""
    return EvalPlan(
        suite_seed=200_000,
        scenarios_per_n=6,
        env_overrides=env_overrides,
        tactical_train=0,
        tactical_held_out=0,
    )


def suite_plan(suite: str, env_overrides: tuple[tuple[str, Any], ...] = ()) -> EvalPlan:
    """``validation`` (above) or ``test``: the evaluation's suite, seed 100000, 10 per n."""
    if suite == "validation":
        return validation_plan(env_overrides)
    if suite == "test":
        return EvalPlan(
            env_overrides=env_overrides, scenarios_per_n=10, tactical_train=0, tactical_held_out=0
        )
    raise ValueError(f"suite must be 'validation' or 'test', got {suite!r}")


@dataclass(frozen=True)
class EpisodeJob:
    """One episode of one rule on one scenario of the validation (or test) suite."""

    checkpoints: tuple[str, ...]
    rule: str
    scenario: ScenarioRef
    speed_feature: bool
    weights: str = "model"
    anchor_checkpoints: tuple[str, ...] = ()
    anchor_name: str = ""
    suite: str = "validation"

    @property
    def label(self) -> str:
        """The rule's name in the records."""
        label = self.rule if self.weights == "model" else f"{self.rule}@{self.weights}"
        return f"{label}|anchor={self.anchor_name}" if self.anchor_checkpoints else label


def _episode(job: EpisodeJob) -> dict[str, Any]:
    plan = suite_plan(job.suite, (("gap_speed_feature", True),) if job.speed_feature else ())
    env = make_env("options", plan)
    try:
        anchors = [Path(p) for p in job.anchor_checkpoints]
        agent = EnsembleRuleAgent([Path(p) for p in job.checkpoints], job.rule, job.weights, anchors)
        metrics, _ = run_episode(env, agent, sim_scenario(job.scenario))
    finally:
        env.close()
    return episode_record(job.label, job.scenario, metrics)


def episode_record(rule: str, ref: ScenarioRef, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON line of one episode of ``rule`` on ``ref`` (sim's episode ``metrics``)."""
    return {
        "rule": rule,
        "scenario": ref.name,
        "kind": ref.kind,
        "n": ref.n_vehicles,
        "avg_speed": float(metrics["average_speed"]),
        "lane_changes": int(metrics["lane_changes"]),
        "collisions": int(metrics["collisions"]),
    }


def append_episodes(
    episode: Callable[[Any], dict[str, Any]], jobs: Sequence[Any], out: Path, workers: int, echo: bool = False
) -> None:
    """Run ``episode(job)`` for every job in ``workers`` processes, appending each record to
    ``out`` as it finishes (an interrupted run keeps what it did); ``echo`` prints them too."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with multiprocessing.get_context("spawn").Pool(workers) as pool, out.open("a") as sink:
        for record in pool.imap_unordered(episode, jobs):
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            if echo:
                print(record, flush=True)


def models_dir(text: str) -> Path:
    """argparse ``type`` of a models directory: one with ``seed_*/checkpoints/last.pt``."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: not an existing directory")
    if not any(path.glob("seed_*/checkpoints/last.pt")):
        raise argparse.ArgumentTypeError(f"no seed_*/checkpoints/last.pt under {text}")
    return path


def check_rule(rule: str, n_models: int) -> None:
    """Raise ``ValueError`` unless ``rule`` is a rule of :func:`choose` (or ``lanes:<rule>``) for
    an ensemble of ``n_models``: the rule applied to a dummy ensemble."""
    try:
        choose(rule.removeprefix("lanes:"), np.zeros((n_models, 2)), np.ones(2), 0)
    except (ValueError, IndexError) as exc:  # unknown name, bad number, model index out of range
        raise ValueError(
            f"bad rule {rule!r}; the rules: greedy, m<k> (k < {n_models}), mean, anchor:<c>, "
            "unanimous:<m>, margin:<m>, lanes:<rule>"
        ) from exc


def checkpoints_under(models: Path | Sequence[Path]) -> tuple[str, ...]:
    """Every ``seed_*/checkpoints/last.pt`` under ``models`` (one directory or several, in order)."""
    dirs = [models] if isinstance(models, Path) else list(models)
    found: list[str] = []
    for d in dirs:
        here = sorted(str(p) for p in d.glob("seed_*/checkpoints/last.pt"))
        if not here:
            raise SystemExit(f"no seed_*/checkpoints/last.pt under {d}")
        found += here
    return tuple(found)


def run(
    models: Sequence[Path],
    out: Path,
    rules: Sequence[str],
    workers: int,
    speed_feature: bool,
    weights: str = "model",
    anchor_models: Path | None = None,
    suite: str = "validation",
) -> None:
    """Every (rule, scenario of ``suite``) episode not yet in ``out``, appended as it finishes."""
    checkpoints = checkpoints_under(models)
    anchors = () if anchor_models is None else checkpoints_under(anchor_models)
    anchor_name = "" if anchor_models is None else anchor_models.name
    done = {(r["rule"], r["scenario"]) for r in read_records([out])} if out.exists() else set()
    scenarios = suite_plan(suite).scenarios()
    jobs = [
        EpisodeJob(checkpoints, rule, ref, speed_feature, weights, anchors, anchor_name, suite)
        for rule in rules
        for ref in scenarios
    ]
    jobs = [j for j in jobs if (j.label, j.scenario.name) not in done]
    append_episodes(_episode, jobs, out, workers)


RECORD_KEYS = frozenset({"rule", "scenario", "kind", "n", "avg_speed", "lane_changes"})
"""What ``summary`` and ``run`` read of an episode record (:func:`episode_record`)."""


class RecordsError(ValueError):
    """A records file that is not JSON lines of episode records."""


def read_records(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """Every episode record of the JSON-lines files ``paths``; :class:`RecordsError` names the
    file and line of one that is not JSON or lacks a field of :data:`RECORD_KEYS`."""
    records: list[dict[str, Any]] = []
    for p in paths:
        for number, line in enumerate(p.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise RecordsError(f"{p}:{number}: not JSON ({exc})") from exc
            if not isinstance(record, dict) or not RECORD_KEYS.issubset(record):
                raise RecordsError(f"{p}:{number}: not an episode record (needs {sorted(RECORD_KEYS)})")
            records.append(record)
    return records


def speed_by_density(records: Sequence[Mapping[str, Any]], rule: str) -> list[float]:
    """Mean speed [m/s] of ``rule`` per density n of the random suite, ascending n."""
    by_n: dict[int, list[float]] = defaultdict(list)
    for r in records:
        if r["rule"] == rule and r["kind"] != "critical":
            by_n[r["n"]].append(r["avg_speed"])
    return [float(np.mean(by_n[n])) for n in sorted(by_n)]


def summary(paths: Sequence[Path]) -> str:
    """Per rule: mean speed over the densities, per density, lane changes, critical speeds [m/s]."""
    records = read_records(paths)
    changes: dict[str, list[int]] = defaultdict(list)
    critical: dict[str, list[str]] = defaultdict(list)
    for r in records:
        if r["kind"] == "critical":
            critical[r["rule"]].append(f"{r['scenario']}={r['avg_speed']:.1f}")
        else:
            changes[r["rule"]].append(r["lane_changes"])
    lines = []
    for rule in changes:
        means = speed_by_density(records, rule)
        lines.append(
            f"{rule:14s} {np.mean(means):6.2f} | {' '.join(f'{m:5.2f}' for m in means)} | "
            f"lc {np.mean(changes[rule]):.1f} | {' '.join(sorted(critical[rule]))}"
        )
    return "\n".join(lines)


def main() -> None:
    """CLI: ``run`` or ``summary``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run")
    p_run.add_argument("--models", type=models_dir, nargs="+", required=True,
                       help="dirs with seed_*/checkpoints/last.pt (several: one joint ensemble)")  # fmt: skip
    p_run.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended)")
    p_run.add_argument("--rules", nargs="+", required=True)
    p_run.add_argument("--workers", type=int, default=2)
    p_run.add_argument("--speed-feature", action="store_true", help="models use the 6th gap feature")
    p_run.add_argument("--weights", choices=("model", "target"), default="model",
                       help="act with the online network (evaluated) or the target network")  # fmt: skip
    p_run.add_argument("--anchor-models", type=models_dir, default=None,
                       help="anchor the rules on this ensemble's mean-q gap instead of greedy's")  # fmt: skip
    p_run.add_argument("--suite", choices=("validation", "test"), default="validation",
                       help="the validation suite (default) or the evaluation's test suite")  # fmt: skip
    p_sum = sub.add_parser("summary")
    p_sum.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args()
    if args.command == "run":
        if args.workers < 1:
            p_run.error(f"--workers must be >= 1, got {args.workers}")
        if args.out.is_dir():
            p_run.error(f"--out {args.out} is a directory, not a JSON-lines file")
        n_models = len(checkpoints_under(args.models))
        try:
            for rule in args.rules:
                check_rule(rule, n_models)
        except ValueError as exc:
            p_run.error(f"--rules: {exc}")
        try:
            run(args.models, args.out, args.rules, args.workers, args.speed_feature, args.weights,
                args.anchor_models, args.suite)  # fmt: skip
        except RecordsError as exc:
            p_run.error(f"--out: {exc}")
    else:
        missing = [str(f) for f in args.files if not f.is_file()]
        if missing:
            p_sum.error(f"not an existing file: {', '.join(missing)}")
        try:
            print(summary(args.files))
        except RecordsError as exc:
            p_sum.error(str(exc))


if __name__ == "__main__":
    main()
