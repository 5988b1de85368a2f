"""The follower's laws (scenario.follower.law) and the threat models (scenario.attack.max_attacked)."""

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from hwattack import game, theory
from hwattack.config import ConfigError, ScenarioConfig, resolve_train_config, validate_scenario
from hwattack.envs.follow import FollowEnv
from hwattack.evaluation import make_eval_env, run_episode
from hwattack.players import FixedBiasAttack, ModelPlayer, make_player
from hwattack.game import SENSORS

NOISE = np.array([0.3, 0.5, 0.1, 1.0])
TAU = np.array([0.5, 1.0, 1.0, 1.5])
QUIET = {"leader": {"process": "constant"}, "sensors": {"noise_std": dict(zip(game.SENSORS, [1e-9] * 4))}}


def test_gm_feedback_with_zero_gain_is_the_printed_gm_step():
    v, est = np.array([20.0, 25.0]), np.array([25.5, 24.0])
    printed = 1.0 * 0.1 * est + (1 - 0.1) * v  # eq. (GMdisc)
    np.testing.assert_allclose(game.gm_follower_speed(v, est, 1.0, 0.1), printed)
    np.testing.assert_allclose(game.gm_follower_speed(v, est, 1.0, 0.1, spacing_gain=0.25, deviation=np.array([2.0, -1.0])),
                               printed + 0.1 * 0.25 * np.array([2.0, -1.0]))


@pytest.mark.parametrize("kappa", [0.1, 0.25, 1.0])
def test_a_held_bias_settles_at_minus_lambda_b_over_kappa_in_the_env(kappa):
    """The env, noise-free with a constant leader, under a full beacon bias and static inverse-variance
    weights: the deviation settles at -lam b / kappa, b = w_b tau_b (the paper's model drifts for ever)."""
    env = make_eval_env(ScenarioConfig.model_validate({**QUIET, "duration": 120.0, "follower": {"spacing_gain": kappa}}))
    result = []
    env.set_opponents([lambda: make_player("constant:beacon", "attacker")])
    env.reset(seed=0)
    defender = make_player("static:beacon", "defender")
    while True:
        _, _, terminated, truncated, info = env.step(defender.act(env))
        result.append(info["deviation"])
        if terminated or truncated:
            break
    assert not terminated
    assert result[-1] == pytest.approx(theory.feedback_steady_deviation(1.0, 1.0, kappa), abs=1e-3)


def test_the_loop_is_stable_up_to_the_jury_bound_and_the_config_refuses_beyond_it():
    bound = theory.feedback_stable_gain(1.0, 0.1)
    assert bound == pytest.approx(380.0)
    for kappa, stable in ((0.01, True), (0.25, True), (bound * 0.99, True), (bound * 1.01, False)):
        a, _ = theory.feedback_matrices(1.0, kappa, 0.1)
        assert (np.abs(np.linalg.eigvals(a)).max() < 1.0) == stable
        assert np.trace(a) == pytest.approx(2 - 0.1 - kappa * 0.01) and np.linalg.det(a) == pytest.approx(0.9)
    with pytest.raises(ConfigError, match="spacing_gain = 400 1/s.2 makes gm_feedback unstable"):
        validate_scenario({"follower": {"spacing_gain": 400.0}})
    validate_scenario({"follower": {"law": "gm", "spacing_gain": 400.0},  # the gain is unused under gm
                       "reward": {"defender": {"steady_deviation_expected": 0.0}}})


def test_noise_gain_is_the_stationary_variance_of_the_simulated_loop():
    """Var(delta) / Var(eps) of the loop driven by white noise, simulated, against the Lyapunov solution
    (and its small-T approximation lam T / (2 kappa))."""
    lam, kappa, dt, n = 1.0, 0.25, 0.1, 100_000
    gain = theory.feedback_noise_gain(lam, kappa, dt)
    assert gain == pytest.approx(lam * dt / (2 * kappa), rel=0.01)
    eps = np.random.default_rng(0).standard_normal(n)
    a, b = theory.feedback_matrices(lam, kappa, dt)
    x, deltas = np.zeros(2), np.empty(n)
    for i in range(n):
        x = a @ x + b * eps[i]
        deltas[i] = x[1]
    assert np.var(deltas[1000:]) == pytest.approx(gain, rel=0.1)


