from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


class GameMetricsCallback(BaseCallback):
    """Log the game's own episode metrics under ``game/``: mean |deviation|, final |deviation|,
    mean regret and collision rate of the episodes that ended during the last rollout.

    :param prefix: logger namespace, e.g. ``"game"`` or ``"attack"``
    """

    def __init__(self, prefix: str = "game", verbose: int = 0):
        super().__init__(verbose)
        self.prefix = prefix
        self.episodes: list[dict[str, float]] = []

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._abs_dev = np.zeros(n)
        self._regret = np.zeros(n)
        self._steps = np.zeros(n)
        self._ended: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"])):
            self._abs_dev[i] += abs(info["deviation"])
            self._regret[i] += info["regret"]
            self._steps[i] += 1
            if done:
                self._ended.append(
                    {
                        "step": float(self.num_timesteps),  # the learner's steps when it ended
                        "mean_abs_deviation": self._abs_dev[i] / self._steps[i],
                        "final_abs_deviation": abs(info["deviation"]),
                        "mean_regret": self._regret[i] / self._steps[i],
                        "collided": float(info["crashed"]),
                    }
                )
                self._abs_dev[i] = self._regret[i] = self._steps[i] = 0.0
        return True

    def _on_rollout_end(self) -> None:
        if not self._ended:
            return
        for key in ("mean_abs_deviation", "final_abs_deviation", "mean_regret"):
            self.logger.record(f"{self.prefix}/{key}", float(np.mean([e[key] for e in self._ended])))
        self.logger.record(f"{self.prefix}/collision_rate", float(np.mean([e["collided"] for e in self._ended])))
        self.episodes.extend(self._ended)
        self._ended = []
