"""Closed-form results of the paper, each in one place.

Equation labels refer to Ferdowsi et al. (2018). Where the printed text is inconsistent, the
docstring says how it is read here; ``docs/theory.md`` has the longer discussion.
"""

from __future__ import annotations

import math

import numpy as np


def check_stable(lam: float, dt: float) -> None:
    """Theorem 1 (i): the discretised GM model is stable iff 0 < lambda T < 2."""
    if not (0.0 < lam * dt < 2.0):
        raise ValueError(
            f"lambda*T = {lam}*{dt} = {lam * dt:g} is outside the stable range 0 < lambda*T < 2 "
            "(Theorem 1)"
        )


def history_length(lam: float = 1.0, dt: float = 0.1, eps: float = 1e-3) -> int:
    """Number of past steps that matter, n_hat (Theorem 1).

    The theorem prints "the smallest integer n with n <= log(eps) / log|1 - lambda T|"; the bound
    only makes sense as the smallest integer *at least* that ratio, which gives the paper's
    n_hat = 66 for lambda = 1, T = 0.1 s, eps = 1e-3 (log(1e-3)/log(0.9) = 65.56).
    With lambda T = 1 the follower copies the estimate in one step and one step of history is enough.
    """
    check_stable(lam, dt)
    if not (0.0 < eps < 1.0):
        raise ValueError(f"eps = {eps} must be in (0, 1)")
    contraction = abs(1.0 - lam * dt)
    if contraction == 0.0:
        return 1
    return max(1, math.ceil(math.log(eps) / math.log(contraction) - 1e-12))


def initial_spacing(
    optimal_spacing: float, mean_speed: float, lam: float = 1.0, dt: float = 0.1, eps: float = 1e-3
) -> float:
    """Initial spacing d*(nu) from which the spacing converges to o(nu) (Proposition 1,
    eq. (initialspacing)), as printed:

        d*(nu) = o(nu) - (n_hat + 2) T nu + T nu sum_{p=0}^{n_hat-1} (1 - (1 - lambda T)^p).

    The proof assumes the follower starts from rest. Its index book-keeping is loose: simulating
    eq. (GMdisc) from rest gains exactly nu (1 - lambda T) / lambda of spacing
    (:func:`spacing_gain_from_rest`), not the (n_hat + 2) T nu - T nu sum(...) used here;
    ``docs/theory.md`` quantifies the difference.
    """
    n_hat = history_length(lam, dt, eps)
    p = np.arange(n_hat)
    partial = np.sum(1.0 - (1.0 - lam * dt) ** p)
    return float(optimal_spacing - (n_hat + 2) * dt * mean_speed + dt * mean_speed * partial)


def spacing_gain_from_rest(
    mean_speed: float, lam: float = 1.0, dt: float = 0.1, accel_max: float = math.inf, tol: float = 1e-9
) -> float:
    """Spacing gained by a follower that starts from rest behind a leader at constant speed nu, with
    a perfect estimate.

    Without an acceleration limit (as in the paper) this is the closed form
    sum_{m>=1} T nu (1 - lambda T)^m = nu (1 - lambda T) / lambda. With a limit, eq. (GMdisc) with
    the clipped acceleration is iterated until the follower reaches nu (within ``tol``).
    """
    check_stable(lam, dt)
    if math.isinf(accel_max):
        return mean_speed * (1.0 - lam * dt) / lam
    from hwattack.game import gm_follower_speed

    v, gain = 0.0, 0.0
    for _ in range(1_000_000):
        v = float(gm_follower_speed(v, mean_speed, lam, dt, -math.inf, accel_max))
        gain += dt * (mean_speed - v)
        if mean_speed - v < tol:
            return gain
    raise RuntimeError("the follower did not reach the leader's speed")


def steady_state_drift_per_step(bias: float, dt: float = 0.1) -> float:
    """Spacing change per step caused by a constant bias b in the estimate, once speeds settle.

    The pure GM model has no spacing feedback: the follower settles at v_{i-1} + b, so
    d(n+1) - d(n) = T (v_{i-1} - v_i) = -T b (eq. (spacingspeed) with eq. (GMdisc) at rest).
    """
    return -dt * bias