def test_expected_steady_regret_is_the_mean_squared_settled_deviation():
    """In the env with white noise and a constant leader: the mean of delta^2 after the loop has settled
    equals game.expected_steady_regret for the held weights and attack."""
    cfg = ScenarioConfig.model_validate({"leader": {"process": "constant"}, "duration": 300.0})
    env = make_eval_env(cfg)
    w = game.inverse_variance_weights(NOISE)
    attack = np.array([0.0, 0.0, 0.2, 0.0])
    expected = game.expected_steady_regret(w, attack, NOISE**2, 1.0 / 0.25, theory.feedback_noise_gain(1.0, 0.25, 0.1))
    squares = []
    for seed in range(4):
        env.set_opponents([lambda: FixedBiasAttack(0.2, ("beacon",))])
        env.reset(seed=seed)
        defender = make_player("inverse_variance", "defender")
        defender.reset(env)
        for step in range(env.max_steps):
            info = env.step(defender.act(env))[4]
            if step >= 200:
                squares.append(info["deviation"] ** 2)
    assert np.mean(squares) == pytest.approx(expected, rel=0.05)
    # bias and noise as the spacing weighs them: the bias term alone is (lam / kappa * w^T a)^2
    assert game.expected_steady_regret(w, attack, 0 * NOISE, 4.0, 0.2) == pytest.approx((4.0 * w[2] * 0.2) ** 2)


def test_env_rewards_the_steady_rms_deviation_of_the_step_and_refuses_it_without_the_spacing_term():
    env = FollowEnv(config={"opponent": "switching", "duration": 10.0})  # the default reward
    env.reset(seed=2)
    gain = theory.feedback_noise_gain(1.0, 0.25, 0.1)
    for _ in range(50):
        injection = env.injection.copy()
        _, reward, _, _, info = env.step(np.zeros(4))
        assert reward == pytest.approx(-np.sqrt(game.expected_steady_regret(info["weights"], injection, NOISE**2, 4.0, gain)))
    with pytest.raises(ConfigError, match="reward.defender.steady_deviation_expected needs follower.law gm_feedback"):
        FollowEnv(config={"follower": {"law": "gm"}})


def test_idm_law_is_highway_envs_idm_on_the_true_gap_with_the_estimate_as_leader_speed():
    env = FollowEnv(config={"follower": {"law": "idm"}, "opponent": "constant:beacon", "duration": 5.0,
                            "reward": {"defender": {"steady_deviation_expected": 0.0}}})
    env.reset(seed=4)
    for _ in range(20):
        follower, spacing, speed, leader_x = env.follower, env.spacing, env.follower_speed, env.leader.position.copy()
        weights = game.inverse_variance_weights(NOISE)
        estimate = float(game.fuse(weights, env.readings))
        # highway-env's own IDM with the scenario's o(v): d0 = s0 + a car length (it measures centres), T = h
        idm = IDMVehicle(env.road, follower.position, 0.0, speed, target_speed=50.0)
        idm.DISTANCE_WANTED, idm.TIME_WANTED = 2.0 + Vehicle.LENGTH, 0.9
        believed = Vehicle(env.road, leader_x, 0.0, estimate)
        assert follower.lane_distance_to(believed) == pytest.approx(spacing + Vehicle.LENGTH)
        accel = float(np.clip(idm.acceleration(follower, believed), -6.0, 3.0))
        info = env.step(np.zeros(4))[4]
        assert info["follower_speed"] == pytest.approx(speed + 0.1 * accel)


