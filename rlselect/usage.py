"""What the commands share for reporting a user's mistake: the error types and their wording.

A library module (``collect``, ``tune``, ``trainer``, ``pipeline``) raises these; its command's
``run`` prints ``<prog>: error: <message>`` (one line) and returns exit code 2.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar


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


class InvalidSettingError(ValueError):
    """An invalid setting (or combination of settings) of a config dataclass.

    ``requirement`` is a template with a ``{field}`` per setting involved, ``values`` those
    settings' values (:func:`describe_invalid`). A subclass names its dataclass in
    :attr:`owner` and its command's renamed flags in :attr:`flags`.
    """

    owner: ClassVar[str] = "config"
    """The config dataclass's name, as the message without flags names it."""
    flags: ClassVar[Mapping[str, str]] = MappingProxyType({})
    """The command's flags whose name is not the field's with dashes (:func:`flag_of`)."""

    def __init__(self, requirement: str, values: Mapping[str, Any]) -> None:
        self.requirement = requirement
        self.values = dict(values)
        super().__init__(describe_invalid(self.owner, requirement, self.values))

    def command_line_message(self) -> str:
        """The message in terms of the command's flags (``--min-vehicles`` for ``min_vehicles``)."""
        return describe_invalid(self.owner, self.requirement, self.values, self.flags)
