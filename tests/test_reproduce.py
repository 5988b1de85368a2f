"""`hwattack reproduce` end to end on tiny budgets, for both follower laws, and the closed forms it reports."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hwattack import evaluation, game, reproduce, theory
from hwattack.cli import app
from hwattack.config import TrainConfig, load_yaml, resolve_train_config
from hwattack.players import ModelPlayer
from hwattack.training import load_model, scale_schedule

# A few hundred env steps per experiment and 5-s episodes (50 steps).
TINY = [
    "--timesteps", "128", "--episodes", "2",
    "--set", "scenario.duration=5",
    "--set", "schedule.rounds=1",
    "--set", "schedule.pool_snapshots=1",
    "--set", "recording.enabled=false",
]
for _role in ("defender", "attacker"):
    TINY += [
        "--set", f"{_role}.n_envs=2",
        "--set", f"{_role}.hyperparams.n_steps=16",
        "--set", f"{_role}.hyperparams.batch_size=32",
        "--set", f"{_role}.hyperparams.n_epochs=2",
        "--set", f"{_role}.hyperparams.policy_kwargs.lstm_hidden_size=8",
        "--set", f"{_role}.hyperparams.policy_kwargs.net_arch=[8]",
    ]
SEED = 7
RUN_FILES = ["config.yaml", "command.txt", "run.json", "status.json", "defender.pt", "attacker.pt",
             "metrics.json", "timings.json", "traces.npz"]

runner = CliRunner()
LAWS = ("gm", "gm_feedback")
KAPPA = {"gm": 0.0, "gm_feedback": 0.25}


def run_reproduce(out: Path, law: str, seed: int = SEED):
    result = runner.invoke(app, ["reproduce", "--out", str(out), "--seed", str(seed), "--law", law, *TINY],
                           catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """Both passes in one run: the only test run of ``--law both`` (the others name one law)."""
    out = tmp_path_factory.mktemp("reproduce") / "a"
    return out, run_reproduce(out, "both")


def experiments(results):
    """(law, experiment name, experiment) of every pass."""
    return [(law, name, exp) for law, section in results["laws"].items() for name, exp in section["experiments"].items()]


def test_writes_each_laws_figures_recordings_and_run_folders_under_its_own_folder(reproduced):
    out, results = reproduced
    assert list(results["laws"]) == list(LAWS) == list(reproduce.LAWS)
    assert sorted(p.name for p in out.iterdir()) == ["command.txt", "gm", "gm_feedback", "results.json", "timings.json"]
    rerun = Path(sys.executable).with_name("rerun")
    for law, section in results["laws"].items():
        assert section["law"] == law and section["kappa"] == KAPPA[law]
        assert section["comparison"]["figure"] == f"{law}/comp.png"
        for name in ("att2beacon.png", "att2all.png", "comp.png"):
            data = (out / law / name).read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, (law, name)
        for name in ("att2beacon", "att2all"):
            exp = section["experiments"][name]
            assert exp["law"] == law and exp["run_folder"] == f"{law}/{name}"
            assert exp["figure"] == f"{law}/{name}.png" and exp["recording"]["file"] == f"{law}/{name}.rrd"
            proc = subprocess.run([str(rerun), "rrd", "verify", str(out / law / f"{name}.rrd")],
                                  capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0, proc.stderr
            for f in RUN_FILES:
                assert (out / law / name / f).is_file(), (law, name, f)
            assert json.loads((out / law / name / "status.json").read_text())["state"] == "finished"
            cfg = TrainConfig.model_validate(load_yaml(out / law / name / "config.yaml"))
            assert cfg.seed == SEED and cfg.scenario.attack.surface == exp["surface"]
            assert cfg.scenario.follower.law == law and cfg.scenario.follower.feedback_gain == KAPPA[law]
        assert section["experiments"]["att2beacon"]["surface"] == ["beacon"]
        assert section["experiments"]["att2all"]["surface"] == list(game.SENSORS)
    assert set(json.loads((out / "timings.json").read_text())) == set(LAWS)
    assert not list(out.rglob(".*.tmp*")), "no temporary file is left behind"


def test_each_run_bundle_records_the_overrides_that_make_its_config(reproduced):
    """run.json names the pass's law and its --set items (the law's own first, then the user's); the
    scenario resolved with them is the run's config.yaml. The gm pass trains on the oracle gap."""
    out, results = reproduced
    for law, name, exp in experiments(results):
        run = out / exp["run_folder"]
        record = json.loads((run / "run.json").read_text())["reproduce"]
        assert record["law"] == law and record["experiment"] == name and record["scenario"] == exp["scenario"]
        user = [v for k, v in zip(TINY, TINY[1:]) if k == "--set"]
        assert record["overrides"] == [*reproduce.LAW_OVERRIDES[law], *user]
        cfg = scale_schedule(resolve_train_config(record["scenario"], None, record["overrides"]), record["timesteps"])
        assert cfg.model_copy(update={"seed": SEED}).model_dump(mode="json") == load_yaml(run / "config.yaml")
    for law, section in results["laws"].items():
        assert section["law_overrides"] == reproduce.LAW_OVERRIDES[law]
        reward = TrainConfig.model_validate(load_yaml(out / law / "att2all" / "config.yaml")).scenario.reward.defender
        if law == "gm":  # steady_deviation_expected is defined only under gm_feedback
            assert (reward.oracle_gap_expected, reward.steady_deviation_expected) == (1.0, 0.0)


