"""Hyper-parameter search over the paper's Table I spaces: Optuna, random sampling, Hyperband.

The paper ran "over 500 random search runs ... using the Hyperband framework". Here each
trial draws its hyper-parameters with Optuna's ``RandomSampler`` from Table I's spaces
(:func:`suggest`), trains a fresh network with :class:`rlselect.trainer.Trainer` in
``reports`` equal segments of its step budget, and after every segment reports an
intermediate value to a ``HyperbandPruner`` (resource = gradient steps), which stops
unpromising trials early.

Objectives (``--objective``), both maximised:

* ``eval`` (default, the real objective): the mean average ego speed [m/s] of the current
  network driving a few seeded validation scenarios in SUMO (the paper's evaluation metric),
  in the tuning process itself (one SUMO per process).
* ``td`` (a cheap validation proxy, no SUMO): minus the mean squared double-Q Bellman error
  on a held-out 10 % of the transitions. It measures how well the network fits the data, not
  how well it drives, so use it for smoke runs and for ranking the learning rate / tau only.

Trials run as Ray tasks (:mod:`rlselect.execution`): ``--workers N`` trials at once on an
embedded local Ray, ``--address`` (or ``RAY_ADDRESS``) on a cluster, ``--workers 0`` one after
the other in this process. Every trial task opens the study's storage by its URL and runs one
trial (:func:`run_trial`); the ``HyperbandPruner`` reads the other trials' intermediate values
from that storage, so it prunes across workers. ``--storage`` takes any Optuna RDB URL; the
default is ``sqlite:///OUT/optuna.db`` (one machine; sqlite waits up to
:data:`SQLITE_TIMEOUT_S` for a lock), ``postgresql://user:pass@host/db`` serves a cluster.
Several ``python -m rlselect tune`` jobs with the same ``--storage`` and ``--study-name``
share one study (``load_if_exists``).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import torch

from rlselect.batch import TransitionTensors
from rlselect.dataset_errors import DatasetError
from rlselect.dataset_loader import load_tensors
from rlselect.execution import Execution, ExecutionConfigError, add_execution_arguments, ray_session
from rlselect.network import NetworkConfig
from rlselect.trainer import TrainConfig, Trainer, usable_indices
from rlselect.usage import InvalidSettingError, check_output_dir

LR_CHOICES: tuple[float, ...] = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
"""Table I: learning rate and tau in [1e-1, 1e-2, ..., 1e-6]."""
TAU_CHOICES: tuple[float, ...] = LR_CHOICES
FC_CHOICES: tuple[int, ...] = (50, 80, 100, 200, 300)
"""Table I: FC1 / FC2 width (both layers share it)."""
PHI_HIDDEN_RANGE: tuple[int, int, int] = (10, 100, 10)
"""(low, high, step) of phi's hidden width."""
PHI_OUT_RANGE: tuple[int, int, int] = (50, 130, 10)
RHO_HIDDEN_RANGE: tuple[int, int, int] = (50, 130, 10)
RHO_OUT_RANGE: tuple[int, int, int] = (10, 100, 10)
OBJECTIVES: tuple[str, ...] = ("eval", "td")
CLI_FLAGS: Mapping[str, str] = MappingProxyType(
    {"n_trials": "--trials", "dataset": "--data", "out_dir": "--out"}
)
"""``tune``'s flags whose name is not the :class:`TuneConfig` field's with dashes."""
SQLITE_TIMEOUT_S = 30.0
"""How long an sqlite storage waits for another process's lock [s] before it fails."""
DEFAULT_STORAGE_FILE = "optuna.db"
"""The sqlite file in ``out_dir`` that holds the study when no ``storage`` is given."""
TRIAL_RETRIES = 1
"""Ray's ``max_retries`` of a trial task whose worker died (the rerun is a new trial; the
dead one stays ``RUNNING`` in the study)."""


class TuneError(RuntimeError):
    """The tuning cannot run (e.g. its Optuna storage cannot be opened)."""


class TuneConfigError(InvalidSettingError):
    """An invalid :class:`TuneConfig` setting, worded with ``tune``'s flags by
    :meth:`command_line_message`."""

    owner = "TuneConfig"
    flags = CLI_FLAGS


