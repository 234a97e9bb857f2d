"""The whole experiment in one command: collect, train, evaluate, plot, report.

``python -m rlselect demo --out runs/demo`` (= ``make demo``) runs the small configuration
``rlselect/configs/demo.json`` (a few thousand transitions per dataset, two models per
learned agent, a reduced suite with both critical scenarios and a few tactical scenes, one
noise level; minutes on 2 cores). ``rlselect/configs/tactical-noise.json`` is issue 23's
evaluation: the tactical family, 30 scenarios per density, three noise levels with the
tracker on and off, and an options model trained on noisy data.
``python -m rlselect reproduce --config rlselect/configs/paper.json`` runs the paper-scale
experiment (5e5 transitions per dataset, 10 models x 75K steps per learned agent, the full
80 + 2 scenario suite); ``rlselect/configs/paper-huber-500k.json`` is the headline run of
docs/results.md and ``rlselect/configs/rollout-labels.json`` its extension.

Every stage resumes: collection continues its dataset, a model whose ``result.json``
reports the full step count is not retrained (an interrupted one, or one trained to fewer
steps than ``train.steps``, continues from its last checkpoint), evaluation skips stored
units. Layout of ``OUT``::

    OUT/config.json                      the configuration used
    OUT/data/{options,highlevel}/        the two datasets (rlselect.dataset format)
    OUT/train/{options,highlevel}/seed_<k>/   trainer runs, checkpoints/last.pt
    OUT/eval/                            units/, episodes.csv, speed_by_n.csv, critical.csv,
                                         summary.json, speed_vs_density.png, critical.png
    OUT/noise/none/, OUT/noise/<condition>/   with a ``noise`` section: the reduced suite
                                         noise-free and under each sensor-noise condition (units/)
    OUT/data/options_noisy/              the options dataset collected under noise.train_level
    OUT/train/options_noisy/seed_<k>/    options models trained on it
    OUT/noise/<condition>-noisy-data/    those models noise-free (none-noisy-data) and under noise
    OUT/noise/summary.json               the noise table's rows (rlselect.eval_noise.NoiseRow)
    OUT/report.md                        the report (tables, figures, run facts)

This module runs the stages and the ``demo`` / ``reproduce`` command; the config's records are
in :mod:`rlselect.pipeline_settings`, its parsing and checks in :mod:`rlselect.pipeline_config`,
the configs each stage runs in :mod:`rlselect.pipeline_jobs`, the resume checks in
:mod:`rlselect.pipeline_resume` and the report's run facts in :mod:`rlselect.pipeline_facts`
(their public names are importable from here as well).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rlselect.atomic_files import atomic_write_json
from rlselect.pipeline_config import REQUIRED_SECTIONS as REQUIRED_SECTIONS
from rlselect.pipeline_config import config_from_dict as config_from_dict
from rlselect.pipeline_config import eval_label as eval_label
from rlselect.pipeline_config import load_config as load_config
from rlselect.pipeline_facts import (
    dataset_facts,
    noise_facts,
    noise_section,
    tactical_text,
    tau_text,
    train_facts,
)
from rlselect.pipeline_facts import options_data_description as options_data_description
from rlselect.pipeline_jobs import NoiseRun as NoiseRun
from rlselect.pipeline_jobs import TrainJob as TrainJob
from rlselect.pipeline_jobs import checkpoints_of, train_config
from rlselect.pipeline_jobs import collect_config as collect_config
from rlselect.pipeline_jobs import collect_env_config as collect_env_config
from rlselect.pipeline_jobs import eval_plan as eval_plan
from rlselect.pipeline_jobs import gap_dim_of as gap_dim_of
from rlselect.pipeline_jobs import noise_plan as noise_plan
from rlselect.pipeline_jobs import noise_runs as noise_runs
from rlselect.pipeline_jobs import noisy_collect_config as noisy_collect_config
from rlselect.pipeline_jobs import noisy_train_jobs as noisy_train_jobs
from rlselect.pipeline_jobs import train_jobs as train_jobs
from rlselect.pipeline_jobs import value_offset_of as value_offset_of
from rlselect.pipeline_resume import ResumeError as ResumeError
from rlselect.pipeline_resume import check_stored_outputs
from rlselect.pipeline_resume import collect_conflict as collect_conflict
from rlselect.pipeline_resume import model_done as model_done
from rlselect.pipeline_resume import train_conflict as train_conflict
from rlselect.pipeline_resume import train_conflicts as train_conflicts
from rlselect.pipeline_settings import CONFIG_DIR as CONFIG_DIR
from rlselect.pipeline_settings import DATASET_MODES as DATASET_MODES
from rlselect.pipeline_settings import LEARNED as LEARNED
from rlselect.pipeline_settings import NOISY_DATASET as NOISY_DATASET
from rlselect.pipeline_settings import CollectStage as CollectStage
from rlselect.pipeline_settings import EvalStage as EvalStage
from rlselect.pipeline_settings import ExperimentConfig as ExperimentConfig
from rlselect.pipeline_settings import NoiseStage as NoiseStage
from rlselect.pipeline_settings import TrainStage as TrainStage
from rlselect.pipeline_settings import learned_agents as learned_agents
from rlselect.pipeline_settings import noise_agents as noise_agents
from rlselect.pipeline_settings import trains_noisy_model as trains_noisy_model

_train_config = train_config
"""The name :func:`rlselect.pipeline_jobs.train_config` had here (tests import it)."""
_tau_text = tau_text
"""The name :func:`rlselect.pipeline_facts.tau_text` had here (tests import it)."""

# ----------------------------------------------------------------------------- stages


def collect_stage(
    cfg: ExperimentConfig, out: Path, progress: bool, modes: Sequence[str] = DATASET_MODES
) -> dict[str, int]:
    """Collect (or complete) the datasets of ``modes``; returns transitions per dataset.

    ``rlselect.collect.collect`` runs for every dataset, complete or not: it refuses a dataset
    collected with other settings (``CollectError``), returns at once for a complete one and
    keeps a dataset collected before the episode-prefix rule that holds the target as it is
    (:func:`rlselect.collect.kept_as_collected`)."""
    from rlselect.collect import collect
    from rlselect.dataset import read_manifest

    sizes: dict[str, int] = {}
    for mode in modes:
        config = collect_config(cfg, out, mode)
        collect(config, progress=progress)
        sizes[mode] = read_manifest(Path(config.out)).total
    return sizes


def check_resume(cfg: ExperimentConfig, out: Path) -> None:
    """:class:`ResumeError` (or ``rlselect.evaluate.EvalResumeError``) when ``out`` holds a
    dataset, a model or evaluated episodes that ``cfg`` would reuse although they were made with
    other settings (:func:`rlselect.pipeline_resume.check_stored_outputs`, given the datasets'
    :func:`collect_config` that :func:`collect_stage` collects with); reads only small files, so it
    runs before any stage (and before ``OUT/config.json`` is rewritten)."""
    datasets = {mode: collect_config(cfg, out, mode) for mode in learned_agents(cfg)}
    if trains_noisy_model(cfg):
        datasets[NOISY_DATASET] = noisy_collect_config(cfg, out)
    check_stored_outputs(cfg, out, datasets)


def train_job(job: TrainJob) -> dict[str, Any]:
    """Train (or finish training) one model; returns its result (module level: a process job)."""
    import torch

    from rlselect.batch import TransitionTensors
    from rlselect.dataset import load_tensors
    from rlselect.train_data import paper_gap_features
    from rlselect.train_loop import Trainer, resume_trainer

    torch.set_num_threads(1)
    out = Path(job.out)
    t0 = time.perf_counter()
    data = load_tensors(Path(job.data), mode=job.mode, gamma=job.stage.gamma)
    if job.mode == "options" and job.stage.options_paper_gap_features:
        data = paper_gap_features(data)

    def build(rows: TransitionTensors) -> Trainer:
        config = train_config(job, int(rows.obs.gaps.shape[-1]), value_offset_of(job, rows))
        return Trainer(config, rows, out_dir=out)

    trainer, _resumed, note = resume_trainer(build(data), build, data, [Path(job.data)])
    if note is not None:
        print(f"train: note: {note}", flush=True)
    result = trainer.train(progress=False)
    return {
        "mode": job.mode,
        "seed": job.seed,
        "step": result.step,
        "wall_s": time.perf_counter() - t0,
        "steps_per_s": result.steps_per_s,
        "checkpoint": str(out / "checkpoints" / "last.pt"),
    }


def train_stage(cfg: ExperimentConfig, out: Path, progress: bool) -> dict[str, list[str]]:
    """Train every model not yet finished (in ``workers`` processes); checkpoints per agent."""
    return train_models(cfg, train_jobs(cfg, out), progress)


def train_models(
    cfg: ExperimentConfig, jobs: Sequence[TrainJob], progress: bool, desc: str = "train"
) -> dict[str, list[str]]:
    """Train the ``jobs`` not yet finished (in ``workers`` processes); checkpoints per agent."""
    from tqdm import tqdm

    s = cfg.train
    todo = [j for j in jobs if not model_done(Path(j.out), s.steps)]
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, unit="model",
              disable=not progress) as bar:  # fmt: skip
        if len(todo) == 1 or cfg.workers == 1:
            for job in todo:  # no process to spawn for a single worker
                train_job(job)
                bar.update(1)
        elif todo:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=max(1, min(cfg.workers, len(todo))), mp_context=ctx) as pool:
                for _ in pool.map(train_job, todo):
                    bar.update(1)
    return checkpoints_of(jobs)


@dataclass(frozen=True, slots=True)
class NoiseOutcome:
    """What :func:`noise_stage` produced."""

    rows: tuple[Any, ...]
    """``rlselect.eval_noise.NoiseRow`` of the evaluated agents, then of the noisy-data models."""
    markdown: str
    """The report's noise section (``rlselect.eval_noise.noise_markdown``)."""
    summary_json: Path
    """``OUT/noise/summary.json``."""
    episodes: int
    """Episodes of every noise run together."""
    noisy_size: int | None
    """Transitions of the noisy options dataset (None: not collected)."""
    stage_s: dict[str, float]
    """Wall time of its parts [s]: ``noise evaluate``, ``noisy collect``, ``noisy train``."""


