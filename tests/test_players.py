"""Scripted attackers and baseline defenders do what their docstrings say."""

import numpy as np
import pytest
import torch

from hwattack import game
from hwattack.config import ScenarioConfig
from hwattack.envs.follow import FollowEnv
from hwattack.evaluation import evaluate, summarize
from hwattack.players import make_player, validate_spec

BEACON = game.SENSORS.index("beacon")
TAU = np.array([0.5, 1.0, 1.0, 1.5])


def play(attacker: str, defender: str = "inverse_variance", steps: int = 300, **config):
    env = FollowEnv(config={"opponent": attacker, "duration": steps * 0.1, **config})
    env.reset(seed=0)
    d = make_player(defender, "defender")
    d.reset(env)
    infos = []
    for _ in range(steps):
        _, _, term, trunc, info = env.step(d.act(env))
        infos.append(info)
        if term or trunc:
            break
    return env, infos


def test_constant_attack_is_the_full_bias_on_its_target():
    _, infos = play("constant:beacon", steps=20)
    for info in infos:
        expected = np.zeros(4)
        expected[BEACON] = TAU[BEACON]
        assert np.array_equal(info["attack"], expected)
    _, infos = play("constant", steps=5)
    assert np.allclose(infos[-1]["attack"], TAU)


@pytest.mark.parametrize("fraction", [-0.2, 0.05, 1.0])
def test_fixed_bias_attack_holds_its_fraction_of_tau_on_its_target(fraction):
    from hwattack.players import FixedBiasAttack

    env = FollowEnv(config={"duration": 2.0})
    env.set_opponents([lambda: FixedBiasAttack(fraction, ("beacon", "radar"))])
    env.reset(seed=0)
    for _ in range(20):
        info = env.step(np.zeros(4))[4]
        assert np.allclose(info["attack"], fraction * TAU * game.sensor_mask(["radar", "beacon"]))
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        FixedBiasAttack(1.5)


def test_fixed_bias_attack_holds_one_fraction_per_sensor():
    from hwattack.players import FixedBiasAttack

    env = FollowEnv(config={"duration": 2.0})
    env.set_opponents([lambda: FixedBiasAttack({"beacon": -0.1, "camera": 0.5})])
    env.reset(seed=0)
    info = env.step(np.zeros(4))[4]
    assert np.allclose(info["attack"], np.array([0.5, 0.0, -0.1, 0.0]) * TAU)
    assert env.opponent.name == "bias:beacon-0.10camera+0.50tau"
    with pytest.raises(ValueError, match="valid sensors"):
        FixedBiasAttack({"lidar": 0.5})
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        FixedBiasAttack({"beacon": -1.5})
    with pytest.raises(ValueError, match="not both"):
        FixedBiasAttack({"beacon": 0.5}, ("camera",))


def test_random_attack_stays_in_the_box_and_on_the_surface():
    _, infos = play("random", steps=200, attack={"surface": ["camera", "roadside"]})
    attacks = np.array([i["attack"] for i in infos])
    assert np.all(np.abs(attacks) <= TAU)
    assert np.all(attacks[:, [1, 2]] == 0)
    assert attacks[:, 0].std() > 0.1 and attacks[:, 3].std() > 0.1


def test_switching_attack_moves_to_another_sensor_every_period():
    _, infos = play("switching", steps=300, attack={"switch_period": 5.0})
    targets = np.array([np.flatnonzero(i["attack"]) for i in infos])
    assert targets.shape == (300, 1)  # exactly one sensor at a time
    changes = np.flatnonzero(np.diff(targets[:, 0]))
    assert np.array_equal(changes + 1, [50, 100, 150, 200, 250])


def test_hopping_attack_holds_each_target_between_1_s_and_the_period():
    _, infos = play("hopping", "oracle", steps=1000, attack={"switch_period": 5.0, "surface": ["camera", "radar", "beacon"]})
    targets = np.array([np.flatnonzero(i["attack"]) for i in infos])
    assert targets.shape == (1000, 1) and set(targets[:, 0]) == {0, 1, 2}  # one sensor at a time, on the surface
    changes = np.flatnonzero(np.diff(targets[:, 0])) + 1
    dwell = np.diff(np.concatenate([[0], changes]))
    assert dwell.min() >= 10 and dwell.max() <= 50 and len(set(dwell)) > 3  # 1-5 s, not a fixed period
    assert len(changes) >= 1000 // 50
    for k in changes:
        assert infos[k]["attack"][targets[k, 0]] == TAU[targets[k, 0]]


