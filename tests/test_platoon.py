"""The platoon: a chain of follow pairs; one follower is the follow game; string-stability metrics."""

import numpy as np
import pytest
from typer.testing import CliRunner

from hwattack.cli import app
from hwattack.config import ScenarioConfig, TrainConfig
from hwattack.envs.platoon import Platoon, PlatoonEnv, pair_seeds
from hwattack.evaluation import make_eval_env, run_episode, run_platoon_episode, string_stability
from hwattack.players import ModelPlayer, spec_factory
from hwattack.training import build_model, make_role_env, set_pool

SHORT = {"duration": 8.0}
runner = CliRunner()


def scenario(**platoon) -> ScenarioConfig:
    return ScenarioConfig(**SHORT, platoon=platoon)


class Steps:
    """An episode observer keeping every step's info (a pair's, or a platoon's list of them)."""

    def __init__(self):
        self.rows = []

    def on_reset(self, info):
        self.rows = [info]

    def on_step(self, info, done):
        self.rows.append(info)


KEYS = ("spacing", "deviation", "leader_speed", "follower_speed", "estimated_speed", "readings", "attack", "weights")


def assert_same_info(a: dict, b: dict) -> None:
    for key in KEYS:
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, atol=1e-12, err_msg=key)
    assert a["crashed"] == b["crashed"]
    assert a["rewards"] == pytest.approx(b["rewards"], rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("defender", ["inverse_variance", "kalman_gated", "median", "oracle", "spacing_rate_gated"])
@pytest.mark.parametrize("attack", ["constant:beacon", "switching", "piecewise", "random"])
def test_a_platoon_of_one_plays_the_follow_episode_step_for_step(defender, attack):
    sc = scenario(followers=1)
    pair, chain = Steps(), Steps()
    run_episode(make_eval_env(sc), spec_factory(defender, "defender")(), spec_factory(attack, "attacker"), seed=11, observer=pair)
    run_platoon_episode(Platoon(sc), [spec_factory(defender, "defender")()], spec_factory(attack, "attacker"),
                        11, defender, attack, observer=chain)
    assert len(pair.rows) == len(chain.rows) == sc.steps + 1
    for a, b in zip(pair.rows[1:], chain.rows[1:]):
        assert_same_info(a, b[0])


@pytest.mark.parametrize("observation", [{}, {"readings_gated_slow": 4.0}], ids=["default", "gated_block"])
def test_a_platoon_of_one_trains_on_the_follow_vec_env_step_for_step(monkeypatch, observation):
    from hwattack import training
    from hwattack.vec_env import GameVecEnv, PlatoonVecEnv

    follow = TrainConfig(scenario=ScenarioConfig(**SHORT, platoon={"followers": 1}, observation=observation), recording={"enabled": False})
    monkeypatch.setattr(training, "BATCHED_PAIRS", False)  # the reference: FollowEnvs in a GameVecEnv
    vec_follow = make_role_env(follow, "defender", 3, seed=5)
    assert isinstance(vec_follow, GameVecEnv)
    vec_platoon = PlatoonVecEnv(Platoon(follow.scenario, "defender", count=3))
    vec_platoon.seed(5)
    for v in (vec_follow, vec_platoon):
        set_pool(v, [spec_factory("piecewise", "attacker"), spec_factory("hopping", "attacker")])
    assert_same_vec_envs(vec_follow, vec_platoon, steps=200, tolerance=1e-6)  # past the 80-step episodes: resets


def assert_same_vec_envs(reference, batched, steps: int, tolerance: float) -> None:
    """Both VecEnvs, given the same random actions, give the same observations, rewards and ends
    (float32 observations; the embedded policies' batched matrix products round differently)."""
    a, b = reference.reset(), batched.reset()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        np.testing.assert_allclose(b, a, rtol=tolerance, atol=tolerance)
        action = rng.uniform(-1, 1, (reference.num_envs, 4)).astype(np.float32)
        a, ra, da, ia = reference.step(action)
        b, rb, db, ib = batched.step(action)
        np.testing.assert_allclose(rb, ra, rtol=tolerance, atol=1e-8)
        np.testing.assert_array_equal(da, db)
        assert [i["TimeLimit.truncated"] for i in ia] == [i["TimeLimit.truncated"] for i in ib]


def test_the_attacker_view_of_a_platoon_of_one_is_the_follow_attackers_env(monkeypatch):
    from hwattack import training
    from hwattack.vec_env import GameVecEnv, PlatoonAttackerVecEnv

    cfg = TrainConfig(scenario=scenario(followers=1), recording={"enabled": False})
    monkeypatch.setattr(training, "BATCHED_PAIRS", False)  # the reference: FollowEnvs in a GameVecEnv
    defender_env = make_role_env(cfg, "defender", 2, 0)
    model = build_model("recurrent_ppo", {"policy": "MlpLstmPolicy", "n_steps": 8, "batch_size": 16,
                                          "policy_kwargs": {"lstm_hidden_size": 8}}, defender_env, 0, None)
    frozen = [lambda: ModelPlayer(model, "defender")]
    pair_env = make_role_env(cfg, "attacker", 2, 9)
    assert isinstance(pair_env, GameVecEnv)
    platoon_env = PlatoonAttackerVecEnv(Platoon(cfg.scenario, "attacker", count=2))
    platoon_env.seed(9)
    for v in (pair_env, platoon_env):
        set_pool(v, frozen)
    assert_same_vec_envs(pair_env, platoon_env, steps=100, tolerance=1e-5)


def test_the_batched_platoon_is_the_chain_of_follow_pairs():
    """The reference: FollowEnv pairs whose leader speed is the pair ahead's follower speed, stepped
    front to back."""
    from hwattack.envs.follow import FollowEnv

    class ChainedPair(FollowEnv):
        predecessor = None

        def _next_leader_speed(self):  # the pair ahead has stepped already: its follower's new speed
            return super()._next_leader_speed() if self.predecessor is None else self.predecessor.follower_speed

    sc = scenario(followers=3, attacked=[2])
    reference = [ChainedPair(config={**sc.model_dump(), "opponent": "none"}) for _ in range(3)]
    for ahead, behind in zip(reference, reference[1:]):
        behind.predecessor = ahead
    reference[1].set_opponents([spec_factory("switching", "attacker")])
    for pair, seed in zip(reference, pair_seeds(3, 3)):
        pair.reset(seed=seed)
    chain = Platoon(sc)
    chain.set_attackers([spec_factory("switching", "attacker")])
    chain.reset(3)
    ref_defenders = [spec_factory("kalman_gated", "defender")() for _ in range(3)]
    defenders = [spec_factory("kalman_gated", "defender")() for _ in range(3)]
    for d, r, v in zip(defenders, ref_defenders, range(3)):
        r.reset(reference[v])
        d.reset(chain.pairs[v])
    for _ in range(sc.steps):
        expected = [pair.step(d.act(pair))[4] for d, pair in zip(ref_defenders, reference)]
        _, _, _, _, infos = chain.step([d.act(p) for d, p in zip(defenders, chain.pairs)])
        for a, b in zip(expected, infos):
            assert_same_info(a, b)
        assert not infos[0]["attack"].any() and not infos[2]["attack"].any()
        assert infos[1]["attack"].any()
    # each follower measured its predecessor's speed after the step before
    assert chain.batch.leader_speed[1] == chain.batch.follower_speed[0]


def test_pair_seeds_keep_the_first_pair_on_the_platoon_seed():
    seeds = pair_seeds(42, 5)
    assert seeds[0] == 42 and len(set(seeds)) == 5
    assert pair_seeds(42, 5) == seeds


def test_string_stability_against_closed_forms():
    deviations = np.array([[1.0, -2.0, 0.5], [0.5, 2.0, -0.5], [0.0, 0.0, 3.0], [1.0, 1.0, 1.0]])  # steps x followers
    out = string_stability(np.abs(deviations).sum(0), (deviations**2).sum(0), np.abs(deviations).max(0), len(deviations))
    norms = np.sqrt((deviations**2).sum(0))
    assert out["amplification"] == pytest.approx(norms.max() / norms[0])
    assert out["downstream_ratio"] == pytest.approx(norms[1:].max() / norms[0])
    assert out["follower_mean_abs_deviation"] == pytest.approx(np.abs(deviations).mean(0))
    assert out["follower_peak_abs_deviation"] == pytest.approx([1.0, 2.0, 3.0])


def test_a_collision_anywhere_ends_every_followers_episode_as_a_termination():
    from hwattack.vec_env import PlatoonVecEnv

    vec = PlatoonVecEnv(Platoon(scenario(followers=3), count=2))
    vec.seed(0)
    vec.reset()
    vec.platoon.batch.spacing[2] = -5.0  # the last follower of platoon 0 is inside its predecessor
    _, _, dones, infos = vec.step(np.zeros((6, 4), dtype=np.float32))
    assert dones.tolist() == [True] * 3 + [False] * 3
    assert [i["crashed"] for i in infos[:3]] == [False, False, True]
    assert not any(i["TimeLimit.truncated"] for i in infos)
    assert all("terminal_observation" in i for i in infos[:3])
    assert vec.platoon.batch.step_count.tolist() == [0, 0, 0, 1, 1, 1]  # platoon 0 reset together


def test_the_attacker_view_plays_the_shared_defender_on_every_follower():
    cfg = TrainConfig(scenario=scenario(followers=3), defender={"n_envs": 3}, attacker={"n_envs": 2}, recording={"enabled": False})
    defender_env = make_role_env(cfg, "defender", 3, 0)
    model = build_model("ppo", {"policy": "MlpPolicy", "n_steps": 8, "batch_size": 8}, defender_env, 0, None)
    env = make_role_env(cfg, "attacker", 2, 1)
    set_pool(env, [lambda: ModelPlayer(model, "defender")])
    obs = env.reset()
    assert obs.shape == (2, env.observation_space.shape[0])
    for _ in range(5):
        obs, rewards, dones, infos = env.step(np.ones((2, 4), dtype=np.float32))
    assert len(infos[0]["platoon"]["deviation"]) == 3
    assert all(opponent.model is model for opponent in env.platoon.batch.opponents)
    assert np.isfinite(rewards).all()


def test_the_gym_env_draws_the_whole_string_and_the_pettingzoo_view_passes_its_api_test():
    from pettingzoo.test import parallel_api_test

    from hwattack.envs.platoon_parallel import PlatoonParallelEnv

    env = PlatoonEnv({"duration": 2.0, "platoon": {"followers": 8}}, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs.shape[0] == 8
    _, reward, _, _, info = env.step(np.zeros((8, 4)))
    assert len(info["followers"]) == 8 and reward == pytest.approx(np.mean(info["rewards"]))
    for pair in info["followers"]:
        assert pair["deviation"] == pytest.approx(pair["spacing"] - pair["optimal_spacing"])
        assert np.sum(pair["weights"]) == pytest.approx(1.0)
    assert env.render().shape == (200, 1200, 3)
    parallel_api_test(PlatoonParallelEnv({"duration": 3.0}), num_cycles=40)


@pytest.mark.parametrize("setting,pattern", [
    ("scenario.platoon.followers=0", "scenario.platoon.followers"),
    ("scenario.platoon.followers=17", "scenario.platoon.followers"),
    ("scenario.platoon.attacked=[5]", "follower(s) [5] outside the string of 4"),
    ("scenario.spacing_feedback.gain=3", "scenario.spacing_feedback (the opt-in feedback through the weights) is not batched"),
])
def test_bad_platoon_input_is_one_line_and_exit_2(tmp_path, setting, pattern):
    result = runner.invoke(app, ["train", "--scenario", "platoon", "--set", setting, "--out", str(tmp_path), "--dry-run"])
    assert result.exit_code == 2, result.output
    assert pattern in result.stderr
    assert result.stderr.count("error:") == 1 and "Traceback" not in result.output


def test_train_and_evaluate_a_platoon_end_to_end(tmp_path):
    import json

    result = runner.invoke(app, [
        "train", "--scenario", "platoon", "--seed", "1", "--out", str(tmp_path), "--set", "recording.frame_every=0",
        "--set", "scenario.duration=3", "--set", "scenario.platoon.followers=2", "--set", "evaluation.episodes=1",
        "--set", "schedule.rounds=1", "--set", "schedule.warmup_steps=32", "--set", "schedule.attacker_steps=16",
        "--set", "schedule.defender_steps=32", "--set", "validation.every=16",
        "--set", "defender.n_envs=2", "--set", "defender.hyperparams.n_steps=16", "--set", "defender.hyperparams.batch_size=32",
        "--set", "attacker.n_envs=1", "--set", "attacker.hyperparams.n_steps=16", "--set", "attacker.hyperparams.batch_size=16",
    ], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "platoon_1" / "metrics.json").read_text())
    cells = {(c["attacker"], c["defender"]): c for c in metrics["evaluation"]}
    learned = cells["constant:beacon", "learned"]
    assert len(learned["follower_mean_abs_deviation"]) == 2 and learned["amplification"] > 0
    assert "amplification" in (tmp_path / "platoon_1" / "evaluation.md").read_text()
    assert list((tmp_path / "platoon_1" / "recordings").glob("*.rrd"))


def test_a_platoon_recording_holds_every_follower_of_the_scored_episode(tmp_path):
    from test_recording import read_rrd

    from hwattack.recording import record_episodes

    sc = ScenarioConfig(duration=4.0, platoon={"followers": 3, "attacked": [2]})
    summary = record_episodes(tmp_path / "p.rrd", sc, spec_factory("inverse_variance", "defender"),
                              spec_factory("constant:beacon", "attacker"), 1, 7, frame_every=20)
    result = run_platoon_episode(Platoon(sc), [spec_factory("inverse_variance", "defender")() for _ in range(3)],
                                 spec_factory("constant:beacon", "attacker"), 7, "inverse_variance", "constant:beacon")
    assert summary.results[0].follower_mean_abs_deviation == result.follower_mean_abs_deviation
    data = read_rrd(summary.path)
    for k in (1, 2, 3):
        rows = data[f"episode_0/plots/deviation/follower_{k}"]["rows"]
        recorded = np.mean([abs(rows[s][0]["Scalars:scalars"][0]) for s in range(1, result.steps + 1)])
        assert recorded == pytest.approx(result.follower_mean_abs_deviation[k - 1], rel=1e-9)
        assert data[f"episode_0/road/follower_{k}"]["rows"]
    assert "attacked" in str(data["episode_0/plots/deviation/follower_2"]["static"])
    assert data["episode_0/frame"]["frames"]  # the highway-env picture of the whole string
    assert summary.frames == len(data["episode_0/frame"]["frames"])


def test_the_idm_law_is_refused_in_one_line():
    from hwattack.config import ConfigError

    sc = ScenarioConfig(follower={"law": "idm"}, reward={"defender": {"steady_deviation_expected": 0.0}}, platoon={"followers": 2})
    with pytest.raises(ConfigError, match="follower.law 'idm' is not batched"):
        Platoon(sc)


def test_a_pair_scenario_trains_on_the_batched_engine_unless_it_cannot():
    from stable_baselines3.common.vec_env import VecMonitor

    from hwattack.vec_env import GameVecEnv, PlatoonVecEnv

    cfg = TrainConfig(scenario=scenario(followers=1), recording={"enabled": False})
    env = make_role_env(cfg, "defender", 4, 0)
    assert isinstance(env, VecMonitor) and isinstance(env.venv, PlatoonVecEnv) and env.num_envs == 4
    idm = TrainConfig(scenario=ScenarioConfig(**SHORT, follower={"law": "idm"}, reward={"defender": {"steady_deviation_expected": 0.0}}),
                      recording={"enabled": False})
    assert isinstance(make_role_env(idm, "defender", 2, 0), GameVecEnv)
    dqn = TrainConfig(scenario=scenario(followers=1), defender={"algo": "paper_dqn"}, recording={"enabled": False})
    assert isinstance(make_role_env(dqn, "defender", 2, 0).venv.venv, PlatoonVecEnv)


@pytest.mark.parametrize("role", ["defender", "attacker"])
def test_paper_dqn_trains_on_the_batched_engine_step_for_step_as_on_follow_envs(monkeypatch, role):
    """The discrete grid indices, mapped to moves by DiscreteVecActions, play the FollowEnvs' game
    with DiscreteGameActions, resets included."""
    from hwattack import training
    from hwattack.paper_dqn import DiscreteVecActions
    from hwattack.vec_env import GameVecEnv

    cfg = TrainConfig(scenario=scenario(followers=1), recording={"enabled": False},
                      **{role: {"algo": "paper_dqn", "history": 10}})
    opponents = ([spec_factory("piecewise", "attacker"), spec_factory("hopping", "attacker")] if role == "defender"
                 else [spec_factory("inverse_variance", "defender"), spec_factory("kalman_gated", "defender")])
    batched = make_role_env(cfg, role, 3, seed=5)
    monkeypatch.setattr(training, "BATCHED_PAIRS", False)  # the reference: FollowEnvs in a GameVecEnv
    reference = make_role_env(cfg, role, 3, seed=5)
    assert isinstance(reference, GameVecEnv) and isinstance(batched.venv, DiscreteVecActions)
    assert reference.action_space == batched.action_space
    for v in (reference, batched):
        set_pool(v, opponents)
    a, b = reference.reset(), batched.reset()
    rng = np.random.default_rng(0)
    for _ in range(200):  # past the 80-step episodes
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
        action = rng.integers(0, reference.action_space.n, reference.num_envs)
        a, ra, da, ia = reference.step(action)
        b, rb, db, ib = batched.step(action)
        np.testing.assert_allclose(rb, ra, rtol=1e-6, atol=1e-8)
        np.testing.assert_array_equal(da, db)
        assert [i["TimeLimit.truncated"] for i in ia] == [i["TimeLimit.truncated"] for i in ib]


@pytest.mark.parametrize("role", ["defender", "attacker"])
def test_a_training_batch_gives_what_training_reads_of_the_full_infos(role):
    """make_role_env's batch builds TRAINING_INFO_KEYS only; their values are the full infos'."""
    from hwattack.envs.batched import INFO_KEYS, TRAINING_INFO_KEYS

    cfg = TrainConfig(scenario=scenario(followers=1), recording={"enabled": False})
    lean, full = make_role_env(cfg, role, 3, 7), make_role_env(cfg, role, 3, 7)
    full.venv.platoon.batch.step_info_keys = INFO_KEYS
    opponents = ([spec_factory("piecewise", "attacker"), spec_factory("multiplex", "attacker")] if role == "defender"
                 else [spec_factory("inverse_variance", "defender")])
    for v in (lean, full):
        set_pool(v, opponents)
        v.reset()
    rng, ended = np.random.default_rng(1), False
    for _ in range(100):  # past the 80-step episodes
        action = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
        _, _, dones, lean_infos = lean.step(action)
        _, _, _, full_infos = full.step(action)
        ended |= bool(dones.any())
        for a, b in zip(lean_infos, full_infos):
            assert set(TRAINING_INFO_KEYS) <= set(a) and not set(a) & (set(INFO_KEYS) - set(TRAINING_INFO_KEYS))
            assert {k: a[k] for k in TRAINING_INFO_KEYS} == {k: b[k] for k in TRAINING_INFO_KEYS}
            assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
    assert ended


def test_a_batch_of_strings_plays_each_platoon_episode_as_the_string_alone_does():
    """evaluate plays every (defender, attacker, seed) string of a platoon in one batch
    (evaluation.play_batch); each is the episode run_platoon_episode plays with that string alone,
    to the last digit for scripted defenders (row-wise ones moved by one act for all their pairs),
    strings that end early on a collision included; a learned defender up to float rounding."""
    from hwattack.evaluation import evaluate
    from hwattack.players import model_factory, spec_factories

    sc = ScenarioConfig(duration=30.0, platoon={"followers": 3, "attacked": [1, 2]}, leader={"braking_rate": 0.2, "braking_decel": 6.0})
    defenders = spec_factories(["static:beacon", "oracle", "inverse_variance", "equal", "kalman_gated"], "defender")
    attackers = spec_factories(["constant:beacon", "switching", "none"], "attacker")
    batched = evaluate(sc, defenders, attackers, 2, 40)
    alone = [run_platoon_episode(Platoon(sc), [defenders[d]() for _ in range(3)], attackers[a], 40 + i, d, a)
             for a in attackers for d in defenders for i in range(2)]
    assert batched == alone  # the row-wise defenders (evaluation.ROW_WISE) move in one act per group, kalman_gated per pair
    assert 0 < sum(r.collided for r in batched) < len(batched)
    row_wise = [d for d in defenders if d != "kalman_gated"]  # a batch of row-wise defenders alone: one Defence of all pairs
    assert evaluate(sc, {d: defenders[d] for d in row_wise}, attackers, 2, 40) == [r for r in alone if r.defender in row_wise]

    cfg = TrainConfig(scenario=sc, recording={"enabled": False})
    model = build_model("recurrent_ppo", {"policy": "MlpLstmPolicy", "n_steps": 8, "batch_size": 24,
                                          "policy_kwargs": {"lstm_hidden_size": 8}}, make_role_env(cfg, "defender", 3, 0), 0, None)
    learned = evaluate(sc, {"learned": model_factory(model, "defender")}, attackers, 2, 40)
    for r, (a, i) in zip(learned, [(a, i) for a in attackers for i in range(2)]):
        one = run_platoon_episode(Platoon(sc), [ModelPlayer(model, "defender") for _ in range(3)], attackers[a], 40 + i, "learned", a)
        assert (r.steps, r.collided, r.first_collision_follower) == (one.steps, one.collided, one.first_collision_follower)
        assert r.follower_mean_abs_deviation == pytest.approx(one.follower_mean_abs_deviation, rel=1e-6)


def test_sigterm_during_a_platoon_validation_stops_training_within_ten_seconds(tmp_path):
    """Validation polls the stop flag at every step of its batch: a SIGTERM in the middle of it
    ends `hwattack train` within seconds as interrupted during the phase it validates (exit 143),
    the last completed phase saved; played to its end, the validation would take tens of seconds."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from test_cli import TINY_ROLE
    from test_interrupt import completed_phases

    # one rollout per phase; the validation and its reference play 2-follower strings of 100 s, 10 per cell: tens of seconds
    settings = ["scenario.platoon.followers=2", "schedule.rounds=1", "schedule.warmup_steps=32", "schedule.attacker_steps=32",
                "schedule.defender_steps=32", "schedule.search_trials=0", "validation.episodes=10", "evaluation.episodes=1"]
    cmd = [sys.executable, "-m", "hwattack", "train", "--scenario", "platoon", "--seed", "3", "--out", str(tmp_path), "--no-record",
           *TINY_ROLE["defender"], *TINY_ROLE["attacker"], *(a for s in settings for a in ("--set", s))]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = tmp_path / "platoon_1"
    deadline = time.monotonic() + 120
    while completed_phases(run) < 2:  # warm-up and round-1 attacker done: the round-1 defender's 32 steps, then validation
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "training did not reach the round-1 defender"
        time.sleep(0.05)
    time.sleep(4.0)  # past the defender's two rollouts: inside the validation
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - sent < 10.0, stderr[-2000:]
    assert proc.returncode == 143, stderr[-2000:]
    status = json.loads((run / "status.json").read_text())
    assert status["state"] == "interrupted" and status["stopped_during"] == "round 1 defender", status
    assert status["signal"] == "SIGTERM" and status["completed_phases"] == 2