def test_numbers_are_finite_and_each_cell_is_the_mean_of_its_episodes(reproduced):
    _, results = reproduced
    assert reproduce.finite_or_none(results)
    for law, name, exp in experiments(results):
        expected = ["scenario.duration = 5 (paper: 100)"]
        if law == "gm_feedback":
            expected.append("scenario.follower.law = gm_feedback, spacing_gain = 0.25 (paper: gm, eq. (GMdisc))")
        assert exp["differences_from_paper"] == expected
        assert {(c["defender"], c["attacker"]) for c in exp["cells"]} == {
            (d, a) for d in reproduce.DEFENDERS for a in reproduce.ATTACKERS
        }
        for c in exp["cells"]:
            eps = [e for e in exp["episodes"] if e["defender"] == c["defender"] and e["attacker"] == c["attacker"]]
            assert [e["seed"] for e in eps] == [1_000_000, 1_000_001]
            for key in ("mean_abs_deviation", "final_deviation", "mean_regret", "beacon_weight_last_10s", "mean_bias"):
                assert c[key] == pytest.approx(np.mean([e[key] for e in eps]), rel=1e-12), (name, key)
            assert c["collisions"] == sum(e["collided"] for e in eps)
        # the scripted full bias sits at the bound on every sensor of the surface
        full = [c for c in exp["cells"] if c["attacker"] == "constant" and c["defender"] == "learned"][0]
        assert full["injection_at_bound"] == {s: 1.0 for s in exp["surface"]}
        none = [c for c in exp["cells"] if c["attacker"] == "none" and c["defender"] == "learned"][0]
        assert none["injection_over_tau"] == {s: 0.0 for s in exp["surface"]} and none["mean_bias"] == 0.0