def test_idm_holds_about_o_v_without_attack():
    env = make_eval_env(ScenarioConfig.model_validate({**QUIET, "follower": {"law": "idm"}, "duration": 60.0,
                                                       "reward": {"defender": {"steady_deviation_expected": 0.0}}}))
    result = run_episode(env, make_player("inverse_variance", "defender"), lambda: make_player("none", "attacker"), seed=0)
    # IDM's equilibrium distance between centres is D*(v) / sqrt(1 - (v / v0)^4), D* = o(v) + a car
    # length: 0.97 m above o(25 m/s) = 24.5 m for v0 = 50 m/s
    centres = 24.5 + Vehicle.LENGTH
    assert result.final_abs_deviation == pytest.approx(centres / np.sqrt(1 - 0.5**4) - centres, abs=0.05)


# ------------------------------------------------------------------ threat models


def test_projection_keeps_the_largest_injections_relative_to_their_bounds():
    surface = np.ones(4, dtype=bool)
    a = np.array([0.45, -0.6, 0.5, 1.4])  # relative: 0.9, 0.6, 0.5, 0.93
    np.testing.assert_allclose(game.bound_injection(a, TAU, surface, 1), [0, 0, 0, 1.4])
    np.testing.assert_allclose(game.bound_injection(a, TAU, surface, 2), [0.45, 0, 0, 1.4])
    np.testing.assert_allclose(game.bound_injection(a, TAU, surface, 4), a)
    batch = np.array([a, [3.0, 0.0, 0.0, -9.0]])  # clipped first (camera 0.5, roadside -1.5), then projected
    np.testing.assert_allclose(game.bound_injection(batch, TAU, surface, 1), [[0, 0, 0, 1.4], [0.5, 0, 0, 0]])
    beacon_only = game.sensor_mask(["beacon"])
    np.testing.assert_allclose(game.bound_injection(a, TAU, beacon_only, 1), [0, 0, 0.5, 0])


def test_every_injection_the_env_plays_satisfies_its_threat_model():
    env = FollowEnv(config={"player": "attacker", "opponent": "inverse_variance", "duration": 3.0,
                            "attack": {"max_attacked": 1}})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        info = env.step(rng.uniform(-2, 2, 4))[4]
        assert np.count_nonzero(info["attack"]) <= 1 and (np.abs(info["attack"]) <= TAU).all()


def test_a_learned_attacker_plays_its_own_threat_model_when_embedded_in_a_larger_one():
    class Always:  # stands in for an SB3 model: the full positive injection on every sensor
        observation_space = type("S", (), {"shape": (5,)})()
        action_space = None
        policy = type("P", (), {"set_training_mode": lambda self, mode: None})()

    player = ModelPlayer(Always(), "attacker", surface=list(game.SENSORS), max_attacked=1)
    env = FollowEnv(config={"duration": 1.0})
    env.reset(seed=0)
    move = player.game_move(env, np.array([0.2, 1.0, 0.9, 0.5]))
    np.testing.assert_allclose(move, [0.0, 1.0, 0.0, 0.0])


def test_scripted_attacks_outside_the_threat_model_are_config_errors():
    with pytest.raises(ConfigError, match="max_attacked"):
        resolve_train_config("switching", overrides=["evaluation.attacks=[constant]"])
    with pytest.raises(ConfigError, match="outside scenario.attack.surface"):
        resolve_train_config("beacon_only", overrides=["evaluation.attacks=[constant:camera]"])
    cfg = resolve_train_config("switching", overrides=["evaluation.attacks=[switching, constant:radar, piecewise, none]"])
    assert cfg.scenario.attack.max_attacked == 1


