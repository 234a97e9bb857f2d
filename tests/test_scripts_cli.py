"""The scripts of ``benchmarks/`` and ``experiments/`` on the command line: ``--help`` exits 0 at
once (it starts no benchmark), and a user mistake gives argparse's one line
``<prog>: error: <what is wrong>`` with exit code 2: no traceback, no warning, no result.

Every case exits before any real work; the subprocesses run a few at a time (most of their
time is importing torch), so the file takes seconds, not the scripts' minutes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    str(p.relative_to(ROOT)) for d in ("benchmarks", "experiments") for p in (ROOT / d).glob("*.py")
)

B, X = "benchmarks/", "experiments/"
ERROR_CASES: dict[str, tuple[str, list[str], str]] = {
    # id: (script, arguments ({tmp}: the fixture files' folder), text of the error line)
    "bench_env-scenes-0": (B + "bench_env.py", ["--scenes", "0"], "--scenes must be >= 1"),
    "bench_env-sim-seconds-0": (B + "bench_env.py", ["--sim-seconds", "0"], "--sim-seconds must be > 0"),
    "bench_planner-scenes-0": (B + "bench_planner.py", ["--scenes", "0"], "--scenes must be >= 1"),
    "bench_planner-sizes-negative": (B + "bench_planner.py", ["--sizes", "-5"], "--sizes must be >= 0"),
    "bench_commonroad-horizon-0": (B + "bench_commonroad.py", ["--horizon", "0"], "--horizon must be > 0"),
    "bench_commonroad-data-missing": (
        B + "bench_commonroad.py",
        ["--data", "{tmp}/missing", "--no-peer"],
        "is not a folder",
    ),
    "bench_evaluate-workers-negative": (
        B + "bench_evaluate.py",
        ["--workers", "-1"],
        "--workers must be >= 0",
    ),
    "bench_evaluate-scenarios-0": (
        B + "bench_evaluate.py",
        ["--scenarios-per-n", "0"],
        "--scenarios-per-n must be >= 1",
    ),
    "bench_highway_env-episodes-0": (
        B + "bench_highway_env.py",
        ["--episodes", "0"],
        "--episodes must be >= 1",
    ),
    "bench_highway_env-unknown-setting": (
        B + "bench_highway_env.py",
        ["--settings", "nowhere"],
        "unknown settings",
    ),
    "peer_reactive-max-seconds-0": (
        B + "peer_reactive.py",
        ["--scenario", "x.cr.xml", "--max-seconds", "0"],
        "--max-seconds must be > 0",
    ),
    "bench_train-steps-0": (B + "bench_train.py", ["--no-collect", "--steps", "0"], "--steps must be >= 1"),
    "bench_train-steps-negative": (B + "bench_train.py", ["--steps", "-1"], "--steps must be >= 1"),
    "band_target_odds-missing-csv": (
        X + "band_target_odds.py",
        ["{tmp}/missing.csv"],
        "not an existing file",
    ),
    "band_target_odds-scenarios-negative": (
        X + "band_target_odds.py",
        ["{tmp}/episodes.csv", "--scenarios", "-3"],
        "--scenarios must be >= 1",
    ),
    "band_target_odds-draws-0": (
        X + "band_target_odds.py",
        ["{tmp}/episodes.csv", "--draws", "0"],
        "--draws must be >= 1",
    ),
    "label_stats-missing-dir": (X + "label_stats.py", ["{tmp}/missing"], "not an existing directory"),
    "label_stats-empty-dir": (X + "label_stats.py", ["{tmp}/empty"], "no manifest"),
    "label_stats-no-speed-feature": (
        X + "label_stats.py",
        ["{tmp}/no_speed_feature"],
        "lacks the planned-speed gap feature",
    ),
    "selection_rules-run-bad-rule": (
        X + "selection_rules.py",
        ["run", "--models", "{tmp}/models", "--out", "{tmp}/rules.jsonl", "--rules", "greedy", "m1"],
        "bad rule 'm1'",
    ),
    "selection_rules-summary-missing": (
        X + "selection_rules.py",
        ["summary", "{tmp}/missing.jsonl"],
        "not an existing file",
    ),
    "selection_rules-summary-malformed": (
        X + "selection_rules.py",
        ["summary", "{tmp}/malformed.jsonl"],
        "malformed.jsonl:2: not JSON",
    ),
    "snapshot_fidelity-episodes-0": (
        X + "snapshot_fidelity.py",
        ["--episodes", "0"],
        "--episodes must be >= 1",
    ),
    "snapshot_fidelity-vehicles-negative": (
        X + "snapshot_fidelity.py",
        ["--vehicles", "-1"],
        "--vehicles must be >= 0",
    ),
    "critical_values-missing-models": (
        X + "critical_values.py",
        ["--models", "{tmp}/missing", "--out", "{tmp}/out.json"],
        "not an existing directory",
    ),
    "critical_values-decisions-0": (
        X + "critical_values.py",
        ["--models", "{tmp}/models", "--out", "{tmp}/out.json", "--decisions", "0"],
        "--decisions must be >= 1",
    ),
    "paired_runs-missing-csv": (
        X + "paired_runs.py",
        ["--reference", "a", "--take", "a={tmp}/missing.csv:options"],
        "not an existing file",
    ),
    "rollout_oracle-workers-0": (
        X + "rollout_oracle.py",
        ["run", "--out", "{tmp}/oracle.jsonl", "--workers", "0"],
        "--workers must be >= 1",
    ),
}


def _write_fixture_files(tmp: Path) -> None:
    """The inputs the cases name: a CSV, an empty folder, a dataset whose gaps have the paper's 5
    features (no planned speed), a models folder, a malformed JSON-lines file."""
    from rlselect.dataset import (
        EpisodeBuffer,
        Manifest,
        chunk_schema,
        commit_chunk,
        write_chunk,
        write_manifest,
        write_metadata,
    )

    (tmp / "episodes.csv").write_text("agent,scenario\n")
    (tmp / "empty").mkdir()
    obs = {
        "ego": np.zeros(3, np.float32),
        "vehicles": np.zeros((2, 3), np.float32),
        "vehicles_mask": np.zeros(2, np.int8),
        "gaps": np.zeros((2, 5), np.float32),
        "action_mask": np.ones(2, np.int8),
    }
    buffer = EpisodeBuffer()
    buffer.add(obs, 0, 0.0, obs, 1, True)
    arrays = buffer.arrays(template=obs)
    data = tmp / "no_speed_feature"
    write_manifest(data, commit_chunk(Manifest(), write_chunk(data, 0, 0, arrays), chunk_schema(arrays)))
    write_metadata(data, {"mode": "options", "collect": {}})
    checkpoint = tmp / "models" / "seed_0" / "checkpoints" / "last.pt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"")
    record = '{"rule": "greedy", "scenario": "eval_n10_0", "kind": "random", "n": 10, "avg_speed": 25.0, '
    (tmp / "malformed.jsonl").write_text(record + '"lane_changes": 1}\n{"rule": \n')


def _run(script: str, args: list[str]) -> subprocess.CompletedProcess[str]:
    """The script run from the repository root; a minute at most (the benchmarks take minutes)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, script, *args], cwd=ROOT, capture_output=True, text=True, timeout=60, env=env
    )


