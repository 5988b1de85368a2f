"""`hwattack compare`: a tiny grid through the CLI, its table, the Ray backend and bad input."""

import csv
import json
import math
import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats
from typer.testing import CliRunner

from hwattack import compare
from hwattack.cli import app

TINY = [
    "--set", "scenario.duration=5",
    "--set", "defender.n_envs=2",
    "--set", "defender.hyperparams.n_steps=32",
    "--set", "ppo:defender.hyperparams.batch_size=64",
    "--set", "ppo:defender.hyperparams.n_epochs=1",
    "--set", "attacker.n_envs=1",
    "--set", "attacker.hyperparams.n_steps=32",
    "--set", "attacker.hyperparams.batch_size=32",
    "--set", "attacker.hyperparams.n_epochs=1",
]
# the scan: the run's own attacker (tiny above), a PPO one with tiny rollouts of its own, a search
SCAN = ["--scan", "recurrent-ppo,ppo:n_steps=8:batch_size=64:n_epochs=1", "--search-trials", "4", "--bootstrap-reps", "100"]
GRID = ["--algos", "ppo,a2c", "--attacks", "beacon", "--seeds", "2", "--timesteps", "300",
        "--br-timesteps", "64", "--episodes", "2", "--baselines", "inverse_variance,oracle", *SCAN, *TINY]
DEFENDERS = ["ppo", "a2c", "inverse_variance", "oracle"]
# wall time differs between runs; everything else is a function of the seeds
DETERMINISTIC = [k for k, _ in compare.METRICS if k != "seconds"]

runner = CliRunner()


