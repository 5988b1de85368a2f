"""Closed-form results of the paper against the implementation."""

import math

import numpy as np
import pytest

from hwattack import game, theory
from hwattack.envs.follow import FollowEnv


def test_history_length_is_66_for_the_papers_parameters():
    assert theory.history_length(1.0, 0.1, 1e-3) == 66
    # log(eps)/log|1 - lambda T| exactly at an integer: 0.5^10 = 1/1024
    assert theory.history_length(1.0, 0.5, 0.5**10) == 10
    assert theory.history_length(1.0, 1.0, 1e-3) == 1  # lambda T = 1: one step suffices
    # |1 - lambda T| is symmetric around lambda T = 1
    assert theory.history_length(1.0, 1.9, 1e-3) == theory.history_length(1.0, 0.1, 1e-3)


@pytest.mark.parametrize("lam,dt", [(1.0, 2.0), (1.0, 0.0), (-1.0, 0.1), (3.0, 1.0)])
def test_history_length_rejects_unstable_steps(lam, dt):
    with pytest.raises(ValueError, match="0 < lambda\\*T < 2"):
        theory.history_length(lam, dt)


def test_initial_spacing_matches_the_printed_sum():
    lam, dt, nu, o = 1.0, 0.1, 25.0, 24.5
    n_hat = 66
    # The printed sum in closed form: sum_{p<n} (1 - q^p) = n - (1 - q^n) / (1 - q), q = 1 - lambda T
    q = 1 - lam * dt
    closed = o - (n_hat + 2) * dt * nu + dt * nu * (n_hat - (1 - q**n_hat) / (1 - q))
    assert theory.initial_spacing(o, nu, lam, dt) == pytest.approx(closed, rel=1e-12)
    assert closed == pytest.approx(o - 1.1990 * nu, abs=0.01)


def _simulate_gm(d0, v_follower0, leader_speed, estimate_bias, steps, lam=1.0, dt=0.1):
    d, v = d0, v_follower0
    spacings = []
    for _ in range(steps):
        v = float(game.gm_follower_speed(v, leader_speed + estimate_bias, lam, dt))
        d = float(game.next_spacing(d, leader_speed, v, dt))
        spacings.append(d)
    return np.array(spacings)


def test_spacing_gain_from_rest_matches_the_discrete_gm_model():
    nu = 25.0
    d = _simulate_gm(10.0, 0.0, nu, 0.0, 400)
    assert d[-1] - 10.0 == pytest.approx(theory.spacing_gain_from_rest(nu), rel=1e-9)
    assert theory.spacing_gain_from_rest(nu) == pytest.approx(0.9 * nu)


def test_constant_bias_drifts_the_spacing_by_minus_T_b_per_step():
    b, dt = 0.7, 0.1
    d = _simulate_gm(30.0, 25.0, 25.0, b, 300, dt=dt)
    drift = np.diff(d[-50:])  # speeds have settled after 250 steps (0.9^250 ~ 4e-12)
    assert np.allclose(drift, theory.steady_state_drift_per_step(b, dt), atol=1e-9)
    assert theory.steady_state_drift_per_step(b, dt) == pytest.approx(-0.07)


def test_env_with_constant_bias_and_no_noise_drifts_at_minus_T_b():
    """The same closed form, through the highway-env scenario: a constant beacon attack of tau_3 = 1
    with all weight on the beacon and no noise."""
    env = FollowEnv(
        config={
            "leader": {"process": "constant"},
            "sensors": {"noise_std": {"camera": 1e-12, "radar": 1e-12, "beacon": 1e-12, "roadside": 1e-12}},
            "opponent": "constant:beacon",
            "duration": 20.0,
            "follower": {"law": "gm"},  # the printed model: no spacing term
            "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}},
            "defender_temperature": 3.0,
        }
    )
    env.reset(seed=0)
    beacon = np.zeros(4)
    beacon[game.SENSORS.index("beacon")] = 1.0
    spacings = []
    for _ in range(150):
        _, _, terminated, _, info = env.step(beacon * 1.0)  # softmax(3 * a): 95% on the beacon
        spacings.append(info["spacing"])
        assert not terminated
    w = game.softmax_weights(beacon, 3.0)
    bias = w[game.SENSORS.index("beacon")] * 1.0
    assert np.allclose(np.diff(spacings[-30:]), -0.1 * bias, atol=1e-9)


