"""Test-wide setup: the test doubles beside the tests (``fake_highway_env``) import in every
process the tests start, Ray workers and ``python -m rlselect`` subprocesses included, the way
a user's own env factory must: through ``PYTHONPATH``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TESTS_DIR = str(Path(__file__).resolve().parent)


def pytest_configure(config: pytest.Config) -> None:
    """Put the tests folder on ``PYTHONPATH`` for the processes the tests start."""
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if TESTS_DIR not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([TESTS_DIR, *paths])