def test_piecewise_pieces_respect_the_threat_model_and_cover_its_sizes_signs_and_subsets():
    for max_attacked in (1, 2, 4):
        env = make_eval_env(ScenarioConfig.model_validate({"attack": {"max_attacked": max_attacked}}))
        pieces = set()
        for seed in range(30):
            env.reset(seed=seed)
            attacker = make_player("piecewise", "attacker")
            attacker.reset(env)
            for step in range(env.max_steps):  # the attack alone: it reads the step count and the env's generator
                env.step_count = step
                a = attacker.act(env)
                assert np.count_nonzero(a) <= max_attacked and (np.abs(a) <= TAU + 1e-12).all()
                pieces.add(tuple(np.round(a / TAU, 6)))
        relative = np.array(sorted(pieces))
        sizes = np.abs(relative[relative != 0])
        assert (relative == 0).all(axis=1).any()  # clean stretches
        assert (relative > 0).any() and (relative < 0).any()
        assert (sizes == 1.0).any() and (sizes < 0.2).any()
        assert max(np.count_nonzero(r) for r in relative) == max_attacked
        if max_attacked == 4:  # the all-sensor full bias, coordinated
            assert (np.abs(relative) == 1).all(axis=1).any() and any(len(set(np.sign(r))) == 1 and r[0] for r in relative)


def test_scenarios_extend_follow_and_share_its_defender():
    base = resolve_train_config("follow")
    for name in ("beacon_only", "all_sensors", "switching"):
        cfg = resolve_train_config(name)
        assert cfg.defender == base.defender
        same = {k: v for k, v in cfg.scenario.model_dump().items() if k != "attack"}
        assert same == {k: v for k, v in base.scenario.model_dump().items() if k != "attack"}
        assert cfg.scenario.follower.law == "gm_feedback"


def test_bias_deviation_with_feedback_is_the_env_path_and_tends_to_the_steady_state():
    kappa, b = 0.25, 0.4
    env = make_eval_env(ScenarioConfig.model_validate({**QUIET, "duration": 30.0}))
    env.set_opponents([lambda: FixedBiasAttack(0.4, ("beacon",))])
    env.reset(seed=0)
    defender = make_player("static:beacon", "defender")
    path = [env.step(defender.act(env))[4]["deviation"] for _ in range(200)]
    np.testing.assert_allclose(path, [theory.bias_deviation(b, n, 1.0, 0.1, kappa) for n in range(1, 201)], atol=1e-6)
    assert theory.bias_deviation(b, 2000, 1.0, 0.1, kappa) == pytest.approx(theory.feedback_steady_deviation(b, 1.0, kappa))
    assert theory.collision_time(b, 24.5, 1.0, 0.1, 10_000, kappa) is None  # settles at -1.6 m
    assert theory.collision_time(b, 24.5, 1.0, 0.1, 10_000) is not None  # the printed model drifts into the leader


def _alternation(spec: str, steps: int, seed: int = 0, sign: int = 1) -> np.ndarray:
    """The injections of ``spec`` over ``steps`` steps of one episode, one row per step."""
    env = make_eval_env(ScenarioConfig.model_validate({"attack": {"max_attacked": 1, "sign": sign}}))
    env.reset(seed=seed)
    attacker = make_player(spec, "attacker")
    attacker.reset(env)
    injected = []
    for step in range(steps):
        env.step_count = step
        injected.append(attacker.act(env))
    return np.array(injected)


def test_alternate_attacks_its_sensors_in_turn_with_the_full_signed_bias():
    for sign in (1, -1):
        injected = _alternation("alternate:camera+beacon", 6, sign=sign)
        camera, beacon = SENSORS.index("camera"), SENSORS.index("beacon")
        assert (np.count_nonzero(injected, axis=1) == 1).all()  # within a one-at-a-time threat model
        np.testing.assert_allclose(injected[0::2, camera], sign * TAU[camera])
        np.testing.assert_allclose(injected[1::2, beacon], sign * TAU[beacon])


def test_alternate_without_a_target_draws_a_pair_of_the_surface_per_episode():
    pairs = set()
    for seed in range(30):
        hit = [int(np.flatnonzero(row)[0]) for row in _alternation("alternate", 4, seed=seed)]
        assert hit[0] != hit[1] and hit[:2] == hit[2:]  # two sensors, in turn
        pairs.add(tuple(sorted(hit[:2])))
    assert len(pairs) == 6  # every pair of the four sensors comes up


