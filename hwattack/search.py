"""Search-based attackers: a derivative-free search over parametric attacks against one frozen
defender, held to the scenario's threat model.

The parameters are those of :class:`~hwattack.players.WaveAttack` (per sensor of the surface an
amplitude in [-1, 1] tau_k of either sign and a phase; a wave among constant, square, pulse and
ramp; its period and duty). Optuna's TPE sampler proposes them (it handles the categorical wave
beside the continuous rest; no hand-written search), a batch at a time, and every batch is played
in one lockstep pass when the defender is a learned model. The score is the defender's mean regret
(spacing - o)^2 on ``episodes`` search episodes; the strongest attack found should then be scored
on other, held-out episodes (its search episodes flatter it).

An outside check found that such a search over constant biases and square waves matches or beats
100k-step PPO and SAC best responses in a fraction of their time: the search is one attacker of a
best-response scan, next to the learned ones.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hwattack import evaluation, seeds
from hwattack.config import ScenarioConfig
from hwattack.game import N_SENSORS, SENSORS
from hwattack.players import Player, WaveAttack


@dataclass
class SearchResult:
    params: dict  # WaveAttack's parameters of the strongest attack found
    regret: float  # its mean regret on the search episodes [m^2]
    mean_abs_deviation: float  # [m], on the same episodes
    trials: int
    seconds: float

    def attacker(self, name: str = "searched attack", max_attacked: int = N_SENSORS) -> Callable[[], Player]:
        params = self.params
        return lambda: wave_attack(params, name, max_attacked)


def wave_attack(params: dict, name: str = "searched attack", max_attacked: int = N_SENSORS) -> WaveAttack:
    """The WaveAttack of a search's parameters (``amplitude_<sensor>``, ``phase_<sensor>``, ``wave``,
    ``period``, ``duty``; a sensor without an amplitude is not attacked), held to at most
    ``max_attacked`` sensors at once (the threat model it was found in, where a wider game plays it)."""
    amplitude = [params.get(f"amplitude_{s}", 0.0) for s in SENSORS]
    phase = [params.get(f"phase_{s}", 0.0) for s in SENSORS]
    return WaveAttack(amplitude, params["wave"], params["period"], phase, params.get("duty", 1.0), name=name,
                      max_attacked=max_attacked)


def describe(params: dict) -> str:
    """One line: the wave, its period and the amplitude per attacked sensor."""
    parts = [f"{s} {params[f'amplitude_{s}']:+.2f} tau" for s in SENSORS if abs(params.get(f"amplitude_{s}", 0.0)) >= 0.005]
    shape = params["wave"] if params["wave"] == "constant" else f"{params['wave']} {params['period']:.3g} s"
    if params["wave"] == "pulse":
        shape += f" duty {params['duty']:.2f}"
    return f"{shape}: " + (", ".join(parts) or "nothing")


def _suggest(trial, surface: list[str]) -> dict:
    params = {"wave": trial.suggest_categorical("wave", list(WaveAttack.WAVES)),
              "period": trial.suggest_float("period", 1.0, 100.0, log=True),
              "duty": trial.suggest_float("duty", 0.05, 1.0)}
    for s in surface:
        params[f"amplitude_{s}"] = trial.suggest_float(f"amplitude_{s}", -1.0, 1.0)
        params[f"phase_{s}"] = trial.suggest_float(f"phase_{s}", 0.0, 1.0)
    return params


def search_attack(
    scenario: ScenarioConfig,
    defender: Callable[[], Player],
    trials: int = 96,
    batch: int = 8,
    episodes: int = 2,
    seed: int = seeds.SEARCH,
    sampler_seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> SearchResult:
    """The parametric attack of the scenario's threat model (``scenario.attack``: surface and
    max_attacked, which the env projects every injection onto) that maximises ``defender``'s mean
    regret over ``episodes`` seeded episodes (seeds ``seed``, ``seed + 1``, ...), from ``trials``
    proposals in batches of ``batch``. Deterministic for a ``sampler_seed``."""
    import optuna

    if trials < 1 or batch < 1 or episodes < 1:
        raise ValueError(f"trials, batch and episodes must be >= 1, got {trials}, {batch}, {episodes}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    started = time.perf_counter()
    surface = list(scenario.attack.surface)
    # a batch of proposals before any is told: the first trials explore at random (TPE's start-up)
    sampler = optuna.samplers.TPESampler(seed=sampler_seed, n_startup_trials=min(trials, max(batch, 16)), multivariate=True,
                                         constant_liar=True)
    study = optuna.create_study(direction="maximize", sampler=sampler)
    done = 0
    best: tuple[float, float, dict] | None = None
    while done < trials:
        asked = [study.ask() for _ in range(min(batch, trials - done))]
        proposals = [_suggest(t, surface) for t in asked]
        scores = _play(scenario, defender, proposals, episodes, seed)
        for trial, params, (regret, deviation) in zip(asked, proposals, scores):
            study.tell(trial, regret)
            if best is None or regret > best[0]:
                best = (regret, deviation, params)
        done += len(asked)
        if progress is not None:
            progress(len(asked))
    regret, deviation, params = best
    return SearchResult(params, regret, deviation, trials, time.perf_counter() - started)


def _play(scenario: ScenarioConfig, defender: Callable[[], Player], proposals: list[dict], episodes: int,
          seed: int) -> list[tuple[float, float]]:
    """(mean regret, mean |deviation|) of the defender under each proposal, on the same episodes."""
    names = [f"proposal {i}" for i in range(len(proposals))]
    attackers = {n: (lambda p=p, n=n: wave_attack(p, n)) for n, p in zip(names, proposals)}
    # the engine plays a learned defender's episodes of every proposal in one lockstep pass
    results = evaluation.evaluate(scenario, {"defender": defender}, attackers, episodes, seed)
    out = []
    for n in names:
        mine = [r for r in results if r.attacker == n]
        out.append((float(np.mean([r.mean_regret for r in mine])), float(np.mean([r.mean_abs_deviation for r in mine]))))
    return out