@dataclass(frozen=True, slots=True)
class TuneConfig:
    """One tuning job (several jobs may share a study through ``storage``)."""

    dataset: str
    """Dataset directory (rlselect.dataset format)."""
    out_dir: str
    """Per-trial training directories go to ``out_dir/trial_<number>``."""
    mode: str = "options"
    """``options`` or ``highlevel``: which network the dataset trains."""
    n_trials: int = 20
    """Trials this job runs (in this process, or as Ray tasks)."""
    steps: int = 75_000
    """Step budget of a trial that is never pruned (Hyperband's max resource)."""
    reports: int = 5
    """Intermediate evaluations per trial (Hyperband's rungs live on these)."""
    objective: str = "eval"
    storage: str | None = None
    """Optuna RDB storage URL (``sqlite:///...``, ``postgresql://...``); None: an sqlite file
    ``out_dir/optuna.db`` (:func:`storage_url`)."""
    study_name: str = "aql-map"
    seed: int = 0
    """Sampler seed (combined with the trial number for the training seed)."""
    reduction_factor: int = 3
    batch_size: int = 64
    gamma: float = 0.99
    val_fraction: float = 0.1
    """Held-out share for the ``td`` objective."""
    eval_scenarios: tuple[tuple[int, int], ...] = ((20, 0), (40, 0), (60, 0))
    """(n vehicles, seed) of the ``eval`` objective's validation scenarios (not in the test suite)."""
    eval_seconds: float = 40.0
    """Simulated length of a validation episode [s]."""

    def __post_init__(self) -> None:
        # (ok, requirement with a {field} per setting involved, the settings involved)
        checks: tuple[tuple[bool, str, tuple[str, ...]], ...] = (
            (self.mode in ("options", "highlevel"), "{mode} must be options or highlevel", ("mode",)),
            (self.objective in OBJECTIVES, "{objective} must be " + " or ".join(OBJECTIVES), ("objective",)),
            (self.n_trials >= 0, "{n_trials} must be >= 0", ("n_trials",)),
            (self.steps >= 1, "{steps} must be >= 1", ("steps",)),
            (self.reports >= 1, "{reports} must be >= 1", ("reports",)),
            (self.reduction_factor >= 2, "{reduction_factor} must be >= 2", ("reduction_factor",)),
            (self.batch_size >= 1, "{batch_size} must be >= 1", ("batch_size",)),
            (0.0 <= self.gamma <= 1.0, "{gamma} must be in [0, 1]", ("gamma",)),
            (0.0 < self.val_fraction < 1.0, "{val_fraction} must be in (0, 1)", ("val_fraction",)),
            (
                math.isfinite(self.eval_seconds) and self.eval_seconds > 0,
                "{eval_seconds} must be > 0",
                ("eval_seconds",),
            ),
            (
                self.objective != "eval" or len(self.eval_scenarios) > 0,
                "{objective} eval needs {eval_scenarios}",
                ("objective", "eval_scenarios"),
            ),
        )
        for ok, requirement, names in checks:
            if not ok:
                raise TuneConfigError(requirement, {n: getattr(self, n) for n in names})


@dataclass(frozen=True, slots=True)
class TuneResult:
    """The study after this job."""

    study_name: str
    n_trials: int
    """Trials in the study (all jobs)."""
    n_complete: int
    n_pruned: int
    best_value: float | None
    best_params: dict[str, Any]
    n_failed: int = 0
    """Trials in the study that raised (state ``FAIL``)."""
    errors: tuple[str, ...] = ()
    """The first line of the error of every trial task of this job that failed (on Ray)."""


def suggest(trial: Any) -> dict[str, Any]:
    """Draw one point of Table I's search space from an ``optuna.Trial``."""
    return {
        "lr": trial.suggest_categorical("lr", list(LR_CHOICES)),
        "tau": trial.suggest_categorical("tau", list(TAU_CHOICES)),
        "phi_hidden": trial.suggest_int("phi_hidden", *PHI_HIDDEN_RANGE[:2], step=PHI_HIDDEN_RANGE[2]),
        "phi_out": trial.suggest_int("phi_out", *PHI_OUT_RANGE[:2], step=PHI_OUT_RANGE[2]),
        "rho_hidden": trial.suggest_int("rho_hidden", *RHO_HIDDEN_RANGE[:2], step=RHO_HIDDEN_RANGE[2]),
        "rho_out": trial.suggest_int("rho_out", *RHO_OUT_RANGE[:2], step=RHO_OUT_RANGE[2]),
        "fc": trial.suggest_categorical("fc", list(FC_CHOICES)),
    }


