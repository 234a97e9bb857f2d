"""``python -m rlselect <command>``: one argparse CLI whose subcommands live in their modules.

A subcommand is a module with ``add_arguments(parser)`` and ``run(args) -> int``; adding one
is one line in :data:`COMMANDS`. Modules are imported only when their command runs (or when
``--help`` lists them), so ``collect`` never imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NamedTuple


class Command(NamedTuple):
    """A subcommand: its name, the module that implements it, a one-line help."""

    name: str
    module: str
    """Module with ``add_arguments(parser: argparse.ArgumentParser) -> None`` and
    ``run(args: argparse.Namespace) -> int``."""
    help: str


COMMANDS: tuple[Command, ...] = (
    Command("collect", "rlselect.collect", "collect a transition dataset in SUMO (parallel)"),
    Command("train", "rlselect.trainer", "train the Q-network on a dataset (Algorithm 1)"),
    Command("verify", "rlselect.dataset", "check a dataset's chunks against its manifest (sha256)"),
    # further commands, one line each:
    Command(
        "evaluate", "rlselect.evaluate", "evaluate agents on the paper's scenarios (Ray tasks, resumable)"
    ),
    Command(
        "report", "rlselect.report", "re-aggregate an evaluation directory's stored episodes: tables, figures"
    ),
    Command("tune", "rlselect.tune", "Optuna + Hyperband search over Table I's spaces (trials as Ray tasks)"),
    Command("demo", "rlselect.pipeline", "small end-to-end pipeline: collect, train, evaluate, plot, report"),
    Command("reproduce", "rlselect.pipeline", "the paper-scale experiment from a JSON config (resumable)"),
)


def build_parser(commands: Sequence[Command] = COMMANDS, only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only`` just that subcommand's module is imported."""
    parser = argparse.ArgumentParser(prog="rlselect", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in commands:
        if only is not None and command.name != only:
            sub.add_parser(command.name, help=command.help, add_help=False)
            continue
        module = importlib.import_module(command.module)
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None, commands: Sequence[Command] = COMMANDS) -> int:
    """Entry point; returns the process exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    names = {c.name for c in commands}
    only = next((a for a in args_list if not a.startswith("-")), None)
    parser = build_parser(commands, only=only if only in names else None)
    args = parser.parse_args(args_list)
    code: int = args._run(args)
    return code
