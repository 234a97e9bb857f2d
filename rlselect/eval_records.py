"""Episode records and their storage: one JSON file per finished unit, CSV read-back.

:class:`UnitStore` keeps every finished unit as ``OUT/units/<agent>/m<model>/<scenario>.json``,
written atomically, so that a killed evaluation resumes from the units it stored.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any

from rlselect.atomic_files import atomic_write
from rlselect.eval_plan import EvalUnit


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """The measured outcome of one episode."""

    agent: str
    model: int
    scenario: str
    kind: str
    n_vehicles: int
    seed: int
    avg_speed: float
    """Mean ego speed over the episode [m/s]."""
    distance: float
    """Distance travelled by the ego [m]."""
    duration: float
    """Simulated episode length [s]."""
    lane_changes: int
    collisions: int
    min_ttc: float
    """Smallest time-to-collision seen [s] (inf if never defined)."""
    min_thw: float
    """Smallest time headway seen [s] (inf if never defined)."""
    fallbacks: int
    """SUMO steps driven on the planner's fallback (no reachable gap, or the followed
    trajectory no longer clear): ``sim.metrics.EpisodeMetrics.planner_fallbacks``."""
    total_reward: float
    """Sum of the per-decision rewards (undiscounted across decisions)."""
    decisions: int
    """Number of agent decisions (environment steps)."""
    solved: bool
    """Critical scenarios: the ego reached the scenario's goal (see docs/experiment.md)."""
    wall_s: float
    """Wall time of the episode [s]."""
    safety_overrides: int = 0
    """SUMO steps at which a followed trajectory was no longer clear and was replaced
    (``sim.metrics.EpisodeMetrics.safety_overrides``)."""
    gap_switches: int = 0
    """Decisions whose target gap is not the continuation of the previous decision's
    (``sim.metrics.EpisodeMetrics.gap_switches``; 0 for the SUMO-driven agent)."""
    final_ds: str = ""
    """Tactical pattern scenes: JSON object text, vehicle id -> ego centre s minus vehicle centre
    s at the episode's end [m], for the ids of the scene's ``criterion.ahead_of`` (a vehicle that
    left the road at its end counts as at ``road_length``: ahead of the ego); "" otherwise."""

    def final_ds_map(self) -> dict[str, float]:
        """:attr:`final_ds` as a dict (empty when "")."""
        if not self.final_ds:
            return {}
        data = json.loads(self.final_ds)
        if not isinstance(data, dict):
            raise ValueError(f"final_ds of {self.scenario!r} is not a JSON object: {self.final_ds!r}")
        return {str(k): float(v) for k, v in data.items()}

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (non-finite floats as strings ``inf``/``nan``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                v = str(v)
            out[f.name] = v
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        """Inverse of :meth:`to_json`."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data and f.default is not MISSING:
                continue  # a record stored before this field existed: its default
            v = data[f.name]
            if f.type in ("float", float):
                v = float(v)
            elif f.type in ("int", int):
                v = int(v)
            elif f.type in ("bool", bool):
                v = v.strip().lower() == "true" if isinstance(v, str) else bool(v)  # CSV text too
            kwargs[f.name] = v
        return cls(**kwargs)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`rlselect.dataset.atomic_write`)."""
    with atomic_write(path) as handle:
        handle.write(text.encode("utf-8"))


SETTINGS_KEY = "settings"
"""Key of a stored unit's :func:`unit_settings` next to its record's fields."""


class UnitStore:
    """Finished units, one JSON file each under ``root/units/<agent>/m<model>/<scenario>.json``:
    the record's fields and, under :data:`SETTINGS_KEY`, the unit's :func:`unit_settings`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.units_dir = self.root / "units"

    def path(self, unit: EvalUnit) -> Path:
        """File of ``unit``."""
        return self.units_dir / f"{unit.key}.json"

    def done(self, unit: EvalUnit) -> bool:
        """True when ``unit`` has a readable stored record."""
        return self.load(unit) is not None

    def entry(self, unit: EvalUnit) -> tuple[EpisodeRecord, dict[str, Any] | None] | None:
        """The stored record of ``unit`` and its settings (``None`` in a unit stored before
        they were); ``None`` if absent or unreadable (then it is rerun)."""
        p = self.path(unit)
        if not p.is_file():
            return None
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            settings = data.get(SETTINGS_KEY)
            return EpisodeRecord.from_json(data), dict(settings) if isinstance(settings, dict) else None
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def load(self, unit: EvalUnit) -> EpisodeRecord | None:
        """The stored record of ``unit``; ``None`` if absent or unreadable (then it is rerun)."""
        entry = self.entry(unit)
        return None if entry is None else entry[0]

    def save(self, unit: EvalUnit, record: EpisodeRecord, settings: Mapping[str, Any] | None = None) -> None:
        """Store ``record`` for ``unit`` atomically, with the unit's ``settings`` if given."""
        data = record.to_json()
        if settings is not None:
            data[SETTINGS_KEY] = dict(settings)
        atomic_write_text(self.path(unit), json.dumps(data, indent=1))


def read_unit_records(out_dir: Path) -> tuple[list[EpisodeRecord], list[tuple[Path, str]]]:
    """Every stored unit record under ``out_dir/units``, and the unit files that are not a
    readable episode record, each with the reason."""
    recs: list[EpisodeRecord] = []
    bad: list[tuple[Path, str]] = []
    for p in sorted((Path(out_dir) / "units").rglob("*.json")):
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            if not isinstance(data, Mapping):
                raise TypeError(f"a JSON {type(data).__name__}, not an object")
            recs.append(EpisodeRecord.from_json(data))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            text = str(exc).strip().splitlines()
            bad.append((p, f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__))
    return recs, bad


def load_records(out_dir: Path) -> list[EpisodeRecord]:
    """Every readable stored unit record under ``out_dir/units`` (:func:`read_unit_records`)."""
    return read_unit_records(out_dir)[0]


def read_episodes_csv(path: Path) -> list[EpisodeRecord]:
    """The records of an ``episodes.csv`` written by :func:`write_results` (its floats carry
    6 significant digits), e.g. to re-aggregate committed records without their units."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return [EpisodeRecord.from_json(row) for row in csv.DictReader(handle)]