NOISY_DATA_LABEL = "options (noisy data)"
"""Label of the noisy-data options models' rows in the noise table."""


def _evaluate_run(
    run: NoiseRun, out: Path, cfg: ExperimentConfig, address: str | None, progress: bool
) -> Any:
    """Run (or resume) one noise run in ``out/noise/<run.name>``; its records of the plan's agents
    (the reference runs the plan adds on control scenes left out)."""
    from rlselect.evaluate import run_evaluation

    report = run_evaluation(run.plan, out / "noise" / run.name, workers=cfg.workers, address=address,
                            progress=progress)  # fmt: skip
    if report.failed:
        raise RuntimeError(
            f"{len(report.failed)} episodes of noise run {run.name} failed, e.g. {report.failed[0][1]}"
        )
    return [r for r in report.records if r.agent in run.plan.agents]


def noise_stage(
    cfg: ExperimentConfig, out: Path, checkpoints: Mapping[str, Sequence[str]], progress: bool,
    address: str | None = None,
) -> NoiseOutcome:  # fmt: skip
    """The noise stage (``cfg.noise``; after the main evaluation): the noise-free baseline of the
    reduced suite ``OUT/noise/none`` and every condition ``OUT/noise/<condition>`` for the
    evaluated agents' first ``noise.models`` models (``checkpoints``); then the noisy options
    dataset ``OUT/data/options_noisy``, its models ``OUT/train/options_noisy/seed_<k>``, and those
    evaluated noise-free and under every condition (``OUT/noise/<condition>-noisy-data``).
    Every part resumes; writes ``OUT/noise/summary.json``."""
    from rlselect.collect import collect
    from rlselect.dataset import read_manifest
    from rlselect.eval_noise import noise_markdown, noise_rows

    stage_s: dict[str, float] = {}
    t = time.perf_counter()
    clean_runs = noise_runs(cfg, checkpoints, ())
    records = {run.name: _evaluate_run(run, out, cfg, address, progress) for run in clean_runs}
    stage_s["noise evaluate"] = time.perf_counter() - t
    noisy_size: int | None = None
    noisy_runs: list[NoiseRun] = []
    if trains_noisy_model(cfg):
        t = time.perf_counter()
        config = noisy_collect_config(cfg, out)
        collect(config, progress=progress)
        noisy_size = read_manifest(Path(config.out)).total
        stage_s["noisy collect"] = time.perf_counter() - t
        t = time.perf_counter()
        noisy = train_models(cfg, noisy_train_jobs(cfg, out), progress, desc="train (noisy data)")["options"]
        stage_s["noisy train"] = time.perf_counter() - t
        t = time.perf_counter()
        noisy_runs = [run for run in noise_runs(cfg, checkpoints, noisy) if run.noisy_data]
        records.update({run.name: _evaluate_run(run, out, cfg, address, progress) for run in noisy_runs})
        stage_s["noise evaluate"] += time.perf_counter() - t
    conditions = [run.name for run in clean_runs if run.name != "none"]
    rows = list(noise_rows(records["none"], {c: records[c] for c in conditions}))
    if noisy_runs:
        noisy_by = {run.condition: records[run.name] for run in noisy_runs}
        rows += noise_rows(noisy_by["none"], {c: noisy_by[c] for c in conditions}, label=NOISY_DATA_LABEL)
    summary = out / "noise" / "summary.json"
    payload = {
        "conditions": ["none", *conditions],
        "runs": {
            run.name: {
                "condition": run.condition,
                "noisy_data": run.noisy_data,
                "episodes": len(records[run.name]),
                "plan": run.plan.to_json(),
            }
            for run in clean_runs + noisy_runs
        },
        "noisy_dataset": None
        if noisy_size is None
        else {"path": str(out / "data" / NOISY_DATASET), "transitions": noisy_size},
        "rows": [_json_safe(asdict(row)) for row in rows],
    }
    atomic_write_json(summary, payload)
    episodes = sum(len(r) for r in records.values())
    return NoiseOutcome(tuple(rows), noise_markdown(rows), summary, episodes, noisy_size, stage_s)


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as the strings ``inf`` / ``-inf`` / ``nan``, tuples as lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


