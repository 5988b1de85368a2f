from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


class GameMetricsCallback(BaseCallback):
    """Log the game's own episode metrics under ``game/``: mean |deviation|, final |deviation|,
    mean regret and collision rate of the episodes that ended during the last rollout.

    :param prefix: logger namespace, e.g. ``"game"`` or ``"attack"``
    """

    def __init__(self, prefix: str = "game", curve_every: int = 2048, verbose: int = 0):
        super().__init__(verbose)
        self.prefix = prefix
        self.curve_every = curve_every
        self.episodes: list[dict[str, float]] = []
        # The learning curve: [learner's env steps, mean |deviation| per step over the last
        # curve_every steps]. Per step, not per episode: short phases of many envs may end no
        # 100-s episode at all.
        self.curve: list[list[float]] = []

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._abs_dev = np.zeros(n)
        self._regret = np.zeros(n)
        self._steps = np.zeros(n)
        self._ended: list[dict[str, float]] = []
        self._chunk_sum, self._chunk_steps, self._chunk_start = 0.0, 0, self.num_timesteps

    def _on_training_end(self) -> None:
        self._close_chunk()

    def _close_chunk(self) -> None:
        if self._chunk_steps:
            self.curve.append([int(self.num_timesteps), round(self._chunk_sum / self._chunk_steps, 4)])
            self.logger.record(f"{self.prefix}/step_abs_deviation", self.curve[-1][1])
        self._chunk_sum, self._chunk_steps, self._chunk_start = 0.0, 0, self.num_timesteps

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        abs_dev = np.abs(np.fromiter((info["deviation"] for info in infos), float, len(infos)))
        self._chunk_sum += float(abs_dev.sum())
        self._chunk_steps += len(infos)
        self._abs_dev += abs_dev
        self._regret += np.fromiter((info["regret"] for info in infos), float, len(infos))
        self._steps += 1
        for i in np.asarray(dones).nonzero()[0].tolist():
            self._ended.append(
                {
                    "mean_abs_deviation": self._abs_dev[i] / self._steps[i],
                    "final_abs_deviation": float(abs_dev[i]),
                    "mean_regret": self._regret[i] / self._steps[i],
                    "collided": float(infos[i]["crashed"]),
                }
            )
            self._abs_dev[i] = self._regret[i] = self._steps[i] = 0.0
        if self.num_timesteps - self._chunk_start >= self.curve_every:
            self._close_chunk()
        return True

    def _on_rollout_end(self) -> None:
        if not self._ended:
            return
        for key in ("mean_abs_deviation", "final_abs_deviation", "mean_regret"):
            self.logger.record(f"{self.prefix}/{key}", float(np.mean([e[key] for e in self._ended])))
        self.logger.record(f"{self.prefix}/collision_rate", float(np.mean([e["collided"] for e in self._ended])))
        self.episodes.extend(self._ended)
        self._ended = []