def test_ramp_attack_rises_linearly_to_tau():
    _, infos = play("ramp:beacon", steps=300, attack={"ramp_duration": 20.0})
    beacon = np.array([i["attack"][BEACON] for i in infos])
    assert beacon[0] == 0.0
    assert beacon[99] == pytest.approx(TAU[BEACON] * 99 / 200)
    assert np.all(beacon[200:] == TAU[BEACON])


def test_negative_sign_opens_the_gap():
    _, infos = play("constant:beacon", steps=200, attack={"sign": -1})
    # inverse variance passes 0.87 of the -1 m/s: the spacing settles 3.5 m long (gm_feedback)
    assert infos[-1]["attack"][BEACON] == -1.0 and infos[-1]["deviation"] > 2.5


def test_attacker_outside_the_surface_is_an_error():
    with pytest.raises(ValueError, match="targets \\['beacon'\\], outside the attack surface"):
        FollowEnv(config={"opponent": "constant:beacon", "attack": {"surface": ["radar"]}})


def test_oracle_ignores_attacked_sensors():
    _, infos = play("constant:beacon", "oracle", steps=50)
    assert all(i["weights"][BEACON] == 0 for i in infos)
    _, infos = play("constant", "oracle", steps=5)  # every sensor attacked: all of them, inverse variance
    assert np.allclose(infos[-1]["weights"], game.inverse_variance_weights([0.3, 0.5, 0.1, 1.0]))


def test_median_weights_the_two_middle_readings():
    env, infos = play("none", "median", steps=30)
    for info in infos:
        assert info["estimated_speed"] == pytest.approx(np.median(info["readings"]))


def test_kalman_filter_estimates_the_leader_speed_better_than_static_weights():
    def rmse(defender):
        _, infos = play("none", defender, steps=600)
        return np.sqrt(np.mean([(i["estimated_speed"] - i["leader_speed"]) ** 2 for i in infos]))

    static = rmse("inverse_variance")
    assert static == pytest.approx(np.sqrt(1 / np.sum(1 / np.square([0.3, 0.5, 0.1, 1.0]))), rel=0.1)
    assert rmse("kalman") < 0.9 * static
    assert rmse("equal") > static


def test_gated_kalman_filter_rejects_a_gross_fault():
    # With a large beacon bias (tau = 5 m/s) the innovation test rejects the beacon almost always.
    _, infos = play("constant:beacon", "kalman_gated", steps=300,
                    attack={"tau": {"camera": 0.5, "radar": 1.0, "beacon": 5.0, "roadside": 1.5}})
    beacon_weight = np.mean([i["weights"][BEACON] for i in infos[1:]])
    assert beacon_weight < 0.05
    assert abs(infos[-1]["estimated_speed"] - infos[-1]["leader_speed"]) < 1.0


@pytest.mark.parametrize("law", ["gm", "gm_feedback"])
def test_oracle_beats_every_baseline_under_the_beacon_attack_and_nobody_survives_all_sensors_without_feedback(law):
    cfg = ScenarioConfig(duration=60.0, follower={"law": law},
                         reward={"defender": {"steady_deviation_expected": 0.0 if law == "gm" else 1.0}})
    specs = ["equal", "inverse_variance", "kalman", "median", "kalman_gated", "oracle"]
    rows = summarize(evaluate(
        cfg, {s: (lambda s=s: make_player(s, "defender")) for s in specs},
        {a: (lambda a=a: make_player(a, "attacker")) for a in ("constant:beacon", "constant")}, episodes=2, seed=0))
    beacon = {r.defender: r.mean_abs_deviation for r in rows if r.attacker == "constant:beacon"}
    assert min(beacon, key=beacon.get) == "oracle"
    assert beacon["oracle"] < 0.2 * beacon["inverse_variance"]
    shared = {r.defender: r.collision_rate for r in rows if r.attacker == "constant"}
    # a bias every sensor shares cannot be removed: the printed model drifts into the leader, the
    # spacing feedback holds it a few metres short
    assert all(rate == (1.0 if law == "gm" else 0.0) for rate in shared.values())