def bias_deviation(bias: float, steps: int, lam: float, dt: float, kappa: float = 0.0) -> float:
    """Spacing deviation after ``steps`` steps of a constant estimation bias b, from a settled
    follower (speed = leader speed, constant leader).

    Pure GM model (kappa = 0; eq. (GMdisc) and eq. (spacingspeed)):
        delta(N) = N * (-T b) + b (1 - lambda T) / lambda * (1 - (1 - lambda T)^N),
    the steady drift of :func:`steady_state_drift_per_step` per step, less the transient that the
    follower's lag gives back (:func:`spacing_gain_from_rest` for a speed step b). With the spacing
    feedback (kappa > 0) the linear loop of :func:`feedback_matrices` is iterated from rest; it
    tends to :func:`feedback_steady_deviation`.
    """
    if kappa == 0.0:
        c = 1.0 - lam * dt
        return steps * steady_state_drift_per_step(bias, dt) + spacing_gain_from_rest(bias, lam, dt) * (1.0 - c**steps)
    a, b = feedback_matrices(lam, kappa, dt)
    x = np.zeros(2)
    for _ in range(steps):
        x = a @ x + b * bias
    return float(x[1])


def collision_time(bias: float, optimal: float, lam: float, dt: float, max_steps: int, kappa: float = 0.0) -> float | None:
    """When a constant bias b closes a spacing that starts at o(nu) [s], or None within ``max_steps``."""
    if kappa == 0.0:
        for n in range(1, max_steps + 1):
            if optimal + bias_deviation(bias, n, lam, dt) <= 0.0:
                return n * dt
        return None
    a, b = feedback_matrices(lam, kappa, dt)
    x = np.zeros(2)
    for n in range(1, max_steps + 1):
        x = a @ x + b * bias
        if optimal + x[1] <= 0.0:
            return n * dt
    return None


def feedback_matrices(lam: float, kappa: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The gm_feedback loop (game.gm_follower_speed with kappa > 0) about a leader at constant speed,
    x(n+1) = A x(n) + B eps(n), with x = (v_i - v_{i-1}, delta) and eps = v~ - v_{i-1} the estimation
    error: the follower's speed error, then the spacing deviation that it integrates."""
    c = 1.0 - lam * dt
    a = np.array([[c, kappa * dt], [-dt * c, 1.0 - kappa * dt * dt]])
    b = np.array([lam * dt, -lam * dt * dt])
    return a, b


def feedback_stable_gain(lam: float, dt: float) -> float:
    """The largest stable kappa of the discrete gm_feedback loop: A has trace 2 - lam T - kappa T^2 and
    determinant 1 - lam T, and Jury's conditions hold for 0 < lam T < 2 and 0 < kappa < (4 - 2 lam T) / T^2."""
    return (4.0 - 2.0 * lam * dt) / dt**2


def feedback_steady_deviation(bias, lam: float, kappa: float):
    """The deviation a held estimation bias b settles at under gm_feedback: delta = -lam b / kappa
    (at rest v_i = v_{i-1}, so lam b + kappa delta = 0). The pure GM model (kappa = 0) never settles."""
    return -lam * np.asarray(bias) / kappa


def feedback_noise_gain(lam: float, kappa: float, dt: float) -> float:
    """Var(delta) / Var(eps) at stationarity for white estimation noise eps under gm_feedback: the
    (delta, delta) entry of the solution P of the discrete Lyapunov equation P = A P A^T + B B^T
    (about lam T / (2 kappa) for small T: 0.2 for lam = 1, T = 0.1 s, kappa = 0.25)."""
    a, b = feedback_matrices(lam, kappa, dt)
    n = len(b)
    p = np.linalg.solve(np.eye(n * n) - np.kron(a, a), np.outer(b, b).ravel()).reshape(n, n)
    return float(p[1, 1])


def regret(deviation):
    """Regret R = (d - o(v_{i-1}))^2 = delta^2 [m^2] (eq. (att)), with delta = spacing - o."""
    return np.square(deviation)


def paper_deviation_step(previous: float, filtered_error: float) -> float:
    """The paper's deviation process delta(n) = delta(n-1) + theta(w, a, e) (eq. (deviationprocess)),
    with theta the error w^T e + w^T a filtered by (1 - lambda T)^l, as accumulated by the caller."""
    return previous + filtered_error


def filtered_estimation_error(previous: float, error: float, lam: float, dt: float) -> float:
    """theta(n) = sum_l (1 - lambda T)^l (w^T e + w^T a)(n - l), computed recursively."""
    return (1.0 - lam * dt) * previous + error


def paper_regret(paper_deviation, lam: float, dt: float):
    """The paper's scaled form R = lambda^2 T^4 delta_paper^2 (eq. (regret)).

    The paper's delta_paper (eq. (deviation)) accumulates estimation errors in m/s; the spacing
    deviation in metres is -lambda T^2 delta_paper when the leader's speed is constant, so this
    equals :func:`regret` of the spacing deviation in that case (a test checks it).
    """
    return (lam**2) * (dt**4) * np.square(paper_deviation)
