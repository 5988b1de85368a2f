"""A SIGKILL at any point of `hwattack train` never changes what `--resume` ends with.

A driver process runs the real CLI with one function wrapped so that its n-th call sends SIGKILL
to the process itself: kill points land exactly between the files of a checkpoint, between the
last file and the rename that commits it, after the rename and before the old unit is deleted, in
the middle of a phase, in the evaluation and before the results are written. Each resume must end
with metrics.json byte for byte equal to the uninterrupted run's, or refuse with exit code 2 and
leave the run folder as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hwattack.cli import app
from test_cli import TINY

runner = CliRunner()

# warm-up, 2 rounds of attacker + defender: 5 phases and 6 checkpoints, each with 4-5 files (the
# best validated defender from the first save after the warm-up on)
SCHEDULE = ["--set", "schedule.warmup_steps=64", "--set", "schedule.rounds=2", "--set", "schedule.attacker_steps=64",
            "--set", "schedule.defender_steps=64", "--set", "evaluation.episodes=1", "--no-record",
            "--set", "evaluation.defenders=[equal]", "--set", "evaluation.attacks=[none,switching]"]

# One process imports hwattack once (torch alone takes seconds) and forks a fresh child per run;
# the child wraps one function so that its n-th call SIGKILLs the child, then runs the real CLI.
ZYGOTE = r"""
import importlib, json, os, signal, sys, traceback
import hwattack.training, hwattack.cli  # noqa: F401  (imported once, before any fork)

def run(request):
    target, nth, args = request["target"], request["nth"], request["args"]
    for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    signal.alarm(300)  # a hung child dies instead of hanging the test
    module_name, _, path = target.partition(":")
    owner = importlib.import_module(module_name)
    *parents, name = path.split(".")
    for part in parents:
        owner = getattr(owner, part)
    original = owner.__dict__[name]
    function = original.__func__ if isinstance(original, staticmethod) else original
    calls = [0]

    def killing(*a, **k):
        calls[0] += 1
        if calls[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)
        return function(*a, **k)

    setattr(owner, name, staticmethod(killing) if isinstance(original, staticmethod) else killing)
    sys.argv = ["hwattack", *args]
    try:
        hwattack.cli.app(args=args, prog_name="hwattack")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else int(e.code is not None)
    return 0

