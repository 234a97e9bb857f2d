"""Typed errors of the planner: every bad input is reported by the field that is wrong."""

from __future__ import annotations


class PlannerInputError(ValueError):
    """An input to the planner (state, object, config) is invalid.

    ``field`` names the offending field, e.g. ``"ego.speed"`` or ``"objects[3].s"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class PlannerConfigError(PlannerInputError):
    """A configuration value is invalid (``field`` is the config attribute)."""


class SolverInputError(PlannerInputError):
    """The matrices or vectors handed to a QP back-end are inconsistent (``field`` is ``"H"``,
    ``"A"``, ``"q"``, ``"l"`` or ``"u"``): wrong shapes, non-finite entries, ``l > u``."""
