"""CLI smoke runs: `python -m rlselect collect` (test-double env) then `train`, with resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rlselect.cli import COMMANDS, Command, build_parser, main

TESTS = Path(__file__).resolve().parent


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "rlselect", *args], capture_output=True, text=True,
                          env=env, timeout=120, check=False)  # fmt: skip


def test_collect_and_train_from_the_command_line(tmp_path: Path) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    proc = _cli("collect", "--out", str(data), "--transitions", "40", "--workers", "2",
                "--mode", "highlevel", "--env-factory", "fake_highway_env:make_env",
                "--env", "step_sleep_s=0.001")  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["transitions"] >= 40
    assert "tr_s" in proc.stderr  # the progress bar reports transitions per second

    proc = _cli("train", "--data", str(data), "--out", str(run), "--steps", "40",
                "--log-every", "10", "--checkpoint-every", "20")  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["step"] == 40 and not out["resumed"] and out["checkpoint"]
    config = json.loads((run / "config.json").read_text())
    assert config["network"]["mode"] == "highlevel"  # taken from the dataset's metadata

    proc = _cli("train", "--data", str(data), "--out", str(run), "--steps", "60")
    assert proc.returncode == 2 and "--resume" in proc.stdout
    proc = _cli("train", "--data", str(data), "--out", str(run), "--steps", "60", "--resume",
                "--log-every", "10", "--checkpoint-every", "20")  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["step"] == 60 and out["resumed"]


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``main(args)`` in this process (no interpreter or torch start-up): exit code and stdout.

    The real entry point, ``python -m rlselect``, is run by the test above."""
    capsys.readouterr()
    code = main(list(args))
    return code, capsys.readouterr().out


def _fake_collect(capsys: pytest.CaptureFixture[str], out: Path, *extra: str) -> str:
    code, stdout = _run(capsys, "collect", "--out", str(out), "--workers", "1", "--no-progress",
                        "--env-factory", "fake_highway_env:make_env", *extra)  # fmt: skip
    assert code == 0, stdout
    return stdout


def test_train_extension_flags_reach_the_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    _fake_collect(capsys, data, "--transitions", "30", "--mode", "options")
    run = tmp_path / "duel"
    code, out = _run(capsys, "train", "--data", str(data), "--out", str(run), "--steps", "20", "--dueling",
                     "--keep-dead-end-truncations", "--loss", "huber", "--huber-delta", "0.5")  # fmt: skip
    assert code == 0, out
    config = json.loads((run / "config.json").read_text())
    assert config["network"]["dueling"] is True
    assert config["drop_dead_end_truncations"] is False
    assert (config["loss"], config["huber_delta"]) == ("huber", 0.5)
    run = tmp_path / "offset"
    code, out = _run(
        capsys, "train", "--data", str(data), "--out", str(run), "--steps", "5", "--value-offset", "auto"
    )
    assert code == 0, out
    assert json.loads((run / "config.json").read_text())["network"]["value_offset"] > 0
    code, out = _run(capsys, "train", "--data", str(data), "--out", str(tmp_path / "o2"), "--steps", "5",
                     "--value-offset", "high")  # fmt: skip
    assert code == 2 and "train: error: --value-offset" in out
    # the prior needs the planned-speed feature, which this dataset does not have
    code, out = _run(capsys, "train", "--data", str(data), "--out", str(tmp_path / "prior"), "--steps", "5",
                     "--planner-prior", "6")  # fmt: skip
    assert code == 2 and "train: error: NetworkConfig.planner_prior" in out
    # so does evaluating the greedy agent
    code, out = _run(capsys, "train", "--data", str(data), "--out", str(tmp_path / "g5"), "--steps", "5",
                     "--target-policy", "greedy")  # fmt: skip
    assert code == 2 and "train: error: TrainConfig.target_policy" in out


