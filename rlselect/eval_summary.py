"""Aggregation of episode records into the paper's tables, and the files that hold them.

Outputs in ``OUT`` (see :func:`write_results`):

* ``episodes.csv``: one row per episode (:class:`rlselect.eval_records.EpisodeRecord`).
* ``speed_by_n.csv``: per agent and number of vehicles n, the average speed [m/s]: mean over
  models of the per-model mean over the n's scenarios, its std over models, and the std over
  all episodes; collisions, lane changes and planner fallbacks.
* ``critical.csv``: per agent and critical scenario, average speed and duration (mean and std
  over models), collisions and the fraction of runs that solved it.
* ``paired.csv``: the options agent against every other agent, paired by scenario.
* ``summary.json``: all of the above plus the plan that produced them.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from rlselect.agent_kinds import AGENT_KINDS
from rlselect.eval_plan import EvalPlan
from rlselect.eval_records import EpisodeRecord, atomic_write_text


@dataclass(frozen=True, slots=True)
class SpeedRow:
    """Average speed of one agent at one density (random suite)."""

    agent: str
    n_vehicles: int
    speed_mean: float
    """Mean over models of the per-model mean speed over the n's scenarios [m/s]."""
    speed_std_models: float
    """Std (ddof 0) of the per-model means [m/s]; 0 with one model."""
    speed_std_episodes: float
    """Std over all episodes of this agent and n [m/s]."""
    models: int
    episodes: int
    collisions: int
    lane_changes_mean: float
    """Per episode."""
    fallbacks_mean: float
    """Planner fallbacks per episode."""
    reward_mean: float
    """Total reward per episode."""


@dataclass(frozen=True, slots=True)
class CriticalRow:
    """One agent in one critical scenario."""

    agent: str
    scenario: str
    speed_mean: float
    """[m/s], mean over models/runs."""
    speed_std: float
    duration_mean: float
    """[s]."""
    duration_std: float
    solved_fraction: float
    collisions: int
    runs: int


@dataclass(frozen=True, slots=True)
class AgentTotals:
    """Per agent over every episode of the random suite."""

    agent: str
    episodes: int
    collisions: int
    collision_episodes: int
    lane_changes_mean: float
    fallbacks_total: int
    fallbacks_mean: float
    speed_mean: float
    min_ttc: float
    min_thw: float
    safety_overrides_total: int = 0
    """Steps at which a stale trajectory was replaced (:attr:`EpisodeRecord.safety_overrides`)."""


PAIRED_REFERENCE = "options"
"""The agent that :class:`PairedRow` compares every other agent with."""
ALL_DENSITIES = -1
"""``PairedRow.n_vehicles`` of the row that pools every density."""


@dataclass(frozen=True, slots=True)
class PairedRow:
    """The options agent against one other agent at one density, paired by scenario.

    Both agents drive the same scenarios, so the per-scenario difference removes what the
    scenarios share (their traffic) but not what the agents' different decisions set off: in
    this traffic a small change early in an episode can move its average speed by several m/s
    (``docs/results.md``, "the noise of one scenario"), and the interval below is that spread's.
    """

    agent: str
    """The agent compared with (the baseline)."""
    n_vehicles: int
    """Density, or :data:`ALL_DENSITIES` for every scenario of the random suite."""
    diff_mean: float
    """Mean over scenarios of (options' speed - the agent's speed), each the mean over the
    models / runs of that agent on the scenario [m/s]."""
    ci95: float
    """Half-width of the 95 % Student-t confidence interval of ``diff_mean`` [m/s] (nan with
    fewer than two scenarios)."""
    scenarios: int
    wins: int
    """Scenarios where options is faster."""
    losses: int
    """Scenarios where the agent is faster."""

    @property
    def significant(self) -> bool:
        """The interval excludes 0."""
        return bool(math.isfinite(self.ci95) and abs(self.diff_mean) > self.ci95)


