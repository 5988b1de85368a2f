from __future__ import annotations

from typing import Callable

from stable_baselines3.common.callbacks import BaseCallback


class ScheduleProgressCallback(BaseCallback):
    """Advance one progress bar that spans the whole training schedule (every ``learn`` call).

    :param advance: called with the number of env steps just taken (``n_envs`` per call)
    :param stop: polled at every step; when it returns True, training stops (a graceful Ctrl-C)
    """

    def __init__(self, advance: Callable[[int], None], stop: Callable[[], bool] = lambda: False, verbose: int = 0):
        super().__init__(verbose)
        self.advance = advance
        self.stop = stop

    def _on_step(self) -> bool:
        self.advance(self.training_env.num_envs)
        return not self.stop()
