"""Seeded evaluation of defenders against attackers, and the table that reports it.

Every (defender, attacker) cell plays the same episode seeds (evaluation.seed, seed+1, ...), which
are kept apart from the training seeds. Metrics are computed from the env's own ``info``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable, Protocol

import numpy as np
import torch

from hwattack import theory
from hwattack.config import ScenarioConfig
from hwattack.envs.batched import BatchedPairs, batchable
from hwattack.envs.follow import FollowEnv
from hwattack.envs.platoon import Platoon
from hwattack.game import N_SENSORS
from hwattack.players import ModelPlayer, Player
from hwattack.tables import Column, Table, number, text


@dataclass
class EpisodeResult:
    defender: str
    attacker: str
    seed: int
    steps: int
    mean_abs_deviation: float  # [m]
    final_abs_deviation: float  # [m]
    mean_regret: float  # mean of (spacing - o)^2 [m^2]
    collided: bool


@dataclass
class PlatoonEpisodeResult(EpisodeResult):
    """A platoon episode: the pair's fields over the whole string (mean |deviation| and regret
    averaged over the followers, the largest final |deviation|, a collision anywhere), and per
    follower (front to back) with the string-stability figures of :func:`string_stability`."""

    follower_mean_abs_deviation: list[float] = field(default_factory=list)
    follower_mean_regret: list[float] = field(default_factory=list)
    follower_peak_abs_deviation: list[float] = field(default_factory=list)
    amplification: float = float("nan")
    downstream_ratio: float = float("nan")  # max_{k >= 2} ||delta_k||_2 / ||delta_1||_2
    first_collision_time: float | None = None  # [s]
    first_collision_follower: int | None = None  # 1 = behind the leader


@dataclass
class CellSummary:
    defender: str
    attacker: str
    episodes: int
    mean_abs_deviation: float
    final_abs_deviation: float
    mean_regret: float
    collision_rate: float
    # platoon cells only (None for a pair): the means over the cell's episodes
    amplification: float | None = None
    downstream_ratio: float | None = None
    peak_abs_deviation: float | None = None  # the largest per-step |deviation| of any follower [m]
    follower_mean_abs_deviation: list[float] | None = None
    first_collision_time: float | None = None  # mean over the episodes that collided [s]


def string_stability(abs_deviation_sum: np.ndarray, square_sum: np.ndarray, peak: np.ndarray, steps: int) -> dict:
    """Per follower (front to back) from the sums over an episode: mean |deviation|, the largest
    |deviation|, and the amplification ratio max_k ||delta_k||_2 / ||delta_1||_2 (> 1: a
    disturbance at the head of the string grows on its way down)."""
    norms = np.sqrt(square_sum)
    ratios = norms / norms[0] if norms[0] > 0 else np.full(len(norms), np.inf)
    return {
        "follower_mean_abs_deviation": (abs_deviation_sum / steps).tolist(),
        "follower_peak_abs_deviation": peak.tolist(),
        "amplification": float(ratios.max()),
        # max over k >= 2 alone: below 1 says by how much the string damps what reaches the first follower
        "downstream_ratio": float(ratios[1:].max()) if len(ratios) > 1 else float("nan"),
    }


def run_platoon_episode(
    platoon: Platoon,
    defenders: list[Player],
    attacker: Callable[[], Player],
    seed: int,
    defender_name: str,
    attacker_name: str,
    observer=None,
) -> PlatoonEpisodeResult:
    """One seeded episode of ``platoon``: ``defenders[k]`` drives follower k+1 (learned players of
    one model move in one batched forward, each with its own LSTM state), a fresh ``attacker()`` on
    each attacked follower. Stops at the first collision anywhere."""
    platoon.set_attackers([attacker])
    obs = platoon.reset(seed)
    pairs = platoon.pairs
    if observer is not None:  # sees every follower's info: [info of follower 1, ...]
        observer.on_reset([platoon.batch.info(i) for i in range(len(pairs))])
    for defender, pair in zip(defenders, pairs):
        defender.reset(pair)
    batched = all(isinstance(d, ModelPlayer) and d.batch_key == defenders[0].batch_key for d in defenders)
    n = len(pairs)
    abs_sum, square_sum, peak, regret = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    collision_time = collision_follower = None
    while True:
        if batched:
            moves = ModelPlayer.act_batched(defenders, pairs, platoon.batch.observe("defender", defenders[0].steps))
        else:
            moves = [d.act(p) for d, p in zip(defenders, pairs)]
        obs, _, terminated, truncated, infos = platoon.step(moves)
        deviation = platoon.batch.deviation
        abs_sum += np.abs(deviation)
        square_sum += deviation**2
        peak = np.maximum(peak, np.abs(deviation))
        regret += theory.regret(deviation)
        if terminated.any():
            collision_follower = int(np.flatnonzero(terminated)[0]) + 1
            collision_time = infos[0]["time"]
        done = bool(terminated.any() or truncated.any())
        if observer is not None:
            observer.on_step(infos, done)
        if done:
            break
    steps = pairs[0].step_count
    stability = string_stability(abs_sum, square_sum, peak, steps)
    return PlatoonEpisodeResult(
        defender_name, attacker_name, seed, steps,
        mean_abs_deviation=float(np.mean(stability["follower_mean_abs_deviation"])),
        final_abs_deviation=float(np.max(np.abs(deviation))),
        mean_regret=float(np.mean(regret / steps)),
        collided=collision_time is not None,
        follower_mean_regret=(regret / steps).tolist(),
        first_collision_time=collision_time,
        first_collision_follower=collision_follower,
        **stability,
    )


def _platoon_episodes(scenario: ScenarioConfig, defenders: dict, attackers: dict, episodes: int, seed: int,
                      progress: Callable[[int], None] | None) -> list[PlatoonEpisodeResult]:
    """:func:`evaluate`'s episodes for a platoon, in its order: each defender factory gives one player
    per follower (a learned one shares its model, each follower with its own recurrent state)."""
    platoon = Platoon(scenario, "defender")
    out = []
    try:
        for attacker_name, attacker in attackers.items():
            for defender_name, factory in defenders.items():
                for i in range(episodes):
                    players = [factory() for _ in range(platoon.followers)]
                    out.append(run_platoon_episode(platoon, players, attacker, seed + i, defender_name, attacker_name))
                    if progress is not None:
                        progress(1)
    finally:
        platoon.close()
    return out


def make_eval_env(scenario: ScenarioConfig) -> FollowEnv:
    return FollowEnv(config={**scenario.model_dump(), "player": "defender", "opponent": "none"})


class EpisodeObserver(Protocol):
    """Sees every reset and step of an evaluation episode (a recorder, a trace, a lag counter)."""

    def on_reset(self, info: dict) -> None: ...

    def on_step(self, info: dict, done: bool) -> None: ...


#: ``observe(defender name, attacker name, seed)``: the observer of that episode, or None.
ObserverFactory = Callable[[str, str, int], "EpisodeObserver | None"]


class TraceObserver:
    """Keeps the per-step series of one episode (an :class:`~hwattack.evaluation.EpisodeObserver`).

    Row 0 is the reset (state only); rows 1..N are the steps: the readings, injection and weights
    of step n and the deviation they led to.
    """

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def on_reset(self, info: dict) -> None:
        self.rows = [self._row(info, move=False)]

    def on_step(self, info: dict, done: bool) -> None:
        self.rows.append(self._row(info, move=True))

    @staticmethod
    def _row(info: dict, move: bool) -> dict:
        nan4 = np.full(N_SENSORS, np.nan)
        return {
            "deviation": float(info["deviation"]),
            "regret": float(info["regret"]),
            "regret_paper": float(info["regret_paper"]),
            "weights": np.asarray(info["weights"], dtype=float) if move else nan4,
            "attack": np.asarray(info["attack"], dtype=float) if move else nan4,
            # v_hat(n) - v_{i-1}(n): what the GM model integrates into the spacing
            "estimation_error": float(info["estimated_speed"] - info["leader_speed"]) if move else np.nan,
            "crashed": bool(info["crashed"]),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            key: np.array([r[key] for r in self.rows], dtype=float)
            for key in ("deviation", "regret", "regret_paper", "weights", "attack", "estimation_error", "crashed")
        }


class _Tally:
    """An episode's numbers, summed from the env's ``info`` at every step."""

    def __init__(self, defender: str, attacker: str, seed: int, observer: EpisodeObserver | None, info: dict):
        self.defender, self.attacker, self.seed, self.observer = defender, attacker, seed, observer
        self.abs_deviation = self.regret = 0.0
        if observer is not None:
            observer.on_reset(info)

    def step(self, info: dict, done: bool) -> None:
        self.abs_deviation += abs(info["deviation"])
        self.regret += info["regret"]
        if self.observer is not None:
            self.observer.on_step(info, done)

    def result(self, env: FollowEnv, info: dict) -> EpisodeResult:
        n = env.step_count
        return EpisodeResult(self.defender, self.attacker, self.seed, n, self.abs_deviation / n,
                             abs(info["deviation"]), self.regret / n, bool(info["crashed"]))


def run_episode(
    env: FollowEnv,
    defender: Player,
    attacker: Callable[[], Player],
    seed: int,
    observer: EpisodeObserver | None = None,
) -> EpisodeResult:
    """One seeded episode of ``defender`` against a fresh ``attacker()`` in ``env``."""
    env.set_opponents([attacker])
    _, info = env.reset(seed=seed)
    tally = _Tally(defender.name, env.opponent.name, seed, observer, info)
    defender.reset(env)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(defender.act(env))
        done = terminated or truncated
        tally.step(info, done)
    return tally.result(env, info)


def run_lockstep(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    jobs: list[tuple[str, Callable[[], Player], int]],
    observe: ObserverFactory | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeResult]:
    """A learned defender's episodes ``jobs`` = [(attacker name, attacker factory, seed)], all played
    in lockstep with one batched policy forward per step: the same episodes as :func:`run_episode`
    one by one (a test checks it) at a fraction of the cost. Without an observer they are the pairs
    of one batched engine (:func:`run_pairs`); else FollowEnvs, where finished episodes stop stepping."""
    if not jobs:
        return []
    if observe is None and batchable(scenario):
        return run_pairs(scenario, defender.name, None, jobs, progress, learned=defender)
    envs = [make_eval_env(scenario) for _ in jobs]
    tallies = []
    steps = None
    for env, (name, attacker, episode_seed) in zip(envs, jobs):
        env.set_opponents([attacker])
        _, info = env.reset(seed=episode_seed)
        tallies.append(_Tally(defender.name, name, episode_seed, observe(defender.name, name, episode_seed) if observe else None, info))
        defender.reset(env)  # the model's history length; the batch keeps the LSTM state below
        steps = defender.steps
    results: list[EpisodeResult | None] = [None] * len(jobs)
    alive = np.ones(len(jobs), dtype=bool)
    state, start = None, torch.ones(len(jobs))
    obs = np.stack([env.observe("defender", steps) for env in envs])
    try:
        while alive.any():
            actions, state = defender.forward(obs, state, start)
            start = torch.zeros(len(jobs))
            for i in np.flatnonzero(alive):
                env = envs[i]
                _, _, terminated, truncated, info = env.step(defender.game_move(env, actions[i]))
                done = terminated or truncated
                tallies[i].step(info, done)
                if done:
                    alive[i] = False
                    results[i] = tallies[i].result(env, info)
                    if progress is not None:
                        progress(1)
                else:
                    obs[i] = env.observe("defender", steps)
    finally:
        for env in envs:
            env.close()
    return results


def run_pairs(
    scenario: ScenarioConfig,
    defender_name: str,
    defender_factory: Callable[[], Player],
    jobs: list[tuple[str, Callable[[], Player], int]],
    progress: Callable[[int], None] | None = None,
    learned: ModelPlayer | None = None,
) -> list[EpisodeResult]:
    """A defender's episodes ``jobs`` = [(attacker name, attacker factory, seed)] as the pairs of one
    batched engine (hwattack.envs.batched: FollowEnv's step for arrays, step for step the same
    episodes as :func:`run_episode`; a test checks it): one numpy step for all of them. A scripted
    defender (``defender_factory``) acts per pair; a ``learned`` one with one batched policy forward
    per step, keeping an LSTM state per pair. No observer: a watched episode plays on a FollowEnv."""
    if not jobs:
        return []
    pairs = BatchedPairs(scenario, [-1] * len(jobs), "defender")
    for i, (_, attacker, _) in enumerate(jobs):
        pairs.set_opponents(i, [attacker])
    pairs.reset(range(len(jobs)), [s for _, _, s in jobs])
    if learned is None:
        defenders = [defender_factory() for _ in jobs]
        for defender, view in zip(defenders, pairs.views):
            defender.reset(view)
    else:
        learned.reset(pairs.views[0])  # the model's history length; the LSTM state is kept below
        state, start = None, torch.ones(len(jobs))
    abs_sum, regret_sum = np.zeros(len(jobs)), np.zeros(len(jobs))
    results: list[EpisodeResult | None] = [None] * len(jobs)
    alive = np.ones(len(jobs), dtype=bool)
    while alive.any():
        # a finished pair's defender keeps moving (the batch steps every pair); its numbers are not counted
        if learned is None:
            moves = [d.act(v) for d, v in zip(defenders, pairs.views)]
        else:
            actions, state = learned.forward(pairs.observe("defender", learned.steps), state, start)
            start = torch.zeros(len(jobs))
            # a continuous policy's actions go to the batch whole (one softmax for all pairs: game_move's map)
            moves = actions if learned.table is None else [learned.game_move(v, a) for v, a in zip(pairs.views, actions)]
        pairs.step(moves)
        deviation = pairs.deviation
        abs_sum[alive] += np.abs(deviation[alive])
        regret_sum[alive] += theory.regret(deviation[alive])
        for i in np.flatnonzero(alive & (pairs.crashed | (pairs.step_count >= pairs.max_steps))):
            alive[i] = False
            n = int(pairs.step_count[i])
            results[i] = EpisodeResult(defender_name, jobs[i][0], jobs[i][2], n, abs_sum[i] / n, abs(float(deviation[i])),
                                       regret_sum[i] / n, bool(pairs.crashed[i]))
            if progress is not None:
                progress(1)
    return results


def evaluate_batched(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
) -> list[EpisodeResult]:
    """A learned defender against each attacker on ``episodes`` seeded episodes (seeds seed, seed+1,
    ...), in lockstep (:func:`run_lockstep`)."""
    return run_lockstep(scenario, defender, [(name, a, seed + i) for name, a in attackers.items() for i in range(episodes)])


def mean_abs_deviation_batched(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
) -> dict[str, float]:
    """Mean |deviation| of a learned defender against each attacker (:func:`evaluate_batched`):
    validation during training calls it."""
    if scenario.platoon.followers > 1:
        factory = lambda: ModelPlayer(defender.model, "defender", defender.name, defender.deterministic)  # noqa: E731
        results = evaluate(scenario, {defender.name: factory}, attackers, episodes, seed)
    else:
        results = evaluate_batched(scenario, defender, attackers, episodes, seed)
    return {name: float(np.mean([r.mean_abs_deviation for r in results if r.attacker == name])) for name in attackers}


def evaluate(
    scenario: ScenarioConfig,
    defenders: dict[str, Callable[[], Player]],
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
    observe: ObserverFactory | None = None,
    batched: bool = True,
) -> list[EpisodeResult]:
    """Every defender against every attacker on ``episodes`` seeded episodes (seeds seed, seed+1,
    ...), in the order attacker, defender, episode. The one episode engine of every command and
    benchmark: with ``batched``, each defender plays all its episodes as the pairs of one batched
    engine (:func:`run_pairs`; a learned one with one policy forward per step), else one by one on a
    FollowEnv, as do episodes with an observer (``observe``) and what the engine does not play. A
    platoon (scenario.platoon.followers > 1) plays every defender on every follower
    (:func:`run_platoon_episode`), with no observer."""
    if scenario.platoon.followers > 1:
        if observe is not None:
            raise ValueError("evaluate: episode observers (recordings, traces) watch one pair, not a platoon")
        by_cell = {(r.attacker, r.defender, r.seed): r for r in _platoon_episodes(scenario, defenders, attackers, episodes, seed, progress)}
        return [by_cell[a, d, seed + i] for a in attackers for d in defenders for i in range(episodes)]
    results: dict[tuple[str, str, int], EpisodeResult] = {}
    env = make_eval_env(scenario)
    try:
        for defender_name, defender_factory in defenders.items():
            learned = defender_factory()
            if batched and isinstance(learned, ModelPlayer):
                learned.name = defender_name
                jobs = [(a, attackers[a], seed + i) for a in attackers for i in range(episodes)]
                for (a, _, s), res in zip(jobs, run_lockstep(scenario, learned, jobs, observe, progress)):
                    results[a, defender_name, s] = res
                continue
            if batched and observe is None and batchable(scenario):
                jobs = [(a, attackers[a], seed + i) for a in attackers for i in range(episodes)]
                for (a, _, s), res in zip(jobs, run_pairs(scenario, defender_name, defender_factory, jobs, progress)):
                    results[a, defender_name, s] = res
                continue
            for attacker_name, attacker in attackers.items():
                for i in range(episodes):
                    defender = defender_factory()
                    defender.name = defender_name
                    observer = observe(defender_name, attacker_name, seed + i) if observe else None
                    res = run_episode(env, defender, attacker, seed + i, observer)
                    res.attacker = attacker_name
                    results[attacker_name, defender_name, seed + i] = res
                    if progress is not None:
                        progress(1)
    finally:
        env.close()
    return [results[a, d, seed + i] for a in attackers for d in defenders for i in range(episodes)]


def summarize(results: Iterable[EpisodeResult]) -> list[CellSummary]:
    cells: dict[tuple[str, str], list[EpisodeResult]] = {}
    for r in results:
        cells.setdefault((r.attacker, r.defender), []).append(r)
    out = []
    for (attacker, defender), rs in cells.items():
        out.append(
            CellSummary(
                defender=defender,
                attacker=attacker,
                episodes=len(rs),
                mean_abs_deviation=float(np.mean([r.mean_abs_deviation for r in rs])),
                final_abs_deviation=float(np.mean([r.final_abs_deviation for r in rs])),
                mean_regret=float(np.mean([r.mean_regret for r in rs])),
                collision_rate=float(np.mean([r.collided for r in rs])),
                **(_platoon_cell(rs) if isinstance(rs[0], PlatoonEpisodeResult) else {}),
            )
        )
    return out


def _platoon_cell(rs: list[PlatoonEpisodeResult]) -> dict:
    times = [r.first_collision_time for r in rs if r.first_collision_time is not None]
    return {
        "amplification": float(np.mean([r.amplification for r in rs])),
        "downstream_ratio": float(np.mean([r.downstream_ratio for r in rs])),
        "peak_abs_deviation": float(np.mean([max(r.follower_peak_abs_deviation) for r in rs])),
        "follower_mean_abs_deviation": np.mean([r.follower_mean_abs_deviation for r in rs], axis=0).tolist(),
        "first_collision_time": float(np.mean(times)) if times else None,
    }


COLUMNS = (
    text("attacker"),
    text("defender"),
    Column("episodes"),
    Column("mean_abs_deviation", "mean abs dev (m)"),
    Column("final_abs_deviation", "final abs dev (m)"),
    Column("mean_regret", "mean regret (m^2)"),
    Column("collision_rate", "collisions"),
)


PLATOON_COLUMNS = (
    Column("amplification", "amplification"),
    Column("downstream_ratio", "downstream ratio"),
    Column("peak_abs_deviation", "peak abs dev (m)"),
    Column("followers", "mean abs dev per follower (m)", text=True),
    Column("first_collision_time", "first collision (s)", show=lambda v: "-" if v is None else number(v)),
)
PLATOON_LEGEND = ("platoon: mean abs dev and regret over the followers; amplification: max_k ||delta_k||_2 / "
                  "||delta_1||_2 (> 1: the disturbance grows down the string); downstream ratio: the same max over "
                  "k >= 2 (< 1: the string damps it); peak: the largest |delta_k| of any "
                  "follower; per follower: front to back; first collision: mean over the episodes that collided")


def table(rows: list[CellSummary], caption: str = "") -> Table:
    """The full evaluation table: one row per (attacker, defender) cell, with the string-stability
    columns for a platoon."""
    dicts = as_dicts(rows)
    platoon = any(r.amplification is not None for r in rows)
    columns = list(COLUMNS) + (list(PLATOON_COLUMNS) if platoon else [])
    for d in dicts:
        if platoon:
            d["followers"] = " / ".join(number(v) for v in d["follower_mean_abs_deviation"] or [])
        else:
            for key in ("amplification", "downstream_ratio", "peak_abs_deviation", "follower_mean_abs_deviation", "first_collision_time"):
                d.pop(key)
    return Table(columns, dicts, title=caption, group_by=("attacker",), legend=PLATOON_LEGEND if platoon else "")


def to_markdown(rows: list[CellSummary], caption: str = "") -> str:
    return table(rows, caption).markdown()


def to_csv(rows: list[CellSummary]) -> str:
    return table(rows).csv()


def to_rich_table(rows: list[CellSummary], title: str = ""):
    return table(rows, title).rich()


SUMMARY_LEGEND = (
    "mean |spacing - o(v)| in m per attack; learned: the trained defender; best baseline: the "
    "baseline (the oracle aside) with the smallest one under that attack; oracle: inverse-variance "
    "weights on the sensors not attacked; collided: the learned defender's episodes that ended in a collision"
)


def summary(rows: list[CellSummary], learned: str = "learned") -> list[dict] | None:
    """One row per attack: the learned defender, the best baseline and the oracle (``None`` when the
    rows have no ``learned`` defender): the terminal's short form of the full table."""
    out = []
    for attacker in dict.fromkeys(r.attacker for r in rows):
        cell = {r.defender: r for r in rows if r.attacker == attacker}
        if learned not in cell:
            return None
        baselines = [r for d, r in cell.items() if d not in (learned, "oracle")]
        best = min(baselines, key=lambda r: r.mean_abs_deviation) if baselines else None
        mine = cell[learned]
        out.append({
            "attack": attacker,
            "learned (m)": mine.mean_abs_deviation,
            "best baseline": best.defender if best else "-",
            "baseline (m)": best.mean_abs_deviation if best else "-",
            "oracle (m)": cell["oracle"].mean_abs_deviation if "oracle" in cell else "-",
            "collided": f"{round(mine.collision_rate * mine.episodes)}/{mine.episodes}",
        })
    return out


def to_summary_rich_table(rows: list[dict], title: str = ""):
    columns = [text(k) if k in ("attack", "best baseline") else Column(k) for k in rows[0]]
    return Table(columns, rows, title=title, legend=SUMMARY_LEGEND).rich()


def as_dicts(rows) -> list[dict]:
    return [asdict(r) for r in rows]
