"""A test double subcommand module for rlselect.cli's registry (add_arguments + run)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", required=True)


def run(args: argparse.Namespace) -> int:
    print(f"hello {args.name}")
    return 7
