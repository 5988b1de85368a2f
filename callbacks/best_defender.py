from __future__ import annotations

from typing import Callable

from stable_baselines3.common.callbacks import BaseCallback


class BestDefenderCallback(BaseCallback):
    """Score the defender on held-out validation episodes every ``every`` env steps and at the end
    of every ``learn`` call, and save it whenever it beats the best score so far (SB3's
    EvalCallback keeps ``best_model.zip`` the same way). One instance spans every defender phase.

    A candidate is always the model *after* the update on the steps it is labelled with: the check
    runs when the next rollout starts (SB3 calls ``on_rollout_start`` after ``train()``), not when a
    rollout ends (before the update on it), and at the end of ``learn`` for the last update. So
    step S names the same parameters whatever ``every`` is, and a phase's last update is validated.

    A policy's quality swings from update to update; the last one is a draw from that spread, the
    best validated one much less so.

    :param score: model -> validation score (lower is better), e.g. mean |deviation| in m; or
        (score, label), the label (e.g. the worst cell's name) kept beside the kept model's score
    :param save: model -> None, writes the new best model
    :param every: env steps between validations
    :param state: ``state_dict()`` of an earlier instance, to continue a resumed run
    :param report: (env steps, score) -> None after every validation, e.g. a tuning trial's pruner
    :param keep: (model, env steps) -> None after every validation, e.g. saves every candidate
    :param prefer_later_within: a later model whose score is within this fraction of the lowest so
        far replaces the kept one: a score on a few episodes per cell is noisy by a few percent, and
        a later model has met more of the training's attackers. 0: only a lower score replaces it
    """

    def __init__(self, score: Callable[[object], float], save: Callable[[object], None], every: int,
                 state: dict | None = None, verbose: int = 0, report: Callable[[int, float], None] | None = None,
                 keep: Callable[[object, int], None] | None = None, prefer_later_within: float = 0.0):
        super().__init__(verbose)
        self.score = score
        self.save = save
        self.every = every
        self.report = report
        self.keep = keep
        self.prefer_later_within = prefer_later_within
        state = state or {}
        self.best_score: float | None = state.get("best_score")  # the kept model's
        self.lowest_score: float | None = state.get("lowest_score", self.best_score)
        self.best_step: int | None = state.get("best_step")
        self.best_label: str | None = state.get("best_label")
        self.history: list[list[float]] = state.get("history", [])  # [env steps, score]
        self._last: int | None = state.get("last_step")  # None: counted from the first learn() it joins

    def state_dict(self) -> dict:
        return {"best_score": self.best_score, "best_step": self.best_step, "best_label": self.best_label,
                "lowest_score": self.lowest_score, "history": self.history, "last_step": self._last}

    def _validate(self) -> None:
        self._last = self.num_timesteps
        result = self.score(self.model)
        value, label = (float(result[0]), result[1]) if isinstance(result, tuple) else (float(result), None)
        self.history.append([int(self.num_timesteps), value])
        self.logger.record("validation/score", value)
        if self.lowest_score is None or value < self.lowest_score * (1.0 + self.prefer_later_within):
            self.best_score, self.best_step, self.best_label = value, int(self.num_timesteps), label
            self.save(self.model)
        self.lowest_score = value if self.lowest_score is None else min(self.lowest_score, value)
        if self.keep is not None:
            self.keep(self.model, int(self.num_timesteps))
        if self.report is not None:
            self.report(int(self.num_timesteps), value)

    def _on_training_start(self) -> None:
        if self._last is None:  # joined after the warm-up: the first validation comes ``every`` steps in
            self._last = self.num_timesteps

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        # after the update on the last rollout (none yet at a phase's first rollout: no steps since _last)
        if self.num_timesteps - self._last >= self.every:
            self._validate()

    def _on_training_end(self) -> None:
        if self.num_timesteps != self._last:
            self._validate()