@pytest.fixture(scope="module")
def runs(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[dict[str, Future[subprocess.CompletedProcess[str]]]]:
    """Every case started at once on a few threads (each a subprocess), by id; ``help:<script>``
    for the ``--help`` of each script."""
    tmp = tmp_path_factory.mktemp("scripts_cli")
    _write_fixture_files(tmp)
    with ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 2))) as pool:
        futures = {
            case: pool.submit(_run, script, [a.replace("{tmp}", str(tmp)) for a in args])
            for case, (script, args, _) in ERROR_CASES.items()
        }
        futures.update({f"help:{script}": pool.submit(_run, script, ["--help"]) for script in SCRIPTS})
        yield futures


def test_every_script_has_an_error_case() -> None:
    assert SCRIPTS
    assert {script for script, _, _ in ERROR_CASES.values()} == set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_exits_at_once(runs: dict[str, Future[subprocess.CompletedProcess[str]]], script: str) -> None:
    result = runs[f"help:{script}"].result()
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: ")
    assert result.stderr == ""


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_a_user_mistake_is_one_error_line(
    runs: dict[str, Future[subprocess.CompletedProcess[str]]], case: str
) -> None:
    script, _, expected = ERROR_CASES[case]
    result = runs[case].result()
    assert "Traceback" not in result.stderr
    assert "Warning" not in result.stderr
    assert result.returncode == 2, result.stderr
    assert result.stdout == ""
    errors = [line for line in result.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1, result.stderr
    assert errors[0] == result.stderr.splitlines()[-1]
    assert errors[0].startswith(Path(script).name)
    assert expected in errors[0]
