"""Plot validation speed per variant from ``selection_rules.py run`` files (session 4 figure).

Each ``--variant LABEL|FILE|RULE[,RULE...]`` is one row of the figure: one dot per rule (a
model, or an ensemble rule) at its mean speed over the densities, and a bar at their mean.
``--reference`` draws a vertical line, e.g. greedy's speed on the same suite::

    python experiments/plot_variants.py --out docs/figures/s4_validation_variants.png \
        --reference "greedy|runs/s4/rules_s3models.jsonl|greedy" \
        --variant "paper protocol|runs/s4/rules_s3models.jsonl|m0,m1,m2,m3,m4" ...

A figure of ``docs/`` is redrawn from its spec, a JSON file with the same three parts
(``{"out": ..., "reference": [...], "variants": [...]}``) under ``experiments/figures/``::

    python experiments/plot_variants.py --spec experiments/figures/s6_validation.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from selection_rules import RecordsError, read_records, speed_by_density  # the sibling script


def density_mean(path: Path, rule: str) -> float:
    """Mean over the densities of the per-density mean speed of ``rule`` in ``path`` [m/s]."""
    speeds = speed_by_density(read_records([path]), rule)
    if not speeds:
        raise SystemExit(f"no random-suite episodes of rule {rule!r} in {path}")
    return float(np.mean(speeds))


def parse(spec: str) -> tuple[str, Path, list[str]]:
    """``LABEL|FILE|RULE[,RULE...]`` -> (label, file, rules); a rule may contain ``|``."""
    parts = spec.split("|", 2) if isinstance(spec, str) else []
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"bad spec {spec!r}: expected LABEL|FILE|RULE[,RULE...]")
    return parts[0], Path(parts[1]), parts[2].split(",")


def main() -> None:
    """CLI."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, help="JSON file with out, reference and variants")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--variant", action="append", default=[], help="LABEL|FILE|RULE[,RULE...]")
    parser.add_argument("--reference", action="append", default=[], help="LABEL|FILE|RULE")
    parser.add_argument("--title", default="Validation suite: mean speed over the densities")
    args = parser.parse_args()
    if args.spec is not None:
        try:
            spec = json.loads(args.spec.read_text())
        except OSError as exc:
            parser.error(f"--spec {args.spec}: {exc.strerror or exc}")
        except ValueError as exc:  # not JSON, not text
            parser.error(f"--spec {args.spec}: not JSON ({exc})")
        if not isinstance(spec, dict) or not all(
            isinstance(spec.get(k, []), list) for k in ("variants", "reference")
        ):
            parser.error(
                f'--spec {args.spec}: expected {{"out": ..., "reference": [...], "variants": [...]}}'
            )
        args.out = args.out or (Path(spec["out"]) if spec.get("out") else None)
        args.variant += spec.get("variants", [])
        args.reference += spec.get("reference", [])
    if args.out is None or not args.variant:
        parser.error("give --spec, or --out and at least one --variant")
    try:
        variants = [parse(s) for s in args.variant]
        references = [parse(s) for s in args.reference]
    except ValueError as exc:
        parser.error(str(exc))
    missing = sorted({str(file) for _, file, _ in [*variants, *references] if not file.is_file()})
    if missing:
        parser.error(f"no such records file: {', '.join(missing)}")
    try:
        variant_speeds = [[density_mean(file, r) for r in rules] for _, file, rules in variants]
        reference_speeds = [density_mean(file, rules[0]) for _, file, rules in references]
    except RecordsError as exc:
        parser.error(str(exc))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 0.45 * len(variants) + 1.4))
    lowest = np.inf
    for row, speeds in enumerate(variant_speeds):
        lowest = min(lowest, *speeds)
        ax.barh(row, np.mean(speeds), color="tab:blue", alpha=0.3)
        ax.plot(speeds, [row] * len(speeds), "o", color="tab:blue", ms=4)
        ax.text(max(speeds) + 0.03, row, f"{np.mean(speeds):.2f}", va="center", fontsize=8)
    for (label, _file, _rules), value in zip(references, reference_speeds, strict=True):
        ax.axvline(value, color="tab:red", ls="--", lw=1)
        ax.text(value, len(variants) - 0.4, f" {label} {value:.2f}", color="tab:red", fontsize=8)
    ax.set_yticks(range(len(variants)), [v[0] for v in variants], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(min(23.0, np.floor(lowest * 4 - 0.5) / 4), 24.8)  # every dot inside, 23 at the least
    ax.set_xlabel("mean speed over n = 10..80 [m/s]  (dots: models or rules, bar: mean)")
    ax.set_title(args.title, fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(args.out)


if __name__ == "__main__":
    main()
