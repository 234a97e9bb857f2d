"""Judging the tactical scenes of an evaluation: success per episode, success rates per pattern.

:func:`judge_tactical` turns the records of tactical scenes into :class:`TacticalResult` s with
the scene's own criterion (``sim.tactical.SuccessCriterion``, ``docs/tactical.md``): a pattern
scene from the record's mean speed, collisions and :attr:`EpisodeRecord.final_ds`; a no-escape
control against the reference runs of the same scene that ``EvalPlan.units`` adds, the ``stay``
agent's mean speed and the greedy agent's lane changes. :func:`success_rows` counts successes
per agent, pattern, split and scene kind with a 95 % Wilson score interval;
:func:`tactical_markdown` renders them.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

from rlselect.agent_kinds import AGENT_KINDS, AGENT_LABELS
from rlselect.eval_plan import GREEDY_AGENT, STAY_AGENT
from rlselect.eval_records import EpisodeRecord
from sim.tactical import EpisodeOutcome, OutcomeError, TacticalScene, parse_name
from sim.tactical_patterns import PATTERNS
from sim.tactical_split import scene as tactical_scene

WILSON_Z = 1.959963984540054
"""Two-sided 95 % standard normal quantile of the Wilson score interval [-]."""
ALL_PATTERNS = "all"
"""Pattern name of the rows over every pattern of a split (:func:`success_rows`)."""
SPLITS: tuple[str, ...] = ("held-out", "train")
"""Split order of the rows: the held-out part (the one that tells planning from habit) first."""


class MissingReferenceError(OutcomeError):
    """A tactical control cannot be judged: the ``stay`` or greedy run of the scene is missing
    from the records (names the scene and the agent)."""

    def __init__(self, scene: str, agent: str) -> None:
        super().__init__(scene, f"a control needs the {agent!r} reference run of the scene, which is missing")
        self.agent = agent


@dataclass(frozen=True, slots=True)
class TacticalResult:
    """The judgement of one episode on a tactical scene."""

    agent: str
    model: int
    scene: str
    """The scene's name (``tac__...``)."""
    pattern: str
    split: str
    """``train`` or ``held-out``."""
    control: bool
    """A no-escape control (success = nothing lost against staying)."""
    success: bool
    failures: tuple[str, ...]
    """Every reason the episode fails the scene's criterion (empty: success)."""
    lane_changes: int
    avg_speed: float
    """Mean ego speed [m/s]."""


def _scene_of(record: EpisodeRecord) -> TacticalScene:
    parsed = parse_name(record.scenario)  # TacticalParamsError for a malformed tac__ name
    if parsed is None:
        raise OutcomeError(record.scenario, "a record of kind 'tactical' needs a tactical scene name")
    return tactical_scene(*parsed)


def _references(records: Sequence[EpisodeRecord], agent: str) -> dict[str, EpisodeRecord]:
    """Per scene, the record of ``agent``'s lowest model (the reference agents are deterministic)."""
    out: dict[str, EpisodeRecord] = {}
    for r in sorted(records, key=lambda r: -r.model):
        if r.agent == agent:
            out[r.scenario] = r
    return out


