"""Ctrl-C / SIGTERM during `hwattack train` loses nothing, and --resume ends where an
uninterrupted run ends."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_cli import TINY

SCHEDULE = ["--set", "schedule.warmup_steps=64", "--set", "schedule.rounds=2", "--set", "schedule.attacker_steps=64",
            "--set", "schedule.defender_steps=1000", "--set", "evaluation.episodes=1", "--no-record"]


def train_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "hwattack", "train", "--seed", "5", "--out", str(out), *TINY, *SCHEDULE, *extra]


def completed_phases(run: Path) -> int:
    manifest = run / "checkpoint" / "manifest.json"
    try:
        return json.loads(manifest.read_text())["completed"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return -1


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    reference = subprocess.run(train_cmd(out), capture_output=True, text=True, timeout=300)
    assert reference.returncode == 0, reference.stderr[-2000:]
    return out / "follow_1"


# SIGINT takes the same path as SIGTERM (one handler, interrupt.signals_raise) and costs 30 s: slow
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM])
def test_signal_saves_the_last_round_and_resume_matches_an_uninterrupted_run(tmp_path, sig, reference_run):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(train_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = out / "follow_1"
    deadline = time.monotonic() + 240
    while completed_phases(run) < 2:  # warm-up and round-1 attacker done: round-1 defender running
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "training did not reach the second phase"
        time.sleep(0.05)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == (130 if sig == signal.SIGINT else 143), stderr[-2000:]
    assert "Traceback" not in stderr
    status = json.loads((run / "status.json").read_text())
    assert status["state"] == "interrupted" and status["stopped_during"] == "round 1 defender"
    assert status["signal"] == signal.Signals(sig).name
    interrupted = json.loads((run / "metrics.json").read_text())
    assert [p["phase"] for p in interrupted["phases"]] == ["warm-up", "round 1 attacker"]
    assert (run / "defender.pt").stat().st_size > 0 and (run / "attacker.pt").stat().st_size > 0
    assert not list(run.glob(".*tmp*")), "no temporary files left behind"

    resumed = subprocess.run([sys.executable, "-m", "hwattack", "train", "--resume", str(run)],
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((run / "status.json").read_text())["state"] == "finished"

    ref_run = reference_run
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in ref_run.iterdir())
    assert (run / "metrics.json").read_bytes() == (ref_run / "metrics.json").read_bytes()
    assert (run / "evaluation.csv").read_text() == (ref_run / "evaluation.csv").read_text()


def test_resume_refuses_a_finished_run_and_extra_options(tmp_path):
    from typer.testing import CliRunner

    from hwattack.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["train", "--timesteps", "64", "--seed", "1", "--out", str(tmp_path), *TINY,
                                 "--set", "schedule.rounds=0", "--set", "evaluation.episodes=1", "--no-record"])
    assert result.exit_code == 0, result.output
    run = tmp_path / "follow_1"
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 2 and "finished already" in result.stderr
    result = runner.invoke(app, ["train", "--resume", str(run), "--seed", "3"])
    assert result.exit_code == 2 and "drop --seed" in result.stderr
    result = runner.invoke(app, ["train", "--resume", str(tmp_path / "nope")])
    assert result.exit_code == 2 and "does not exist" in result.stderr