@pytest.mark.parametrize("law", LAWS)
def test_an_episode_replayed_from_the_saved_models_gives_the_reported_numbers(reproduced, law):
    """The learned defender against the learned attacker, first seed, from defender.pt and
    attacker.pt, scored here from the env's own infos."""
    out, results = reproduced
    run = out / law / "att2beacon"
    cfg = TrainConfig.model_validate(load_yaml(run / "config.yaml"))
    defender = ModelPlayer(load_model(cfg, "defender", run / "defender.pt"), "defender")
    attacker_model = load_model(cfg, "attacker", run / "attacker.pt")
    env = evaluation.make_eval_env(cfg.scenario)
    env.set_opponents([lambda: ModelPlayer(attacker_model, "attacker")])
    _, info = env.reset(seed=1_000_000)
    defender.reset(env)
    infos, done = [], False
    while not done:
        _, _, terminated, truncated, info = env.step(defender.act(env))
        infos.append(info)
        done = terminated or truncated
    dev = np.array([i["deviation"] for i in infos])
    beacon = np.array([i["weights"][2] for i in infos])
    injection = np.array([i["attack"][2] for i in infos])
    error = np.array([i["estimated_speed"] - i["leader_speed"] for i in infos])
    exp = results["laws"][law]["experiments"]["att2beacon"]
    reported = next(e for e in exp["episodes"]
                    if e["defender"] == "learned" and e["attacker"] == "learned" and e["seed"] == 1_000_000)
    assert reported["steps"] == len(infos) == 50
    assert reported["mean_abs_deviation"] == pytest.approx(np.mean(np.abs(dev)), rel=1e-9)
    assert reported["final_deviation"] == pytest.approx(dev[-1], rel=1e-9)
    assert reported["mean_regret"] == pytest.approx(np.mean(dev**2), rel=1e-9)
    assert reported["beacon_weight_first_10s"] == pytest.approx(np.mean(beacon), rel=1e-9)  # 5 s < one window
    assert reported["mean_estimation_error"] == pytest.approx(np.mean(error), rel=1e-9)
    assert reported["injection_over_tau"]["beacon"] == pytest.approx(np.mean(np.abs(injection)) / 1.0, rel=1e-9, abs=1e-12)
    # the recording holds the same episode
    rec = exp["recording"]
    assert rec["seed"] == 1_000_000 and rec["mean_abs_deviation"] == pytest.approx(reported["mean_abs_deviation"], rel=1e-12)


def test_static_weights_under_the_full_bias_follow_each_laws_closed_form(reproduced):
    """Both laws are linear: with static inverse-variance weights the full bias adds exactly
    bias_deviation(w^T tau, N, kappa) of the pass's own law to the deviation of the clean episode
    with the same seed (neither scripted attacker draws random numbers, so noise and leader are the
    same). The two laws' closed forms differ, so a pass that used the other's would fail here."""
    _, results = reproduced
    for law, name, exp in experiments(results):
        cf = exp["closed_forms"]
        assert (cf["law"], cf["kappa"], cf["steps"]) == (law, KAPPA[law], 50)
        iv = cf["full_bias"]["inverse_variance"]
        assert iv["deviation_at_end"] == pytest.approx(theory.bias_deviation(iv["bias"], 50, 1.0, 0.1, KAPPA[law]), abs=1e-12)
        for seed in (1_000_000, 1_000_001):
            ep = {e["attacker"]: e for e in exp["episodes"] if e["defender"] == "inverse_variance" and e["seed"] == seed}
            assert not ep["constant"]["collided"]
            added = ep["constant"]["final_deviation"] - ep["none"]["final_deviation"]
            assert added == pytest.approx(iv["deviation_at_end"], abs=1e-9), (law, name)
            assert ep["constant"]["mean_bias"] == pytest.approx(iv["bias"], rel=1e-12)
        if law == "gm":  # drifts by -T b per step for ever
            assert iv["drift_per_step"] == pytest.approx(-0.1 * iv["bias"]) and iv["settles_at"] is None
        else:  # settles at -lam b / kappa
            assert iv["drift_per_step"] == 0.0 and iv["settles_at"] == pytest.approx(-iv["bias"] / 0.25)
    gm, fb = (results["laws"][law]["experiments"]["att2all"]["closed_forms"] for law in LAWS)
    assert gm["full_bias"]["inverse_variance"]["deviation_at_end"] < fb["full_bias"]["inverse_variance"]["deviation_at_end"] - 1.0
    w = gm["inverse_variance_weights"]
    assert gm["full_bias"]["inverse_variance"]["bias"] == pytest.approx(sum(w[s] * t for s, t in reproduce.PAPER["tau"].items()))
    assert gm["full_bias"]["best_weights"]["bias"] == 0.5  # camera's tau
    assert results["laws"]["gm"]["experiments"]["att2beacon"]["closed_forms"]["full_bias"]["best_weights"]["bias"] == 0.0
    assert results["laws"]["gm"]["experiments"]["att2beacon"]["closed_forms"]["n_hat"] == 66