def test_seesaw_attacks_its_sensors_in_turn_with_opposite_signs():
    camera, beacon = SENSORS.index("camera"), SENSORS.index("beacon")
    for sign in (1, -1):
        injected = _alternation("seesaw:camera+beacon", 6, sign=sign)
        assert (np.count_nonzero(injected, axis=1) == 1).all()  # within a one-at-a-time threat model
        np.testing.assert_allclose(injected[0::2, camera], sign * TAU[camera])
        np.testing.assert_allclose(injected[1::2, beacon], -sign * TAU[beacon])
    # round a cycle of three, each sensor keeps its sign: + - + on the first three, then again
    injected = _alternation("seesaw:camera+radar+beacon", 6)
    np.testing.assert_allclose(injected.sum(axis=1), np.tile([TAU[0], -TAU[1], TAU[2]], 2))
    pairs = set()
    for seed in range(30):  # without a target: a pair of the surface per episode, of opposite signs
        injected = _alternation("seesaw", 4, seed=seed)
        hit = [int(np.flatnonzero(row)[0]) for row in injected]
        assert hit[0] != hit[1] and hit[:2] == hit[2:]
        assert np.sign(injected[0, hit[0]]) == -np.sign(injected[1, hit[1]])
        pairs.add(tuple(sorted(hit[:2])))
    assert len(pairs) == 6


def test_multiplex_draws_its_sensor_as_generator_choice_does():
    """Its step draws what Generator.choice(subset, p=shares) would, from the same stream: the
    shortcut changes no seed's episode."""
    env = make_eval_env(ScenarioConfig.model_validate({"attack": {"max_attacked": 1}}))
    for seed in range(5):
        env.reset(seed=seed)
        attacker = make_player("multiplex", "attacker")
        attacker.reset(env)
        reference = np.random.default_rng(0)
        reference.bit_generator.state = env.np_random.bit_generator.state
        played = [int(np.flatnonzero(attacker.act(env))[0]) for _ in range(300)]
        assert played == [int(reference.choice(attacker.subset, p=attacker.shares)) for _ in range(300)]
        assert env.np_random.random() == reference.random()  # and leaves the stream where choice leaves it


def test_multiplex_attacks_one_sensor_per_step_and_averages_to_a_mixed_bias():
    env = make_eval_env(ScenarioConfig.model_validate({"attack": {"max_attacked": 1}}))
    subsets, signs = set(), set()
    for seed in range(20):
        env.reset(seed=seed)
        attacker = make_player("multiplex", "attacker")
        attacker.reset(env)
        injected = np.array([attacker.act(env) for _ in range(2000)])
        assert (np.count_nonzero(injected, axis=1) == 1).all()  # within a one-at-a-time threat model
        hit = np.sort(attacker.subset)
        assert len(hit) >= 2 and set(np.flatnonzero(np.abs(injected).sum(axis=0))) <= set(hit)
        # each sensor of the subset carries its held bias, on its share of the steps
        on = (injected[:, hit] != 0).sum(axis=0)
        np.testing.assert_allclose(injected[:, hit].sum(axis=0)[on > 0] / on[on > 0], attacker.bias[hit][on > 0])
        np.testing.assert_allclose((injected[:, hit] != 0).mean(axis=0), attacker.shares[np.argsort(attacker.subset)], atol=0.05)
        assert (np.abs(attacker.bias) <= TAU + 1e-12).all()
        subsets.add(len(hit))
        signs.update(np.sign(attacker.bias[hit]))
    assert subsets == {2, 3, 4} and signs == {-1.0, 1.0}
    with pytest.raises(ValueError, match="outside the attack surface"):
        beacon_only = make_eval_env(ScenarioConfig.model_validate({"attack": {"surface": ["beacon"], "max_attacked": 1}}))
        beacon_only.reset(seed=0)
        make_player("multiplex:camera+radar", "attacker").reset(beacon_only)