def train_config_for(params: dict[str, Any], cfg: TuneConfig, seed: int, gap_dim: int = 5) -> TrainConfig:
    """The :class:`TrainConfig` of one trial's hyper-parameters; ``gap_dim``: features per gap of
    the data (5, or 6 with ``HighwayConfig.gap_speed_feature``)."""
    network = NetworkConfig(
        mode=cfg.mode,
        gap_dim=gap_dim,
        phi_hidden=int(params["phi_hidden"]),
        phi_out=int(params["phi_out"]),
        rho_hidden=int(params["rho_hidden"]),
        rho_out=int(params["rho_out"]),
        head_hidden=(int(params["fc"]), int(params["fc"])),
    )
    return TrainConfig(
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        lr=float(params["lr"]),
        tau=float(params["tau"]),
        seed=seed,
        log_every=max(1, min(100, cfg.steps // max(1, cfg.reports))),
        checkpoint_every=max(1, cfg.steps),
        network=network,
    )


def split_validation(
    data: TransitionTensors, fraction: float, seed: int
) -> tuple[TransitionTensors, TransitionTensors]:
    """(train, validation) split of ``data``; ``fraction`` of the rows (at least 1) held out."""
    n = data.size
    n_val = max(1, round(n * fraction))
    if n_val >= n:
        raise ValueError(f"dataset of {n} transitions is too small to hold out {n_val}")
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    return data.index(perm[n_val:]), data.index(perm[:n_val])


def bellman_error(trainer: Trainer, data: TransitionTensors, batch: int = 4096) -> float:
    """Mean squared Bellman error (the trainer's targets) of ``trainer``'s networks on ``data``."""
    total, count = 0.0, 0
    trainer.online.eval()
    with torch.no_grad():
        for start in range(0, data.size, batch):
            idx = torch.arange(start, min(start + batch, data.size))
            b = data.index(idx)
            y = trainer.targets(b)
            q = trainer.online(b.obs).gather(1, b.action.unsqueeze(1)).squeeze(1)
            err = (q - y) ** 2
            total += float(err.sum())
            count += int(err.numel())
    trainer.online.train()
    return total / max(1, count)


def evaluate_checkpoint_speed(checkpoint: Path, cfg: TuneConfig, work_dir: Path) -> float:
    """Mean average speed [m/s] of the checkpoint's agent on ``cfg.eval_scenarios`` (SUMO, in process)."""
    from rlselect.eval_episode import run_unit_in_sim
    from rlselect.eval_plan import EvalPlan, EvalUnit, ScenarioRef

    agent = "options" if cfg.mode == "options" else "highlevel"
    plan = EvalPlan(agents=(agent,), episode_seconds=cfg.eval_seconds, critical=())
    cache: dict[str, Any] = {}
    speeds = []
    try:
        for n, seed in cfg.eval_scenarios:
            sc = ScenarioRef(f"val_n{n}_s{seed}", "random", n, 10_000_000 + seed)
            rec = run_unit_in_sim(EvalUnit(agent, 0, sc, str(checkpoint)), plan, cache)
            speeds.append(rec.avg_speed)
    finally:
        for v in cache.values():
            close = getattr(v, "close", None)
            if callable(close):
                close()
    return float(sum(speeds) / len(speeds))


def make_objective(cfg: TuneConfig, data: TransitionTensors) -> Callable[[Any], float]:
    """The Optuna objective of ``cfg`` over ``data`` (the whole dataset, in memory)."""
    import optuna

    train_data, val_data = split_validation(data, cfg.val_fraction, cfg.seed)
    if cfg.objective == "eval":
        train_data = data  # the validation is driving, not held-out transitions
    usable_indices(train_data)  # ValueError now, not in the first trial, if nothing is trainable

    def objective(trial: optuna.Trial) -> float:
        params = suggest(trial)
        seed = cfg.seed * 100_003 + trial.number
        tcfg = train_config_for(params, cfg, seed, int(train_data.obs.gaps.shape[-1]))
        trial_dir = Path(cfg.out_dir) / f"trial_{trial.number:04d}"
        trainer = Trainer(tcfg, train_data, out_dir=trial_dir)
        value = -math.inf
        for r in range(1, cfg.reports + 1):
            step = max(1, round(cfg.steps * r / cfg.reports))
            result = trainer.train(steps=step, progress=False)
            if cfg.objective == "td":
                value = -bellman_error(trainer, val_data)
            else:
                assert result.checkpoint is not None
                value = evaluate_checkpoint_speed(result.checkpoint, cfg, trial_dir)
            if not math.isfinite(value):
                raise optuna.TrialPruned(f"non-finite objective at step {step}")
            trial.report(value, step)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at step {step}")
        return value

    return objective


def storage_url(cfg: TuneConfig) -> str:
    """The study's storage URL: ``cfg.storage``, else ``sqlite:///<out_dir>/optuna.db``. An sqlite
    file path is made absolute, so that every worker process opens the same file."""
    url = cfg.storage if cfg.storage is not None else f"sqlite:///{Path(cfg.out_dir) / DEFAULT_STORAGE_FILE}"
    prefix = "sqlite:///"
    if url.startswith(prefix) and url[len(prefix) :] not in ("", ":memory:"):
        return prefix + str(Path(url[len(prefix) :]).expanduser().absolute())
    return url


def open_storage(cfg: TuneConfig) -> Any:
    """The Optuna storage of :func:`storage_url` (an sqlite one waits :data:`SQLITE_TIMEOUT_S`
    for a lock; the default one's directory is created).

    Raises :class:`TuneError` naming the URL if it cannot be opened (a malformed URL, an
    unknown dialect, a missing driver, an unreachable database).
    """
    import optuna

    url = storage_url(cfg)
    engine: dict[str, Any] = {}
    if url.startswith("sqlite"):
        engine["connect_args"] = {"timeout": SQLITE_TIMEOUT_S}
    if cfg.storage is None:
        Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    try:
        return optuna.storages.get_storage(optuna.storages.RDBStorage(url, engine_kwargs=engine))
    except Exception as exc:  # sqlalchemy's ArgumentError, NoSuchModuleError, OperationalError, ...
        text = str(exc).strip().splitlines()
        reason = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
        raise TuneError(f"Optuna storage {url!r} cannot be opened ({reason})") from exc


def load_data(cfg: TuneConfig) -> TransitionTensors:
    """The dataset of ``cfg`` (its mode and discount checked); :class:`DatasetError` otherwise."""
    return load_tensors(Path(cfg.dataset), mode=cfg.mode, gamma=cfg.gamma)


def make_pruner(cfg: TuneConfig) -> Any:
    """The study's ``HyperbandPruner``: resource = gradient steps, one rung per report."""
    import optuna

    return optuna.pruners.HyperbandPruner(
        min_resource=max(1, cfg.steps // cfg.reports),
        max_resource=cfg.steps,
        reduction_factor=cfg.reduction_factor,
    )


def trial_sampler_seed(cfg: TuneConfig, index: int) -> int:
    """Seed of the ``RandomSampler`` of the ``index``-th trial of a study (0: the first trial of
    the study's first job): a joining job or a trial task never replays another's draws."""
    return cfg.seed if index == 0 else cfg.seed * 1_000_003 + index


def prepare_study(
    cfg: TuneConfig, data: TransitionTensors, storage: Any = None
) -> tuple[Any, Callable[[Any], float]]:
    """Create or join the study of ``cfg`` and build its objective, before any trial: every
    mistake in ``cfg`` and ``data`` that can be found without training shows here.

    ``storage``: :func:`open_storage`'s, if already opened. Returns ``(study, objective)``.
    Raises :class:`TuneError` (storage) or ``ValueError`` (data too small, nothing trainable).
    """
    import optuna

    objective = make_objective(cfg, data)
    if storage is None:
        storage = open_storage(cfg)
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    study = optuna.create_study(
        study_name=cfg.study_name,
        storage=storage,
        load_if_exists=True,
        direction="maximize",
        sampler=optuna.samplers.RandomSampler(seed=cfg.seed),
        pruner=make_pruner(cfg),
    )
    if study.trials:
        # A job joining a shared study must not replay the draws of the jobs before it.
        study = optuna.load_study(
            study_name=cfg.study_name,
            storage=storage,
            sampler=optuna.samplers.RandomSampler(seed=trial_sampler_seed(cfg, len(study.trials))),
            pruner=make_pruner(cfg),
        )
    study.set_user_attr("tune_config", json.loads(json.dumps(asdict(cfg), default=str)))
    return study, objective


def run_trial(cfg: TuneConfig, data: TransitionTensors, sampler_seed: int) -> None:
    """One trial of the study of ``cfg``, opened by its storage URL: the body of a Ray task.

    The trial draws its hyper-parameters with a ``RandomSampler`` seeded by ``sampler_seed``
    and reports to the study's ``HyperbandPruner``, which prunes on every trial in the storage.
    An objective that raises marks the trial ``FAIL`` and raises here.
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(
        study_name=cfg.study_name,
        storage=open_storage(cfg),
        sampler=optuna.samplers.RandomSampler(seed=sampler_seed),
        pruner=make_pruner(cfg),
    )
    study.optimize(make_objective(cfg, data), n_trials=1)


def for_workers(cfg: TuneConfig) -> TuneConfig:
    """``cfg`` with the paths a worker process opens made absolute (its working directory may
    be another): the trials' ``out_dir`` and the storage URL."""
    return replace(cfg, out_dir=str(Path(cfg.out_dir).absolute()), storage=storage_url(cfg))


def _run_trials_on_ray(
    ray: Any, cfg: TuneConfig, data: TransitionTensors, first: int, workers: int, progress: bool
) -> list[str]:
    """``cfg.n_trials`` trial tasks (:func:`run_trial`), at most ``workers`` at once; the error
    text of every trial task that failed. ``first``: trials in the study before this job."""
    from tqdm import tqdm

    task = ray.remote(num_cpus=1, max_retries=TRIAL_RETRIES)(run_trial)
    shared = for_workers(cfg)
    data_ref = ray.put(data)
    todo = deque(range(cfg.n_trials))
    in_flight: list[Any] = []
    errors: list[str] = []
    with tqdm(total=cfg.n_trials, desc="tune", unit="trial", disable=not progress, dynamic_ncols=True) as bar:
        try:
            while todo or in_flight:
                while todo and len(in_flight) < workers:
                    in_flight.append(
                        task.remote(shared, data_ref, trial_sampler_seed(cfg, first + todo.popleft()))
                    )
                (ref,), _ = ray.wait(in_flight, num_returns=1)
                in_flight.remove(ref)
                try:
                    ray.get(ref)
                except ray.exceptions.RayError as exc:
                    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
                    errors.append(
                        f"{type(exc).__name__}: {lines[-1].strip()}" if lines else type(exc).__name__
                    )
                bar.update(1)
        finally:
            for ref in in_flight:
                ray.cancel(ref, force=True)
    return errors


def run_tuning(
    cfg: TuneConfig,
    data: TransitionTensors | None = None,
    progress: bool = False,
    execution: Execution | None = None,
) -> TuneResult:
    """Create or join the study of ``cfg`` and run ``cfg.n_trials`` trials; ``execution``
    (default: in this process) says where (:func:`optimize`)."""
    if data is None:
        data = load_data(cfg)
    study, objective = prepare_study(cfg, data)
    return optimize(cfg, study, objective, progress, execution=execution, data=data)


def optimize(
    cfg: TuneConfig,
    study: Any,
    objective: Callable[[Any], float],
    progress: bool = False,
    execution: Execution | None = None,
    data: TransitionTensors | None = None,
) -> TuneResult:
    """Run ``cfg.n_trials`` trials of :func:`prepare_study`'s ``study`` and ``objective``; writes
    ``out_dir/tune_result.json``.

    In process (``execution`` None or ``workers`` 0) the trials run one after the other and an
    objective's exception propagates. On Ray every trial is a task on ``data`` (required
    there) that opens the storage by its URL; a trial that raises is counted in
    :attr:`TuneResult.n_failed` and the others go on.
    """
    import optuna

    errors: list[str] = []
    if execution is None or execution.in_process:
        study.optimize(objective, n_trials=cfg.n_trials, show_progress_bar=progress)
    else:
        if data is None:
            raise ValueError("optimize: trials on Ray need the data")
        with ray_session(execution) as ray:
            errors = _run_trials_on_ray(ray, cfg, data, len(study.trials), execution.workers, progress)
        study = optuna.load_study(study_name=cfg.study_name, storage=open_storage(cfg))
    return write_result(cfg, study, errors)


def write_result(cfg: TuneConfig, study: Any, errors: Sequence[str] = ()) -> TuneResult:
    """The :class:`TuneResult` of ``study``, also written to ``out_dir/tune_result.json``."""
    import optuna

    states = [t.state for t in study.trials]
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.value if t.value is not None else -math.inf, default=None)
    result = TuneResult(
        study_name=cfg.study_name,
        n_trials=len(states),
        n_complete=len(complete),
        n_pruned=sum(1 for s in states if s == optuna.trial.TrialState.PRUNED),
        best_value=None if best is None else best.value,
        best_params={} if best is None else dict(best.params),
        n_failed=sum(1 for s in states if s == optuna.trial.TrialState.FAIL),
        errors=tuple(errors),
    )
    (Path(cfg.out_dir) / "tune_result.json").write_text(json.dumps(asdict(result), indent=1, default=str))
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``python -m rlselect tune``."""
    d = TuneConfig(dataset="", out_dir="")
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--out", required=True, help="directory for the trials' training runs")
    parser.add_argument("--mode", choices=("options", "highlevel"), default=d.mode)
    parser.add_argument("--trials", type=int, default=d.n_trials, help="trials this job runs")
    parser.add_argument("--steps", type=int, default=d.steps, help="max gradient steps of a trial")
    parser.add_argument("--reports", type=int, default=d.reports, help="intermediate values per trial")
    parser.add_argument("--objective", choices=OBJECTIVES, default=d.objective)
    parser.add_argument(
        "--storage",
        default=None,
        help=f"Optuna RDB storage URL (default sqlite:///OUT/{DEFAULT_STORAGE_FILE}; a cluster: postgresql://...)",
    )
    parser.add_argument("--study-name", default=d.study_name)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--eval-seconds", type=float, default=d.eval_seconds)
    add_execution_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> TuneConfig:
    """The :class:`TuneConfig` of parsed CLI arguments."""
    return TuneConfig(
        dataset=args.data,
        out_dir=args.out,
        mode=args.mode,
        n_trials=args.trials,
        steps=args.steps,
        reports=args.reports,
        objective=args.objective,
        storage=args.storage,
        study_name=args.study_name,
        seed=args.seed,
        eval_seconds=args.eval_seconds,
    )


def with_steps(cfg: TuneConfig, steps: int) -> TuneConfig:
    """``cfg`` with another step budget."""
    return replace(cfg, steps=steps)


def run(args: argparse.Namespace) -> int:
    """``python -m rlselect tune`` from parsed arguments (the CLI registry's entry point)."""
    try:
        cfg = config_from_args(args)
        execution = Execution(workers=args.workers, address=getattr(args, "address", None))
        check_output_dir(cfg.out_dir)
        storage = open_storage(cfg) if cfg.storage is not None else None  # a given URL: before the data
        data = load_data(cfg)
        study, objective = prepare_study(cfg, data, storage)
    except (TuneConfigError, ExecutionConfigError) as exc:
        print(f"tune: error: {exc.command_line_message()}")
        return 2
    except (TuneError, DatasetError, ValueError) as exc:  # ValueError: rlselect.usage.UsageError, tiny data
        print(f"tune: error: {exc}")
        return 2
    result = optimize(cfg, study, objective, progress=not args.no_progress, execution=execution, data=data)
    print(json.dumps(asdict(result), indent=1, default=str))
    for error in result.errors:
        print(f"tune: a trial failed: {error}")
    return 1 if result.errors else 0