def hwattack(*args, timeout=600, env=None):
    return subprocess.run([sys.executable, "-m", "hwattack", *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def local_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "local"
    proc = hwattack("compare", *GRID, "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def read_table(out: Path) -> list[dict]:
    with open(out / "compare.csv") as f:
        return list(csv.DictReader(f))


def test_table_has_one_row_per_defender_and_numbers_in_every_cell(local_grid):
    out, _ = local_grid
    rows = read_table(out)
    assert [r["defender"] for r in rows] == DEFENDERS
    assert {r["setting"] for r in rows} == {"beacon"}
    for r in rows:
        assert int(r["seeds"]) == 2 and int(r["episodes"]) == 2
        for key, _ in compare.METRICS:
            mean, std = float(r[f"{key}_mean"]), float(r[f"{key}_std"])
            assert math.isfinite(mean) and math.isfinite(std) and std >= 0, (r["defender"], key)
    for name in ("compare.md", "compare.json", "statistics.csv", "command.txt", "run.json", "curves-beacon.png",
                 "intervals-beacon.png", "profile-beacon.png"):
        assert (out / name).is_file(), name
    md = (out / "compare.md").read_text()
    assert "Training seeds [0, 1]" in md and "2 evaluation episode(s)" in md and "cores" in md
    assert "Versions:" in md and "rliable" in md and "IQM [95 % CI]" in md and "![beacon: interval estimates](intervals-beacon.png)" in md
    # two tables (the statistics, the per-attack figures); in each, every row has as many cells as the header
    tables = [block.splitlines() for block in md.split("\n\n") if block.startswith("|")]
    assert len(tables) == 2
    for lines in tables:
        assert len({line.count("|") for line in lines}) == 1


def test_cells_are_computed_from_the_raw_episodes(local_grid):
    out, _ = local_grid
    data = json.loads((out / "compare.json").read_text())
    jobs = [j for j in data["jobs"] if j["job"]["defender"] == "ppo"]
    assert len(jobs) == 2
    per_seed = []
    for job in jobs:
        attacks = {e["attacker"] for e in job["episodes"]}
        assert len(job["adaptive"]) == 3 and job["adaptive"][-1] == "search"  # two learned members and the search
        assert [m["member"] for m in job["scan"]] == ["recurrent-ppo", "ppo:n_steps=8:batch_size=64:n_epochs=1", "search"]
        assert attacks == {"none", "constant", "ramp", "random", *job["adaptive"]}
        assert all(e["steps"] > 0 for e in job["episodes"])
        strongest = []
        for name in job["adaptive"]:
            br = [e["mean_abs_deviation"] for e in job["episodes"] if e["attacker"] == name]
            assert len(br) == 2
            strongest.append(np.mean(br))
        per_seed.append(max(strongest))
    row = next(r for r in read_table(out) if r["defender"] == "ppo")
    assert float(row["best_response_mean"]) == pytest.approx(np.mean(per_seed), rel=1e-5)
    assert float(row["best_response_std"]) == pytest.approx(np.std(per_seed, ddof=1), rel=1e-5, abs=1e-9)
    # the worst case is the strongest attack found, scripted or best response
    for job in data["jobs"]:
        m = compare.job_metrics(job)
        assert m["worst_case"] == max(m["worst_scripted"], m["best_response"])
    # the trained runs are real run folders with their own reproducibility bundle
    run = Path(jobs[0]["run_dir"])
    for name in ("config.yaml", "command.txt", "run.json", "defender.pt"):
        assert (run / name).is_file()
    assert (run / "command.txt").read_text().startswith("hwattack train --scenario beacon_only --algo ppo --seed")


def test_statistics_are_rliable_estimates_of_each_runs_worst_case(local_grid):
    out, _ = local_grid
    data = json.loads((out / "compare.json").read_text())
    with open(out / "statistics.csv") as f:
        stats = {r["defender"]: r for r in csv.DictReader(f)}
    assert set(stats) == set(DEFENDERS)
    assert [float(r["iqm_point"]) for r in stats.values()] == sorted(float(r["iqm_point"]) for r in stats.values())
    for defender, row in stats.items():
        # the scores: every run's episodes under the attack with its largest mean |deviation|
        scores = np.vstack([compare.worst_case_episodes(j)[1] for j in data["jobs"] if j["job"]["defender"] == defender])
        assert scores.shape == (2, 2) and row["runs"] == "2 x 2"
        assert float(row["iqm_point"]) == pytest.approx(scipy_stats.trim_mean(scores.ravel(), 0.25), rel=1e-5)
        assert float(row["median_point"]) == pytest.approx(np.median(scores.mean(axis=0)), rel=1e-5)
        for k in ("iqm", "median"):
            assert float(row[f"{k}_low"]) <= float(row[f"{k}_point"]) + 1e-9 <= float(row[f"{k}_high"]) + 2e-9
    # no RecurrentPPO in this grid: no probability of improvement over it
    assert all(r["probability_of_improvement"] == "nan" for r in stats.values())


def test_running_again_reuses_the_finished_jobs(local_grid):
    out, _ = local_grid
    before = (out / "compare.csv").read_text()
    proc = hwattack("compare", *GRID, "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "(8 finished already)" in proc.stderr
    after = (out / "compare.csv").read_text()
    strip = lambda text: [[c for k, c in zip(text.splitlines()[0].split(","), line.split(",")) if "seconds" not in k]
                          for line in text.splitlines()]
    assert strip(before) == strip(after)


def test_dry_run_lists_the_runs_and_writes_nothing(tmp_path):
    result = runner.invoke(app, ["compare", *GRID, "--out", str(tmp_path / "x"), "--dry-run"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "8 runs" in result.output
    for name in ("beacon/ppo/seed0", "beacon/a2c/seed1", "beacon/oracle/seed1"):
        assert name in result.output
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--algos", "ppo,dqn"], "unknown algorithm(s) ['dqn']; valid choices: ['recurrent-ppo'"),
        (["--attacks", "beakon"], "unknown attack setting(s) ['beakon']; valid choices: ['beacon', 'all', 'switching'"),
        (["--baselines", "kalmann"], "unknown defender 'kalmann'"),
        (["--backend", "slurm"], "--backend 'slurm'; valid choices: ['local', 'ray']"),
        (["--backend", "ray"], "--backend ray needs --address"),
        (["--set", "dqn:defender.n_envs=2"], "unknown algorithm scope 'dqn'"),
        (["--set", "ppo:defender.hyperparams.n_step=8"], "unknown ppo hyperparameter(s) ['n_step']"),
        (["--scan", "dqn"], "unknown attacker algorithm 'dqn'; valid choices: ['recurrent-ppo'"),
        (["--scan", "ppo:n_step=8"], "best-response scan member ppo:n_step=8"),
        (["--scan", "ppo:lr"], "'lr' is not key=value"),
        (["--scan", "", "--search-trials", "0"], "a best-response scan of size 0"),
        (["--search-trials", "-1"], "search trials must be >= 0"),
    ],
)
def test_bad_input_is_one_line_naming_the_choices(tmp_path, args, message):
    result = runner.invoke(app, ["compare", "--algos", "ppo", "--attacks", "beacon", *args, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2, result.output
    assert message in result.output.replace("\n", " ") or message in " ".join(result.output.split())
    assert "Traceback" not in result.output
    assert not (tmp_path / "x").exists()


def test_paper_dqn_and_algorithm_aliases_resolve():
    jobs = compare.plan(["paper-dqn", "recurrent-ppo"], ["all"], [0], 20000, 100, 1, 0, baselines=[], check=False)
    cfg = compare.job_config(jobs[0])
    assert cfg.defender.algo == "paper_dqn" and cfg.defender.history == 66
    assert cfg.scenario.attack.surface == ["camera", "radar", "beacon", "roadside"]
    assert compare.job_config(jobs[1]).defender.algo == "recurrent_ppo"


# ------------------------------------------------------------------ the Ray backend


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray started by the test: 2 CPUs, no dashboard, bound to 127.0.0.1."""
    if os.environ.get("CI") != "true":
        pytest.importorskip("ray")
    import ray  # noqa: F401  (in CI, a missing Ray is a failure, not a skip)

    ray_cli = Path(sys.executable).with_name("ray")
    port = _free_port()
    # Token authentication, as newer Ray versions require for `ray start --head`; the driver
    # (`hwattack compare`) reads the same token from the environment.
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    start = [str(ray_cli), "start", "--head", "--num-cpus=2", "--include-dashboard=false",
             "--node-ip-address=127.0.0.1", f"--port={port}", "--disable-usage-stats"]
    proc = subprocess.run(start, capture_output=True, text=True, timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([str(ray_cli), "stop", "--force"], capture_output=True, timeout=120, env=env)


def test_ray_backend_gives_the_same_table_as_local(local_grid, ray_cluster, tmp_path):
    local, _ = local_grid
    ray_cluster, env = ray_cluster
    out = tmp_path / "ray"
    proc = hwattack("compare", *GRID, "--out", str(out), "--backend", "ray", "--address", ray_cluster, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"backend ray at {ray_cluster}" in proc.stderr.replace("\n", "")
    local_rows, ray_rows = read_table(local), read_table(out)
    assert len(ray_rows) == len(local_rows) == len(DEFENDERS)
    for a, b in zip(local_rows, ray_rows):
        assert a["defender"] == b["defender"]
        for key in DETERMINISTIC:
            assert a[f"{key}_mean"] == b[f"{key}_mean"] and a[f"{key}_std"] == b[f"{key}_std"], (a["defender"], key)


def test_ray_backend_without_a_cluster_is_a_clear_error(tmp_path):
    pytest.importorskip("ray")
    port = _free_port()  # nothing listens there
    result = runner.invoke(app, ["compare", *GRID, "--out", str(tmp_path / "x"), "--backend", "ray",
                                 "--address", f"127.0.0.1:{port}"])
    assert result.exit_code == 2, result.output
    assert "cannot connect to a Ray cluster" in result.output


@pytest.mark.parametrize("scan, search_trials, says", [
    (("ppo", "recurrent-ppo"), 32, "threat model: ppo, recurrent-ppo and a search of 32 proposals (20000 env steps per learned attacker)."),
    (("ppo",), 0, "threat model: ppo (20000 env steps per learned attacker)."),
    ((), 32, "threat model: a search of 32 proposals. "),
])
def test_the_caption_names_the_scan_that_ran(scan, search_trials, says):
    job = compare.Job("beacon", "inverse_variance", False, 0, 1000, 20000, 1, 3000000, scan=scan, search_trials=search_trials)
    text = compare.caption([job], 1.0, "hwattack compare", [{"job": {"trained": False}, "seconds": {"total": 1.0}}])
    assert says in text
