"""The highway-env scenario: registration, checkers, info, rendering, errors, determinism."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import hwattack
from hwattack import game, theory
from hwattack.config import ConfigError
from hwattack.envs.follow import FollowAttackerEnv, FollowEnv

INFO_KEYS = {
    "spacing", "optimal_spacing", "deviation", "regret", "leader_speed", "follower_speed",
    "estimated_speed", "readings", "attack", "weights", "crashed",
}


@pytest.mark.parametrize("env_id", sorted(hwattack.ENV_IDS))
def test_checkers_pass_on_every_registered_env(env_id):
    env = gym.make(env_id, config={"duration": 5.0})
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)


@pytest.mark.parametrize("env_id", sorted(e for e in hwattack.ENV_IDS if "platoon" not in e))  # a platoon's: test_platoon
def test_info_carries_the_game_state(env_id):
    env = gym.make(env_id, config={"duration": 2.0})
    _, info = env.reset(seed=0)
    assert INFO_KEYS <= set(info)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert INFO_KEYS <= set(info)
    for key in ("readings", "attack", "weights"):
        assert np.asarray(info[key]).shape == (4,)
    assert np.sum(info["weights"]) == pytest.approx(1.0)
    assert info["deviation"] == pytest.approx(info["spacing"] - info["optimal_spacing"])
    assert info["regret"] == pytest.approx(info["deviation"] ** 2)


def test_info_readings_are_what_the_step_fused():
    env = FollowEnv(config={"opponent": "random", "duration": 3.0})
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, 4))
        assert info["estimated_speed"] == pytest.approx(float(np.dot(info["weights"], info["readings"])))


def test_same_seed_same_trajectory():
    def run(seed):
        env = FollowEnv(config={"opponent": "switching", "duration": 10.0})
        env.reset(seed=seed)
        rng = np.random.default_rng(5)
        out = []
        done = False
        while not done:
            _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 4))
            out.append((info["spacing"], info["estimated_speed"], r, *info["readings"]))
            done = term or trunc
        return np.array(out)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_render_returns_a_real_frame_with_distinct_vehicle_colours():
    env = FollowEnv(config={"duration": 2.0}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(4))
    frame = env.render()
    h, w = env.config["screen_height"], env.config["screen_width"]
    assert frame.shape == (h, w, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not blank
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    from hwattack.envs.follow import FOLLOWER_COLOR, LEADER_COLOR

    assert LEADER_COLOR in colours and FOLLOWER_COLOR in colours
    env.close()


def test_collision_terminates():
    # The all-sensor constant attack pushes every reading up: the printed GM follower closes in and crashes.
    env = FollowEnv(config={"opponent": "constant", "duration": 200.0, "follower": {"law": "gm"}, "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}}})
    env.reset(seed=0)
    terminated = False
    for _ in range(2000):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        if terminated or truncated:
            break
    assert terminated and info["crashed"] and info["spacing"] <= 0


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, 0]])
@pytest.mark.parametrize("cls", [FollowEnv, FollowAttackerEnv])
def test_bad_actions_raise_a_clear_error(cls, bad):
    env = cls(config={"duration": 2.0})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf|must have shape"):
        env.step(np.array(bad, dtype=float))


def test_out_of_range_attacker_actions_are_clipped_to_tau():
    env = FollowAttackerEnv(config={"duration": 2.0, "attack": {"surface": ["radar", "beacon"]}})
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0, -7.0, 3.0, 9.0]))
    tau = env.tau
    assert np.allclose(info["attack"], [0.0, -tau[1], tau[2], 0.0])


def test_unknown_config_key_names_the_valid_keys():
    with pytest.raises(ConfigError, match="unknown config key\\(s\\) \\['bogus'\\]; scenario keys: .*'attack'"):
        FollowEnv(config={"bogus": 1})
    with pytest.raises(ConfigError, match="attack.tau: .*tau of beacon is -1.0"):
        FollowEnv(config={"attack": {"tau": {"camera": 0.5, "radar": 1, "beacon": -1, "roadside": 1.5}}})
    with pytest.raises(ConfigError, match="attack.surface: .*empty"):
        FollowEnv(config={"attack": {"surface": []}})
    with pytest.raises(ConfigError, match="Theorem 1 needs 0 < lam\\*dt < 2"):
        FollowEnv(config={"lam": 25.0})
    with pytest.raises(ConfigError, match="opponent: .*unknown attacker 'laser'; valid attackers"):
        FollowEnv(config={"opponent": "laser"})


def test_reset_options_config_changes_the_scenario():
    env = FollowEnv(config={"duration": 2.0})
    env.reset(seed=0, options={"config": {"leader": {"mean_speed": 10.0}}})
    assert env.leader_speed == 10.0


@pytest.mark.parametrize(
    "mode,expected_final",
    [
        ("optimal", lambda o, nu: o),
        ("convergent", lambda o, nu: o),
        # the paper's d*(nu) converges short of o(nu) by 1.199 nu - 0.9 nu (docs/theory.md)
        ("proposition1", lambda o, nu: theory.initial_spacing(o, nu) + theory.spacing_gain_from_rest(nu)),
    ],
)
def test_initial_spacing_modes(mode, expected_final):
    nu = 25.0
    env = FollowEnv(
        config={
            "duration": 60.0,
            "leader": {"process": "constant", "mean_speed": nu},
            "sensors": {"noise_std": {s: 1e-12 for s in game.SENSORS}},
            "opponent": "none",
            # the paper's model: no spacing term, no acceleration limit
            "follower": {"initial_spacing": mode, "accel_max": 1e6, "law": "gm"},
            "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}},
            "spacing": {"standstill": 2.0, "headway": 2.0},
        }
    )
    env.reset(seed=0)
    o = 2.0 + 2.0 * nu
    for _ in range(500):
        _, _, _, _, info = env.step(np.zeros(4))
    assert info["spacing"] == pytest.approx(expected_final(o, nu), abs=1e-6)


def test_convergent_start_reaches_the_optimal_spacing_under_acceleration_limits():
    env = FollowEnv(
        config={
            "duration": 60.0,
            "leader": {"process": "constant"},
            "sensors": {"noise_std": {s: 1e-12 for s in game.SENSORS}},
            "opponent": "none",
            "follower": {"initial_spacing": "convergent", "accel_max": 3.0, "law": "gm"},
            "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}},
            "spacing": {"standstill": 2.0, "headway": 6.0},
        }
    )
    env.reset(seed=0)
    assert env.follower_speed == 0.0
    for _ in range(500):
        _, _, _, _, info = env.step(np.zeros(4))
    assert info["spacing"] == pytest.approx(info["optimal_spacing"], abs=1e-6)


@pytest.mark.parametrize("weights", [[0.5, 0.5, 0.5, 0.5], [1.5, -0.5, 0, 0], [np.nan, 0, 0, 1]])
def test_a_defence_off_the_simplex_is_refused(weights):
    from hwattack.players import Defence

    env = FollowEnv(config={"duration": 2.0})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="simplex|NaN or inf"):
        env.step(Defence(np.array(weights, dtype=float)))


def test_history_window_stacks_the_last_n_hat_steps():
    n_hat = theory.history_length(1.0, 0.1, 1e-3)
    env = FollowEnv(config={"duration": 10.0, "observation": {"history": n_hat, "readings": "none"}})
    sb3_check_env(env, warn=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (n_hat * 5,)
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(3):
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, 4))
        rows.append(np.r_[info["weights"], info["deviation"] / env.params.observation.deviation_scale])
    window = obs.reshape(n_hat, 5)
    assert np.allclose(window[-3:], rows, atol=1e-6)  # newest last, the paper's (w, delta) pairs
    assert np.allclose(window[:-4], 0.0)  # zero-padded before the episode start


def test_braking_events_decelerate_the_leader():
    env = FollowEnv(config={"duration": 30.0, "opponent": "none",
                            "leader": {"process": "constant", "braking_rate": 0.1, "braking_decel": 3.0,
                                       "braking_duration": 1.0}})
    env.reset(seed=0)
    speeds = [env.leader_speed]
    for _ in range(200):
        env.step(np.zeros(4))
        speeds.append(env.leader_speed)
    steps = np.diff(speeds)
    assert np.any(np.isclose(steps, -0.3))  # 3 m/s^2 for 0.1 s
    assert set(np.round(steps, 9)) <= {0.0, -0.3}  # constant speed between events


def test_smoothed_residuals_are_exponential_averages_of_what_the_step_saw():
    n_avg = 10.0
    env = FollowEnv(config={"duration": 5.0, "opponent": "constant:beacon",
                            "observation": {"readings": "residual_to_median", "readings_smoothing": n_avg, "readings_smoothing_slow": 0,
                                            "readings_gated_slow": 0}})
    obs, _ = env.reset(seed=3)
    assert obs.shape == (5 + 4 + 4,) == env.observation_space.shape
    avg = np.zeros(4)
    residual = (env.readings - game.median_reading(env.readings)) / env.noise_std
    avg = avg + (residual - avg) / n_avg
    for _ in range(40):
        assert np.allclose(obs[5:9], np.clip(residual, -10, 10), atol=1e-5)
        # each average in its own standard errors
        assert np.allclose(obs[9:13], np.clip(avg / game.exponential_average_std(n_avg), -10, 10), atol=1e-5)
        obs, _, _, _, info = env.step(np.zeros(4))
        residual = (env.readings - game.median_reading(env.readings)) / env.noise_std
        avg = avg + (residual - avg) / n_avg
    # the beacon carries +tau: its average residual stands out
    assert avg[game.SENSORS.index("beacon")] > 0.5


def test_slow_smoothing_is_a_second_exponential_average_after_the_first():
    env = FollowEnv(config={"duration": 5.0, "opponent": "constant:beacon",
                            "observation": {"readings": "residual_to_median", "readings_smoothing": 5.0, "readings_smoothing_slow": 40.0,
                                            "readings_gated_slow": 0}})
    obs, _ = env.reset(seed=3)
    assert obs.shape == (5 + 3 * 4,) == env.observation_space.shape
    fast, slow = np.zeros(4), np.zeros(4)
    std_fast, std_slow = game.exponential_average_std(5.0), game.exponential_average_std(40.0)
    for _ in range(30):
        residual = (env.readings - game.median_reading(env.readings)) / env.noise_std
        fast, slow = fast + (residual - fast) / 5.0, slow + (residual - slow) / 40.0
        assert np.allclose(obs[9:13], np.clip(fast / std_fast, -10, 10), atol=1e-5)
        assert np.allclose(obs[13:17], np.clip(slow / std_slow, -10, 10), atol=1e-5)
        obs, *_ = env.step(np.zeros(4))
    with pytest.raises(ConfigError, match="readings_smoothing_slow needs readings_smoothing"):
        FollowEnv(config={"observation": {"readings_smoothing": 0, "readings_smoothing_slow": 40.0}})


def test_gated_slow_average_skips_the_steps_a_sensor_reads_far_off():
    """readings_gated_slow: a fourth block, the slow average of the residuals within the gate (in
    noise stds), beside the ungated one. Under camera and beacon alternating at full bias the
    beacon's attacked steps (10 stds) stay out, so its gated average reads clean while the ungated
    one is saturated; a beacon bias of one noise std passes the gate and shows in both."""
    from hwattack.players import FixedBiasAttack, make_player

    standard_error = game.exponential_average_std(20.0)  # what the blocks are divided by

    def slow_blocks(attacker, steps: int = 300):
        env = FollowEnv(config={"duration": 40.0, "attack": {"max_attacked": 1}})  # the default blocks: the gate at 4 stds
        env.set_opponents([attacker])
        obs, _ = env.reset(seed=4)
        assert obs.shape == (5 + 4 * 4,) == env.observation_space.shape
        slow, gated = np.zeros(4), np.zeros(4)
        for _ in range(steps):
            z = (env.readings - env.spacing_rate_speed) / env.noise_std
            slow = slow + (z - slow) / 20.0
            gated = np.where(np.abs(z) <= 4.0, gated + (z - gated) / 20.0, gated)
            assert np.allclose(obs[13:17], np.clip(slow / standard_error, -10, 10), atol=1e-4)
            assert np.allclose(obs[17:21], np.clip(gated / standard_error, -10, 10), atol=1e-4)
            obs, *_ = env.step(np.zeros(4))
        return slow, gated

    beacon = game.SENSORS.index("beacon")
    clean = 4.0 * standard_error  # 4 standard errors of a clean sensor's average
    plain, gated = slow_blocks(lambda: make_player("alternate:camera+beacon", "attacker"))
    assert abs(gated[beacon]) < clean and plain[beacon] > 4.0
    plain, gated = slow_blocks(lambda: FixedBiasAttack(0.1, ("beacon",)))
    # one noise std, the bias itself, in both: beyond 4 standard errors of a clean average
    assert gated[beacon] > clean and gated[beacon] == pytest.approx(plain[beacon], rel=0.1) == pytest.approx(1.0, abs=0.35)
    with pytest.raises(ConfigError, match="readings_gated_slow gates the slow average"):
        FollowEnv(config={"observation": {"readings_smoothing_slow": 0}})


def test_each_residual_is_in_its_own_sensors_noise_stds():
    env = FollowEnv(config={"duration": 1.0, "observation": {"readings": "residual_to_median"}})
    obs, _ = env.reset(seed=0)
    expected = (env.readings - game.median_reading(env.readings)) / env.noise_std
    assert np.allclose(obs[5:9], np.clip(expected, -10, 10), atol=1e-5)


def test_exponential_average_std_is_the_averages_noise():
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((200, 20_000))
    average = np.zeros(20_000)
    for row in noise:
        average = game.exponential_average(average, row, 20.0)
    assert np.std(average) == pytest.approx(game.exponential_average_std(20.0), rel=0.03)
    assert game.exponential_average_std(1.0) == 1.0


def test_standard_error_normalisation_puts_every_clean_block_at_unit_std():
    """Each block of a clean sensor is ~N(0, 1) (the spacing-rate reference is exact), and a bias
    of 1 noise std on the beacon reads, in the slow block, as sqrt(2 W - 1) standard errors."""
    config = {"duration": 400.0, "observation": {"readings_smoothing": 5.0, "readings_smoothing_slow": 50.0}}
    env = FollowEnv(config={**config, "opponent": "none"})
    env.reset(seed=0)
    rows = np.array([env.step(np.zeros(4))[0][5:] for _ in range(4000)])[200:]  # the averages settled
    assert np.allclose(rows.std(axis=0), 1.0, atol=0.2)
    assert np.allclose(rows.mean(axis=0), 0.0, atol=0.4)
    beacon_std = env.noise_std[game.SENSORS.index("beacon")]
    env = FollowEnv(config={**config, "opponent": "constant:beacon", "attack": {"sign": 1, "tau": {"beacon": beacon_std}}})
    env.reset(seed=0)
    slow_beacon = np.array([env.step(np.zeros(4))[0][5 + 8 + 2] for _ in range(1000)])[300:]
    assert np.mean(slow_beacon) == pytest.approx(np.sqrt(2 * 50.0 - 1), rel=0.1)


def test_inverse_variance_prior_makes_the_zero_action_the_static_baseline():
    env = FollowEnv(config={"duration": 1.0})
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(4))
    assert np.allclose(info["weights"], game.inverse_variance_weights(env.noise_std))


@pytest.mark.parametrize("opponent", ["constant:beacon", "switching", "hopping", "ramp:beacon"])
def test_attack_sign_random_draws_each_episode_in_both_directions(opponent):
    """attack.sign: random gives the full-bias attacks +tau or -tau per episode, the same for the
    same seed; a fixed sign is never drawn."""
    def injections(sign, seeds):
        env = FollowEnv(config={"duration": 30.0, "opponent": opponent, "attack": {"sign": sign}})
        out = []
        for seed in seeds:
            env.reset(seed=seed)
            played = [env.step(np.zeros(4))[4]["attack"] for _ in range(300)]
            out.append(np.sum(played, axis=0))
        return np.array(out)

    drawn = injections("random", range(16))
    signs = np.sign(drawn.sum(axis=1))
    assert set(signs) == {-1.0, 1.0}
    assert np.array_equal(drawn, injections("random", range(16)))
    assert np.all(np.sign(injections(-1, range(4)).sum(axis=1)) == -1.0)
    assert np.all(np.sign(injections(1, range(4)).sum(axis=1)) == 1.0)
    with pytest.raises(ValueError, match="sign"):
        FollowEnv(config={"attack": {"sign": 0}})


def test_expected_oracle_gap_is_the_mean_of_the_sampled_gap():
    """game.expected_oracle_gap against a Monte Carlo mean of (w^T (z + a) - w_o^T (z + a))^2."""
    rng = np.random.default_rng(3)
    sigma = np.array([0.3, 0.5, 0.1, 1.0])
    w, oracle = np.array([0.1, 0.2, 0.6, 0.1]), game.oracle_weights(1.0 / sigma**2, np.array([0.0, 0.0, 0.7, 0.0]))
    a = np.array([0.0, 0.0, 0.7, 0.0])
    z = 25.0 + rng.standard_normal((400_000, 4)) * sigma + a
    sampled = np.square(z @ w - z @ oracle)
    expected = game.expected_oracle_gap(w, oracle, a, sigma**2)
    assert expected == pytest.approx(((w - oracle) @ a) ** 2 + np.square(w - oracle) @ sigma**2)
    assert sampled.mean() == pytest.approx(expected, abs=4 * sampled.std() / np.sqrt(len(sampled)))
    assert game.expected_oracle_gap(oracle, oracle, a, sigma**2) == 0.0


def test_env_expected_oracle_gap_per_step_and_on_average():
    from hwattack.players import make_player

    env = FollowEnv(config={"duration": 100.0, "opponent": "switching", "attack": {"switch_period": 2.0},
                            "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}}})
    env.reset(seed=2)
    player = make_player("inverse_variance", "defender")
    player.reset(env)
    sampled, expected = [], []
    for _ in range(1000):
        injection, readings = env.injection.copy(), env.readings.copy()
        _, reward, _, _, info = env.step(player.act(env))
        oracle = game.oracle_weights(1.0 / env.noise_std**2, injection)
        gap = info["rewards"]["oracle_gap_expected"]
        assert gap == pytest.approx(((info["weights"] - oracle) @ injection) ** 2
                                    + np.square(info["weights"] - oracle) @ env.noise_std**2, abs=1e-12)
        assert reward == pytest.approx(-gap)
        sampled.append((info["estimated_speed"] - game.fuse(oracle, readings)) ** 2), expected.append(gap)
    sampled = np.array(sampled)
    assert np.mean(sampled) == pytest.approx(np.mean(expected), abs=4 * sampled.std() / np.sqrt(len(sampled)))
    assert np.std(expected) < np.std(sampled)  # the point of it: no sampling noise
