"""Output paths, damaged state files and signals outside `train`: one line and the documented exit
code, never a traceback, no temp file left, no child process left."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from hwattack import compare as cmp
from hwattack.cli import app
from test_cli import TINY

runner = CliRunner()
TRAIN = ["train", "--seed", "1", "--timesteps", "128", *TINY, "--set", "evaluation.episodes=1", "--no-record"]
RECORD = ["record", "--defender", "kalman", "--attacker", "switching", "--set", "scenario.duration=100",
          "--frame-every", "0"]
COMPARE = ["compare", "--algos", "", "--baselines", "equal", "--attacks", "beacon", "--seeds", "1",
           "--br-timesteps", "16", "--episodes", "1", "--workers", "1", "--set", "scenario.duration=2",
           "--set", "attacker.n_envs=1", "--set", "attacker.hyperparams.n_steps=16", "--set", "attacker.hyperparams.batch_size=16"]


def one_line_error(result, exit_code: int, *names: str) -> str:
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == exit_code, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip() and not ln.startswith(("run folder", "defender:",
                                                                                          "attacker:", "schedule:"))]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in result.output, lines
    for name in names:
        assert name in errors[0], errors[0]
    return errors[0]


def hidden_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith(".")]


# ------------------------------------------------------------------ output paths


def _can_mount() -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    probe = Path("/tmp") / f"hwattack-mount-probe-{os.getpid()}"
    probe.mkdir(exist_ok=True)
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["umount", str(probe)], check=True)
    probe.rmdir()
    return ok


CAN_MOUNT = _can_mount()


@pytest.fixture
def mount(tmp_path):
    """mount(options) -> a fresh tmpfs (e.g. "ro" or "size=200k"), unmounted after the test."""
    mounted = []

    def make(options: str) -> Path:
        if not CAN_MOUNT:
            pytest.skip("needs root and tmpfs mounts")
        point = tmp_path / f"mnt{len(mounted)}"
        point.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], check=True)
        mounted.append(point)
        return point

    yield make
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], check=False)


def _fill(root: Path, leave: int) -> None:
    """Fill the tmpfs at ``root`` until only about ``leave`` bytes are free."""
    free = shutil.disk_usage(root).free - leave
    with open(root / "filler", "wb") as f:
        f.write(b"\0" * max(0, free))


# command -> (--out for a given base folder, bytes left free for "full": room to start, not to end)
COMMANDS = {
    "train": (TRAIN, lambda base: base, 120_000),
    "record": (RECORD, lambda base: base / "a.rrd", 200_000),
    "compare": (COMPARE, lambda base: base, 0),
}
KINDS = ["file", "below_a_file", "read_only", "missing_parent", "full"]


@pytest.mark.parametrize("command,kind", list(itertools.product(COMMANDS, KINDS)))
def test_every_kind_of_output_path_is_written_or_refused_in_one_line(tmp_path, mount, command, kind):
    args, out_of, room = COMMANDS[command]
    if kind == "missing_parent" and command != "record":
        pytest.skip("train and compare make missing parents as they make the run folder (test_cli, test_compare)")
    base = {"read_only": lambda: mount("ro,size=64k"), "full": lambda: mount("size=600k")}.get(kind, lambda: tmp_path)()
    if kind == "full":
        _fill(base, room)
    if kind == "file":
        out = base / "taken"
        out.write_text("x")
    elif kind == "below_a_file":
        (base / "taken").write_text("x")
        out = out_of(base / "taken" / "sub")
    elif kind == "missing_parent":
        out = out_of(base / "a" / "b")
    else:
        out = out_of(base)
    if kind == "file" and command == "record":
        out = base / "taken.rrd"
        out.mkdir()  # a folder where the file should go
    result = runner.invoke(app, [*args, "--out", str(out)])
    if kind == "missing_parent":
        assert result.exit_code == 0, result.output
        assert out.is_file()
        return
    one_line_error(result, 1 if kind == "full" else 2)
    assert not hidden_files(base), "no temp file left"
    if kind == "full" and command == "train":
        (run,) = [p for p in base.iterdir() if p.is_dir()]
        status = json.loads((run / "status.json").read_text())
        assert status["state"] == "failed" and status["stopped_during"] and "No space left" in status["error"]


# ------------------------------------------------------------------ damaged state files


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    result = runner.invoke(app, [*TRAIN, "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out / "follow_1"


def _resumable(run: Path, where: Path) -> Path:
    """A copy of a finished run that says it was interrupted: `--resume` would run its evaluation."""
    copy = where / "run"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(run, copy, symlinks=True)
    (copy / "status.json").write_text(json.dumps({"state": "interrupted"}))
    return copy


corruptions = st.one_of(
    st.floats(0.0, 0.95).map(lambda f: ("truncated", f)),
    st.sampled_from([("replaced", b"[]"), ("replaced", b"\xff\xfe\x00garbage"), ("replaced", b""),
                     ("replaced", b"[" * 5000), ("replaced", b"null"), ("replaced", b'"text"')]),
    st.binary(min_size=1, max_size=64).map(lambda b: ("replaced", b"\x80" + b)),
)
STATE_FILES = {  # file -> the command that reads it
    "metrics.json": "evaluate",
    "status.json": "resume",
    "checkpoint/manifest.json": "resume",
    "checkpoint/state.json": "resume",
    "checkpoint/defender.pt": "resume",
    "checkpoint/defender_best.pt": "resume",
}


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(STATE_FILES)), corruption=corruptions)
def test_a_damaged_state_file_is_one_line_naming_it(finished_run, tmp_path_factory, name, corruption):
    run = _resumable(finished_run, tmp_path_factory.mktemp("damaged"))
    path = run / name
    assert path.is_file(), f"the tiny run has no {name}: the test would test nothing"
    how, arg = corruption
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * arg)] if how == "truncated" else arg)
    args = ["evaluate", str(run)] if STATE_FILES[name] == "evaluate" else ["train", "--resume", str(run)]
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    result = runner.invoke(app, args)
    one_line_error(result, 2, Path(name).name)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before, "a refusal writes nothing"


def test_evaluate_reads_metrics_before_replaying_any_episode(finished_run, tmp_path):
    run = _resumable(finished_run, tmp_path)
    (run / "metrics.json").write_bytes((run / "metrics.json").read_bytes()[:100])
    started = time.perf_counter()
    result = runner.invoke(app, ["evaluate", str(run), "--episodes", "50"])
    one_line_error(result, 2, "metrics.json", "truncated")
    assert time.perf_counter() - started < 5, "the truncated file was found only after the evaluation"


@settings(max_examples=30, deadline=None)
@given(raw=st.one_of(st.binary(max_size=80), st.sampled_from([b"[]", b"{}", b"null", b'{"job": 1}'])),
       fields=st.one_of(st.none(), st.dictionaries(st.sampled_from(["episodes", "seconds", "curve", "train_steps", "adaptive"]),
                                                   st.sampled_from([[], {}, 1, None, "x"]), max_size=3)))
def test_a_damaged_compare_job_file_is_run_again(tmp_path_factory, raw, fields):
    """Garbage, or the job's own spec with fields missing or of the wrong type: not reused."""
    out = tmp_path_factory.mktemp("compare")
    job = cmp.Job("beacon", "equal", False, 0, 0, 16, 1, 3_000_000, (), str(out))
    (out / "jobs").mkdir()
    content = raw if fields is None else json.dumps({"job": job.spec(), **fields}).encode()
    cmp.job_file(out, job).write_bytes(content)
    assert cmp.load_finished(out, [job]) == {}