@dataclass(frozen=True, slots=True)
class PipelineResult:
    """What :func:`run_pipeline` produced."""

    report: Path
    summary_json: Path
    wall_s: float
    stage_s: dict[str, float]
    dataset_sizes: dict[str, int]


def run_pipeline(
    cfg: ExperimentConfig,
    out: Path,
    progress: bool = True,
    config_path: str = "",
    address: str | None = None,
) -> PipelineResult:
    """Run (or resume) every stage of ``cfg`` in ``out``; returns the report's path.

    Collection and evaluation run on one Ray (:func:`rlselect.execution.ray_session`, which
    both stages join) with ``cfg.workers`` simulators: the cluster at ``address`` (or
    ``RAY_ADDRESS``), else an embedded local Ray started once for the run.
    :func:`check_resume` first: :class:`ResumeError` / ``EvalResumeError`` when ``out`` holds
    data, models or episodes made with other settings (nothing is written then)."""
    from rlselect.execution import Execution, ray_session

    out = Path(out)
    check_resume(cfg, out)  # before anything in OUT is written, and before Ray starts
    with ray_session(Execution(workers=cfg.workers, address=address)):
        return _run_stages(cfg, out, progress, config_path, address)


def _run_stages(
    cfg: ExperimentConfig, out: Path, progress: bool, config_path: str, address: str | None
) -> PipelineResult:
    """The stages of :func:`run_pipeline`, its resume checks made."""
    from rlselect.eval_summary import write_results
    from rlselect.evaluate import run_evaluation
    from rlselect.plots import write_plots
    from rlselect.report import ReportContext, report_figures, write_report

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_json(), indent=1), encoding="utf-8")
    t0 = time.perf_counter()
    stage_s: dict[str, float] = {}
    t = time.perf_counter()
    sizes = collect_stage(cfg, out, progress, modes=learned_agents(cfg))
    stage_s["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    checkpoints = train_stage(cfg, out, progress)
    stage_s["train"] = time.perf_counter() - t
    t = time.perf_counter()
    plan = eval_plan(cfg, checkpoints)
    eval_dir = out / "eval"
    report = run_evaluation(plan, eval_dir, workers=cfg.workers, address=address, progress=progress)
    if report.failed:
        raise RuntimeError(f"{len(report.failed)} evaluation episodes failed, e.g. {report.failed[0][1]}")
    summary, files = write_results(report.records, eval_dir, plan, extra={"config": cfg.to_json()})
    plots = write_plots(summary, eval_dir)
    stage_s["evaluate"] = time.perf_counter() - t
    noise = noise_stage(cfg, out, checkpoints, progress, address) if cfg.noise is not None else None
    if noise is not None:
        stage_s.update(noise.stage_s)
        if noise.noisy_size is not None:
            sizes[NOISY_DATASET] = noise.noisy_size
    wall = time.perf_counter() - t0
    e = cfg.evaluate
    facts: dict[str, str] = {
        "configuration": config_path or cfg.name,
        **dataset_facts(cfg.collect, sizes),
        **train_facts(out, checkpoints),
        "hyper-parameters": f"lr {cfg.train.lr:g}, {tau_text(cfg.train)}, batch {cfg.train.batch_size}, "
        f"gamma {cfg.train.gamma}, phi {cfg.train.phi_hidden}/{cfg.train.phi_out}, "
        f"rho {cfg.train.rho_hidden}/{cfg.train.rho_out}, FC {cfg.train.fc}/{cfg.train.fc}",
        "random suite": f"n in {list(e.n_values)}, {e.scenarios_per_n} scenarios each, "
        f"{e.episode_seconds:g} s episodes; random agent {e.random_runs} runs",
        "critical scenarios": ", ".join(e.critical) or "none",
        "tactical scenes": tactical_text(e),
        **({} if noise is None else noise_facts(cfg, out, noise.episodes, noise.noisy_size)),
        "episodes evaluated": str(len(report.records)),
        "wall time of this call": f"{wall:.0f} s ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in stage_s.items())
        + f"; {cfg.workers} workers, {os.cpu_count()} CPUs)",
    }
    context = ReportContext(
        title=f"AQL-MAP: {cfg.name}",
        facts=tuple(facts.items()),
        figures=report_figures(plots),
        notes=(
            "A critical scenario counts as *solved* when the ego reaches the scenario's goal distance "
            "without collision at an average speed at least 1 m/s above the speed of the slow traffic "
            "it starts in (rlselect.evaluate.SOLVED_MARGIN).",
        ),
    )
    extra = () if noise is None else (("Sensor noise", noise_section(noise.markdown, noise.rows)),)
    path = write_report(summary, out / "report.md", context, extra_sections=extra)
    return PipelineResult(path, files.summary_json, wall, stage_s, sizes)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect demo`` and ``python -m rlselect reproduce``."""
    parser.add_argument("--out", default=None, help="run directory (default runs/<config name>)")
    parser.add_argument(
        "--config", default=None, help="experiment JSON (demo default: rlselect/configs/demo.json)"
    )
    parser.add_argument("--workers", type=int, default=None, help="override the config's worker count")
    parser.add_argument(
        "--address",
        default=None,
        help="collect and evaluate on the Ray cluster at this address (default: $RAY_ADDRESS, else an "
        "embedded local Ray with the config's workers)",
    )
    parser.add_argument(
        "--agents",
        default=None,
        help="comma-separated agents to run instead of the config's evaluate.agents (e.g. "
        "random,greedy,sumo,options: a learned agent left out is neither collected nor trained)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the pipeline of ``demo`` / ``reproduce``; the last line printed is the report path."""
    command = getattr(args, "command", "demo")
    if args.config is None:
        if command == "reproduce":
            print("reproduce: error: --config is required (e.g. rlselect/configs/paper.json)")
            return 2
        args.config = str(CONFIG_DIR / "demo.json")
    try:
        cfg = load_config(args.config)
    except (OSError, ValueError, TypeError) as exc:
        print(f"{command}: error: {args.config}: {exc}")
        return 2
    data = cfg.to_json()
    if args.workers is not None:
        data["workers"] = args.workers
    if args.agents is not None:
        data["evaluate"]["agents"] = [a.strip() for a in args.agents.split(",") if a.strip()]
    try:  # the overrides go through the config's own checks
        cfg = config_from_dict(data)
    except (ValueError, TypeError) as exc:
        print(f"{command}: error: {args.config} with --workers / --agents: {exc}")
        return 2
    from rlselect.collect import CollectError
    from rlselect.dataset import DatasetError
    from rlselect.eval_checks import EvalResumeError

    out = Path(args.out) if args.out else Path("runs") / cfg.name
    try:
        result = run_pipeline(
            cfg,
            out,
            progress=not args.no_progress,
            config_path=str(args.config),
            address=getattr(args, "address", None),
        )
    except (ResumeError, EvalResumeError, CollectError, DatasetError) as exc:  # OUT it cannot resume
        print(f"{command}: error: {exc}")
        return 2
    stages = {k: round(v, 1) for k, v in result.stage_s.items()}
    info = {"wall_s": round(result.wall_s, 1), "stages_s": stages, "datasets": result.dataset_sizes}
    print(json.dumps({**info, "summary": str(result.summary_json)}))
    print(f"report: {result.report}")
    return 0