def test_inverse_variance_fusion_is_unbiased_without_attack():
    rng = np.random.default_rng(0)
    std = np.array([0.3, 0.5, 0.1, 1.0])
    w = game.inverse_variance_weights(std)
    assert w.sum() == pytest.approx(1.0)
    assert np.all(np.diff(w[[3, 1, 0, 2]]) > 0)  # weights rise as noise falls
    v = 25.0
    readings = game.sensor_readings(np.full(200_000, v), rng.standard_normal((200_000, 4)) * std)
    est = game.fuse(w, readings)
    # mean within 5 standard errors of the truth, variance equal to 1 / sum(1/sigma^2)
    var = 1.0 / np.sum(1.0 / std**2)
    assert abs(est.mean() - v) < 5 * math.sqrt(var / len(est))
    assert est.var() == pytest.approx(var, rel=0.02)


def test_paper_regret_equals_spacing_regret_with_a_constant_leader():
    """eq. (regret): lambda^2 T^4 delta_paper^2 = (d - o)^2 when the leader's speed is constant, in the
    paper's own model (the spacing term of gm_feedback is not in eq. (deviationprocess))."""
    env = FollowEnv(config={"leader": {"process": "constant"}, "opponent": "random", "duration": 30.0,
                            "follower": {"law": "gm"}, "reward": {"defender": {"steady_deviation_expected": 0.0, "oracle_gap_expected": 1.0}}})
    env.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4))
        assert info["regret_paper"] == pytest.approx(info["regret"], rel=1e-9, abs=1e-12)
        if terminated or truncated:
            break
    assert info["regret"] > 0


def test_softmax_weights_are_on_the_simplex():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (1000, 4))
    w = game.softmax_weights(a, 3.0)
    assert np.all(w > 0) and np.allclose(w.sum(axis=1), 1.0)
    assert np.allclose(game.softmax_weights(np.zeros(4), 3.0), 0.25)


def test_bound_injection_never_exceeds_tau_or_leaves_the_surface():
    rng = np.random.default_rng(0)
    tau = np.array([0.5, 1.0, 1.0, 1.5])
    surface = np.array([False, True, True, False])
    a = rng.normal(0, 10, (10_000, 4))
    bounded = game.bound_injection(a, tau, surface)
    assert np.all(np.abs(bounded) <= tau)
    assert np.all(bounded[:, ~surface] == 0)
    inside = np.abs(a) <= tau
    assert np.all(bounded[:, surface][inside[:, surface]] == a[:, surface][inside[:, surface]])


def test_median_reading_matches_numpy():
    rng = np.random.default_rng(0)
    for n in (3, 4, 5):
        x = rng.normal(size=(100, n))
        assert np.allclose(game.median_reading(x), np.median(x, axis=-1))


def test_softmax_with_the_inverse_variance_prior_plays_inverse_variance_at_zero():
    sigma = np.array([0.3, 0.5, 0.1, 1.0])
    w = game.softmax_weights(np.zeros(4), 5.0, -2.0 * np.log(sigma))
    assert np.allclose(w, game.inverse_variance_weights(sigma))


def test_exponential_average_keeps_a_bias_and_shrinks_the_noise_variance_to_1_over_2n_minus_1():
    rng = np.random.default_rng(0)
    steps, bias, sigma = 20.0, 0.3, 1.0
    m, values = 0.0, []
    for x in bias + sigma * rng.standard_normal(200_000):
        m = game.exponential_average(m, x, steps)
        values.append(m)
    values = np.asarray(values[1000:])
    assert values.mean() == pytest.approx(bias, abs=0.01)
    # stationary variance of m <- m + (x - m)/n: sigma^2 / (2n - 1)
    assert values.var() == pytest.approx(sigma**2 / (2 * steps - 1), rel=0.05)
    assert game.exponential_average(5.0, 2.0, 1.0) == 2.0