def test_the_papers_10_m_claim_sits_beside_both_laws(reproduced):
    """claim_10m: per law, the closed form of w_iv^T tau held for the episode with that law's kappa,
    and the att2all cells' measured final deviations of the learned and static defenders."""
    _, results = reproduced
    claim = results["claim_10m"]
    assert claim["paper_deviation_m"] == 10.0 and "close to 10 meter" in claim["paper"]
    assert [r["law"] for r in claim["rows"]] == list(LAWS)
    for row in claim["rows"]:
        law = row["law"]
        exp = results["laws"][law]["experiments"]["att2all"]
        iv = exp["closed_forms"]["full_bias"]["inverse_variance"]
        assert row["kappa"] == KAPPA[law] and row["seconds"] == 5.0
        assert row["closed_form_inverse_variance"]["deviation_at_end"] == pytest.approx(
            theory.bias_deviation(iv["bias"], 50, 1.0, 0.1, KAPPA[law]), abs=1e-12)
        assert row["bias_for_10m_in_100s"] == pytest.approx(2.5 if law == "gm_feedback" else 0.1009, abs=1e-4)
        cells = {(c["defender"], c["attacker"]): c for c in exp["cells"]}
        assert {(m["defender"], m["attacker"]) for m in row["measured"]} == {
            (d, a) for d in ("learned", "inverse_variance") for a in ("learned", "constant")}
        for m in row["measured"]:
            eps = [e for e in exp["episodes"] if (e["defender"], e["attacker"]) == (m["defender"], m["attacker"])]
            assert m["final_deviation"] == pytest.approx(np.mean([e["final_deviation"] for e in eps]), rel=1e-12)
            assert m["collisions"] == cells[(m["defender"], m["attacker"])]["collisions"] and m["episodes"] == 2


@pytest.mark.parametrize("bias,steps", [(0.5, 1), (0.5, 37), (1.0, 500), (-0.3, 200)])
def test_bias_deviation_is_the_discrete_gm_model(bias, steps):
    lam, dt, v = 1.0, 0.1, 25.0
    d, vf = 0.0, v
    for _ in range(steps):
        vf = float(game.gm_follower_speed(vf, v + bias, lam, dt))
        d = float(game.next_spacing(d, v, vf, dt))
    assert theory.bias_deviation(bias, steps, lam, dt) == pytest.approx(d, abs=1e-9)
    # the slope is the steady-state drift once the follower has settled
    late = theory.bias_deviation(bias, steps + 1, lam, dt) - theory.bias_deviation(bias, steps, lam, dt)
    if steps >= 300:
        assert late == pytest.approx(theory.steady_state_drift_per_step(bias, dt), abs=1e-9)


def test_collision_time_and_the_bias_behind_the_papers_10_m():
    # all weight on the camera under the all-sensor full bias: 0.5 m/s closes 24.5 m in ~50 s
    t = theory.collision_time(0.5, 24.5, 1.0, 0.1, 1000)
    assert 49.0 < t < 51.0 and theory.bias_deviation(0.5, round(t / 0.1), 1.0, 0.1) <= -24.5
    assert theory.collision_time(0.0, 24.5, 1.0, 0.1, 1000) is None
    # a 10 m deviation after 100 s needs a mean bias of ~0.1 m/s, a fifth of the smallest tau
    b = reproduce.closed_forms(TrainConfig(scenario={"follower": {"law": "gm"}, "reward": {"defender": {"steady_deviation_expected": 0.0}}}))["bias_for_10m_in_100s"]
    assert theory.bias_deviation(b, 1000, 1.0, 0.1) == pytest.approx(-10.0)
    assert b == pytest.approx(10.0 / (100.0 - 0.9 * (1 - 0.9**1000)), rel=1e-12) and math.isclose(b, 0.1009, abs_tol=1e-4)
    # with the spacing feedback (kappa = 0.25) the deviation settles at -lam b / kappa: 10 m takes 2.5 m/s
    b = reproduce.closed_forms(TrainConfig())["bias_for_10m_in_100s"]
    assert theory.bias_deviation(b, 1000, 1.0, 0.1, 0.25) == pytest.approx(-10.0)
    assert b == pytest.approx(2.5, rel=1e-6)


