"""The opt-in spacing feedback through the weights (game.spacing_feedback_weights, scenario.spacing_feedback).
Where a test needs the pure GM model's closed forms it sets follower.law: gm."""

import numpy as np
import pytest

from hwattack import game
from hwattack.config import ConfigError
from hwattack.envs.follow import FollowEnv
from hwattack.evaluation import make_eval_env, run_episode
from hwattack.players import FixedBiasAttack, make_player

NOISE = np.array([0.3, 0.5, 0.1, 1.0])  # camera, radar, beacon, roadside (the follow scenario's)
INVERSE_VARIANCE = game.inverse_variance_weights(NOISE)  # beacon 0.86, camera 0.10, radar 0.03, roadside 0.01


def test_share_is_gain_times_deviation_capped_and_the_pick_is_among_the_trusted_sensors():
    readings = np.array([25.2, 24.5, 25.1, 26.9])  # the roadside reads highest, camera and beacon are trusted
    for deviation, pick in ((0.1, 0), (-0.1, 2)):  # fallen back: the higher of camera/beacon; too close: the lower
        w = game.spacing_feedback_weights(INVERSE_VARIANCE, readings, deviation, gain=3.0, candidates=2)
        share = 0.3
        expected = (1 - share) * INVERSE_VARIANCE
        expected[pick] += share
        np.testing.assert_allclose(w, expected)
        assert w.sum() == pytest.approx(1.0) and (w >= 0).all()
    capped = game.spacing_feedback_weights(INVERSE_VARIANCE, readings, 5.0, gain=3.0, max_share=0.4, candidates=4)
    assert capped[3] == pytest.approx(0.4 + 0.6 * INVERSE_VARIANCE[3])  # four candidates: the roadside's high reading
    assert game.spacing_feedback_weights(INVERSE_VARIANCE, readings, 0.0, gain=3.0) is INVERSE_VARIANCE
    dropped = np.array([0.7, 0.3, 0.0, 0.0])  # a defender that dropped the beacon: it is never picked
    for deviation in (2.0, -2.0):
        w = game.spacing_feedback_weights(dropped, np.array([25.0, 25.1, 40.0, 10.0]), deviation, gain=1.0)
        assert w[2] == 0.0 and w[3] == 0.0


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_pick_moves_the_estimate_by_the_expected_maximum_of_two_readings(sign):
    """With the whole weight on the higher of the beacon and the camera, E[w^T z] - v is
    E[max(e_b, e_c)] = sqrt(sigma_b^2 + sigma_c^2) / sqrt(2 pi) = 0.126 m/s; the lower, minus that."""
    rng = np.random.default_rng(0)
    speed, n = 25.0, 20_000
    readings = speed + rng.standard_normal((n, 4)) * NOISE
    shift = np.array([game.fuse(game.spacing_feedback_weights(INVERSE_VARIANCE, z, sign * 10.0, gain=1.0), z)
                      for z in readings]) - speed
    closed_form = np.hypot(NOISE[0], NOISE[2]) / np.sqrt(2 * np.pi)
    assert shift.mean() == pytest.approx(sign * closed_form, abs=4 * shift.std() / np.sqrt(n))


def test_the_learned_defender_plays_the_feedback_and_the_rewards_score_its_own_weights():
    config = {"duration": 30.0, "opponent": "switching", "attack": {"switch_period": 5.0},
              "spacing_feedback": {"gain": 2.0},
              "reward": {"defender": {"oracle_gap_expected": 1.0, "steady_deviation_expected": 0.0}}}
    env = FollowEnv(config=config)
    env.reset(seed=3)
    fed_back = 0
    for _ in range(300):
        readings, injection, deviation = env.readings.copy(), env.injection.copy(), env.deviation
        _, reward, terminated, _, info = env.step(np.zeros(4))
        own = INVERSE_VARIANCE  # the zero action under the inverse-variance prior
        np.testing.assert_allclose(info["weights"], game.spacing_feedback_weights(own, readings, deviation, 2.0, candidates=3))
        oracle = game.oracle_weights(1.0 / NOISE**2, injection)
        gap = game.expected_oracle_gap(own, oracle, injection, NOISE**2)
        assert info["rewards"]["oracle_gap_expected"] == pytest.approx(gap, abs=1e-12)
        assert reward == pytest.approx(-gap - 10.0 * info["crashed"])  # the policy's own weights, not the fed-back ones
        assert info["estimated_speed"] == pytest.approx(game.fuse(info["weights"], readings))
        fed_back += not np.allclose(info["weights"], own)
        if terminated:
            break
    assert fed_back > 100  # the feedback acted on most steps


