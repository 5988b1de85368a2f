"""The attack game's math, written once.

Every function here is plain numpy and broadcasts over leading batch dimensions, so the
highway-env scenario, the baselines, the evaluation and any batched simulator call the same
code. Equation labels refer to Ferdowsi et al., "Robust Deep Reinforcement Learning for
Security and Safety in Autonomous Vehicle Systems" (2018).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

#: Sensor order of the measurement vector z = [c, r, u, s] (paper, Section II-A).
SENSORS: tuple[str, ...] = ("camera", "radar", "beacon", "roadside")
N_SENSORS = len(SENSORS)

#: Measurement Jacobian: every sensor measures the leader's speed directly (H = [1, 1, 1, 1]^T).
H = np.ones(N_SENSORS)


class Defence(NamedTuple):
    """The defender's move: weights on the simplex, or an estimate of its own (a filter's)."""

    weights: np.ndarray  # on the simplex
    estimate: float | None = None  # None: the env fuses w^T z (eq. (estimation2))
    # The weights the privileged rewards score, when they are not the fused ones: a policy's own
    # weights before the opt-in spacing feedback (FollowEnv.spacing_feedback). None: ``weights``.
    scored: np.ndarray | None = None


def clip(x, low, high):
    """np.clip for the hot path: two ufuncs are several times faster than np.clip on small arrays."""
    return np.minimum(np.maximum(x, low), high)


def sensor_mask(sensors: list[str] | tuple[str, ...]) -> np.ndarray:
    """Boolean mask over :data:`SENSORS` for a list of sensor names."""
    unknown = [s for s in sensors if s not in SENSORS]
    if unknown:
        raise ValueError(f"unknown sensor(s) {unknown}; valid sensors: {list(SENSORS)}")
    return np.array([s in sensors for s in SENSORS])


def sensor_readings(leader_speed: np.ndarray | float, noise: np.ndarray) -> np.ndarray:
    """Clean readings z = H v_{i-1} + e (paper, generic linear model before eq. (cost))."""
    return np.asarray(leader_speed, dtype=float)[..., None] * H + noise


def attacked_readings(readings: np.ndarray, injection: np.ndarray) -> np.ndarray:
    """Readings under attack z~ = z + a (paper, Section II-B)."""
    return readings + injection


def bound_injection(injection: np.ndarray, tau: np.ndarray, surface: np.ndarray, max_attacked: int = N_SENSORS) -> np.ndarray:
    """Project an injection onto the threat model: |a_k| <= tau_k (eq. (att)) on the attack surface,
    and at most ``max_attacked`` sensors non-zero.

    Out-of-bound values are clipped to the bound; sensors outside the surface get no injection. Over
    the cardinality limit the ``max_attacked`` largest injections relative to their bounds, |a_k| / tau_k,
    are kept (the nearest point of the set in that scale; ties go to the earlier sensor), the others
    zeroed. The paper writes a strict inequality; the closed box is used so that the supremum is playable.
    """
    out = clip(injection, -tau, tau) * surface
    if max_attacked < out.shape[-1] and np.count_nonzero(out) > max_attacked:
        drop = np.argsort(-np.abs(out) / tau, axis=-1, kind="stable")[..., max_attacked:]
        np.put_along_axis(out, drop, 0.0, axis=-1)  # out is a fresh array
    return out


def fuse(weights: np.ndarray, readings: np.ndarray) -> np.ndarray:
    """Weighted least-squares estimate of the leader's speed, v_bar = w^T z (eq. (estimation2)).

    With H = 1 and w on the simplex, [H^T W H]^{-1} H^T W z (eq. (estimation)) reduces to w^T z.
    """
    return np.sum(weights * readings, axis=-1)


def median_reading(readings: np.ndarray) -> np.ndarray:
    """Median of the readings along the last axis (np.median is ~30x slower on four values)."""
    s = np.sort(readings, axis=-1)
    n = s.shape[-1]
    return 0.5 * (s[..., (n - 1) // 2] + s[..., n // 2])


def exponential_average(previous, value, steps: float):
    """Exponential moving average with time constant ``steps``: m <- m + (value - m) / steps.

    Averages sensor noise out (variance / (2 steps - 1)) and keeps a persistent bias, which is what
    the GM model integrates into spacing drift; ``steps = 1`` returns ``value``.
    """
    return previous + (value - previous) / steps  # floats stay Python floats: this runs every step


def gated_exponential_average(previous, value, steps: float, gate: float):
    """exponential_average of the steps where |value| <= ``gate`` (value in noise stds), held on the
    others: an innovation gate, as a gated Kalman filter drops an outlying measurement. A bias
    hidden in the noise still moves it; a reading far off (a full bias on a precise sensor, or
    the attacked steps of an alternation) does not, so between two attacked steps a sensor's gated
    average reads what its clean steps say. ``gate = 0``: no gate."""
    if gate <= 0:
        return exponential_average(previous, value, steps)
    return np.where(np.abs(value) <= gate, previous + (value - previous) / steps, previous)


def exponential_average_std(steps: float) -> float:
    """The stationary std of exponential_average over unit white noise: 1 / sqrt(2 steps - 1)
    (the average's variance a^2 / (1 - (1 - a)^2) with a = 1 / steps)."""
    return 1.0 / np.sqrt(2.0 * steps - 1.0)


def softmax_weights(action: np.ndarray, temperature: float, prior_logits: np.ndarray | float = 0.0) -> np.ndarray:
    """Map an unconstrained action in [-1, 1]^4 onto the simplex: w = softmax(prior + temperature * a).

    With ``prior_logits = log(1 / sigma^2)`` the action a = 0 plays the inverse-variance weights and
    a learner only has to learn departures from them.
    """
    logits = prior_logits + temperature * np.asarray(action, dtype=float)
    logits = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(logits)
    return e / e.sum(axis=-1, keepdims=True)


def spacing_feedback_weights(weights: np.ndarray, readings: np.ndarray, deviation: float, gain: float,
                             max_share: float = 1.0, candidates: int = 2) -> np.ndarray:
    """Move a share min(max_share, gain |d|) of the weight onto one reading: the highest of the
    ``candidates`` most-weighted sensors when the follower has fallen back (d = spacing - o > 0),
    the lowest when it is too close. The result stays on the simplex.

    A spacing controller inside the fusion (``scenario.spacing_feedback``, off by default: the
    spacing feedback belongs in the car-following law, ``follower.law: gm_feedback``). Weights that
    depend on the readings are not an unbiased fusion: the larger of two readings with noise
    sigma_1, sigma_2 exceeds the speed by sqrt(sigma_1^2 + sigma_2^2) / sqrt(2 pi) on average
    (0.13 m/s for the beacon and the camera), so the pick pushes the follower's speed against the
    deviation: a proportional spacing controller acting through w alone. Candidates are the
    defender's most trusted sensors, so that an attacked one it has dropped is never picked.
    """
    share = min(max_share, gain * abs(deviation))
    if share <= 0.0:
        return weights
    trusted = np.argsort(-weights, kind="stable")[:candidates]
    pick = trusted[np.argmax(readings[trusted])] if deviation > 0 else trusted[np.argmin(readings[trusted])]
    out = (1.0 - share) * weights
    out[pick] += share
    return out


def simplex_grid(resolution: int, n: int = N_SENSORS) -> np.ndarray:
    """Every weight vector on the simplex whose entries are multiples of 1/resolution, shape
    (C(resolution + n - 1, n - 1), n): the defender's discretised action set for Q-learning.

    The paper's w lies on the continuous simplex; Q-learning (eq. (Qfunction)) needs a finite set.
    """
    if resolution < 1:
        raise ValueError(f"simplex resolution must be >= 1, got {resolution}")
    points = [c for c in itertools.product(range(resolution + 1), repeat=n) if sum(c) == resolution]
    return np.asarray(points, dtype=float) / resolution


def box_grid(levels: int, n: int = N_SENSORS) -> np.ndarray:
    """The grid of ``levels`` evenly spaced values in [-1, 1] per sensor, shape (levels^n, n): the
    attacker's discretised action set (multiplied by tau_k, it spans the attack box |a_k| <= tau_k)."""
    if levels < 2:
        raise ValueError(f"attack grid levels must be >= 2, got {levels}")
    values = np.linspace(-1.0, 1.0, levels)
    return np.asarray(list(itertools.product(values, repeat=n)), dtype=float)


def inverse_variance_weights(noise_std: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Minimum-variance unbiased weights w_k proportional to 1/sigma_k^2 over the sensors in ``mask``.

    This is the static "Kalman" weighting of the paper's baseline (Section V, Fig. "comp").
    An empty mask falls back to all sensors.
    """
    precision = 1.0 / np.square(np.asarray(noise_std, dtype=float))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            mask = np.ones_like(mask)
        precision = precision * mask
    return precision / precision.sum(axis=-1, keepdims=True)


def oracle_weights(precision: np.ndarray, injection: np.ndarray) -> np.ndarray:
    """Inverse-variance weights over the sensors that carry no injection at this step (over all of
    them when every sensor is attacked): the oracle defender, which knows where the attack is.

    ``precision`` is 1 / sigma_k^2 (computed once per episode: this runs at every env step).
    """
    clean = injection == 0.0
    w = np.where(clean.any(axis=-1, keepdims=True), precision * clean, precision)
    return w / w.sum(axis=-1, keepdims=True)


def expected_oracle_gap(weights: np.ndarray, oracle: np.ndarray, injection: np.ndarray, variance: np.ndarray):
    """E[(w^T (z + a) - w_o^T (z + a))^2 | w, a] over the sensor noise, z = v 1 + e, e ~ N(0, diag(sigma^2)):
    ((w - w_o)^T a)^2 + sum_k (w_k - w_o,k)^2 sigma_k^2.

    The leader's speed cancels (both weight vectors sum to 1): the first term is the bias the
    attack passes through w that the oracle's w_o would not pass, the second the variance w adds
    over w_o's. The mean of the sampled oracle gap, without its sampling noise: a noise-free
    training signal in which a small bias is not drowned by the noise of each step's readings.
    """
    gap = weights - oracle
    return np.sum(gap * injection, axis=-1) ** 2 + np.sum(np.square(gap) * variance, axis=-1)


def expected_steady_regret(weights: np.ndarray, injection: np.ndarray, variance: np.ndarray,
                           bias_gain: float, noise_gain: float):
    """E[delta^2] once the spacing has settled under a fusion w and an attack a held still, with white
    sensor noise, under gm_feedback: (bias_gain w^T a)^2 + noise_gain sum_k w_k^2 sigma_k^2.

    The fused estimate's error is w^T a + w^T e (eq. (estimationUattack)); the loop turns its mean into
    a steady deviation -lambda/kappa times it (bias_gain = lambda / kappa) and its variance into
    noise_gain times it (theory.feedback_noise_gain). So this is the regret (eq. (att)) the step's
    choice would cost if it were held: it weighs a small bias against noise as the spacing does, and
    ranks the weights when every sensor is attacked, with no reference estimator.
    """
    weights = np.asarray(weights, dtype=float)
    return (bias_gain * np.sum(weights * injection, axis=-1)) ** 2 + noise_gain * np.sum(np.square(weights) * variance, axis=-1)


def gm_follower_speed(
    follower_speed: np.ndarray | float,
    estimated_leader_speed: np.ndarray | float,
    lam: float,
    dt: float,
    accel_min: float = -np.inf,
    accel_max: float = np.inf,
    spacing_gain: float = 0.0,
    deviation: np.ndarray | float = 0.0,
) -> np.ndarray:
    """One step of the discretised GM car-following model, with the paper's spacing feedback.

    v_i(n+1) = v_i(n) + T [lambda (v~_{i-1}(n) - v_i(n)) + kappa delta(n)], the acceleration clipped
    to [accel_min, accel_max] and the speed kept >= 0. With kappa = ``spacing_gain`` = 0 this is
    eq. (GMdisc), v_i(n+1) = lambda T v~_{i-1}(n) + (1 - lambda T) v_i(n), the printed model, which
    has no spacing term. kappa > 0 is the fix the paper suggests after Fig. "att2all" ("the AV can
    feedback the spacing deviation delta to its car following model"): a held estimation bias b
    then settles at delta = -lambda b / kappa instead of drifting (theory.feedback_steady_deviation).
    """
    accel = lam * (np.asarray(estimated_leader_speed) - np.asarray(follower_speed))
    if spacing_gain:
        accel = accel + spacing_gain * np.asarray(deviation)
    accel = clip(accel, accel_min, accel_max)
    return np.maximum(follower_speed + dt * accel, 0.0)


def next_spacing(spacing, leader_speed_next, follower_speed_next, dt: float):
    """Spacing update d(n+1) = d(n) + T (v_{i-1}(n+1) - v_i(n+1)) (eq. (spacingspeed), discretised
    as in the proof of Proposition 1)."""
    return spacing + dt * (leader_speed_next - follower_speed_next)


def spacing_rate_speed(follower_speed, spacing, previous_spacing, dt: float):
    """The leader's speed that the spacing's rate implies, eq. (spacingspeed) solved for v_{i-1}:
    v_{i-1}(n) = v_i(n) + (d(n) - d(n-1)) / T.

    The follower knows its own speed and the spacing (it feeds delta back, Section V), and the
    attacker reaches only the four speed readings; so this is a reference no injection moves, the
    one against which a bias on any subset of the sensors shows.
    """
    return follower_speed + (spacing - previous_spacing) / dt


def time_headway_spacing(speed, standstill: float, headway: float):
    """Optimal safe spacing o(v) = s0 + h v: a constant time-headway rule.

    The paper leaves o(v) undefined; this is the usual choice in the car-following literature.
    """
    return standstill + headway * np.asarray(speed)


def ou_leader_speed(speed, mean_speed: float, theta: float, sigma: float, dt: float, xi):
    """Euler-Maruyama step of an Ornstein-Uhlenbeck leader speed with mean nu (E{v_{i-1}} = nu,
    Proposition 1): v(n+1) = v + theta (nu - v) T + sigma sqrt(T) xi, kept >= 0."""
    return np.maximum(speed + theta * (mean_speed - speed) * dt + sigma * np.sqrt(dt) * xi, 0.0)
