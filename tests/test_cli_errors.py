"""Command-line mistakes end in one line ``<prog>: error: <what is wrong>`` and exit code 2.

Every case runs ``rlselect.cli.main`` in this process (as ``tests/test_cli_learner.py`` does)
on small datasets of the test-double env (``tests/fake_highway_env.py``).
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import pytest

from rlselect.cli import main
from rlselect.dataset import Manifest, write_manifest, write_metadata

FAKE = ("--env-factory", "fake_highway_env:make_env")


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``main(args)``: exit code and stdout (stderr must hold no traceback)."""
    capsys.readouterr()
    code = main(list(args))
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "Traceback" not in captured.out
    return code, captured.out


def _error(capsys: pytest.CaptureFixture[str], prog: str, *args: str) -> str:
    """Run a command that must fail: exit code 2 and one line ``prog: error: ...``; the message."""
    code, out = _run(capsys, prog, *args)
    assert code == 2, out
    lines = out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), out
    return lines[0].removeprefix(f"{prog}: error: ")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An options and a high-level dataset of about 30 transitions each."""
    from rlselect.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("data")
    out = {}
    for mode in ("options", "highlevel"):
        out[mode] = root / mode
        config = CollectConfig(out=str(out[mode]), transitions=30, workers=1, mode=mode, env_factory=FAKE[1])
        collect(config, progress=False)
    return out


# ----------------------------------------------------------------------------- collect


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--transitions", "0"), "--transitions must be >= 1, got --transitions 0"),
        (("--workers", "-1"), "--workers must be >= 0, got --workers -1"),
        (
            ("--min-vehicles", "10", "--max-vehicles", "5"),
            "--min-vehicles must be <= --max-vehicles, got --min-vehicles 10, --max-vehicles 5",
        ),
        (("--env-factory", "nocolon"), "--env-factory must be 'module:function', got --env-factory nocolon"),
        (
            ("--mode", "highlevel", "--greedy-fraction", "0.5"),
            "--greedy-fraction > 0 needs --mode options, got --greedy-fraction 0.5, --mode highlevel",
        ),
        (
            ("--rollout-horizon", "5", "--branch-actions", "2"),
            "--rollout-horizon > 0 excludes --branch-actions > 0",
        ),
        (("--seed", "-1"), "--seed must be >= 0, got --seed -1"),
        (("--stall-timeout", "0"), "--stall-timeout must be > 0"),
        (("--env", "bogus_key=3"), "env override 'bogus_key': HighwayConfig has no such field"),
        (("--env-factory", "nosuch.mod:fn"), "env factory 'nosuch.mod:fn' cannot be imported"),
    ],
)
def test_collect_mistakes_are_one_line_and_create_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: tuple[str, ...], message: str
) -> None:
    out = tmp_path / "ds"
    base = ["--out", str(out), "--no-progress"]
    if "--transitions" not in args:
        base += ["--transitions", "5"]
    assert message in _error(capsys, "collect", *base, *args)
    assert not out.exists()


def test_out_that_is_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], datasets: dict[str, Path]
) -> None:
    file = tmp_path / "a_file"
    file.write_text("x")
    below = file / "sub"
    data = str(datasets["options"])
    for out in (file, below):
        want = f"--out {file} exists and is not a directory" if out == file else f"{file} is not a directory"
        assert want in _error(
            capsys, "collect", "--out", str(out), "--transitions", "5", "--no-progress", *FAKE
        )
        assert want in _error(capsys, "train", "--data", data, "--out", str(out), "--steps", "2")
        assert want in _error(capsys, "tune", "--data", data, "--out", str(out), "--objective", "td")
    assert file.read_text() == "x"


def test_collect_that_cannot_start_a_worker_names_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An env factory that raises in the workers: the one-line error gives the exception (not
    "exit code 0"); the factory's traceback is a diagnostic on stderr, shown once."""
    out = tmp_path / "ds"
    capsys.readouterr()
    code = main(["collect", "--out", str(out), "--transitions", "5", "--workers", "2", "--no-progress",
                 *FAKE, "--env", "fail_init=true"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 2
    assert captured.out.strip() == (
        "collect: error: workers keep failing at start-up: the env factory 'fake_highway_env:make_env' "
        "raised RuntimeError: fake simulator cannot start"
    )
    assert captured.err.count("Traceback") == 1 and "cannot build its environment" in captured.err
    assert not out.exists()  # no half-made dataset for `train` to trip over


# ----------------------------------------------------------------------------- train


def test_train_on_a_dataset_a_failed_collect_left(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The directory an older failed collect left: ``"env": null``, no chunks."""
    root = tmp_path / "left"
    write_manifest(root, Manifest())
    write_metadata(root, {"mode": "options", "collect": {}, "env": None})
    for extra in ((), ("--rediscount",), ("--change-penalty", "-0.1")):
        message = _error(capsys, "train", "--data", str(root), "--out", str(tmp_path / "r"), *extra)
        assert message == f"dataset {root} has no committed transitions"


@pytest.mark.parametrize("content", ["[1, 2]", '"text"', "{broken", '{"format": 1, "segments": [3]}'])
def test_a_manifest_that_is_not_an_object_is_a_manifest_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str
) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    (root / "manifest.json").write_text(content)
    message = _error(capsys, "train", "--data", str(root), "--out", str(tmp_path / "r"))
    assert "manifest" in message and str(root) in message
    code, out = _run(capsys, "verify", str(root))
    report = json.loads(out)
    assert code == 1 and report["error"] == "ManifestError" and not report["ok"]


def test_metadata_that_is_not_an_object_is_a_dataset_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], datasets: dict[str, Path]
) -> None:
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(datasets["options"], root)
    (root / "metadata.json").write_text("[]")
    message = _error(capsys, "train", "--data", str(root), "--out", str(tmp_path / "r"))
    assert message == f"unreadable {root / 'metadata.json'}: a JSON list, not an object"


def test_train_and_tune_name_the_data_mode_against_the_requested_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], datasets: dict[str, Path]
) -> None:
    opt, hl = datasets["options"], datasets["highlevel"]
    for data, asked, held in ((opt, "highlevel", "options"), (hl, "options", "highlevel")):
        want = f"dataset {data} holds {held} data, the requested mode is {asked}"
        out = str(tmp_path / "r")
        assert _error(capsys, "train", "--data", str(data), "--out", out, "--mode", asked) == want
        assert (
            _error(capsys, "tune", "--data", str(data), "--out", out, "--mode", asked, "--objective", "td")
            == want
        )


def test_resume_from_a_junk_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], datasets: dict[str, Path]
) -> None:
    run = tmp_path / "run"
    args = ("--data", str(datasets["options"]), "--out", str(run), "--no-progress")
    code, out = _run(capsys, "train", *args, "--steps", "2")
    assert code == 0, out
    last = run / "checkpoints" / "last.pt"
    last.write_bytes(b"junk junk junk")
    message = _error(capsys, "train", *args, "--steps", "4", "--resume")
    assert message.startswith(f"{last} is not a readable checkpoint")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--steps", "0"), "TrainConfig.steps: invalid value 0"),
        (("--planner-prior", "nan"), "TrainConfig.network.planner_prior: invalid value nan"),
    ],
)
def test_train_rejects_settings_that_would_silently_do_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    datasets: dict[str, Path],
    extra: tuple[str, ...],
    message: str,
) -> None:
    run = tmp_path / "run"
    assert _error(capsys, "train", "--data", str(datasets["options"]), "--out", str(run), *extra) == message
    assert not run.exists()


def test_train_rejects_the_same_dataset_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], datasets: dict[str, Path]
) -> None:
    data = datasets["options"]
    other_spelling = data.parent / "." / data.name
    for second in (data, other_spelling):
        message = _error(capsys, "train", "--data", str(data), str(second), "--out", str(tmp_path / "r"))
        assert message.startswith(f"dataset {str(second)!r} is given twice")


# ----------------------------------------------------------------------------- tune


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--steps", "0"), "--steps must be >= 1, got --steps 0"),
        (("--reports", "0"), "--reports must be >= 1, got --reports 0"),
        (("--trials", "-1"), "--trials must be >= 0, got --trials -1"),
        (("--storage", "bogus://x"), "Optuna storage 'bogus://x' cannot be opened (NoSuchModuleError"),
        (("--storage", "bogus"), "Optuna storage 'bogus' cannot be opened"),
        (
            ("--objective", "eval", "--eval-seconds", "-1"),
            "--eval-seconds must be > 0, got --eval-seconds -1.0",
        ),
    ],
)
def test_tune_mistakes_are_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    datasets: dict[str, Path],
    extra: tuple[str, ...],
    message: str,
) -> None:
    args = ["--data", str(datasets["options"]), "--out", str(tmp_path / "t"), "--no-progress"]
    if "--objective" not in extra:
        args += ["--objective", "td"]
    assert message in _error(capsys, "tune", *args, "--trials", "1", "--steps", "2", *extra)


def test_tune_on_missing_or_empty_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nothing"
    out = str(tmp_path / "t")
    assert _error(capsys, "tune", "--data", str(missing), "--out", out) == (
        f"no manifest at {missing / 'manifest.json'}"
    )
    empty = tmp_path / "empty"
    write_manifest(empty, Manifest())
    assert (
        _error(capsys, "tune", "--data", str(empty), "--out", out)
        == f"dataset {empty} has no committed transitions"
    )


# ----------------------------------------------------------------------------- report


def _episode_record() -> dict[str, object]:
    from rlselect.evaluate import EpisodeRecord

    kinds = {"int": 0, "float": 1.0, "bool": False}
    rec: dict[str, object] = {f.name: kinds.get(str(getattr(f.type, "__name__", f.type)), "x")
                              for f in fields(EpisodeRecord)}  # fmt: skip
    rec.update(agent="greedy", kind="random", scenario="random_n10_s0", n_vehicles=10)
    return rec


def test_report_names_a_corrupt_summary_and_corrupt_units(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    units = out / "units" / "greedy" / "m0"
    units.mkdir(parents=True)
    good = units / "a.json"
    good.write_text(json.dumps(_episode_record()))
    summary = out / "summary.json"
    for content, what in (("{broken", "is not readable JSON"), ("[1]", "is a JSON list, not an object")):
        summary.write_text(content)
        message = _error(capsys, "report", str(out), "--no-plots")
        assert message.startswith(f"{summary} {what}") and "repair or remove it" in message
    summary.unlink()
    bad = units / "b.json"
    bad.write_text("{half a reco")
    message = _error(capsys, "report", str(out), "--no-plots")
    assert message.startswith("1 unit file(s) cannot be read: ") and str(bad) in message
    good.write_text("[]")  # every unit unreadable: named, not "no stored episodes"
    message = _error(capsys, "report", str(out), "--no-plots")
    assert message.startswith("2 unit file(s) cannot be read: ") and str(good) in message
    good.write_text(json.dumps(_episode_record()))
    bad.unlink()
    code, stdout = _run(capsys, "report", str(out), "--no-plots")
    assert code == 0 and json.loads(stdout)["episodes"] == 1
