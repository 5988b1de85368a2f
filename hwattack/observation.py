"""The layout of a role's flat observation, written once: FollowEnv builds observations by it and
every policy that looks inside one (the paper's HistoryLSTM, an embedded model) reads it from here.

    [ steps x (own last action (4), last deviation) | defender only: 4 per readings block ]

The readings blocks, in order, are the current residuals and, when their smoothing is on, the
fast and the slow exponential averages of them and the slow average of the steps within
observation.readings_gated_slow noise stds, each in its own standard errors (~N(0, 1) for a clean
sensor in every block).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from hwattack.game import N_SENSORS

FEATURES_PER_STEP = N_SENSORS + 1  # own last action (4) + last deviation
MAX_HISTORY = 1000  # steps, as ObservationConfig.history allows
READINGS_BLOCKS = ("residuals", "average", "slow_average", "gated_average")


@dataclass(frozen=True)
class ObservationLayout:
    steps: int  # history rows, oldest first
    readings: tuple[str, ...] = ()  # the readings blocks after the history, a prefix-ordered subset of READINGS_BLOCKS

    def __post_init__(self):
        if not 1 <= self.steps <= MAX_HISTORY:
            raise ValueError(f"an observation history of {self.steps} steps; it must be in [1, {MAX_HISTORY}]")
        unknown = [b for b in self.readings if b not in READINGS_BLOCKS]
        if unknown:
            raise ValueError(f"unknown readings block(s) {unknown}; valid: {list(READINGS_BLOCKS)}")

    @property
    def history_size(self) -> int:
        return self.steps * FEATURES_PER_STEP

    @property
    def readings_size(self) -> int:
        return N_SENSORS * len(self.readings)

    @property
    def size(self) -> int:
        return self.history_size + self.readings_size

    def with_steps(self, steps: int) -> ObservationLayout:
        return replace(self, steps=steps)

    def steps_for(self, size: int) -> int | None:
        """The history length that makes an observation of ``size`` entries with these readings
        blocks, or None when none does."""
        steps, rest = divmod(size - self.readings_size, FEATURES_PER_STEP)
        return steps if rest == 0 and 1 <= steps <= MAX_HISTORY else None

    def history(self, observations):
        """The history rows of a batch of observations (numpy or torch), shape (..., steps, 5)."""
        return observations[..., : self.history_size].reshape(*observations.shape[:-1], self.steps, FEATURES_PER_STEP)

    def rest(self, observations):
        """The readings blocks of a batch of observations, shape (..., readings_size)."""
        return observations[..., self.history_size :]
