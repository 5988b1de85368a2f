"""Stable-Baselines3 callbacks of hwattack (installed as ``hwattack.callbacks``)."""

from hwattack.callbacks.best_defender import BestDefenderCallback
from hwattack.callbacks.game_metrics import GameMetricsCallback
from hwattack.callbacks.progress import ScheduleProgressCallback

__all__ = ["BestDefenderCallback", "GameMetricsCallback", "ScheduleProgressCallback"]