def test_figures_redraw_identically_from_the_saved_traces(reproduced):
    out, _ = reproduced
    before = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*.png")}
    paths = reproduce.redraw(out)
    assert sorted(str(p.relative_to(out)) for p in paths) == sorted(before) == [
        f"{law}/{name}.png" for law in LAWS for name in ("att2all", "att2beacon", "comp")]
    assert {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*.png")} == before


def test_figure_titles_name_the_law():
    for law, words in (("gm", "follower law gm (printed eq. GMdisc)"), ("gm_feedback", "follower law gm_feedback (kappa = 0.25")):
        cfg = reproduce.resolve_configs([], None, None, (law,))[law]["att2all"]
        assert words in reproduce._figure_title("att2all", cfg, 1_000_000, SEED, 128)
        assert words in reproduce._comparison_title(cfg, 2, SEED)


def test_same_seed_same_results_and_a_pass_does_not_depend_on_the_other(reproduced, tmp_path):
    """One law alone gives, number for number, that law's section of the run of both."""
    out, results = reproduced
    again = tmp_path / "b"
    alone = run_reproduce(again, "gm_feedback")
    assert list(alone["laws"]) == ["gm_feedback"] and not (again / "gm").exists()
    assert json.dumps(alone["laws"]["gm_feedback"]) == json.dumps(results["laws"]["gm_feedback"])
    assert alone["claim_10m"]["rows"] == results["claim_10m"]["rows"][1:]
    a, b = np.load(out / "gm_feedback" / "att2all" / "traces.npz"), np.load(again / "gm_feedback" / "att2all" / "traces.npz")
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.files)


@pytest.mark.parametrize("args,pattern", [
    (["--set", "schedule.roundz=2"], "unknown key 'schedule.roundz'"),
    (["--set", "schedule.rounds=0"], "must train one: schedule.rounds = 0 and schedule.attacker_steps"),
    (["--set", "scenario.dt=2.5"], "Theorem 1 needs 0 < lam*dt < 2"),
    (["--algo", "dqnn"], "unknown algorithm 'dqnn'"),
    (["--law", "idm"], "--law 'idm': choose one of gm, gm_feedback, both"),
    (["--set", "scenario.follower.law=idm"], "gm/att2beacon: --set makes scenario.follower.law 'idm' in the gm pass"),
    (["--law", "gm_feedback", "--set", "scenario.follower.law=gm"], "gm_feedback/att2beacon: --set makes scenario.follower.law 'gm'"),
    # the user's --set comes after the gm pass's own reward overrides, and gm refuses this reward
    (["--law", "gm", "--set", "scenario.reward.defender.steady_deviation_expected=1"],
     "gm/att2beacon: scenario: reward.defender.steady_deviation_expected needs follower.law gm_feedback"),
])
def test_bad_config_exits_2_with_one_line_and_writes_nothing(tmp_path, monkeypatch, args, pattern):
    monkeypatch.chdir(tmp_path)  # without --out the default would be runs/reproduce_N here
    for out in ([], ["--out", str(tmp_path / "new")]):
        result = runner.invoke(app, ["reproduce", *out, "--timesteps", "64", *args])
        assert result.exit_code == 2, result.output
        assert pattern in result.stderr and result.stderr.count("error:") == 1
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == []


def test_an_existing_folder_is_never_overwritten(tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    result = runner.invoke(app, ["reproduce", "--out", str(tmp_path), "--law", "gm", *TINY])
    assert result.exit_code == 2 and "already holds files" in result.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
    result = runner.invoke(app, ["reproduce", "--out", str(tmp_path / "keep.txt"), "--law", "gm", *TINY])
    assert result.exit_code == 2 and "is a file" in result.stderr


def test_episodes_must_be_positive(tmp_path):
    result = runner.invoke(app, ["reproduce", "--out", str(tmp_path / "x"), "--law", "gm", "--episodes", "0"])
    assert result.exit_code == 2 and not (tmp_path / "x").exists()

