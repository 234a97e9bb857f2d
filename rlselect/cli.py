"""``python -m rlselect <command>``: one argparse CLI whose subcommands live in their modules.

A subcommand is a module with ``add_arguments(parser)`` and ``run(args) -> int``; adding one
is one line in :data:`COMMANDS`. Modules are imported only when their command runs (or when
``--help`` lists them), so ``collect`` never imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple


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
        "evaluate", "rlselect.evaluate", "evaluate agents on the paper's scenarios (parallel, resumable)"
    ),
    Command(
        "report", "rlselect.report", "re-aggregate an evaluation directory's stored episodes: tables, figures"
    ),
    Command("tune", "rlselect.tune", "Optuna + Hyperband search over Table I's hyper-parameter spaces"),
    Command("demo", "rlselect.pipeline", "small end-to-end pipeline: collect, train, evaluate, plot, report"),
    Command("reproduce", "rlselect.pipeline", "the paper-scale experiment from a JSON config (resumable)"),
)


class UsageError(ValueError):
    """A mistake on the command line: the command prints ``<prog>: error: <message>`` (one line)
    and returns exit code 2."""


def check_output_dir(path: str | Path, flag: str = "--out") -> Path:
    """``path`` as a :class:`~pathlib.Path` if it can be (or already is) a directory.

    Raises :class:`UsageError` naming ``flag`` if ``path`` exists and is not a directory, or if
    its nearest existing ancestor is not one (``mkdir`` would fail). Nothing is created. For
    every command with an output directory (``collect``, ``train``, ``tune``, ``evaluate``,
    ``demo``, ...).
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{flag} {path} exists and is not a directory")
        return path
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{flag} {path}: {parent} is not a directory")
            break
    return path


def flag_of(name: str, flags: Mapping[str, str] | None = None) -> str:
    """The command-line flag of a config field: ``flags[name]`` or ``--`` + the name with dashes."""
    if flags is not None and name in flags:
        return flags[name]
    return "--" + name.replace("_", "-")


def describe_invalid(
    owner: str, requirement: str, values: Mapping[str, Any], flags: Mapping[str, str] | None = None
) -> str:
    """One line on an invalid setting (or combination) of a config dataclass.

    ``requirement`` is a template with one ``{field}`` placeholder per key of ``values`` (the
    settings involved, in order), e.g. ``"{min_vehicles} must be <= {max_vehicles}"``. Without
    ``flags`` it names the fields (``"CollectConfig.min_vehicles: min_vehicles must be <=
    max_vehicles, got min_vehicles=10, max_vehicles=5"``); with ``flags`` (the command line's
    renames, :func:`flag_of`) it names the flags (``"--min-vehicles must be <= --max-vehicles,
    got --min-vehicles 10, --max-vehicles 5"``).
    """
    if flags is None:
        names = {k: k for k in values}
        got = ", ".join(f"{k}={v!r}" for k, v in values.items())
        return f"{owner}.{next(iter(values))}: {requirement.format(**names)}, got {got}"
    names = {k: flag_of(k, flags) for k in values}
    got = ", ".join(f"{names[k]} {v}" for k, v in values.items())
    return f"{requirement.format(**names)}, got {got}"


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
