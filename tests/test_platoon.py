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
from hwattack.envs.pairs import step_pairs

SHORT = {"duration": 8.0}
runner = CliRunner()


def scenario(**platoon) -> ScenarioConfig:
    return ScenarioConfig(**SHORT, platoon=platoon)


@pytest.mark.parametrize("defender", ["inverse_variance", "kalman_gated", "oracle"])
@pytest.mark.parametrize("attack", ["constant:beacon", "switching", "piecewise"])
def test_a_platoon_of_one_plays_the_follow_episode(defender, attack):
    sc = scenario(followers=1)
    pair = run_episode(make_eval_env(sc), spec_factory(defender, "defender")(), spec_factory(attack, "attacker"), seed=11)
    chain = run_platoon_episode(Platoon(sc), [spec_factory(defender, "defender")()], spec_factory(attack, "attacker"),
                                11, defender, attack)
    assert chain.steps == pair.steps
    assert chain.mean_abs_deviation == pytest.approx(pair.mean_abs_deviation, rel=1e-12)
    assert chain.mean_regret == pytest.approx(pair.mean_regret, rel=1e-12)
    assert chain.amplification == 1.0


def test_a_platoon_of_one_trains_on_the_follow_vec_env_step_for_step():
    follow = TrainConfig(scenario=scenario(followers=1))
    vec_follow = make_role_env(follow, "defender", 2, seed=5)
    platoon = Platoon(follow.scenario, "defender")
    from hwattack.vec_env import PlatoonVecEnv

    vec_platoon = PlatoonVecEnv([platoon, Platoon(follow.scenario, "defender")])
    vec_platoon.seed(5)
    for v in (vec_follow, vec_platoon):
        set_pool(v, [spec_factory("piecewise", "attacker")])
    a, b = vec_follow.reset(), vec_platoon.reset()
    rng = np.random.default_rng(0)
    for _ in range(200):  # past the end of an episode (80 steps): resets included
        np.testing.assert_array_equal(a, b)
        action = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
        a, ra, da, _ = vec_follow.step(action)
        b, rb, db, _ = vec_platoon.step(action)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)


def test_each_follower_measures_its_predecessor_and_the_attack_reaches_the_attacked_one_only():
    sc = scenario(followers=3, attacked=[2])
    chain = Platoon(sc)
    chain.set_attackers([spec_factory("constant", "attacker")])
    chain.reset(3)
    defenders = [spec_factory("inverse_variance", "defender")() for _ in chain.pairs]
    for d, pair in zip(defenders, chain.pairs):
        d.reset(pair)
    before = [pair.follower_speed for pair in chain.pairs]
    for _ in range(30):
        infos = [r[4] for r in step_pairs(chain.pairs, [d.act(p) for d, p in zip(defenders, chain.pairs)])]
        # the readings of follower k+1 at this step measured follower k's speed after the last step
        assert infos[1]["leader_speed"] == before[0] and infos[2]["leader_speed"] == before[1]
        before = [i["follower_speed"] for i in infos]
        assert not infos[0]["attack"].any() and not infos[2]["attack"].any()
        assert infos[1]["attack"].any()
        # the pair's spacing update with the predecessor's speed as the leader's
        assert chain.pairs[1].leader_speed == chain.pairs[0].follower_speed


def test_pair_seeds_keep_the_first_pair_on_the_platoon_seed():
    seeds = pair_seeds(42, 5)
    assert seeds[0] == 42 and len(set(seeds)) == 5
    assert pair_seeds(42, 5) == seeds


def test_string_stability_against_closed_forms():
    deviations = np.array([[1.0, -2.0, 0.5], [0.5, 2.0, -0.5], [0.0, 0.0, 3.0], [1.0, 1.0, 1.0]])  # steps x followers
    out = string_stability(np.abs(deviations).sum(0), (deviations**2).sum(0), np.abs(deviations).max(0), len(deviations))
    norms = np.sqrt((deviations**2).sum(0))
    assert out["amplification"] == pytest.approx(norms.max() / norms[0])
    assert out["follower_mean_abs_deviation"] == pytest.approx(np.abs(deviations).mean(0))
    assert out["follower_peak_abs_deviation"] == pytest.approx([1.0, 2.0, 3.0])


def test_a_collision_anywhere_ends_every_followers_episode_as_a_termination():
    from hwattack.vec_env import PlatoonVecEnv

    vec = PlatoonVecEnv([Platoon(scenario(followers=3))])
    vec.seed(0)
    vec.reset()
    vec.platoons[0].pairs[2].spacing = -5.0  # the last follower is inside its predecessor
    _, _, dones, infos = vec.step(np.zeros((3, 4), dtype=np.float32))
    assert dones.all()
    assert [i["crashed"] for i in infos] == [False, False, True]
    assert not any(i["TimeLimit.truncated"] for i in infos)
    assert all("terminal_observation" in i for i in infos)
    assert all(p.step_count == 0 for p in vec.platoons[0].pairs)  # reset together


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
    assert all(pair.opponent.model is model for p in env.platoons for pair in p.pairs)
    assert np.isfinite(rewards).all()


def test_the_gym_env_draws_the_whole_string_and_the_pettingzoo_view_passes_its_api_test():
    from pettingzoo.test import parallel_api_test

    from hwattack.envs.platoon_parallel import PlatoonParallelEnv

    env = PlatoonEnv({"duration": 2.0, "platoon": {"followers": 8}}, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs.shape[0] == 8
    env.step(np.zeros((8, 4)))
    assert env.render().shape == (200, 1200, 3)
    parallel_api_test(PlatoonParallelEnv({"duration": 3.0}), num_cycles=40)


@pytest.mark.parametrize("setting,pattern", [
    ("scenario.platoon.followers=0", "scenario.platoon.followers"),
    ("scenario.platoon.followers=17", "scenario.platoon.followers"),
    ("scenario.platoon.attacked=[5]", "follower(s) [5] outside the string of 4"),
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