def test_a_complete_compare_job_file_is_reused(tmp_path):
    job = cmp.Job("beacon", "equal", False, 0, 0, 16, 1, 3_000_000, (), str(tmp_path))
    (tmp_path / "jobs").mkdir()
    result = {"job": job.spec(), "name": job.name, "episodes": [], "curve": [], "train_steps": 0, "seconds": {"total": 1.0},
              "adaptive": []}
    cmp.job_file(tmp_path, job).write_text(json.dumps(result))
    assert cmp.load_finished(tmp_path, [job]) == {0: result}


# ------------------------------------------------------------------ signals outside train


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _older_than(proc, seconds: float) -> bool:
    ticks = int(Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    uptime = float(Path("/proc/uptime").read_text().split()[0])
    return uptime - ticks / os.sysconf("SC_CLK_TCK") > seconds


def _view_ready(out: Path, proc) -> bool:
    return any(_descendants(proc.pid)) and "serving" in (out / "stderr").read_text()


SIGNAL_COMMANDS = {
    # args for a folder, and when the command is in the middle of its work
    "record": (lambda d: ["record", "--defender", "kalman", "--attacker", "switching", "--set", "scenario.duration=400",
                          "--episodes", "5", "--out", str(d / "a.rrd")],
               lambda d, proc: bool(hidden_files(d))),  # its temp file is being written
    "compare": (lambda d: ["compare", "--algos", "", "--baselines", "equal", "--attacks", "beacon", "--seeds", "2",
                           "--br-timesteps", "1000000", "--episodes", "1", "--workers", "2", "--out", str(d / "c")],
                lambda d, proc: len(_descendants(proc.pid)) >= 2),  # the workers run
    "view": (lambda d: ["view", str(d / "b.rrd"), "--web", "--port", "9397", "--grpc-port", "9398"], _view_ready),
    # prints nothing before its table: busy once the imports are surely done
    "evaluate": (lambda d: ["evaluate", "--defender", "kalman", "--episodes", "500"], lambda d, proc: _older_than(proc, 15)),
}
# the default suite keeps two cases once found broken (SIGTERM: record ignored it, view left
# the server listening); compare's orphaned workers, Ctrl-C and evaluate run with the slow ones
SLOW_SIGNAL_CASES = {(c, "SIGINT") for c in SIGNAL_COMMANDS} | {("evaluate", "SIGTERM"), ("compare", "SIGTERM")}


@pytest.mark.parametrize("command,sig", [
    pytest.param(c, s, marks=[pytest.mark.slow] if (c, s) in SLOW_SIGNAL_CASES else [])
    for c, s in itertools.product(SIGNAL_COMMANDS, ["SIGINT", "SIGTERM"])])
def test_a_signal_ends_every_command_and_its_children_cleanly(tmp_path, command, sig):
    if command == "view":  # a small recording to serve
        result = runner.invoke(app, ["record", "--defender", "kalman", "--attacker", "none", "--set", "scenario.duration=1",
                                     "--frame-every", "0", "--out", str(tmp_path / "b.rrd")])
        assert result.exit_code == 0, result.output
    args, busy = SIGNAL_COMMANDS[command]
    with open(tmp_path / "stderr", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "hwattack", *args(tmp_path)], stdout=subprocess.DEVNULL, stderr=err,
                                cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while not busy(tmp_path, proc):
            assert proc.poll() is None, (tmp_path / "stderr").read_text()[-2000:]
            assert time.monotonic() < deadline, "the command never got busy"
            time.sleep(0.1)
        children = _descendants(proc.pid)
        proc.send_signal(getattr(signal, sig))
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = (tmp_path / "stderr").read_text()
    assert proc.returncode == (130 if sig == "SIGINT" else 143), stderr[-2000:]
    assert "Traceback" not in stderr and f"{sig}" in stderr, stderr[-500:]
    time.sleep(0.5)
    assert not [pid for pid in children if _alive(pid)], "a child outlived the command"
    assert not hidden_files(tmp_path), "no temp file left"


@pytest.mark.parametrize("argv0", ["/usr/bin/hwattack", "/some/venv/lib/python3.11/site-packages/hwattack/__main__.py",
                                   "/src/hwattack/cli/__main__.py"])
def test_the_command_a_run_records_is_what_a_user_types(argv0):
    from hwattack.runs import command_line

    assert command_line([argv0, "compare", "--out", "a b"]) == "hwattack compare --out 'a b'"
    assert command_line(["benchmarks/soak.py", "--x"]) == "benchmarks/soak.py --x"
