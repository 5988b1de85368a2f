"""benchmarks/defender_quality.py --report: the side-by-side table of several runs."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "defender_quality.py"


def _script():
    spec = importlib.util.spec_from_file_location("defender_quality", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _result(seed: int, learned: float, br: float, mechanism_br: float) -> dict:
    cell = lambda d: {"mean_abs_deviation": d, "collision_rate": 0.0, "mean_regret": d * d}  # noqa: E731
    return {
        "training_seed": seed,
        "cells": {
            "none": {"learned": cell(0.14), "oracle": cell(0.14), "inverse_variance": cell(0.14)},
            "beacon +0.1 tau": {"learned": cell(learned), "oracle": cell(0.17), "inverse_variance": cell(0.34)},
            "switching best response ppo": {"learned": cell(br), "spacing_rate_gated": cell(mechanism_br)},
        },
        "strongest": {"switching": {"best_response": "switching best response ppo", "scripted": "beacon +0.1 tau"}},
    }


def test_side_by_side_has_every_runs_learned_column_and_the_first_runs_baselines():
    table = _script().side_by_side([_result(0, 0.16, 0.18, 0.2), _result(7, 0.21, 0.83, 0.21)], ["seed 0", "seed 7"])
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("| attack"))
    assert header.split("|")[2:4] == [" seed 0 ", " seed 7 "] and "oracle" in header and "inverse_variance" in header
    small = next(line for line in lines if line.startswith("| beacon +0.1 tau"))
    assert [c.strip() for c in small.split("|")[1:6]] == ["beacon +0.1 tau", "0.16", "0.21", "0.17", "0.34"]
    assert not any(line.startswith("| switching best response") for line in lines)  # scan cells: in the scan row only
    scan = next(line for line in lines if line.startswith("| switching threat, strongest adaptive attack"))
    assert [c.strip() for c in scan.split("|")[2:4]] == ["0.18 (0.2)", "0.83 (0.21)"]


def test_candidates_scores_every_saved_validated_defender(tmp_path):
    """--candidates on a tiny run trained with validation.keep_candidates: a row per saved defender,
    each played from its own file, beside the validation score training gave it."""
    import json
    import subprocess
    import sys

    from test_cli import TINY

    out = tmp_path / "runs"
    train = [sys.executable, "-m", "hwattack", "train", "--scenario", "follow", "--timesteps", "512", "--seed", "3",
             "--no-record", "--out", str(out), *TINY, "--set", "validation.keep_candidates=true",
             "--set", "validation.every=64", "--set", "validation.episodes=1", "--set", "validation.candidates=all"]
    proc = subprocess.run(train, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run,) = out.iterdir()
    saved = sorted(int(p.stem.removeprefix("step_")) for p in (run / "candidates").glob("step_*.pt"))
    history = json.loads((run / "metrics.json").read_text())["validation"]
    assert saved == [step for step, _ in history["history"]] and len(saved) >= 2

    score = [sys.executable, str(SCRIPT), str(run), "--candidates", "--episodes", "1", "--set", "scenario.duration=2"]
    proc = subprocess.run(score, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((run / "defender_quality-candidates.json").read_text())["candidates"]
    assert [r["step"] for r in rows] == saved
    assert [r["validation_score"] for r in rows] == [s for _, s in history["history"]]
    assert [r["step"] for r in rows if r["kept"]] == [history["kept_step"]]
    assert all({"f", "alternate", "collisions"} <= set(r["targets"]) for r in rows)
    assert len({json.dumps(r["targets"], sort_keys=True) for r in rows}) > 1  # each row plays its own defender
    assert "(kept)" in proc.stdout and "worst alternate / oracle" in proc.stdout

    bare = tmp_path / "bare"
    bare.mkdir()
    proc = subprocess.run([sys.executable, str(SCRIPT), str(bare), "--candidates"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "keep_candidates=true" in proc.stderr

    # search_trace.py replays a saved search attack: a beacon bias whose sign flips every 0.5 s
    trace = [sys.executable, str(SCRIPT.parent / "search_trace.py")]
    proc = subprocess.run([*trace, str(run)], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "defender_quality.json not found" in proc.stderr
    square = {"wave": "square", "period": 1.0, "duty": 1.0, "amplitude_beacon": 0.5, "phase_beacon": 0.0}
    (run / "defender_quality.json").write_text(json.dumps({"eval_seed": 2_000_000, "search": {"beacon": {"params": square}}}))
    proc = subprocess.run([*trace, str(run), "--episodes", "1", "--seconds", "1", "--changes", "2"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("change at") == 2 and "change at 0.5 s" in proc.stdout and "held at its start" in proc.stdout
    proc = subprocess.run([*trace, str(run), "--threat", "switching"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "searched: ['beacon']" in proc.stderr

    # --member trains the scan's learned attacker again (the benchmark's seed) and summarises its play
    saved = {"eval_seed": 2_000_000, "br_steps": 256, "scan": ["recurrent-ppo", "ppo"],
             "strongest": {"switching": {}}, "search": {"beacon": {"params": square}}}
    (run / "defender_quality.json").write_text(json.dumps(saved))
    proc = subprocess.run([*trace, str(run), "--threat", "switching", "--member", "ppo", "--episodes", "1"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "best response ppo (seed 2001050, 256 steps, switching threat)" in proc.stdout  # member 1: + 1000
    shares = [float(v) for v in proc.stdout.split("share of steps attacked ")[1].split(";")[0].split()]
    assert len(shares) == 4 and sum(shares) <= 1.0 + 1e-9  # one sensor at a time: the switching threat model
    proc = subprocess.run([*trace, str(run), "--member", "sac"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "its members: ['recurrent-ppo', 'ppo']" in proc.stderr
