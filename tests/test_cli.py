"""`hwattack train` and `hwattack evaluate` end to end, on tiny budgets."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hwattack.cli import app

TINY_COMMON = [
    "--set", "scenario.duration=3",
    "--set", "evaluation.episodes=2",
    "--set", "schedule.rounds=1",
    "--set", "schedule.pool_snapshots=1",
]
TINY_ROLE = {}
for role in ("defender", "attacker"):
    TINY_ROLE[role] = [
        "--set", f"{role}.n_envs=2",
        "--set", f"{role}.hyperparams.n_steps=16",
        "--set", f"{role}.hyperparams.batch_size=32",
        "--set", f"{role}.hyperparams.n_epochs=2",
        "--set", f"{role}.hyperparams.policy_kwargs.lstm_hidden_size=8",
        "--set", f"{role}.hyperparams.policy_kwargs.net_arch=[8]",
    ]
TINY = TINY_COMMON + TINY_ROLE["defender"] + TINY_ROLE["attacker"]

ARTEFACTS = ["config.yaml", "command.txt", "run.json", "defender.pt", "attacker.pt", "metrics.json",
             "timings.json", "status.json", "evaluation.md", "evaluation.csv"]
DEFENDERS = {"learned", "inverse_variance", "spacing_rate_gated", "median", "kalman_gated", "static:camera", "oracle"}
ATTACKS = {"none", "constant:beacon", "switching", "constant:camera+radar", "constant", "flip:beacon", "learned"}

runner = CliRunner()


def run_cli(*args):
    result = runner.invoke(app, list(args), catch_exceptions=False)
    return result


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """One tiny training run through the real console entry point, in a subprocess."""
    out = tmp_path_factory.mktemp("runs")
    cmd = [sys.executable, "-m", "hwattack", "train", "--scenario", "follow", "--timesteps", "256",
           "--seed", "3", "--out", str(out), *TINY]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run,) = out.iterdir()
    return run, proc


def test_train_writes_every_artefact(trained_run):
    run, proc = trained_run
    assert run.name == "follow_1"
    for name in ARTEFACTS:
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    assert any((run / "tb").rglob("events.out.tfevents.*"))
    assert "--seed 3" in (run / "command.txt").read_text()
    bundle = json.loads((run / "run.json").read_text())
    assert bundle["seed"] == 3 and bundle["versions"]["stable-baselines3"] != "not installed"
    assert "torch" in bundle["versions"]["cpu"]  # the same seed trains other policies on another CPU
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file() and "cpu family" in cpuinfo.read_text():  # x86 Linux: the generation, not only the name
        assert "family" in bundle["versions"]["cpu"]
    assert "learned" in proc.stdout and "oracle" in proc.stdout  # the printed table


def test_train_records_an_episode_after_the_warm_up_and_every_round(trained_run):
    run, _ = trained_run
    recordings = sorted(p.name for p in (run / "recordings").iterdir())
    assert recordings == ["round0.rrd", "round1.rrd"]
    rerun = Path(sys.executable).with_name("rerun")
    for name in recordings:
        proc = subprocess.run([str(rerun), "rrd", "verify", str(run / "recordings" / name)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr


def test_evaluation_table_covers_every_defender_and_attack(trained_run):
    run, _ = trained_run
    rows = list(csv.DictReader((run / "evaluation.csv").open()))
    assert {(r["defender"], r["attacker"]) for r in rows} == {(d, a) for d in DEFENDERS for a in ATTACKS}
    metrics = json.loads((run / "metrics.json").read_text())
    episodes = metrics["evaluation_episodes"]
    assert len(episodes) == len(rows) * 2
    for r in rows:
        assert r["episodes"] == "2"
        cell = [e for e in episodes if e["defender"] == r["defender"] and e["attacker"] == r["attacker"]]
        # every cell is the mean of its episodes, computed from the env's info
        assert float(r["mean_abs_deviation"]) == pytest.approx(sum(e["mean_abs_deviation"] for e in cell) / 2)
        for key in ("mean_abs_deviation", "final_abs_deviation", "mean_regret", "collision_rate"):
            assert math.isfinite(float(r[key]))
    assert metrics["attacker_trained_steps"] > 0
    assert [p["phase"] for p in metrics["phases"]] == ["warm-up", "round 1 attacker", "round 1 defender"]


def test_evaluate_prints_the_saved_table_and_a_replay_gives_the_same_numbers(trained_run):
    run, _ = trained_run
    saved = json.loads((run / "metrics.json").read_text())["evaluation"]
    result = run_cli("evaluate", str(run), "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == saved
    result = run_cli("evaluate", str(run), "--json", "--replay")  # the episodes played again
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == saved


def test_same_seed_same_metrics(tmp_path):
    def metrics(folder, seed=11):
        result = run_cli("train", "--timesteps", "128", "--seed", str(seed), "--out", str(folder), *TINY)
        assert result.exit_code == 0, result.output
        (run,) = folder.iterdir()
        return (run / "metrics.json").read_bytes()

    a = metrics(tmp_path / "a")
    assert a == metrics(tmp_path / "b")  # byte for byte: wall-clock figures live in timings.json
    assert a != metrics(tmp_path / "c", seed=12)


def test_a_new_run_never_overwrites_an_existing_folder(tmp_path):
    (tmp_path / "follow_1").mkdir()
    (tmp_path / "follow_1" / "keep.txt").write_text("x")
    result = run_cli("train", "--timesteps", "64", "--seed", "1", "--out", str(tmp_path), *TINY,
                     "--set", "schedule.rounds=0", "--set", "evaluation.episodes=1", "--no-record")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "follow_1" / "keep.txt").read_text() == "x"
    assert (tmp_path / "follow_2" / "metrics.json").is_file()
    assert not (tmp_path / "follow_2" / "recordings").exists()  # --no-record


@pytest.mark.parametrize("args,pattern", [
    (["train", "--scenario", "folow"], "unknown scenario 'folow'"),
    (["train", "--set", "schedule.roundz=2"], "unknown key 'schedule.roundz'"),
    (["train", "--set", "scenario.attack.tau.beacon=0"], "tau of beacon is 0.0"),
    (["train", "--algo", "dqnn"], "unknown algorithm 'dqnn'"),
    (["train", "--set", "defender.hyperparams.n_stepz=3"], "unknown recurrent_ppo hyperparameter(s) ['n_stepz']"),
    (["train", "--set", "defender.hyperparams.policy_kwargs.lstm_size=3"], "unknown MlpLstmPolicy argument(s) ['lstm_size']"),
    (["train", "--set", "defender.hyperparams.n_steps=1.5"], "defender.hyperparams.n_steps = 1.5; it must be of type int"),
    (["train", "--set", "defender.hyperparams.policy_kwargs.activation_fn=relu"],
     "defender.hyperparams.policy_kwargs.activation_fn = 'relu' (did you mean 'ReLU'?)"),
    (["train", "--set", "defender.hyperparams.normalize_advantage=3"], "normalize_advantage = 3; it must be of type bool"),
    (["train", "--seed", "abc"], "Invalid value for '--seed'"),
    (["train", "--bogus"], "No such option: --bogus"),
    (["compare", "--dry-run", "--algos", "sac", "--set", "sac:defender.hyperparams.gamma=2"],
     "defender.hyperparams.gamma = 2; it must be a number in [0, 1]"),
    (["train", "--set", "attacker.hyperparams.batch_size=0"], "attacker.hyperparams.batch_size = 0; it must be a number >= 1"),
    (["train", "--set", "defender.hyperparams.gamma=1.5"], "defender.hyperparams.gamma = 1.5; it must be a number in [0, 1]"),
    (["evaluate", "/nonexistent/run"], "does not exist"),
    (["evaluate", "--defender", "oracle:beacon"], "takes no sensor target"),
    (["evaluate", "--defender", "a.pt", "--defender", "b.pt"], "--defender takes one model file per run, got 2"),
    (["evaluate", "--defender", "model.zip"], "pass --trust-pickle to load it"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, pattern):
    if args[0] == "train":
        args = [*args, "--out", str(tmp_path), "--timesteps", "64"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert pattern in result.stderr
    assert "Traceback" not in result.output
    assert result.stderr.count("error:") == 1
    assert len([ln for ln in result.stderr.splitlines() if ln.strip()]) == 1, "one line, no usage box"
    if args[0] == "train":
        assert not any(tmp_path.iterdir()), "a rejected config must not leave a run folder"


def test_truncated_model_file_gives_a_clear_error(trained_run, tmp_path):
    run, _ = trained_run
    broken = tmp_path / "run"
    broken.mkdir()
    for name in ("config.yaml", "attacker.pt"):
        (broken / name).write_bytes((run / name).read_bytes())
    (broken / "defender.pt").write_bytes((run / "defender.pt").read_bytes()[:200])
    result = runner.invoke(app, ["evaluate", str(broken)])
    assert result.exit_code == 2
    assert "defender.pt is not a model file of this package" in result.stderr
    assert not (Path(broken) / "metrics.json").exists()


def test_wheel_installs_configs_and_callbacks_inside_the_package(tmp_path):
    """configs/ and callbacks/ live at the top of the repo but must install as hwattack.configs and
    hwattack.callbacks (no bare top-level `callbacks` module in site-packages)."""
    import zipfile

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(root)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("hwattack-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("hwattack/configs/follow.yaml", "hwattack/configs/beacon_only.yaml",
                     "hwattack/configs/all_sensors.yaml", "hwattack/configs/algos/recurrent_ppo.yaml",
                     "hwattack/callbacks/__init__.py", "hwattack/envs/follow.py"):
        assert required in names, required
    top_level = {n.split("/")[0] for n in names}
    assert top_level <= {"hwattack"} | {n.split("/")[0] for n in names if ".dist-info" in n}


def test_foreign_model_file_gives_a_clear_error(tmp_path):
    import zipfile

    foreign = tmp_path / "model.zip"
    with zipfile.ZipFile(foreign, "w") as z:
        z.writestr("hello.txt", "not a model")
    result = runner.invoke(app, ["evaluate", "--defender", str(foreign), "--episodes", "1", "--trust-pickle"])
    assert result.exit_code == 2
    assert "cannot load the SB3 model" in result.stderr and "Traceback" not in result.output
    (tmp_path / "model.pt").write_bytes(b"not a model")
    result = runner.invoke(app, ["evaluate", "--defender", str(tmp_path / "model.pt"), "--episodes", "1"])
    assert result.exit_code == 2 and "is not a model file of this package" in result.stderr


@pytest.mark.parametrize("algo,hyper", [
    ("ppo", ["n_steps=16", "batch_size=16", "n_epochs=1", "policy_kwargs.net_arch=[8]"]),
    ("sac", ["learning_starts=16", "buffer_size=2000", "batch_size=16", "policy_kwargs.net_arch=[8]"]),
])
def test_other_sb3_algorithms_train_as_the_defender(tmp_path, algo, hyper):
    args = ["train", "--algo", algo, "--timesteps", "96", "--seed", "2", "--out", str(tmp_path),
            *TINY_COMMON, *TINY_ROLE["attacker"],
            "--set", "defender.n_envs=2", "--set", "scenario.observation.history=4",
            "--set", "evaluation.episodes=1", "--no-record"]
    for item in hyper:
        args += ["--set", f"defender.hyperparams.{item}"]
    result = run_cli(*args)
    assert result.exit_code == 0, result.output
    run = tmp_path / "follow_1"
    cfg = (run / "config.yaml").read_text()
    assert f"algo: {algo}" in cfg
    if algo == "sac":  # off-policy checkpoints keep the replay buffer, so a resume continues it
        assert (run / "checkpoint" / "defender_replay.npz").is_file()
    result = run_cli("evaluate", str(run), "--json")
    assert result.exit_code == 0 and json.loads(result.stdout)


@pytest.mark.parametrize("algo", ["recurrent_ppo", "ppo", "a2c", "sac", "td3", "tqc", "ddpg", "paper_dqn"])
def test_every_algorithm_resolves_builds_and_dumps_its_config(algo, tmp_path):
    """--dry-run builds both models first: the resolved config must survive that (SB3's A2C writes
    its optimizer class into the policy_kwargs it is given)."""
    result = runner.invoke(app, ["train", "--algo", algo, "--dry-run", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert f"algo: {algo}" in result.output
    assert not any(tmp_path.iterdir())


def test_run_script_ends_a_bad_config_with_one_line_and_exit_2(capsys):
    from hwattack.cli.common import fail, run_script
    from hwattack.config import ConfigError

    def bad_set():
        raise ConfigError("unknown key 'x'")

    for main, needle in ((bad_set, "unknown key 'x'"), (lambda: fail("no run folder"), "no run folder")):
        with pytest.raises(SystemExit) as stop:
            run_script(main)
        assert stop.value.code == 2
        assert needle in capsys.readouterr().err


def test_help_lists_the_algorithms_shows_no_type_for_flags_and_the_version_prints():
    from hwattack.config import ALGOS

    result = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert all(a in result.output for a in ALGOS) and "<bool>" not in result.output
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("hwattack ")
    listed = runner.invoke(app, ["scenarios"]).output.splitlines()
    assert any(line.startswith("beacon_only") and "beacon" in line[len("beacon_only"):] for line in listed)


def test_the_schedule_line_gives_the_env_steps_the_run_takes(trained_run):
    import re

    from hwattack.config import TrainConfig, load_yaml
    from hwattack.training import schedule_env_steps

    run, proc = trained_run
    taken = json.loads((run / "metrics.json").read_text())["total_steps"]
    assert schedule_env_steps(TrainConfig.model_validate(load_yaml(run / "config.yaml"))) == taken
    said = re.search(r"(\d+) env steps in whole rollouts( \(asked: (\d+)\))?", proc.stderr)
    assert said and int(said.group(1)) == taken
    assert abs(taken - 256) <= 2 * 16, "--timesteps 256 trains 256 steps, give or take one rollout (2 envs x 16)"
    assert (said.group(2) is None) == (taken == 256)  # the line says what was asked when it differs
    assert "hyperparams" not in proc.stderr and "'learning_rate'" not in proc.stderr  # only with --verbose


@pytest.mark.parametrize("asked", [10_000, 50_000, 123_456, 300_000])
def test_timesteps_train_what_is_asked_give_or_take_one_rollout(asked):
    from hwattack.config import resolve_train_config
    from hwattack.training import rollout_size, scale_schedule, schedule_env_steps

    cfg = scale_schedule(resolve_train_config("follow"), asked)
    assert abs(schedule_env_steps(cfg) - asked) <= rollout_size(cfg.defender)
    assert schedule_env_steps(cfg) == cfg.schedule.total_steps  # whole rollouts already: nothing is rounded up later
    s = cfg.schedule
    assert min(s.warmup_steps, s.attacker_steps, s.defender_steps) > 0  # no phase emptied


@pytest.mark.parametrize("args, says", [
    (["--timesteps", "4096"], "the least it trains is 8192: 4096 env steps more than asked; give --timesteps >= 8192"),
    (["--timesteps", "4096", "--set", "schedule.rounds=10000"], "30717952 env steps more than asked"),
    (["--timesteps", "6000", "--set", "schedule.warmup_steps=0", "--set", "schedule.rounds=5"],
     "each of the 5 round(s) trains whole defender rollouts of 2048 env steps, 15360 in all: 9360 env steps more"),
])
def test_timesteps_that_cannot_be_met_within_one_rollout_are_refused_with_by_how_much(tmp_path, args, says):
    result = run_cli("train", *args, "--out", str(tmp_path / "runs"))
    assert result.exit_code == 2
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and says in lines[0], lines
    assert not (tmp_path / "runs").exists(), "refused before any run folder exists"


def test_timesteps_within_one_rollout_of_the_least_schedule_train_it():
    from hwattack.config import resolve_train_config
    from hwattack.training import scale_schedule, schedule_env_steps

    cfg = resolve_train_config("follow")
    assert schedule_env_steps(scale_schedule(cfg, 8192 - 2048)) == 8192  # one defender rollout short: the least
    assert schedule_env_steps(scale_schedule(cfg, 8192)) == 8192


@pytest.mark.parametrize("setting", ["schedule.rounds=true", "schedule.warmup_steps=false", "defender.n_envs=yes",
                                     "scenario.duration=true"])
def test_a_yaml_boolean_is_not_a_number(setting):
    result = run_cli("train", "--set", setting, "--dry-run")
    key = setting.split("=")[0].rsplit(".", 1)[-1]
    assert result.exit_code == 2 and f"{key} = " in result.stderr and "a boolean" in result.stderr, result.stderr


def test_an_empty_out_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run_cli("train", "--out", "", *TINY)
    assert result.exit_code == 2 and "--out" in result.stderr, result.stderr
    assert list(tmp_path.iterdir()) == []


def test_eval_episodes_sets_the_evaluation_of_a_small_run():
    import yaml

    result = run_cli("train", "--eval-episodes", "2", "--dry-run")
    assert result.exit_code == 0 and yaml.safe_load(result.stdout)["evaluation"]["episodes"] == 2
    assert run_cli("train", "--eval-episodes", "0", "--dry-run").exit_code == 2


def test_the_schedule_line_says_why_only_when_timesteps_were_too_few():
    from hwattack.cli.train import schedule_line
    from hwattack.config import resolve_train_config
    from hwattack.training import scale_schedule

    cfg = resolve_train_config("follow")
    assert schedule_line(cfg, None).endswith("264192 env steps in whole rollouts (asked: 260000)")  # phases round up
    assert schedule_line(scale_schedule(cfg, 7000), 7000).endswith("8192 env steps in whole rollouts (asked: 7000)")
    assert "asked" not in schedule_line(scale_schedule(cfg, 10240), 10240)