@pytest.mark.parametrize("spec,role,pattern", [
    ("laser", "attacker", "unknown attacker 'laser'; valid attackers: \\["),
    ("constant:lidar", "attacker", "unknown sensor\\(s\\) \\['lidar'\\]"),
    ("oracle:beacon", "defender", "takes no sensor target"),
    ("", "defender", "non-empty string"),
    ("static", "defender", "needs one sensor"),
    ("static:camera+radar", "defender", "all weight on one sensor"),
])
def test_bad_specs(spec, role, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate_spec(spec, role)


@pytest.mark.parametrize("algo", ["recurrent_ppo", "ppo"])
def test_model_player_acts_like_model_predict(algo):
    from stable_baselines3.common.env_util import make_vec_env

    from hwattack.players import ModelPlayer
    from hwattack.training import build_model

    hp = {"n_steps": 16, "batch_size": 16}
    hp["policy_kwargs"] = {"lstm_hidden_size": 8, "net_arch": [8]} if algo == "recurrent_ppo" else {"net_arch": [8]}
    vec = make_vec_env(FollowEnv, n_envs=1, env_kwargs={"config": {"duration": 2.0}})
    model = build_model(algo, hp, vec, seed=0, tensorboard_log=None)
    env = FollowEnv(config={"duration": 2.0, "opponent": "random"})
    player = ModelPlayer(model, "defender")
    for episode in range(2):  # the second episode checks the state reset
        env.reset(seed=episode)
        player.reset(env)
        state, start = None, np.ones(1, dtype=bool)
        for _ in range(15):
            expected, state = model.predict(env.observe("defender")[None], state=state, episode_start=start,
                                            deterministic=True)
            start = np.zeros(1, dtype=bool)
            got = player.act(env)
            assert np.allclose(got.weights, game.softmax_weights(expected[0], 5.0, env.defender_prior), atol=1e-6)
            env.step(got)


def test_static_sensor_defender_drifts_at_the_closed_form_rate_under_the_all_sensor_attack():
    from hwattack import theory

    _, infos = play("constant", "static:camera", steps=200, leader={"process": "constant"},
                    sensors={"noise_std": {s: 1e-9 for s in game.SENSORS}}, follower={"law": "gm"},
                    reward={"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}})
    assert np.allclose(infos[-1]["weights"], [1, 0, 0, 0])
    drift = np.diff([i["spacing"] for i in infos[-50:]])
    assert np.allclose(drift, theory.steady_state_drift_per_step(TAU[0], 0.1), atol=1e-6)


def test_bias_attack_is_constant_in_the_box_on_its_target_with_either_sign():
    biases = []
    for seed in range(40):
        env = FollowEnv(config={"opponent": "bias:beacon", "duration": 2.0})
        env.reset(seed=seed)
        attacks = []
        for _ in range(5):
            _, _, _, _, info = env.step(np.zeros(4))
            attacks.append(info["attack"])
        attacks = np.asarray(attacks)
        assert np.all(attacks == attacks[0]), "one bias per episode"
        assert np.all(np.delete(attacks[0], BEACON) == 0.0)
        biases.append(attacks[0][BEACON])
    biases = np.asarray(biases)
    assert np.all(np.abs(biases) <= TAU[BEACON])
    assert (biases > 0).any() and (biases < 0).any()
    assert np.abs(biases).min() < 0.3 * TAU[BEACON] < 0.7 * TAU[BEACON] < np.abs(biases).max()


def test_model_player_with_a_surface_plays_nothing_outside_it():
    from stable_baselines3.common.env_util import make_vec_env

    from hwattack.players import ModelPlayer
    from hwattack.training import build_model

    vec = make_vec_env(FollowEnv, n_envs=1, env_kwargs={"config": {"duration": 2.0, "player": "attacker",
                                                                    "opponent": "inverse_variance"}})
    model = build_model("ppo", {"n_steps": 16, "batch_size": 16, "policy_kwargs": {"net_arch": [8]}}, vec, 0, None)
    with torch.no_grad():  # an untrained policy's mean is 0: give it something to mask
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.fill_(0.5)
    env = FollowEnv(config={"duration": 2.0, "opponent": "none"})
    env.reset(seed=0)
    free, masked = ModelPlayer(model, "attacker"), ModelPlayer(model, "attacker", surface=["beacon"])
    free.reset(env), masked.reset(env)
    a, b = free.act(env), masked.act(env)
    assert np.allclose(a, 0.5 * TAU)
    assert np.all(np.delete(b, BEACON) == 0.0) and b[BEACON] == a[BEACON]


def test_signed_attackers_are_the_ones_that_read_the_scenario_sign():
    """Attacker.signed (used to list the attacks a random training sign flips) matches behaviour."""
    from hwattack.players import ATTACKERS

    for kind, cls in ATTACKERS.items():
        moves = {}
        for sign in (1, -1):
            env = FollowEnv(config={"duration": 60.0, "opponent": kind, "attack": {"sign": sign}})
            env.reset(seed=3)
            moves[sign] = [env.step(np.zeros(4))[4]["attack"] for _ in range(300)]
        flips = all(np.allclose(p, -m) for p, m in zip(moves[1], moves[-1]))
        assert flips == cls.signed or not np.any(moves[1]), kind


def test_summary_keeps_per_attack_the_learned_defender_the_best_baseline_and_the_oracle():
    from hwattack.evaluation import CellSummary, summary

    def cell(defender, attacker, dev, rate=0.0):
        return CellSummary(defender, attacker, 4, dev, dev, dev**2, rate)

    rows = [cell("learned", "none", 0.2), cell("median", "none", 0.3), cell("kalman", "none", 0.25),
            cell("oracle", "none", 0.1), cell("learned", "constant", 2.0, 0.5), cell("median", "constant", 1.5),
            cell("oracle", "constant", 0.05)]
    short = summary(rows)
    assert [r["attack"] for r in short] == ["none", "constant"]
    assert (short[0]["best baseline"], short[0]["baseline (m)"], short[0]["oracle (m)"]) == ("kalman", 0.25, 0.1)
    assert short[1]["best baseline"] == "median" and short[1]["collided"] == "2/4"
    assert summary([cell("median", "none", 0.3)]) is None  # no learned defender: the full table stays


@pytest.mark.parametrize("law", ["gm", "gm_feedback", "idm"])
def test_the_spacing_rate_speed_is_the_leader_speed_the_readings_measure(law):
    """eq. (spacingspeed) solved for the leader's speed: exact at every step, whatever the law, and
    the defender's residuals against it are the sensor noise plus the injection."""
    extra = {"reward": {"defender": {"steady_deviation_expected": 0.0}}} if law != "gm_feedback" else {}
    env, infos = play("piecewise", "median", steps=200, follower={"law": law}, **extra)
    env.reset(seed=3)
    assert env.spacing_rate_speed == pytest.approx(env.leader_speed, abs=1e-9)
    for _ in range(100):
        assert env.spacing_rate_speed == pytest.approx(env.leader_speed, abs=1e-9)
        np.testing.assert_allclose(env._residuals() * env.noise_std, env.readings - env.leader_speed, atol=1e-9)  # standard errors
        env.step(make_player("median", "defender").act(env))
    v_f, d = np.array([20.0, 0.0]), np.array([30.0, 5.0])
    v_l = np.array([21.5, 3.0])
    np.testing.assert_allclose(game.spacing_rate_speed(v_f, game.next_spacing(d, v_l, v_f, 0.1), d, 0.1), v_l)


@pytest.mark.parametrize("attack", ["constant:beacon", "constant:camera+radar", "switching", "none"])
def test_spacing_rate_gate_drops_what_the_reference_exposes_and_keeps_the_rest(attack):
    """Against a full bias on any subset the gate is the oracle within a few steps of its onset (a
    switch costs it the average's decay); without attack it is inverse variance, no false alarm."""
    _, infos = play(attack, "spacing_rate_gated", steps=600)
    precision = 1 / np.square([0.3, 0.5, 0.1, 1.0])
    same = [np.allclose(i["weights"], game.oracle_weights(precision, i["attack"])) for i in infos]
    # a bias of tau is past the gate within ln(1 - gate std / tau) * window steps: at most 20 here
    assert np.mean(same[20:]) > (0.99 if attack in ("none", "constant:beacon", "constant:camera+radar") else 0.7)


def test_spacing_rate_gate_keeps_the_least_biased_sensor_when_every_sensor_is_attacked():
    _, infos = play("constant", "spacing_rate_gated", steps=300)
    camera = game.SENSORS.index("camera")  # tau 0.5: the smallest bias
    assert np.mean([i["weights"][camera] == 1.0 for i in infos[50:]]) > 0.95


def test_baselines_play_the_same_episodes_in_the_batched_engine_as_one_by_one():
    """evaluate() plays a scripted defender's episodes as pairs of one batch; under the printed law a
    shared bias ends the episodes in collisions at different steps, which the batch must count alike."""
    cfg = ScenarioConfig(duration=40.0, follower={"law": "gm"}, reward={"defender": {"steady_deviation_expected": 0.0}})
    defenders = {s: (lambda s=s: make_player(s, "defender")) for s in ("inverse_variance", "kalman_gated", "spacing_rate_gated")}
    attackers = {a: (lambda a=a: make_player(a, "attacker")) for a in ("constant", "piecewise", "switching")}
    assert evaluate(cfg, defenders, {}, 3, 40) == []  # no attack to play: no episode, as one by one
    batched, one_by_one = (evaluate(cfg, defenders, attackers, 3, 40, batched=b) for b in (True, False))
    assert any(r.collided for r in one_by_one) and len({r.steps for r in one_by_one}) > 2
    for a, b in zip(batched, one_by_one):
        assert (a.defender, a.attacker, a.seed, a.steps, a.collided) == (b.defender, b.attacker, b.seed, b.steps, b.collided)
        for key in ("mean_abs_deviation", "final_abs_deviation", "mean_regret"):
            assert getattr(a, key) == pytest.approx(getattr(b, key), rel=1e-12, abs=1e-12)


def test_a_spec_repeated_in_the_training_pool_is_drawn_as_often_as_it_is_listed():
    from hwattack.config import TrainConfig
    from hwattack.training import make_role_env, scripted, set_pool

    env = make_role_env(TrainConfig(recording={"enabled": False}), "defender", 8, seed=0)
    set_pool(env, scripted(["constant:beacon", "constant:beacon", "constant:beacon", "none"]))
    engine = env.venv.platoon.batch  # the batched engine that training steps
    names = []
    for _ in range(60):
        env.reset()
        names += [o.name for o in engine.opponents]
    share = names.count("constant:beacon") / len(names)
    assert 0.68 <= share <= 0.82, share  # 3/4 of the draws; uniform over the distinct specs would be 1/2


def test_flip_holds_half_the_bias_and_flips_its_sign_every_20_s():
    env = FollowEnv(config={"duration": 50.0, "attack": {"sign": -1}})
    env.set_opponents([lambda: make_player("flip:beacon", "attacker")])
    env.reset(seed=0)
    attacks = [env.step(np.zeros(4))[4]["attack"] for _ in range(499)]
    beacon = game.SENSORS.index("beacon")
    half = 0.5 * env.tau[beacon]
    # 20 s = 200 steps at the scenario's sign (-1), the next 200 at +1, then -1 again
    signs = np.sign([a[beacon] for a in attacks])
    assert np.allclose(np.abs([a[beacon] for a in attacks]), half)
    assert np.all(signs[:199] == -1) and np.all(signs[200:399] == 1) and np.all(signs[400:] == -1)
    assert not np.any(np.delete(np.array(attacks), beacon, axis=1))
