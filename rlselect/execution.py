"""Ray as the one execution layer of collection, evaluation and tuning.

Every parallel command takes ``--workers N`` and ``--address ADDR``:

- ``--workers 0``: everything runs in this process, no Ray (tests, debugging, profiling);
- ``--workers N`` without an address: an embedded local Ray with ``N`` CPUs is started for
  the command and shut down after it, nothing to start by hand;
- ``--address ADDR`` (or the ``RAY_ADDRESS`` environment variable): the command joins an
  existing Ray cluster (``ray start --head`` on one machine, ``ray start --address ...`` on the
  others); ``N`` then bounds how many simulators run at once.

Ray is imported only when a command runs with workers, so ``import rlselect`` stays light.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from rlselect.usage import InvalidSettingError

RAY_ADDRESS_ENV = "RAY_ADDRESS"
"""Environment variable that points a command at an existing Ray cluster."""


class ExecutionConfigError(InvalidSettingError):
    """An invalid ``--workers`` or ``--address``."""

    owner = "Execution"


@dataclass(frozen=True, slots=True)
class Execution:
    """Where a parallel command runs."""

    workers: int = 2
    """Simulators that run at once; 0 runs everything in this process without Ray."""
    address: str | None = None
    """Address of an existing Ray cluster (``host:port`` or ``ray://host:port``); None starts an
    embedded local Ray, unless ``RAY_ADDRESS`` is set."""

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 0:
            raise ExecutionConfigError("{workers} must be an int >= 0", {"workers": self.workers})
        if self.address is not None and (not isinstance(self.address, str) or not self.address.strip()):
            raise ExecutionConfigError("{address} must be a non-empty string", {"address": self.address})

    @property
    def in_process(self) -> bool:
        """Whether the work runs in this process, without Ray."""
        return self.workers == 0

    def cluster_address(self) -> str | None:
        """The cluster to join: ``address``, else ``RAY_ADDRESS``, else None (embedded Ray)."""
        return self.address or os.environ.get(RAY_ADDRESS_ENV) or None


def add_execution_arguments(parser: argparse.ArgumentParser, default_workers: int = 2) -> None:
    """Add ``--workers`` and ``--address`` to a subcommand's parser."""
    parser.add_argument(
        "--workers",
        type=int,
        default=default_workers,
        help=f"simulators run at once on Ray; 0 runs in this process without Ray (default {default_workers})",
    )
    parser.add_argument(
        "--address",
        default=None,
        help=f"join an existing Ray cluster at this address (default: ${RAY_ADDRESS_ENV}, "
        "else an embedded local Ray with --workers CPUs)",
    )


def execution_from_args(args: argparse.Namespace) -> Execution:
    """The :class:`Execution` a parsed command line asks for."""
    return Execution(workers=args.workers, address=getattr(args, "address", None))


@contextmanager
def ray_session(execution: Execution) -> Iterator[Any]:
    """Ray for the duration of a command; yields the ``ray`` module, or None in process.

    Joins the cluster of :meth:`Execution.cluster_address` when there is one, else starts an
    embedded Ray with ``execution.workers`` CPUs. Ray that was already initialised in this
    process (a test's cluster, a notebook) is used as it is and left running; Ray that this
    call started is shut down on exit.
    """
    if execution.in_process:
        yield None
        return
    import ray

    if ray.is_initialized():
        yield ray
        return
    address = execution.cluster_address()
    common: dict[str, Any] = {"log_to_driver": False, "logging_level": "ERROR"}
    if address is None:  # "local": a new instance, never one that `ray start` left on this machine
        ray.init(address="local", num_cpus=execution.workers, include_dashboard=False, **common)
    else:
        ray.init(address=address, **common)
    try:
        yield ray
    finally:
        ray.shutdown()