def judge_tactical(records: Sequence[EpisodeRecord]) -> list[TacticalResult]:
    """The :class:`TacticalResult` of every tactical record (``kind == "tactical"``; the others
    are ignored) except the ``stay`` agent's, which are the controls' reference, in input order.

    Raises:
        MissingReferenceError: a control scene lacks its ``stay`` or greedy run (names both).
        sim.tactical.OutcomeError: a pattern scene's record lacks ``final_ds`` of a judged vehicle.
        sim.tactical_patterns.TacticalParamsError: a record's name is no tactical scene's.
    """
    tactical = [r for r in records if r.kind == "tactical"]
    stay = _references(tactical, STAY_AGENT)
    greedy = _references(tactical, GREEDY_AGENT)
    out: list[TacticalResult] = []
    for r in tactical:
        if r.agent == STAY_AGENT:
            continue
        sc = _scene_of(r)
        stay_speed: float | None = None
        greedy_changes: int | None = None
        if sc.is_control:
            if r.scenario not in stay:
                raise MissingReferenceError(r.scenario, STAY_AGENT)
            if r.scenario not in greedy:
                raise MissingReferenceError(r.scenario, GREEDY_AGENT)
            stay_speed, greedy_changes = stay[r.scenario].avg_speed, greedy[r.scenario].lane_changes
        try:
            final_ds = r.final_ds_map()
        except ValueError as exc:
            raise OutcomeError(
                r.scenario, f"final_ds of {r.agent} model {r.model} is unreadable: {exc}"
            ) from exc
        outcome = EpisodeOutcome(
            avg_speed=r.avg_speed,
            lane_changes=r.lane_changes,
            collisions=r.collisions,
            final_ds=final_ds,
            stay_speed=stay_speed,
            greedy_lane_changes=greedy_changes,
        )
        failures = sc.failures(outcome)
        out.append(
            TacticalResult(
                agent=r.agent,
                model=r.model,
                scene=r.scenario,
                pattern=sc.pattern,
                split=sc.split,
                control=sc.is_control,
                success=not failures,
                failures=failures,
                lane_changes=r.lane_changes,
                avg_speed=r.avg_speed,
            )
        )
    return out


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927; Brown, Cai and DasGupta,
    Statist. Sci. 2001, eq. 4): ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``
    with ``p = successes / n``; (0, 1) when ``n == 0``.

    Raises:
        ValueError: unless 0 <= successes <= n.
    """
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    denom = 1 + z2 / n
    return max(0.0, (centre - half) / denom), min(1.0, (centre + half) / denom)


@dataclass(frozen=True, slots=True)
class SuccessRow:
    """Successes of one agent over one group of tactical episodes."""

    agent: str
    pattern: str
    """A pattern of ``sim.tactical_patterns.PATTERNS`` or :data:`ALL_PATTERNS`."""
    split: str
    control: bool
    """The group's scenes are no-escape controls (else pattern scenes)."""
    n: int
    """Episodes (every model of a learned agent on every scene of the group)."""
    successes: int
    rate: float
    """successes / n [-]."""
    lo: float
    """Lower end of the 95 % Wilson interval of the rate [-] (episodes taken as independent)."""
    hi: float
    """Upper end of the 95 % Wilson interval [-]."""


def _agent_order(agent: str) -> tuple[int, str]:
    order = list(AGENT_KINDS)
    return (order.index(agent), agent) if agent in order else (len(order), agent)


def success_rows(results: Sequence[TacticalResult]) -> list[SuccessRow]:
    """One :class:`SuccessRow` per (agent, pattern, split, control) that has results, and one per
    (agent, :data:`ALL_PATTERNS`, split, control); ordered by agent (the paper's order), split
    (:data:`SPLITS`), pattern scenes before controls, patterns by name and "all" last."""
    groups: dict[tuple[str, str, str, bool], list[bool]] = defaultdict(list)
    for r in results:
        groups[(r.agent, r.pattern, r.split, r.control)].append(r.success)
        groups[(r.agent, ALL_PATTERNS, r.split, r.control)].append(r.success)
    patterns = [*sorted(PATTERNS), ALL_PATTERNS]

    def key(k: tuple[str, str, str, bool]) -> tuple[tuple[int, str], int, bool, int, str]:
        agent, pattern, split, control = k
        return (
            _agent_order(agent),
            SPLITS.index(split) if split in SPLITS else len(SPLITS),
            control,
            patterns.index(pattern) if pattern in patterns else len(patterns),
            pattern,
        )

    rows: list[SuccessRow] = []
    for k in sorted(groups, key=key):
        agent, pattern, split, control = k
        ok = groups[k]
        n, s = len(ok), sum(ok)
        lo, hi = wilson_interval(s, n)
        rows.append(SuccessRow(agent, pattern, split, control, n, s, s / n, lo, hi))
    return rows


def tactical_markdown(rows: Sequence[SuccessRow]) -> str:
    """A markdown table of ``rows``: per agent, split and scene kind the success rate with its
    95 % interval, pattern by pattern and over all patterns (bold); "" without rows."""
    if not rows:
        return ""
    lines = [
        "| agent | split | scenes | pattern | episodes | successes | rate | 95 % interval |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        kind = "controls" if r.control else "patterns"
        rate = f"{100 * r.rate:.0f} %"
        interval = f"[{100 * r.lo:.0f}, {100 * r.hi:.0f}] %"
        pattern = r.pattern
        if r.pattern == ALL_PATTERNS:
            pattern, rate, interval = f"**{pattern}**", f"**{rate}**", f"**{interval}**"
        label = AGENT_LABELS.get(r.agent, r.agent)
        lines.append(
            f"| {label} | {r.split} | {kind} | {pattern} | {r.n} | {r.successes} | {rate} | {interval} |"
        )
    return "\n".join(lines) + "\n"
