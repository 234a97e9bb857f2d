"""Resume checks of the pipeline: whether the datasets, models and evaluated episodes stored in a
run directory were made with the settings of the config that would reuse them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rlselect.eval_checks import is_int
from rlselect.pipeline_jobs import (
    TrainJob,
    checkpoints_of,
    eval_plan,
    gap_dim_of,
    noise_runs,
    noisy_train_jobs,
    train_config,
    train_jobs,
)
from rlselect.pipeline_settings import ExperimentConfig


class ResumeError(ValueError):
    """``OUT`` holds data or models made with other settings than the config's (a resume would
    reuse them): refused before anything runs or is written."""


def collect_conflict(config: Any) -> str | None:
    """Why the dataset in ``config.out`` cannot be resumed by ``config`` (a
    :class:`rlselect.collect.CollectConfig`), or None: the comparison ``collect`` makes before it
    collects (:func:`rlselect.collect.settings_conflict`)."""
    from rlselect.collect import settings_conflict
    from rlselect.dataset import DatasetError, read_metadata

    root = Path(config.out)
    try:
        metadata = read_metadata(root)
    except (OSError, ValueError, DatasetError) as exc:
        return f"{root}: its metadata.json cannot be read ({exc})"
    return settings_conflict(config, metadata) if metadata else None


_UNCOMPARED_TRAIN_KEYS = ("log_every", "checkpoint_every", "num_threads")
"""TrainConfig fields that do not change the trained model (logging, checkpoint period, threads)."""


def _train_settings(job: TrainJob, gap_dim: int) -> tuple[dict[str, Any], dict[str, Any]] | str | None:
    """The settings of the model in ``job.out`` (its stored ``config.json``; fields added since
    count as their defaults) and of the :class:`TrainConfig` the job trains with, flat
    (``network.<field>``), as far as they make the model: None without a stored model, a message
    if it cannot be read. An ``"auto"`` value offset, read from the data, is not compared; a
    stored ``steps`` up to the job's is not a difference (``train_job`` resumes the model to
    more steps), a larger one is (a model is not trained back to fewer)."""
    from rlselect.network import NetworkConfig
    from rlselect.train_config import TrainConfig

    path = Path(job.out) / "config.json"
    if not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        old = {**TrainConfig().to_dict(), **stored}
        old["network"] = {**NetworkConfig().to_dict(), **stored.get("network", {})}
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        return f"{path} cannot be read ({exc})"
    offset = job.stage.options_value_offset if job.mode == "options" else 0.0
    new = train_config(job, gap_dim, 0.0 if isinstance(offset, str) else float(offset)).to_dict()
    if isinstance(offset, str):
        new["network"]["value_offset"] = old["network"].get("value_offset")
    if is_int(old.get("steps")) and old["steps"] <= new["steps"]:
        old["steps"] = new["steps"]

    def flat(d: Mapping[str, Any]) -> dict[str, Any]:
        out = {k: v for k, v in d.items() if k != "network" and k not in _UNCOMPARED_TRAIN_KEYS}
        out.update({f"network.{k}": v for k, v in d["network"].items()})
        return json.loads(json.dumps(out))  # tuples as lists, as stored

    return flat(old), flat(new)


def train_conflict(job: TrainJob, gap_dim: int) -> str | None:
    """Why the model in ``job.out`` does not match ``job`` (:func:`_train_settings`), or None."""
    from rlselect.collect import settings_difference

    settings = _train_settings(job, gap_dim)
    if settings is None or isinstance(settings, str):
        return settings
    return settings_difference(f"{job.out} was trained", *settings)


def train_conflicts(cfg: ExperimentConfig, jobs: Sequence[TrainJob], out: Path) -> list[str]:
    """:func:`train_conflict` of every job, the models with the same difference in one clause
    (``"10 models under OUT/train (e.g. OUT/train/options/seed_0) were trained with other
    settings (lr): ..."``)."""
    from rlselect.collect import settings_difference

    problems: list[str] = []
    groups: dict[str, list[tuple[TrainJob, tuple[dict[str, Any], dict[str, Any]]]]] = {}
    for job in jobs:
        settings = _train_settings(job, gap_dim_of(cfg, job.mode))
        if isinstance(settings, str):
            problems.append(settings)
        elif settings is not None:
            difference = settings_difference("", *settings)
            if difference is not None:
                groups.setdefault(difference, []).append((job, settings))
    for members in groups.values():
        (first, settings), count = members[0], len(members)
        what = (
            f"{first.out} was"
            if count == 1
            else f"{count} models under {out / 'train'} (e.g. {first.out}) were"
        )
        problems.append(str(settings_difference(f"{what} trained", *settings)))
    return problems


def check_stored_outputs(cfg: ExperimentConfig, out: Path, datasets: Mapping[str, Any]) -> None:
    """:class:`ResumeError` (or ``rlselect.evaluate.EvalResumeError``) when ``out`` holds a
    dataset, a model or evaluated episodes that ``cfg`` would reuse although they were made with
    other settings; reads only small files, so it runs before any stage (and before
    ``OUT/config.json`` is rewritten). ``datasets``: the :class:`rlselect.collect.CollectConfig`
    of every dataset the run collects, by name (``rlselect.pipeline.check_resume`` passes the
    learned agents' and the noisy options dataset's, as its collection stages run them).

    A model stored with fewer ``train.steps`` is fine (it is trained on to the config's), but
    episodes evaluated with its checkpoint are refused up front: that checkpoint will change,
    and the evaluation would refuse them only after the training. A model stored with more
    steps is refused (:func:`_train_settings`); models with the same difference are named in
    one clause (:func:`train_conflicts`). The noise runs' stored units (``OUT/noise/<run>``)
    are checked like the main evaluation's: a noise setting that changes an episode (the
    condition's sensor overrides, a checkpoint) is refused, one that adds units is not."""
    from rlselect.collect import kept_as_collected, prefix_end
    from rlselect.dataset import DatasetError, read_manifest
    from rlselect.eval_checks import check_resume as check_eval_resume

    problems: list[str] = []
    main_jobs, noisy_jobs = train_jobs(cfg, out), noisy_train_jobs(cfg, out)
    jobs = main_jobs + noisy_jobs
    for config in datasets.values():
        conflict = collect_conflict(config)
        if conflict is not None:
            problems.append(conflict)
            continue
        root = Path(config.out)
        trained = [j.out for j in jobs if Path(j.data) == root and (Path(j.out) / "config.json").is_file()]
        if trained and (root / "manifest.json").is_file():
            try:
                manifest = read_manifest(root)
            except (DatasetError, OSError, ValueError) as exc:
                problems.append(f"{root}: {exc}")
                continue
            extends = prefix_end(manifest, config.transitions) is None
            if extends and not kept_as_collected(root, manifest, config.transitions):
                problems.append(
                    f"{root} does not hold the episode prefix of {config.transitions} transitions "
                    f"({manifest.total} in {len(manifest.chunks)} episodes): collect would add episodes, "
                    f"but {trained[0]} was trained on the dataset as it is"
                )
    problems += train_conflicts(cfg, jobs, out)
    if problems:
        raise ResumeError(
            f"{out} cannot be resumed with this config: {'; '.join(problems)}; use another --out"
        )
    further = [  # checkpoints train_stage changes: models resumed to cfg.train.steps
        str(Path(job.out) / "checkpoints" / "last.pt")
        for job in jobs
        if (Path(job.out) / "checkpoints" / "last.pt").is_file()
        and not model_done(Path(job.out), cfg.train.steps)
    ]
    checkpoints = checkpoints_of(main_jobs)
    check_eval_resume(eval_plan(cfg, checkpoints), out / "eval", trained_further=further)
    noisy = checkpoints_of(noisy_jobs).get("options", [])
    for run in noise_runs(cfg, checkpoints, noisy):
        check_eval_resume(run.plan, out / "noise" / run.name, trained_further=further)


def model_done(run_dir: Path, steps: int) -> bool:
    """True when ``run_dir`` holds a finished run of at least ``steps`` steps with its checkpoint
    (:func:`check_stored_outputs` refuses a model stored with more steps than a config asks for)."""
    result = run_dir / "result.json"
    if not result.is_file() or not (run_dir / "checkpoints" / "last.pt").is_file():
        return False
    try:
        return int(json.loads(result.read_text())["step"]) >= steps
    except (ValueError, KeyError, OSError):
        return False