@dataclass(frozen=True, slots=True)
class Summary:
    """Aggregated evaluation results."""

    speed: tuple[SpeedRow, ...]
    critical: tuple[CriticalRow, ...]
    totals: tuple[AgentTotals, ...]
    paired: tuple[PairedRow, ...] = ()
    """Options against every other agent (:class:`PairedRow`); empty without options."""

    def agents(self) -> list[str]:
        """Agents present, in the canonical order of :data:`AGENT_KINDS`."""
        present = {r.agent for r in self.speed} | {r.agent for r in self.critical}
        order = [a for a in AGENT_KINDS if a in present]
        return order + sorted(present - set(order))

    def speed_of(self, agent: str, n: int) -> SpeedRow | None:
        """The row of ``agent`` at density ``n``."""
        for r in self.speed:
            if r.agent == agent and r.n_vehicles == n:
                return r
        return None

    def critical_of(self, agent: str, scenario: str) -> CriticalRow | None:
        """The row of ``agent`` in ``scenario``."""
        for r in self.critical:
            if r.agent == agent and r.scenario == scenario:
                return r
        return None

    def paired_of(self, agent: str, n: int) -> PairedRow | None:
        """The paired row of ``agent`` at density ``n`` (:data:`ALL_DENSITIES`: pooled)."""
        for r in self.paired:
            if r.agent == agent and r.n_vehicles == n:
                return r
        return None

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict."""
        return _json_safe(
            {
                "speed": [asdict(r) for r in self.speed],
                "critical": [asdict(r) for r in self.critical],
                "totals": [asdict(r) for r in self.totals],
                "paired": [asdict(r) for r in self.paired],
            }
        )

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Summary:
        """Inverse of :meth:`to_json`."""
        return cls(
            speed=tuple(SpeedRow(**_floats(r)) for r in data["speed"]),
            critical=tuple(CriticalRow(**_floats(r)) for r in data["critical"]),
            totals=tuple(AgentTotals(**_floats(r)) for r in data["totals"]),
            paired=tuple(PairedRow(**_floats(r)) for r in data.get("paired", ())),
        )


def _floats(row: Mapping[str, Any]) -> dict[str, Any]:
    return {
        k: (float(v) if isinstance(v, str) and v in ("inf", "-inf", "nan") else v) for k, v in row.items()
    }


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def _mean(xs: Iterable[float]) -> float:
    a = np.asarray(list(xs), dtype=np.float64)
    return float(a.mean()) if a.size else float("nan")


def _std(xs: Iterable[float]) -> float:
    a = np.asarray(list(xs), dtype=np.float64)
    return float(a.std()) if a.size else float("nan")


def scenario_speeds(records: Iterable[EpisodeRecord]) -> tuple[dict[tuple[str, str], float], dict[str, int]]:
    """Random-suite speed per (agent, scenario) [m/s], the mean over models / runs, and the
    number of vehicles of each scenario."""
    per_scenario: dict[tuple[str, str], list[float]] = defaultdict(list)
    density: dict[str, int] = {}
    for r in records:
        if r.kind == "random":
            per_scenario[(r.agent, r.scenario)].append(r.avg_speed)
            density[r.scenario] = r.n_vehicles
    return {key: _mean(v) for key, v in per_scenario.items()}, density


def paired_rows(records: Iterable[EpisodeRecord], reference: str = PAIRED_REFERENCE) -> list[PairedRow]:
    """``reference`` against every other agent, per density and pooled (:class:`PairedRow`);
    only scenarios of the random suite that both agents drove count (an agent without such a
    scenario gets no row)."""
    from scipy import stats

    speed, density = scenario_speeds(records)
    agents = sorted({a for a, _ in speed} - {reference})
    rows: list[PairedRow] = []
    for agent in agents:
        shared = [s for s in sorted(density) if (reference, s) in speed and (agent, s) in speed]
        if not shared:
            continue
        diffs = {s: speed[(reference, s)] - speed[(agent, s)] for s in shared}
        for n in [*sorted({density[s] for s in shared}), ALL_DENSITIES]:
            d = np.array([v for s, v in diffs.items() if n in (ALL_DENSITIES, density[s])])
            ci = float("nan")
            if d.size >= 2:
                ci = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
            rows.append(
                PairedRow(agent, n, float(d.mean()), ci, int(d.size), int((d > 0).sum()), int((d < 0).sum()))
            )
    return rows


def aggregate(records: Iterable[EpisodeRecord]) -> Summary:
    """Aggregate episode records into the paper's tables (see the module docstring)."""
    recs = list(records)
    speed_rows: list[SpeedRow] = []
    groups: dict[tuple[str, int], list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "random":
            groups[(r.agent, r.n_vehicles)].append(r)
    for (agent, n), rs in groups.items():
        per_model: dict[int, list[float]] = defaultdict(list)
        for r in rs:
            per_model[r.model].append(r.avg_speed)
        model_means = [_mean(v) for v in per_model.values()]
        speed_rows.append(
            SpeedRow(
                agent=agent,
                n_vehicles=n,
                speed_mean=_mean(model_means),
                speed_std_models=_std(model_means),
                speed_std_episodes=_std(r.avg_speed for r in rs),
                models=len(per_model),
                episodes=len(rs),
                collisions=sum(r.collisions for r in rs),
                lane_changes_mean=_mean(r.lane_changes for r in rs),
                fallbacks_mean=_mean(r.fallbacks for r in rs),
                reward_mean=_mean(r.total_reward for r in rs),
            )
        )
    crit_rows: list[CriticalRow] = []
    cgroups: dict[tuple[str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "critical":
            cgroups[(r.agent, r.scenario)].append(r)
    for (agent, scenario), rs in cgroups.items():
        crit_rows.append(
            CriticalRow(
                agent=agent,
                scenario=scenario,
                speed_mean=_mean(r.avg_speed for r in rs),
                speed_std=_std(r.avg_speed for r in rs),
                duration_mean=_mean(r.duration for r in rs),
                duration_std=_std(r.duration for r in rs),
                solved_fraction=_mean(float(r.solved) for r in rs),
                collisions=sum(r.collisions for r in rs),
                runs=len(rs),
            )
        )
    totals: list[AgentTotals] = []
    by_agent: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for r in recs:
        if r.kind == "random":
            by_agent[r.agent].append(r)
    for agent, rs in by_agent.items():
        totals.append(
            AgentTotals(
                agent=agent,
                episodes=len(rs),
                collisions=sum(r.collisions for r in rs),
                collision_episodes=sum(1 for r in rs if r.collisions > 0),
                lane_changes_mean=_mean(r.lane_changes for r in rs),
                fallbacks_total=sum(r.fallbacks for r in rs),
                fallbacks_mean=_mean(r.fallbacks for r in rs),
                safety_overrides_total=sum(r.safety_overrides for r in rs),
                speed_mean=_mean(r.avg_speed for r in rs),
                min_ttc=min((r.min_ttc for r in rs), default=float("inf")),
                min_thw=min((r.min_thw for r in rs), default=float("inf")),
            )
        )
    order = {a: i for i, a in enumerate(AGENT_KINDS)}

    def akey(a: str) -> int:
        return order.get(a, len(order))

    paired = paired_rows(recs) if any(r.agent == PAIRED_REFERENCE for r in recs) else []
    return Summary(
        speed=tuple(sorted(speed_rows, key=lambda r: (akey(r.agent), r.n_vehicles))),
        critical=tuple(sorted(crit_rows, key=lambda r: (akey(r.agent), r.scenario))),
        totals=tuple(sorted(totals, key=lambda r: akey(r.agent))),
        paired=tuple(
            sorted(paired, key=lambda r: (akey(r.agent), r.n_vehicles == ALL_DENSITIES, r.n_vehicles))
        ),
    )


def _write_csv(path: Path, rows: Sequence[Any]) -> None:
    if not rows:
        atomic_write_text(path, "")
        return
    names = [f.name for f in fields(rows[0])]

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(names)
    for r in rows:
        w.writerow([_fmt(getattr(r, n)) for n in names])
    atomic_write_text(path, buf.getvalue())


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


@dataclass(frozen=True, slots=True)
class ResultFiles:
    """Paths written by :func:`write_results`."""

    episodes_csv: Path
    speed_csv: Path
    critical_csv: Path
    summary_json: Path
    paired_csv: Path | None = None
    """``paired.csv`` (:class:`PairedRow`), when the options agent was evaluated."""

    def paths(self) -> list[Path]:
        """Every file written."""
        found = [self.summary_json, self.speed_csv, self.critical_csv, self.episodes_csv]
        return found + ([self.paired_csv] if self.paired_csv is not None else [])


def write_results(
    records: Sequence[EpisodeRecord],
    out_dir: Path,
    plan: EvalPlan | Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> tuple[Summary, ResultFiles]:
    """Aggregate ``records`` and write the CSV and JSON files into ``out_dir``; ``plan``: the
    plan, or its JSON form (as read back from an earlier ``summary.json``)."""
    out_dir = Path(out_dir)
    summary = aggregate(records)
    files = ResultFiles(
        episodes_csv=out_dir / "episodes.csv",
        speed_csv=out_dir / "speed_by_n.csv",
        critical_csv=out_dir / "critical.csv",
        summary_json=out_dir / "summary.json",
        paired_csv=out_dir / "paired.csv" if summary.paired else None,
    )
    ordered = sorted(records, key=lambda r: (r.agent, r.model, r.kind, r.n_vehicles, r.scenario))
    _write_csv(files.episodes_csv, ordered)
    _write_csv(files.speed_csv, summary.speed)
    _write_csv(files.critical_csv, summary.critical)
    if files.paired_csv is not None:
        _write_csv(files.paired_csv, summary.paired)
    payload: dict[str, Any] = {"summary": summary.to_json(), "episodes": len(records)}
    if plan is not None:
        payload["plan"] = _json_safe(plan.to_json() if isinstance(plan, EvalPlan) else dict(plan))
    if extra:
        payload["extra"] = _json_safe(dict(extra))
    atomic_write_text(files.summary_json, json.dumps(payload, indent=1, default=str))
    return summary, files


def load_summary(path: Path) -> Summary:
    """The :class:`Summary` stored in a ``summary.json``."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    return Summary.from_json(data["summary"])
