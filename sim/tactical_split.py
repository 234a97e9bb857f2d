"""Train / held-out split of the tactical scene family, the seeded sampler and the guard.

The held-out part is fixed in :data:`HELD_OUT`: whole patterns, a band of common speeds and,
per pattern, a band of the timing parameter. A scene is held out when any of them applies
(:func:`is_held_out`); training data may contain only the rest. Collection calls
:func:`assert_not_held_out` on what it is about to run.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sim.scenarios import Scenario
from sim.tactical import Split, TacticalScene, make_scene, parse_name, quantize
from sim.tactical_patterns import MAX_DISTRACTORS, PATTERNS, TacticalParams, TacticalParamsError

_MAX_DRAWS = 10_000
"""Rejection-sampling attempts per scene before the sampler gives up."""


@dataclass(frozen=True, slots=True)
class HeldOutConfig:
    """What no training data may contain (closed ranges, on the quantised parameters)."""

    patterns: tuple[str, ...]
    """Patterns held out entirely (their controls too)."""
    speed_band: tuple[float, float]
    """Common speeds held out in every pattern [m/s]."""
    timing_bands: tuple[tuple[str, float, float], ...]
    """(pattern, lo, hi): timing values held out in that pattern [s]."""

    def __post_init__(self) -> None:
        for name in self.patterns + tuple(p for p, _, _ in self.timing_bands):
            if name not in PATTERNS:
                raise TacticalParamsError("held_out", f"unknown pattern {name!r}")
        bands = (self.speed_band, *((lo, hi) for _, lo, hi in self.timing_bands))
        if any(not lo <= hi for lo, hi in bands):
            raise TacticalParamsError("held_out", "every band needs lo <= hi")

    def timing_band(self, pattern: str) -> tuple[float, float] | None:
        """The held-out timing band of ``pattern`` [s] (``None``: none)."""
        for name, lo, hi in self.timing_bands:
            if name == pattern:
                return lo, hi
        return None


HELD_OUT = HeldOutConfig(
    patterns=("trap_lane",),
    speed_band=(22.0, 24.0),
    timing_bands=(
        ("boxed_in", 2.6, 2.8),
        ("brake_to_merge", 0.6, 0.7),
        ("slow_platoon", 1.8, 2.0),
        ("closing_gap", 10.0, 11.0),
    ),
)
"""The fixed held-out part: the trap pattern, common speeds 22-24 m/s, the top of each timing
range (``docs/tactical.md``)."""


class HeldOutSceneError(RuntimeError):
    """A scene of the held-out part was about to enter training data; names it."""

    def __init__(self, scene: str, reason: str) -> None:
        super().__init__(f"tactical scene {scene!r} is held out ({reason}); training data may not contain it")
        self.scene = scene
        self.reason = reason


def held_out_reason(pattern: str, params: TacticalParams, config: HeldOutConfig = HELD_OUT) -> str | None:
    """Why ``pattern`` under ``params`` is held out; ``None`` when it belongs to training."""
    q = quantize(params)
    if pattern in config.patterns:
        return f"pattern {pattern}"
    lo, hi = config.speed_band
    if lo <= q.speed <= hi:
        return f"speed {q.speed:.2f} m/s in [{lo}, {hi}]"
    band = config.timing_band(pattern)
    if band is not None and band[0] <= q.timing <= band[1]:
        return f"timing {q.timing:.2f} s in [{band[0]}, {band[1]}]"
    return None


def is_held_out(scene: TacticalScene | Scenario, config: HeldOutConfig = HELD_OUT) -> bool:
    """True when ``scene`` (a record, or a scenario with a tactical name) is held out."""
    return _reason(scene, config) is not None


def _reason(scene: TacticalScene | Scenario, config: HeldOutConfig) -> str | None:
    if isinstance(scene, TacticalScene):
        return held_out_reason(scene.pattern, scene.params, config)
    parsed = parse_name(scene.name)
    return None if parsed is None else held_out_reason(parsed[0], parsed[1], config)


def assert_not_held_out(scenes: Iterable[TacticalScene | Scenario], config: HeldOutConfig = HELD_OUT) -> None:
    """The guard collection calls: passes when no scene is held out (scenarios that are not
    tactical always pass).

    Raises:
        HeldOutSceneError: naming the first held-out scene and why.
    """
    for scene in scenes:
        reason = _reason(scene, config)
        if reason is not None:
            raise HeldOutSceneError(scene.name, reason)


def scene(pattern: str, params: TacticalParams, config: HeldOutConfig = HELD_OUT) -> TacticalScene:
    """The record of ``pattern`` under ``params`` with its split decided by ``config``."""
    split: Split = "held-out" if held_out_reason(pattern, params, config) is not None else "train"
    return make_scene(pattern, params, split)


def _draw(rng: np.random.Generator, pattern: str, control_fraction: float) -> TacticalParams:
    spec = PATTERNS[pattern]
    return quantize(
        TacticalParams(
            speed=float(rng.uniform(*spec.speed_range)),
            shift=float(rng.uniform(*spec.shift_range)),
            timing=float(rng.uniform(*spec.timing_range)),
            distractors=int(rng.integers(0, MAX_DISTRACTORS + 1)),
            mirrored=bool(rng.random() < 0.5),
            control=bool(rng.random() < control_fraction),
        )
    )


def sample(
    split: Split, n: int, seed: int, control_fraction: float = 0.25, config: HeldOutConfig = HELD_OUT
) -> list[TacticalScene]:
    """``n`` scenes of ``split``, everything drawn from ``seed`` (same seed: same scenes).

    Each scene: a pattern uniformly among those the split can contain, every parameter
    uniform in the pattern's range (distractors uniform in 0..4, mirrored with probability
    1/2, a control with probability ``control_fraction``), redrawn until it falls in
    ``split``.

    Raises:
        TacticalParamsError: for a bad ``split``, ``n``, ``seed`` or ``control_fraction``.
    """
    if split not in ("train", "held-out"):
        raise TacticalParamsError("split", f"must be 'train' or 'held-out', got {split!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise TacticalParamsError("n", f"must be an int >= 0, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise TacticalParamsError("seed", f"must be an int >= 0, got {seed!r}")
    if not 0.0 <= control_fraction <= 1.0:
        raise TacticalParamsError("control_fraction", f"must lie in [0, 1], got {control_fraction!r}")
    names = sorted(PATTERNS) if split == "held-out" else sorted(set(PATTERNS) - set(config.patterns))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7AC7]))
    out: list[TacticalScene] = []
    for _ in range(n):
        pattern = names[int(rng.integers(len(names)))]
        for _attempt in range(_MAX_DRAWS):
            params = _draw(rng, pattern, control_fraction)
            held = held_out_reason(pattern, params, config) is not None
            if held == (split == "held-out"):
                out.append(make_scene(pattern, params, split))
                break
        else:
            raise TacticalParamsError("split", f"no {split} scene of {pattern} in {_MAX_DRAWS} draws")
    return out
