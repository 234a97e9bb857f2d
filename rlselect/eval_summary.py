"""Aggregation of episode records into the paper's tables, and the files that hold them.

Outputs in ``OUT`` (see :func:`write_results`):

* ``episodes.csv``: one row per episode (:class:`rlselect.eval_records.EpisodeRecord`).
* ``speed_by_n.csv``: per agent and number of vehicles n, the average speed [m/s]: mean over
  models of the per-model mean over the n's scenarios, its std over models, and the std over
  all episodes; collisions, lane changes and planner fallbacks.
* ``critical.csv``: per agent and critical scenario, average speed and duration (mean and std
  over models), collisions and the fraction of runs that solved it.
* ``paired.csv``: the options agent against every other agent, paired by scenario.
* ``verdicts.csv``: every agent against greedy and options against high-level, per density
  and overall: the mean paired speed difference, its 95 % bootstrap interval and the verdict
  (:mod:`rlselect.paired_stats`).
* ``lane_changes.csv``: lane changes per episode per agent and scene kind (:data:`SCENE_KINDS`).
* ``tactical.csv``: success rates per agent, tactical pattern, split and control
  (:mod:`rlselect.eval_tactical`), when the plan ran tactical scenes.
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
from rlselect.eval_tactical import SuccessRow, judge_tactical, success_rows
from rlselect.paired_stats import DEFAULT_MARGIN, DEFAULT_RESAMPLES, OVERALL, VerdictRow, verdict_pairs
from rlselect.paired_stats import verdict_table as paired_verdict_table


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


@dataclass(frozen=True, slots=True)
class LaneChangeRow:
    """Lane changes of one agent in one scene kind (:data:`SCENE_KINDS`)."""

    agent: str
    scene_kind: str
    episodes: int
    lane_changes_mean: float
    """Per episode, mean over every episode of the kind (all models / runs)."""
    lane_changes_std: float
    """Std (ddof 0) over those episodes."""


SCENE_KINDS: tuple[str, ...] = (
    "random",
    "critical",
    "tactical train",
    "tactical held-out",
    "tactical control",
)
"""Scene kinds of the lane-change table: tactical scenes by split, the controls of both splits
apart (:func:`scene_kind`)."""
VERDICT_BASELINE = "greedy"
"""The baseline every agent is compared with in the verdict table."""
VERDICT_EXTRA_PAIRS: tuple[tuple[str, str], ...] = (("options", "highlevel"),)
"""(agent, baseline) compared besides every agent against :data:`VERDICT_BASELINE`."""
VERDICT_SEED = 0
"""Seed of the verdict table's bootstrap (:func:`rlselect.paired_stats.compare`)."""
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
    verdicts: tuple[VerdictRow, ...] = ()
    """Paired bootstrap comparisons of the random suite (:func:`verdict_table`)."""
    lane_changes: tuple[LaneChangeRow, ...] = ()
    """Per agent and scene kind (:func:`lane_change_rows`)."""
    tactical: tuple[SuccessRow, ...] = ()
    """Success rates per agent, pattern (and ``"all"``), split, control (:func:`tactical_summary`)."""
    tactical_error: str = ""
    """Why the tactical scenes could not be judged (e.g. a missing reference run); "" if they were."""

    def agents(self) -> list[str]:
        """Agents present, in the canonical order of :data:`AGENT_KINDS`."""
        present = {r.agent for r in self.speed} | {r.agent for r in self.critical}
        present |= {r.agent for r in self.lane_changes}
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

    def verdict_of(self, agent: str, baseline: str, density: int = OVERALL) -> VerdictRow | None:
        """The verdict row of ``agent`` against ``baseline`` at ``density`` (default: overall)."""
        for r in self.verdicts:
            if (r.agent, r.baseline, r.density) == (agent, baseline, density):
                return r
        return None

    def lane_changes_of(self, agent: str, scene_kind: str) -> LaneChangeRow | None:
        """The lane-change row of ``agent`` in ``scene_kind``."""
        for r in self.lane_changes:
            if r.agent == agent and r.scene_kind == scene_kind:
                return r
        return None

    def lane_change_ratio(
        self, agent: str = "options", baseline: str = VERDICT_BASELINE, scene_kind: str = "random"
    ) -> float | None:
        """Lane changes per episode of ``agent`` over ``baseline``'s in ``scene_kind`` (inf when
        only the baseline never changes lanes); ``None`` when either is missing."""
        a, b = self.lane_changes_of(agent, scene_kind), self.lane_changes_of(baseline, scene_kind)
        if a is None or b is None:
            return None
        if b.lane_changes_mean == 0.0:
            return 1.0 if a.lane_changes_mean == 0.0 else math.inf
        return a.lane_changes_mean / b.lane_changes_mean

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict."""
        return _json_safe(
            {
                "speed": [asdict(r) for r in self.speed],
                "critical": [asdict(r) for r in self.critical],
                "totals": [asdict(r) for r in self.totals],
                "paired": [asdict(r) for r in self.paired],
                "verdicts": [asdict(r) for r in self.verdicts],
                "lane_changes": [asdict(r) for r in self.lane_changes],
                "tactical": [asdict(r) for r in self.tactical],
                "tactical_error": self.tactical_error,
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
            verdicts=tuple(VerdictRow(**_floats(r)) for r in data.get("verdicts", ())),
            lane_changes=tuple(LaneChangeRow(**_floats(r)) for r in data.get("lane_changes", ())),
            tactical=tuple(SuccessRow(**_floats(r)) for r in data.get("tactical", ())),
            tactical_error=str(data.get("tactical_error", "")),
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


def _agent_order(agents: Iterable[str]) -> list[str]:
    """``agents`` in the order of :data:`AGENT_KINDS`, others after them by name."""
    present = set(agents)
    order = [a for a in AGENT_KINDS if a in present]
    return order + sorted(present - set(order))


def verdict_table(
    records: Iterable[EpisodeRecord], margin: float = DEFAULT_MARGIN, n_resamples: int = DEFAULT_RESAMPLES
) -> list[VerdictRow]:
    """The paired verdicts of the random suite: every agent against :data:`VERDICT_BASELINE`,
    then :data:`VERDICT_EXTRA_PAIRS` (:func:`rlselect.paired_stats.verdict_table`)."""
    recs = [r for r in records if r.kind == "random"]
    pairs = verdict_pairs(_agent_order(r.agent for r in recs), VERDICT_BASELINE, VERDICT_EXTRA_PAIRS)
    return paired_verdict_table(recs, pairs, margin, n_resamples, seed=VERDICT_SEED)


def scene_kind(record: EpisodeRecord) -> str:
    """The :data:`SCENE_KINDS` entry of ``record``: its ``kind``, a tactical scene by its split
    (``sim.tactical_split``), every tactical control as ``"tactical control"``."""
    if record.kind != "tactical":
        return record.kind
    from sim.tactical import parse_name
    from sim.tactical_split import held_out_reason

    parsed = parse_name(record.scenario)
    if parsed is None:
        return "tactical"
    pattern, params = parsed
    if params.control:
        return "tactical control"
    return "tactical held-out" if held_out_reason(pattern, params) is not None else "tactical train"


def lane_change_rows(records: Iterable[EpisodeRecord]) -> list[LaneChangeRow]:
    """Lane changes per episode for every agent and scene kind it drove (agents in canonical
    order, kinds in the order of :data:`SCENE_KINDS`)."""
    groups: dict[tuple[str, str], list[int]] = defaultdict(list)
    for r in records:
        groups[(r.agent, scene_kind(r))].append(r.lane_changes)
    kinds = [k for k in SCENE_KINDS if any(k == kind for _, kind in groups)]
    kinds += sorted({kind for _, kind in groups} - set(kinds))
    return [
        LaneChangeRow(agent, kind, len(changes), _mean(changes), _std(changes))
        for agent in _agent_order(a for a, _ in groups)
        for kind in kinds
        if (changes := groups.get((agent, kind)))
    ]


def tactical_summary(records: Iterable[EpisodeRecord]) -> tuple[tuple[SuccessRow, ...], str]:
    """(success rows, "") of the tactical records (:func:`rlselect.eval_tactical.judge_tactical`,
    :func:`~rlselect.eval_tactical.success_rows`); ``((), "")`` without any; ``((), why)`` when
    they cannot be judged (a missing reference run, a record without its final positions)."""
    tactical = [r for r in records if r.kind == "tactical"]
    if not tactical:
        return (), ""
    try:
        return tuple(success_rows(judge_tactical(tactical))), ""
    except ValueError as exc:
        return (), f"{type(exc).__name__}: {exc}"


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
    tactical, tactical_error = tactical_summary(recs)
    return Summary(
        speed=tuple(sorted(speed_rows, key=lambda r: (akey(r.agent), r.n_vehicles))),
        critical=tuple(sorted(crit_rows, key=lambda r: (akey(r.agent), r.scenario))),
        totals=tuple(sorted(totals, key=lambda r: akey(r.agent))),
        paired=tuple(
            sorted(paired, key=lambda r: (akey(r.agent), r.n_vehicles == ALL_DENSITIES, r.n_vehicles))
        ),
        verdicts=tuple(verdict_table(recs)),
        lane_changes=tuple(lane_change_rows(recs)),
        tactical=tactical,
        tactical_error=tactical_error,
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
    verdicts_csv: Path | None = None
    """``verdicts.csv`` (:class:`~rlselect.paired_stats.VerdictRow`), when there is a comparison."""
    lane_changes_csv: Path | None = None
    """``lane_changes.csv`` (:class:`LaneChangeRow`)."""
    tactical_csv: Path | None = None
    """``tactical.csv`` (``rlselect.eval_tactical.SuccessRow``), when tactical scenes were judged."""

    def paths(self) -> list[Path]:
        """Every file written."""
        found = [self.summary_json, self.speed_csv, self.critical_csv, self.episodes_csv]
        optional = (self.paired_csv, self.verdicts_csv, self.lane_changes_csv, self.tactical_csv)
        return found + [p for p in optional if p is not None]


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
        verdicts_csv=out_dir / "verdicts.csv" if summary.verdicts else None,
        lane_changes_csv=out_dir / "lane_changes.csv" if summary.lane_changes else None,
        tactical_csv=out_dir / "tactical.csv" if summary.tactical else None,
    )
    ordered = sorted(records, key=lambda r: (r.agent, r.model, r.kind, r.n_vehicles, r.scenario))
    _write_csv(files.episodes_csv, ordered)
    _write_csv(files.speed_csv, summary.speed)
    _write_csv(files.critical_csv, summary.critical)
    for path, rows in (
        (files.paired_csv, summary.paired),
        (files.verdicts_csv, summary.verdicts),
        (files.lane_changes_csv, summary.lane_changes),
        (files.tactical_csv, summary.tactical),
    ):
        if path is not None:
            _write_csv(path, rows)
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