def test_feedback_baselines_need_a_gain():
    env = make_eval_env(FollowEnv(config={}).params)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="spacing_feedback.gain"):
        make_player("oracle_feedback", "defender").reset(env)
    with pytest.raises(ConfigError, match="candidates"):
        FollowEnv(config={"spacing_feedback": {"candidates": 0}})
    with pytest.raises(ConfigError, match="spacing_feedback"):
        FollowEnv(config={"spacing_feedback": {"gainn": 1.0}})


def test_feedback_holds_the_spacing_under_a_bias_below_the_noise():
    """A -0.1 m/s beacon bias (one beacon std): static inverse-variance weights pass 0.86 of it,
    a drift of 0.086 m/s that the GM model never corrects (2.6 m on average over 60 s in closed
    form); the same weights with the feedback hold the spacing to a fraction of a metre."""
    env = make_eval_env(FollowEnv(config={"duration": 60.0, "spacing_feedback": {"gain": 3.0},
                                          "follower": {"law": "gm"}, "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}}}).params)
    attack = lambda: FixedBiasAttack(-0.1, ("beacon",))  # noqa: E731
    plain = run_episode(env, make_player("inverse_variance", "defender"), attack, seed=5)
    fed_back = run_episode(env, make_player("inverse_variance_feedback", "defender"), attack, seed=5)
    drift = 0.1 * INVERSE_VARIANCE[2]
    assert plain.mean_abs_deviation == pytest.approx(drift * 60.0 / 2, rel=0.3)
    assert fed_back.mean_abs_deviation < 0.15 * plain.mean_abs_deviation


def test_the_discrete_defender_plays_the_feedback_too():
    from hwattack.paper_dqn import DiscreteGameActions

    env = DiscreteGameActions(FollowEnv(config={"duration": 5.0, "opponent": "constant:beacon",
                                                "spacing_feedback": {"gain": 5.0}}), "defender")
    env.reset(seed=1)
    for index in range(20):
        point = env.table[index]
        readings, deviation = env.unwrapped.readings.copy(), env.unwrapped.deviation
        info = env.step(index)[4]
        np.testing.assert_allclose(info["weights"], game.spacing_feedback_weights(point, readings, deviation, 5.0, candidates=3))
    assert abs(deviation) > 0.0  # the feedback had a deviation to act on


def test_the_spacing_settles_where_the_pick_cancels_the_bias_it_lets_through():
    """Static inverse-variance weights under a beacon bias b pass beta = w_b b; with the feedback's
    share s = gain * d on the higher of the beacon and the camera, the estimate's bias is
    (1 - s) beta + s E[max(b + e_b, e_c)], zero at d = s / gain (E of the max of two Gaussians
    in closed form: mu_1 Phi(a) + mu_2 Phi(-a) + theta phi(a), theta^2 = sigma_1^2 + sigma_2^2,
    a = (mu_1 - mu_2) / theta). The GM loop holds the spacing there on average."""
    from math import erf, exp, pi, sqrt

    bias, gain = -0.1, 3.0
    beta = INVERSE_VARIANCE[2] * bias
    theta = float(np.hypot(NOISE[2], NOISE[0]))
    a = bias / theta
    expected_max = bias * 0.5 * (1 + erf(a / sqrt(2))) + theta * exp(-a * a / 2) / sqrt(2 * pi)
    settled = -beta / (expected_max - beta) / gain  # 0.17 m behind o(v)
    env = make_eval_env(FollowEnv(config={"spacing_feedback": {"gain": gain, "candidates": 2},
                                          "follower": {"law": "gm"}, "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}}}).params)
    defender, deviations = make_player("inverse_variance_feedback", "defender"), []
    for seed in range(4):
        env.set_opponents([lambda: FixedBiasAttack(bias, ("beacon",))])
        env.reset(seed=seed)
        defender.reset(env)
        for step in range(env.max_steps):
            deviation = env.step(defender.act(env))[4]["deviation"]
            if step >= 300:  # after the first 30 s: the loop has settled (time constant ~ 2 s)
                deviations.append(deviation)
    assert settled == pytest.approx(0.17, abs=0.01)
    assert np.mean(deviations) == pytest.approx(settled, abs=0.05)