def test_train_evaluates_the_greedy_agent_on_speed_feature_data(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    _fake_collect(capsys, data, "--transitions", "30", "--mode", "options", "--env", "gap_speed_feature=true")
    code, out = _run(capsys, "train", "--data", str(data), "--out", str(run), "--steps", "20",
                     "--target-policy", "greedy")  # fmt: skip
    assert code == 0, out
    config = json.loads((run / "config.json").read_text())
    assert config["target_policy"] == "greedy" and config["network"]["gap_dim"] == 6


def test_registry_plugs_in_new_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert [c.name for c in COMMANDS][:2] == ["collect", "train"]
    extra = (*COMMANDS, Command("hello", "cli_plugin_double", "a plugged-in command"))
    sys.modules.pop("cli_plugin_double", None)
    plugin = TESTS / "cli_plugin_double.py"
    assert plugin.exists()
    assert main(["hello", "--name", "x"], commands=extra) == 7
    assert "hello x" in capsys.readouterr().out
    parser = build_parser(COMMANDS)
    with pytest.raises(SystemExit):
        parser.parse_args(["nope"])


def test_verify_names_a_corrupted_chunk(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rlselect.collect import CollectConfig, collect
    from rlselect.dataset import read_manifest

    root = tmp_path / "data"
    collect(CollectConfig(out=str(root), transitions=15, workers=1, env_factory="fake_highway_env:make_env"),
            progress=False)  # fmt: skip
    assert main(["verify", str(root)]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True
    victim = read_manifest(root).chunks[0].file
    path = root / victim
    raw = bytearray(path.read_bytes())
    raw[-30] ^= 0x55
    path.write_bytes(bytes(raw))
    assert main(["verify", str(root)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["error"] == "CorruptChunkError" and report["chunk"] == victim and not report["ok"]


def test_train_joins_several_datasets_of_one_mode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sizes = {}
    for name, mode, seed in (("a", "options", "0"), ("b", "options", "1"), ("hl", "highlevel", "0")):
        out = _fake_collect(capsys, tmp_path / name, "--transitions", "20", "--mode", mode, "--seed", seed)
        sizes[name] = json.loads(out.strip().splitlines()[-1])["transitions"]
    run = tmp_path / "run"
    both = (str(tmp_path / "a"), str(tmp_path / "b"))
    code, out = _run(capsys, "train", "--data", *both, "--out", str(run), "--steps", "10")
    assert code == 0, out
    assert json.loads((run / "result.json").read_text())["transitions"] == sizes["a"] + sizes["b"]
    # the test-double env records no change penalty, so it cannot be retargeted
    code, out = _run(
        capsys, "train", "--data", *both, "--out", str(tmp_path / "p"), "--change-penalty", "-0.1"
    )
    assert code == 2 and "env.change_penalty" in out
    code, out = _run(
        capsys, "train", "--data", str(tmp_path / "a"), str(tmp_path / "hl"), "--out", str(tmp_path / "x")
    )
    assert code == 2 and "different modes" in out


def test_train_resumes_a_checkpoint_of_the_commit_ordered_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run trained before the episode-order loader (it read chunks in commit order) resumes on its
    own rows: one note line, and the same weights as an uninterrupted run on them."""
    import torch

    from rlselect.dataset import (
        Manifest,
        chunk_schema,
        commit_chunk,
        read_chunk,
        read_manifest,
        write_chunk,
        write_manifest,
    )

    data, before = tmp_path / "data", tmp_path / "before"
    _fake_collect(capsys, data, "--transitions", "30", "--mode", "options")
    manifest = read_manifest(data)
    commit = (*manifest.chunks[1:], manifest.chunks[0])  # as two workers might have committed them
    write_manifest(data, Manifest(chunks=commit, failed=manifest.failed, schema=manifest.schema))
    renumbered = Manifest()  # the same chunks, numbered in that commit order: what the loader read
    for episode, record in enumerate(commit):
        arrays = read_chunk(data, record)
        record = write_chunk(before, episode, record.seed, arrays)
        renumbered = commit_chunk(renumbered, record, chunk_schema(arrays))
    write_manifest(before, renumbered)
    (before / "metadata.json").write_bytes((data / "metadata.json").read_bytes())
    flags = ("--value-offset", "auto", "--log-every", "5", "--checkpoint-every", "10", "--no-progress")

    def train(source: Path, run: str, steps: int, *more: str) -> tuple[int, str]:
        out = str(tmp_path / run)
        return _run(
            capsys, "train", "--data", str(source), "--out", out, "--steps", str(steps), *flags, *more
        )

    assert train(before, "straight", 40)[0] == 0
    assert train(before, "old", 20)[0] == 0  # the old run, stopped at step 20
    code, out = train(data, "old", 40, "--resume")
    assert code == 0, out
    lines = out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("train: note: ") and "commit order" in lines[0], out
    assert json.loads(lines[1])["resumed"] and json.loads(lines[1])["step"] == 40
    a, b = (
        torch.load(tmp_path / r / "checkpoints" / "last.pt", weights_only=True) for r in ("straight", "old")
    )
    assert a["config"] == b["config"] and a["data"] == b["data"]
    for key in ("model", "target"):
        assert all(torch.equal(a[key][name], b[key][name]) for name in a[key])
    shuffled = tmp_path / "shuffled"  # other rows than either order: refused as before (their auto
    # value offset differs too, and the network is checked first)
    _fake_collect(capsys, shuffled, "--transitions", "30", "--mode", "options", "--seed", "5")
    code, out = train(shuffled, "old", 50, "--resume")
    assert code == 2 and out.startswith("train: error: checkpoint network") and "note" not in out, out
