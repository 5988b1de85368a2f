"""Model files that cannot run code, and one writer per run folder.

A payload is an object whose unpickling runs a shell command that creates a marker file; it is
planted in every model file a command reads (with the checkpoint's manifest rewritten to vouch for
it, as a tamperer would), and the command must refuse in one line without the marker appearing.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hwattack import model_files
from hwattack.cli import app
from test_cli import TINY
from test_reliability import _resumable, finished_run, one_line_error  # noqa: F401  (a fixture)

runner = CliRunner()


class Payload:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def torch_payload(marker: Path) -> bytes:
    """A torch.save file in the shape of a model file, with an object that runs code."""
    buffer = io.BytesIO()
    torch.save({"format": model_files.FORMAT, "role": "defender", "agent": {}, "params": {}, "evil": Payload(marker)}, buffer)
    return buffer.getvalue()


def sb3_payload(marker: Path) -> bytes:
    """An SB3 zip whose ``data`` entry holds a cloudpickled payload (what SB3's load would run)."""
    data = {"policy_class": {":type:": "<class 'type'>", ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}}
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("policy.pth", b"")
    return buffer.getvalue()


PAYLOADS = {"torch": torch_payload, "pickle": lambda marker: pickle.dumps(Payload(marker)), "sb3": sb3_payload}


def plant(run: Path, name: str, data: bytes) -> None:
    """``data`` as ``run/name``, and the checkpoint's manifest rewritten to vouch for it."""
    path = run / name
    path.write_bytes(data)
    manifest_path = run / "checkpoint" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    unit = (run / "checkpoint").resolve()
    key = path.name if path.resolve().parent == unit else name
    if key in manifest["files"]:
        manifest["files"][key] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        manifest_path.write_text(json.dumps(manifest))


RECORD = ["--episodes", "1", "--frame-every", "0", "--set", "scenario.duration=2"]
READERS = [  # (file, the command that reads it)
    ("defender.pt", ["evaluate", "{run}", "--replay", "--episodes", "1"]),
    ("attacker.pt", ["evaluate", "{run}", "--replay", "--episodes", "1"]),
    ("defender.pt", ["record", "{run}", "--out", "{tmp}/x.rrd", *RECORD]),
    ("attacker.pt", ["record", "{run}", "--out", "{tmp}/x.rrd", *RECORD]),
    ("checkpoint/defender.pt", ["train", "--resume", "{run}"]),
    ("checkpoint/attacker.pt", ["train", "--resume", "{run}"]),
    ("checkpoint/defender_best.pt", ["train", "--resume", "{run}"]),
    ("snapshots/attacker_round1.pt", ["train", "--resume", "{run}"]),
]


@pytest.mark.parametrize("payload", sorted(PAYLOADS))
@pytest.mark.parametrize("name, command", READERS, ids=[f"{c[0]}:{n}" for n, c in READERS])
def test_a_planted_payload_never_runs(finished_run, tmp_path, payload, name, command):  # noqa: F811
    run = _resumable(finished_run, tmp_path)
    marker = tmp_path / "payload-ran"
    assert (run / name).is_file(), f"the tiny run has no {name}: the test would test nothing"
    plant(run, name, PAYLOADS[payload](marker))
    args = [a.format(run=run, tmp=tmp_path) for a in command]
    result = runner.invoke(app, args)
    error = one_line_error(result, 2, Path(name).name)
    assert not marker.exists(), "the payload ran"
    if payload == "sb3":
        assert "--trust-pickle" in error
    else:
        assert "not a model file of this package" in error


def test_an_older_run_folder_of_sb3_zips_loads_only_with_trust_pickle_and_a_warning(finished_run, tmp_path):  # noqa: F811
    from hwattack.runs import RunFolder
    from hwattack.training import load_model

    run = _resumable(finished_run, tmp_path)
    cfg = RunFolder.open(run).config()
    for role in ("defender", "attacker"):  # the files an earlier version wrote
        load_model(cfg, role, run / f"{role}.pt").save(run / f"{role}.zip")
        (run / f"{role}.pt").unlink()
    result = runner.invoke(app, ["evaluate", str(run), "--replay", "--episodes", "1"])
    one_line_error(result, 2, "defender.zip", "--trust-pickle")
    result = runner.invoke(app, ["evaluate", str(run), "--replay", "--episodes", "1", "--trust-pickle"])
    assert result.exit_code == 0, result.output
    assert "warning: SB3 .zip model files are pickles" in result.stderr
    marker = tmp_path / "payload-ran"
    (run / "defender.zip").write_bytes(sb3_payload(marker))
    result = runner.invoke(app, ["record", str(run), "--out", str(tmp_path / "x.rrd"), *RECORD])
    one_line_error(result, 2, "--trust-pickle")
    assert not marker.exists()


@pytest.mark.parametrize("algo, hyper", [
    ("ppo", {"n_steps": 16, "batch_size": 16, "n_epochs": 1}),
    ("sac", {"learning_starts": 8, "buffer_size": 500, "batch_size": 8}),
    ("td3", {"learning_starts": 8, "buffer_size": 500, "batch_size": 8, "policy_delay": 2}),
])
def test_a_model_and_its_replay_buffer_come_back_as_they_were(tmp_path, algo, hyper):
    from hwattack.config import resolve_train_config
    from hwattack.training import build_model, load_model, make_role_env, save_model

    sets = [f"defender.algo={algo}", "defender.n_envs=2", "scenario.duration=3", "defender.hyperparams.policy_kwargs.net_arch=[8]"]
    cfg = resolve_train_config("follow", overrides=sets + [f"defender.hyperparams.{k}={v}" for k, v in hyper.items()])
    env = make_role_env(cfg, "defender", 2, 0)
    model = build_model(algo, cfg.defender.hyperparams, env, seed=3, tensorboard_log=None)
    model.learn(48)
    save_model(cfg, "defender", model, tmp_path / "m.pt")
    loaded = load_model(cfg, "defender", tmp_path / "m.pt", env=make_role_env(cfg, "defender", 2, 0))
    for name, state in model.get_parameters().items():
        again = loaded.get_parameters()[name]
        flat, flat_again = torch.utils._pytree.tree_leaves(state), torch.utils._pytree.tree_leaves(again)
        assert len(flat) == len(flat_again) and all(
            torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b for a, b in zip(flat, flat_again)), name
    for counter in ("num_timesteps", "_n_updates", "_episode_num"):
        assert getattr(loaded, counter) == getattr(model, counter), counter
    if algo == "sac":
        assert torch.equal(loaded.log_ent_coef, model.log_ent_coef)
    if hasattr(model, "replay_buffer"):
        model_files.save_replay_buffer(model, tmp_path / "r.npz")
        model_files.load_replay_buffer(loaded, tmp_path / "r.npz")
        a, b = model.replay_buffer, loaded.replay_buffer
        assert (a.pos, a.full) == (b.pos, b.full) and a.pos > 0
        for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
        np.savez(tmp_path / "evil.npz", observations=np.array([Payload(tmp_path / "ran")], dtype=object), _pos=1, _full=False)
        with pytest.raises(model_files.ConfigError, match="not a replay buffer"):
            model_files.load_replay_buffer(loaded, tmp_path / "evil.npz")
        assert not (tmp_path / "ran").exists()


def test_a_model_file_of_the_other_role_is_refused(finished_run, tmp_path):  # noqa: F811
    run = _resumable(finished_run, tmp_path)
    shutil.copyfile(run / "attacker.pt", run / "defender.pt")
    one_line_error(runner.invoke(app, ["evaluate", str(run), "--replay", "--episodes", "1"]), 2,
                   "holds a 'attacker' model, not a 'defender' one")


# ------------------------------------------------------------------ one writer per run folder

HOLD = r"""
import sys, time
from pathlib import Path
from hwattack import runs
run = Path(sys.argv[1])
runs.write_status(run, "running")
with runs.writer_lock(run):
    print("held", flush=True)
    time.sleep(120)
"""


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_holder_leaves_no_lock(finished_run, tmp_path):  # noqa: F811
    run = _resumable(finished_run, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
        one_line_error(runner.invoke(app, ["train", "--resume", str(run)]), 2, f"process {holder.pid}")
        assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before, "a refused writer writes nothing"
        evaluated = runner.invoke(app, ["evaluate", str(run)])  # a reader needs no lock
        assert evaluated.exit_code == 0, evaluated.output
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    resumed = runner.invoke(app, ["train", "--resume", str(run)])  # the kernel released the dead holder's lock
    assert resumed.exit_code == 0, resumed.output
    assert "its process died during the evaluation" in resumed.stderr  # status said running: it died without a word


def test_resume_while_the_run_is_training_is_refused(tmp_path):
    """Two real processes: `train`, and `train --resume` of the same folder while it trains."""
    args = [sys.executable, "-m", "hwattack", "train", "--seed", "4", "--out", str(tmp_path), *TINY, "--no-record",
            "--set", "schedule.warmup_steps=4096", "--set", "evaluation.episodes=1"]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run = tmp_path / "follow_1"
    try:
        deadline = time.monotonic() + 120
        while not (run / "checkpoint").is_symlink():  # the first checkpoint is written: training is under way
            assert first.poll() is None and time.monotonic() < deadline, "the first run ended before it was tested"
            time.sleep(0.1)
        second = subprocess.run([sys.executable, "-m", "hwattack", "train", "--resume", str(run)],
                                capture_output=True, text=True, timeout=120)
        assert first.poll() is None, "the first run must still be training"
        assert second.returncode == 2, second.stderr
        lines = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and f"is being written by process {first.pid}" in lines[0], lines
    finally:
        first.kill()
        first.wait(timeout=30)


def test_resume_removes_the_temporary_files_a_killed_writer_left(finished_run, tmp_path):  # noqa: F811
    run = _resumable(finished_run, tmp_path)
    left = [run / ".defender.pt.k2j3h4g5.pt", run / "snapshots" / ".attacker_round1.pt.a1b2c3d4.pt",
            run / ".status.json.zz99yy88.tmp"]
    for path in left:
        path.write_bytes(b"half a file")
    result = runner.invoke(app, ["train", "--resume", str(run)])
    assert result.exit_code == 0, result.output
    assert "removed 3 temporary file(s)" in result.stderr
    assert not [p for p in left if p.exists()]
