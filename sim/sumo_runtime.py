"""Finding SUMO and running one libsumo simulation per process.

SUMO comes from the pip packages ``eclipse-sumo`` / ``libsumo``; ``SUMO_HOME`` is taken from
the environment when it points at a SUMO installation, otherwise from ``sumo.SUMO_HOME``.
libsumo holds a single simulation per process: :class:`SumoRuntime` starts it once, reloads it
(``libsumo.load``) for every further episode, and refuses to start when some other code in
this process already runs one. Every libsumo failure is re-raised as
:class:`sim.errors.SumoError` naming the scenario and seed, with SUMO's own error message
(captured through ``--error-log``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import libsumo

from sim.errors import SumoError

T = TypeVar("T")


def find_sumo_home() -> Path:
    """The SUMO installation directory (with ``bin/``), without any manual setting needed.

    The ``eclipse-sumo`` wheel (``sumo.SUMO_HOME``) comes first, then ``$SUMO_HOME``. (Importing
    libsumo points ``$SUMO_HOME`` at the data-only ``sumo_data`` package, which has no
    executables.)

    Raises:
        SumoError: when neither gives an installation.
    """
    candidates: list[Path] = []
    try:
        import sumo  # type: ignore[import-untyped]  # the eclipse-sumo wheel

        candidates.append(Path(sumo.SUMO_HOME))
    except (ImportError, AttributeError):  # pragma: no cover - depends on installation
        pass
    env = os.environ.get("SUMO_HOME")
    if env:
        candidates.append(Path(env))
    for home in candidates:
        if (home / "bin").is_dir():
            return home
    for home in candidates:
        if (home / "data").is_dir():
            return home
    raise SumoError("-", -1, "SUMO not found: install eclipse-sumo (pip) or set SUMO_HOME")


def sumo_binary(name: str) -> Path:
    """Path of a SUMO executable (``"sumo"``, ``"netconvert"``, ...).

    Looks in ``<SUMO home>/bin`` first (see :func:`find_sumo_home`), then on ``PATH``.
    """
    home = find_sumo_home()
    candidate = home / "bin" / name
    if candidate.is_file() and os.access(candidate, os.X_OK):
        return candidate
    found = shutil.which(name)
    if found is None:
        raise SumoError("-", -1, f"SUMO executable {name!r} not found in {home / 'bin'} or on PATH")
    return Path(found)


class SumoRuntime:
    """Owner of this process's libsumo simulation.

    ``start`` begins (or reloads) a simulation with the given SUMO arguments; ``call`` runs a
    libsumo function translating its exceptions into :class:`SumoError`; ``close`` ends it.
    """

    def __init__(self) -> None:
        self._running = False
        self._scenario = "-"
        self._seed = -1
        self._log_dir = Path(tempfile.mkdtemp(prefix="aqlmap-sumo-"))
        self._error_log = self._log_dir / "error.log"

    @property
    def running(self) -> bool:
        """Whether this runtime owns a loaded simulation."""
        return self._running

    def context(self, scenario: str, seed: int) -> None:
        """Name the scenario and seed that subsequent errors will report."""
        self._scenario, self._seed = scenario, seed

    def start(self, args: Sequence[str], scenario: str, seed: int) -> None:
        """Start the simulation (first call) or reload it with new ``args`` (later calls).

        ``args`` are SUMO options without the binary name.

        Raises:
            SumoError: SUMO rejected the arguments or inputs, or another simulation is
                already running in this process.
        """
        self.context(scenario, seed)
        self._error_log.write_text("")
        full = [*args, "--error-log", str(self._error_log)]
        if not self._running and libsumo.simulation.isLoaded():
            raise SumoError(
                scenario,
                seed,
                "another libsumo simulation is already running in this process "
                "(libsumo runs one per process: close the other environment first)",
            )
        captured = self._log_dir / "stderr.log"
        try:
            with _stderr_to(captured):
                if self._running:
                    libsumo.load(full)
                else:
                    libsumo.start([str(sumo_binary("sumo")), *full])
        except libsumo.TraCIException as exc:
            self._running = bool(libsumo.simulation.isLoaded())
            raise SumoError(scenario, seed, self._explain(exc, captured)) from exc
        self._running = True

    def call(self, fn: Callable[..., T], *args: object) -> T:
        """``fn(*args)`` with libsumo errors raised as :class:`SumoError`."""
        try:
            return fn(*args)
        except libsumo.TraCIException as exc:
            raise SumoError(self._scenario, self._seed, self._explain(exc)) from exc

    def fail(self, message: str) -> SumoError:
        """A :class:`SumoError` for the current scenario and seed (to be raised by the caller)."""
        return SumoError(self._scenario, self._seed, message)

    def close(self) -> None:
        """End the simulation (idempotent)."""
        if self._running:
            with contextlib.suppress(libsumo.TraCIException):  # closing a broken simulation
                libsumo.close()
            self._running = False

    def cleanup(self) -> None:
        """Close and remove the temporary log directory."""
        self.close()
        shutil.rmtree(self._log_dir, ignore_errors=True)

    def _explain(self, exc: Exception, captured: Path | None = None) -> str:
        text = str(exc)
        lines: list[str] = []
        for path in (self._error_log, captured):
            if path is None:
                continue
            with contextlib.suppress(OSError):
                lines += [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
        if lines:
            text = f"{text}: " + " | ".join(dict.fromkeys(lines[-5:]))
        return text


@contextlib.contextmanager
def _stderr_to(path: Path) -> Iterator[None]:
    """Redirect the process's stderr (file descriptor 2, where SUMO's C++ code writes) to
    ``path`` for the duration of the block."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "wb") as fh:
            os.dup2(fh.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)
