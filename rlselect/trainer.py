"""``python -m rlselect train``: train the Q-network on a dataset (paper Algorithm 1).

The training itself lives in modules by job; their public names are importable from here too:
:mod:`rlselect.train_config` (:class:`TrainConfig`), :mod:`rlselect.train_data` (transforms and
facts of the training rows), :mod:`rlselect.train_checkpoint` (checkpoint format and loading),
:mod:`rlselect.train_loop` (:class:`Trainer`, the loop of Algorithm 1, and
:func:`resume_trainer`).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from rlselect.batch import TransitionTensors
from rlselect.network import NetworkConfig
from rlselect.targets import TARGET_POLICIES
from rlselect.train_checkpoint import CHECKPOINT_FORMAT as CHECKPOINT_FORMAT
from rlselect.train_checkpoint import CHECKPOINT_KEYS as CHECKPOINT_KEYS
from rlselect.train_checkpoint import CheckpointError as CheckpointError
from rlselect.train_checkpoint import load_checkpoint as load_checkpoint
from rlselect.train_config import LOSSES as LOSSES
from rlselect.train_config import TrainConfig as TrainConfig
from rlselect.train_config import with_mode as with_mode
from rlselect.train_data import ASSOCIATION_COLUMN as ASSOCIATION_COLUMN
from rlselect.train_data import commit_order as commit_order
from rlselect.train_data import data_change_penalty as data_change_penalty
from rlselect.train_data import data_discount as data_discount
from rlselect.train_data import data_fingerprint as data_fingerprint
from rlselect.train_data import data_value_offset as data_value_offset
from rlselect.train_data import dead_end_truncations as dead_end_truncations
from rlselect.train_data import option_discount_sum as option_discount_sum
from rlselect.train_data import paper_gap_features as paper_gap_features
from rlselect.train_data import parse_value_offset as parse_value_offset
from rlselect.train_data import recorded_env_setting as recorded_env_setting
from rlselect.train_data import rediscount_options as rediscount_options
from rlselect.train_data import shift_change_penalty as shift_change_penalty
from rlselect.train_data import usable_indices as usable_indices
from rlselect.train_loop import LOG_COLUMNS as LOG_COLUMNS
from rlselect.train_loop import Resumed as Resumed
from rlselect.train_loop import StepStats as StepStats
from rlselect.train_loop import Trainer as Trainer
from rlselect.train_loop import TrainResult as TrainResult
from rlselect.train_loop import resume_trainer as resume_trainer

# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m rlselect train``."""
    d = TrainConfig()
    parser.add_argument("--data", required=True, nargs="+",
                        help="dataset directory (from `collect`); several of one mode join")  # fmt: skip
    parser.add_argument("--out", required=True, help="run directory (logs, checkpoints)")
    parser.add_argument("--mode", choices=["options", "highlevel"], default=None,
                        help="network variant (default: the dataset's mode)")  # fmt: skip
    parser.add_argument("--steps", type=int, default=d.steps)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--gamma", type=float, default=d.gamma)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--tau", type=float, default=d.tau)
    parser.add_argument("--loss", choices=LOSSES, default=d.loss)
    parser.add_argument("--huber-delta", type=float, default=d.huber_delta)
    parser.add_argument("--grad-clip", type=float, default=None)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--log-every", type=int, default=d.log_every)
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    parser.add_argument("--threads", type=int, default=d.num_threads, help="torch threads")
    parser.add_argument("--fc", type=int, nargs="+", default=list(d.network.head_hidden),
                        help="Q-head hidden sizes (Table I: 100 100)")  # fmt: skip
    parser.add_argument("--phi", type=int, nargs=2, default=[d.network.phi_hidden, d.network.phi_out],
                        metavar=("HIDDEN", "OUT"))  # fmt: skip
    parser.add_argument("--rho", type=int, nargs=2, default=[d.network.rho_hidden, d.network.rho_out],
                        metavar=("HIDDEN", "OUT"))  # fmt: skip
    parser.add_argument("--dueling", action="store_true",
                        help="options network: q = V(s) + A(s, g) - mean A (extension)")  # fmt: skip
    parser.add_argument("--planner-prior", type=float, default=d.network.planner_prior, metavar="W",
                        help="add W * min(1, v_g / v_des) to q (needs the speed feature)")  # fmt: skip
    parser.add_argument("--value-offset", default="0", metavar="V",
                        help="add V to every q, or 'auto': mean reward / (1 - gamma) of the data, "
                        "the mean label of rollout labels (extension; 0 = paper)")  # fmt: skip
    parser.add_argument("--change-penalty", type=float, default=None, metavar="P",
                        help="options: train with action-change penalty P (extension)")  # fmt: skip
    parser.add_argument("--rediscount", action="store_true",
                        help="re-discount the option rewards to --gamma (extension)")  # fmt: skip
    parser.add_argument("--target-policy", choices=TARGET_POLICIES, default=d.target_policy,
                        help="bootstrap with max q (paper) or evaluate the greedy agent (extension, "
                        "needs the speed feature)")  # fmt: skip
    parser.add_argument("--paper-gap-features", action="store_true",
                        help="train on the paper's 5 gap features (drop a planned-speed column)")  # fmt: skip
    parser.add_argument("--keep-dead-end-truncations", action="store_true",
                        help="also train on time-limit cuts whose s' proposes nothing (y = r)")  # fmt: skip
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoints/last.pt if it exists")  # fmt: skip
    parser.add_argument("--no-verify", action="store_true", help="skip the chunk checksums")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``train`` from parsed arguments; prints a JSON summary."""
    from rlselect.dataset_errors import DatasetError
    from rlselect.dataset_loader import load_tensors
    from rlselect.dataset_metadata import read_metadata
    from rlselect.usage import check_output_dir

    roots = [Path(d) for d in args.data]
    try:
        check_output_dir(args.out)
        check_gamma = None if args.rediscount else args.gamma
        data = load_tensors(roots, verify=not args.no_verify, mode=args.mode, gamma=check_gamma)
        if args.paper_gap_features:
            data = paper_gap_features(data)
        mode = args.mode or str(read_metadata(roots[0]).get("mode", "options"))  # one mode, checked
        shift = 0.0 if args.change_penalty is None else args.change_penalty - data_change_penalty(roots)
        data_gamma = data_discount(roots) if args.rediscount else None
    except (DatasetError, ValueError) as exc:
        print(f"train: error: {exc}")
        return 2

    def build(rows: TransitionTensors) -> Trainer:
        offset = parse_value_offset(
            args.value_offset, rows, args.gamma if data_gamma is None else data_gamma, args.gamma
        )
        network = NetworkConfig(
            mode=mode,
            gap_dim=int(rows.obs.gaps.shape[-1]),  # 5 (paper) or 6 (HighwayConfig.gap_speed_feature)
            phi_hidden=args.phi[0],
            phi_out=args.phi[1],
            rho_hidden=args.rho[0],
            rho_out=args.rho[1],
            head_hidden=tuple(args.fc),
            dueling=bool(args.dueling),
            planner_prior=float(args.planner_prior),
            value_offset=offset,
        )
        config = TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            gamma=args.gamma,
            lr=args.lr,
            tau=args.tau,
            loss=args.loss,
            huber_delta=args.huber_delta,
            grad_clip=args.grad_clip,
            seed=args.seed,
            log_every=args.log_every,
            checkpoint_every=args.checkpoint_every,
            num_threads=args.threads,
            drop_dead_end_truncations=not args.keep_dead_end_truncations,
            change_penalty_shift=shift,
            data_gamma=data_gamma,
            target_policy=args.target_policy,
            network=network,
        )
        return Trainer(config, rows, out_dir=Path(args.out))

    try:
        trainer = build(data)
    except ValueError as exc:  # a bad size, value offset or an extension the data cannot feed
        print(f"train: error: {exc}")
        return 2
    last = trainer.checkpoint_dir / "last.pt" if trainer.checkpoint_dir else None
    if last is not None and last.exists() and not args.resume:
        print(f"train: error: {last} exists; pass --resume to continue or use another --out")
        return 2
    resumed = False
    if args.resume:
        try:
            trainer, resumed, note = resume_trainer(trainer, build, data, roots)
        except (CheckpointError, DatasetError, ValueError) as exc:
            print(f"train: error: {exc}")
            return 2
        if note is not None:
            print(f"train: note: {note}")
    result = trainer.train(progress=not args.no_progress)
    summary = asdict(result)
    summary["checkpoint"] = None if result.checkpoint is None else str(result.checkpoint)
    summary["resumed"] = resumed
    summary["transitions"] = data.size
    print(json.dumps(summary))
    return 0