for line in sys.stdin:
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        code = 70
        try:
            code = run(request)
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    print(json.dumps(os.waitstatus_to_exitcode(status)), flush=True)
"""

WRITE, COMMIT, PRUNE = "hwattack.training:Checkpoint._write", "hwattack.training:Checkpoint._commit", "hwattack.training:Checkpoint._prune"
STEP = "hwattack.callbacks.progress:ScheduleProgressCallback._on_step"
EVALUATE = "hwattack.evaluation:evaluate"
RESULTS = "hwattack.cli.train:write_results"


@dataclass
class Outcome:
    returncode: int  # negative: killed by that signal
    stderr: str


@pytest.fixture(scope="module")
def zygote():
    proc = subprocess.Popen([sys.executable, "-c", ZYGOTE], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    yield proc
    proc.stdin.close()
    proc.wait(timeout=60)


@pytest.fixture(scope="module")
def killed_at(zygote, tmp_path_factory):
    """Run `hwattack ARGS` in a fresh child, SIGKILLed at the nth call of ``target`` (0: never)."""
    logs = tmp_path_factory.mktemp("logs")
    counter = iter(range(10**6))

    def run(target: str, nth: int, *args: str) -> Outcome:
        i = next(counter)
        stdout, stderr = logs / f"stdout{i}.txt", logs / f"stderr{i}.txt"
        request = {"target": target, "nth": nth, "args": list(args), "stdout": str(stdout), "stderr": str(stderr)}
        zygote.stdin.write(json.dumps(request) + "\n")
        zygote.stdin.flush()
        returncode = json.loads(zygote.stdout.readline())
        return Outcome(returncode, stderr.read_text())

    return run


def train_args(out: Path) -> list[str]:
    return ["train", "--seed", "7", "--out", str(out), *TINY, *SCHEDULE]


@pytest.fixture(scope="module")
def reference(killed_at, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    outcome = killed_at(WRITE, 0, *train_args(out))  # the uninterrupted run
    assert outcome.returncode == 0, outcome.stderr[-2000:]
    return out / "follow_1"


def snapshot(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def assert_killed(outcome: Outcome) -> None:
    assert outcome.returncode == -signal.SIGKILL, (outcome.returncode, outcome.stderr[-2000:])


def resume(killed_at, run: Path, reference: Path, target: str | None = None, nth: int = 0) -> Outcome:
    """Resume (killed again at ``target``'s ``nth`` call when given); a resume that ran to the end
    must have made exactly what the uninterrupted run made."""
    outcome = killed_at(target or WRITE, nth if target else 0, "train", "--resume", str(run))
    if target is None:
        assert outcome.returncode == 0, outcome.stderr[-2000:]
        assert json.loads((run / "status.json").read_text())["state"] == "finished"
        assert (run / "metrics.json").read_bytes() == (reference / "metrics.json").read_bytes()
        assert (run / "evaluation.csv").read_bytes() == (reference / "evaluation.csv").read_bytes()
        assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in reference.iterdir())
        assert not [p for p in run.rglob("*") if p.name.startswith(".")], "no temp file or link left"
    return outcome


def assert_refused(run: Path, names: str | None = None) -> None:
    """`train --resume` exits 2 with one line (naming ``names`` when given) and writes nothing."""
    before = snapshot(run)
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    if names is not None:
        assert names in lines[0], lines[0]
    assert snapshot(run) == before, "a refused resume writes nothing"


# One run killed again and again: each process is killed at another point of the schedule and
# resumed by the next. (target, n-th call in that process): the resumed process's own call count.
# The slow sweep below kills at every call of the checkpoint's functions instead.
CHAIN = [
    (WRITE, 6),  # first process: save 1 (after the warm-up), between defender.pt and attacker.pt
    (PRUNE, 3),  # resume: after the rename of save 1, before its old unit is deleted
    (STEP, 40),  # resume: in the middle of round 1 defender
    (COMMIT, 1),  # resume: save 3's files and manifest are written, the rename not done
    (RESULTS, 1),  # resume of the rest: evaluated, killed before the tables and metrics.json are written
]  # about 5 s a process


def test_a_run_killed_at_every_kind_of_point_resumes_to_the_uninterrupted_result(tmp_path, killed_at, reference):
    out = tmp_path / "killed"
    (target, nth), *rest = CHAIN
    assert_killed(killed_at(target, nth, *train_args(out)))
    run = out / "follow_1"
    kept = tmp_path / "kept"
    shutil.copytree(run, kept, symlinks=True)
    for target, nth in rest:
        assert_killed(resume(killed_at, run, reference, target, nth))
    resume(killed_at, run, reference)

    # the first kill's checkpoint, damaged afterwards (any file of the unit, or the link): refused
    unit = kept / os.readlink(kept / "checkpoint")
    for name in sorted(p.name for p in unit.iterdir()):
        copy = tmp_path / f"damaged-{name}"
        shutil.copytree(kept, copy, symlinks=True)
        path = copy / unit.name / name
        path.write_bytes(path.read_bytes()[:-3])
        assert_refused(copy, names=name)
    (kept / "checkpoint").unlink()
    (kept / "checkpoint").symlink_to("checkpoint-9")
    assert_refused(kept, names="checkpoint-9")


@pytest.mark.slow  # the sweep below kills before the first checkpoint too
def test_a_kill_before_the_first_checkpoint_is_refused(tmp_path, killed_at):
    assert_killed(killed_at(WRITE, 2, *train_args(tmp_path)))  # between the first save's two models
    run = tmp_path / "follow_1"
    assert not (run / "checkpoint").exists()
    assert_refused(run, names="no complete checkpoint")


def _calls_in_an_uninterrupted_run() -> list[tuple[str, int]]:
    """Every call of the checkpoint's write, commit and prune in the reference run, in order (6
    saves: 27 writes, 6 commits, 12 prunes), and a step in the middle of each phase."""
    points = [(WRITE, n) for n in range(1, 28)] + [(COMMIT, n) for n in range(1, 7)] + [(PRUNE, n) for n in range(1, 13)]
    return points + [(STEP, n) for n in (16, 48, 80, 112, 144)] + [(EVALUATE, 1), (RESULTS, 1)]


@pytest.mark.slow
@pytest.mark.parametrize("target,nth", _calls_in_an_uninterrupted_run(),
                         ids=lambda v: v.rsplit(".", 1)[-1] if isinstance(v, str) else str(v))
def test_every_kill_point_resumes_to_the_uninterrupted_result_or_is_refused(tmp_path, killed_at, reference, target, nth):
    assert_killed(killed_at(target, nth, *train_args(tmp_path)))
    run = tmp_path / "follow_1"
    if (run / "checkpoint").exists():
        resume(killed_at, run, reference)
    else:  # killed before the first checkpoint was committed
        assert (target == WRITE and nth <= 4) or (target, nth) in ((PRUNE, 1), (COMMIT, 1))
        assert_refused(run)


@pytest.mark.slow
def test_the_sweep_reaches_every_checkpoint_call(tmp_path, killed_at):
    """The sweep's call counts are the reference run's: one call past the last of each never kills."""
    for target, last in ((WRITE, 27), (COMMIT, 6), (PRUNE, 12)):
        assert killed_at(target, last + 1, *train_args(tmp_path / f"{target[-6:]}")).returncode == 0
