import numpy as np
from stable_baselines3.common.logger import Logger

from callbacks.game_metrics import GameMetricsCallback


class _Model:
    """What the callback reads of a model: its env's size, its step count and its logger."""

    num_timesteps = 0
    logger = Logger(None, [])

    def get_env(self):
        return type("Env", (), {"num_envs": 3})()


def test_game_metrics_are_each_episodes_means_and_the_chunks_per_step_means():
    cb = GameMetricsCallback(curve_every=6)
    cb.model = _Model()
    cb._on_training_start()
    rng = np.random.default_rng(0)
    deviations, regrets = rng.normal(size=(4, 3)), rng.uniform(size=(4, 3))
    dones = np.array([[False, False, False], [False, True, False], [False, False, False], [True, False, False]])
    for t in range(4):
        cb.locals = {"infos": [{"deviation": d, "regret": r, "crashed": bool(k == 0)}
                               for k, (d, r) in enumerate(zip(deviations[t], regrets[t]))], "dones": dones[t]}
        cb.model.num_timesteps += 3
        cb.on_step()
    # env 1 ended after 2 steps, env 0 after 4; env 2 is still running
    assert [e["mean_abs_deviation"] for e in cb._ended] == [np.abs(deviations[:2, 1]).mean(), np.abs(deviations[:, 0]).mean()]
    assert cb._ended[1]["mean_regret"] == regrets[:, 0].mean() and cb._ended[1]["collided"] == 1.0
    assert cb._ended[0]["final_abs_deviation"] == abs(deviations[1, 1]) and cb._ended[0]["collided"] == 0.0
    # chunks close every 6 steps of the learner: the per-step mean |deviation| of each
    assert [c[0] for c in cb.curve] == [6, 12]
    np.testing.assert_allclose([c[1] for c in cb.curve], [np.abs(deviations[:2]).mean().round(4), np.abs(deviations[2:]).mean().round(4)])
