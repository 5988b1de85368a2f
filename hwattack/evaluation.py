"""Seeded evaluation of defenders against attackers, and the table that reports it.

Every (defender, attacker) cell plays the same episode seeds (evaluation.seed, seed+1, ...), which
are kept apart from the training seeds. Metrics are computed from the env's own ``info``.
"""

from __future__ import annotations

import signal
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable, Protocol

import numpy as np
import torch

from hwattack import theory
from hwattack.config import ScenarioConfig
from hwattack.envs.batched import INFO_KEYS, RowsView, batchable, check_batchable
from hwattack.envs.follow import FollowEnv
from hwattack.envs.platoon import Platoon
from hwattack.game import N_SENSORS, Defence
from hwattack.interrupt import StopFlag
from hwattack.players import EqualWeights, InverseVariance, ModelPlayer, Oracle, Player, StaticSensor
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
    """One seeded episode of ``platoon`` (one string, ``count`` 1): ``defenders[k]`` drives follower
    k+1 (learned players of one model move in one batched forward, each with its own LSTM state), a
    fresh ``attacker()`` on each attacked follower. Stops at the first collision anywhere. The
    episode loop of :func:`play_batch`, for one string."""
    return play_batch(platoon, [(defender_name, attacker_name, attacker, seed)], players=defenders, observer=observer)[0]


#: One episode of :func:`play_batch`: (defender name, attacker name, attacker factory, episode seed).
BatchJob = tuple[str, str, Callable[[], Player], int]


def stop_in_force() -> StopFlag | None:
    """The :class:`~hwattack.interrupt.StopFlag` whose handler SIGTERM has now (one is in force
    inside its ``with`` block), or None."""
    owner = getattr(signal.getsignal(signal.SIGTERM), "__self__", None)
    return owner if isinstance(owner, StopFlag) else None


def play_batch(
    platoon: Platoon,
    jobs: list[BatchJob],
    players: list[Player] | None = None,
    learned: ModelPlayer | None = None,
    observer=None,
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeResult]:
    """The episode loop of the batched engine: string j of ``platoon`` (``count`` = len(jobs) strings
    of N = ``followers`` pairs; N = 1: a follow pair) plays job j to its end, a collision anywhere in
    it or the episode's length, all strings in one numpy step (step for step the episodes one
    string alone plays: each pair has its own random stream; tests/test_platoon.py checks it).

    The defenders: ``players`` (one per pair, batch order: string j's pairs j N .. j N + N - 1, front
    to back; learned ones of one model move in one forward), or ``learned``, one model for every
    pair with one batched policy forward per step and an LSTM state per pair. Job j's attacker is a
    fresh ``attacker()`` on each attacked follower of string j, ``none`` on the others.

    Returns one result per job, in order: an :class:`EpisodeResult` for N = 1, else a
    :class:`PlatoonEpisodeResult`. ``observer`` (string 0 only) hears the infos of string 0's pairs
    at its reset and every step; ``progress(n)`` hears every step and the n >= 0 episodes it ended
    (a caller may poll its own stop flag there); then the :class:`~hwattack.interrupt.StopFlag` in
    force (:func:`stop_in_force`) is polled (Interrupted, "evaluation"). A string that has ended is
    retired (BatchedPairs.retire): its defenders and attackers make no more moves, its numbers no
    longer count, and the LSTM state of a ``learned`` defender keeps only the pairs still playing."""
    batch = platoon.batch
    if len(jobs) != platoon.count:
        raise ValueError(f"play_batch: {len(jobs)} jobs for {platoon.count} strings")
    for j, (_, _, attacker, _) in enumerate(jobs):
        platoon.set_attackers([attacker], j=j)
    platoon.reset_strings([seed for *_, seed in jobs])
    keys, batch.step_info_keys = batch.step_info_keys, INFO_KEYS if observer is not None else ()  # none read: none built
    try:
        return _play_batch(platoon, jobs, players, learned, observer, progress)
    finally:
        batch.step_info_keys = keys


#: Scripted defenders whose act maps the arrays of a view row by row and keeps no state but fixed
#: weights: one act on a RowsView of every pair they drive (one class and weights) gives each pair
#: the move of one act per pair, to the last digit (tests/test_platoon.py checks each of them).
ROW_WISE = (EqualWeights, InverseVariance, StaticSensor, Oracle)


def _row_groups(players: list[Player]) -> tuple[list[tuple[Player, np.ndarray]], np.ndarray]:
    """The pairs of ROW_WISE players by class and weights, each group with the player that moves
    it, and the pairs of every other player (one act each)."""
    groups: dict[tuple, list[int]] = {}
    rest = []
    for i, player in enumerate(players):
        if type(player) in ROW_WISE:
            weights = getattr(player, "weights", None)
            groups.setdefault((type(player), None if weights is None else np.asarray(weights).tobytes()), []).append(i)
        else:
            rest.append(i)
    return [(players[rows[0]], np.array(rows)) for rows in groups.values()], np.array(rest, dtype=int)


def _play_batch(platoon: Platoon, jobs: list[BatchJob], players, learned, observer, progress) -> list[EpisodeResult]:
    n, count, batch = platoon.followers, platoon.count, platoon.batch
    views, size = batch.views, batch.size
    if observer is not None:
        observer.on_reset(batch.infos()[:n])
    if learned is not None:
        learned.reset(views[0])  # the model's history length; the LSTM state is kept below
        state, start = None, torch.ones(size)
    else:
        for player, view in zip(players, views):
            player.reset(view)
        shared = all(isinstance(p, ModelPlayer) and p.batch_key == players[0].batch_key for p in players)
        groups, rest = _row_groups(players)
    stop = stop_in_force()
    dt = batch.params.dt
    abs_sum, square_sum, peak, regret = np.zeros(size), np.zeros(size), np.zeros(size), np.zeros(size)
    results: list[EpisodeResult | None] = [None] * count
    alive = np.ones(count, dtype=bool)  # the strings still playing
    playing, everyone = np.arange(size), True  # their pairs; everyone: all pairs (then basic indexing)
    on = np.ones(size, dtype=bool)  # the pairs of the strings still playing
    idle = Defence(np.full(N_SENSORS, 1.0 / N_SENSORS))  # the move of an ended string's pairs
    while alive.any():
        if stop is not None:
            stop.check("evaluation")
        rows, observed = (slice(None), None) if everyone else (playing, playing)
        if learned is not None:
            actions, state = learned.forward(batch.observe("defender", learned.steps, observed), state, start)
            start = torch.zeros(len(actions))
            if learned.table is None:  # a continuous policy's actions go to the batch whole (one softmax: game_move's map)
                moves = actions
                if not everyone:
                    moves = np.zeros((size, actions.shape[1]), dtype=actions.dtype)
                    moves[playing] = actions
            else:
                moves = [idle] * size
                for i, a in zip(playing.tolist(), actions):
                    moves[i] = learned.game_move(views[i], a)
        elif shared:
            moves = [idle] * size
            acting = [players[i] for i in playing.tolist()]
            for i, move in zip(playing.tolist(), ModelPlayer.act_batched(acting, [views[i] for i in playing.tolist()],
                                                                         batch.observe("defender", acting[0].steps, observed))):
                moves[i] = move
        else:
            weights = np.empty((size, N_SENSORS))  # a fresh array: the batch keeps it as this step's weights
            if not everyone:
                weights[~on] = idle.weights
            for player, group in groups:
                group = group if everyone else group[on[group]]
                if len(group):
                    weights[group] = player.act(RowsView(batch, group)).weights
            moves = Defence(weights)
            if len(rest):
                moves = [Defence(w) for w in weights]
                for i in (rest if everyone else rest[on[rest]]).tolist():
                    moves[i] = players[i].act(views[i])
        _, _, _, _, infos = platoon.step(moves)
        deviation = batch.deviation
        played = deviation[rows]
        magnitude = np.abs(played)
        abs_sum[rows] += magnitude
        square_sum[rows] += played**2
        peak[rows] = np.maximum(peak[rows], magnitude)
        regret[rows] += theory.regret(played)
        crashed = batch.crashed
        ended = alive & (crashed.reshape(count, n).any(axis=1) | (batch.step_count[::n] >= batch.max_steps))
        if observer is not None:
            observer.on_step(infos[:n], bool(ended[0]))
        if progress is not None:
            progress(int(ended.sum()))
        if not ended.any():
            continue
        alive &= ~ended
        on = np.repeat(alive, n)
        batch.retire(np.flatnonzero(np.repeat(ended, n)))
        still = on[playing]  # which of the pairs played on play on
        playing, everyone = playing[still], False
        if learned is not None and state is not None:  # the LSTM state of the pairs that play on
            keep = torch.as_tensor(still)
            state, start = tuple(s[:, keep] for s in state), torch.zeros(len(playing))
        for j in np.flatnonzero(ended).tolist():
            defender_name, attacker_name, _, seed = jobs[j]
            lo, hi = j * n, (j + 1) * n
            steps = int(batch.step_count[lo])
            if n == 1:
                results[j] = EpisodeResult(defender_name, attacker_name, seed, steps, abs_sum[lo] / steps,
                                           abs(float(deviation[lo])), regret[lo] / steps, bool(crashed[lo]))
                continue
            stability = string_stability(abs_sum[lo:hi], square_sum[lo:hi], peak[lo:hi], steps)
            hit = np.flatnonzero(crashed[lo:hi])
            results[j] = PlatoonEpisodeResult(
                defender_name, attacker_name, seed, steps,
                mean_abs_deviation=float(np.mean(stability["follower_mean_abs_deviation"])),
                final_abs_deviation=float(np.max(np.abs(deviation[lo:hi]))),
                mean_regret=float(np.mean(regret[lo:hi] / steps)),
                collided=len(hit) > 0,
                follower_mean_regret=(regret[lo:hi] / steps).tolist(),
                first_collision_time=float(steps * dt) if len(hit) else None,
                first_collision_follower=int(hit[0]) + 1 if len(hit) else None,
                **stability,
            )
    return results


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
        return run_pairs(scenario, [(defender.name, None, a, attacker, s) for a, attacker, s in jobs], progress, learned=defender)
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
    stop = stop_in_force()
    try:
        while alive.any():
            if stop is not None:
                stop.check("evaluation")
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


#: One episode of :func:`run_pairs`: (defender name, defender factory, attacker name, attacker factory, seed).
PairJob = tuple[str, "Callable[[], Player] | None", str, Callable[[], Player], int]


def run_pairs(
    scenario: ScenarioConfig,
    jobs: list[PairJob],
    progress: Callable[[int], None] | None = None,
    learned: ModelPlayer | None = None,
) -> list[EpisodeResult]:
    """The episodes ``jobs`` as the pairs of one batched engine (hwattack.envs.batched: FollowEnv's
    step for arrays, step for step the same episodes as :func:`run_episode`; a test checks it), or
    for a platoon (scenario.platoon.followers = N > 1) as N chained pairs each, the defender on
    every follower: one numpy step for all of them (:func:`play_batch`). A scripted defender (a
    job's factory) acts per pair, a fresh one on each; a ``learned`` one plays every job (the
    factories unused) with one batched policy forward per step, keeping an LSTM state per pair. No
    observer: a watched pair's episode plays on a FollowEnv, a watched platoon's on
    :func:`run_platoon_episode`."""
    if not jobs:
        return []
    platoon = Platoon(scenario, "defender", count=len(jobs))
    players = None if learned is not None else [factory() for _, factory, *_ in jobs for _ in range(platoon.followers)]
    return play_batch(platoon, [(d, a, attacker, s) for d, _, a, attacker, s in jobs], players, learned, progress=progress)


def evaluate_batched(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeResult]:
    """A learned defender against each attacker on ``episodes`` seeded episodes (seeds seed, seed+1,
    ...), in lockstep (:func:`run_lockstep`): a pair's, or a platoon's, all in one batch."""
    jobs = [(name, a, seed + i) for name, a in attackers.items() for i in range(episodes)]
    return run_lockstep(scenario, defender, jobs, progress=progress)


def mean_abs_deviation_batched(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
) -> dict[str, float]:
    """Mean |deviation| of a learned defender against each attacker (:func:`evaluate_batched`):
    validation during training calls it."""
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
    benchmark: with ``batched``, the episodes of every scripted defender are the pairs of one
    batched engine (:func:`run_pairs`) and each learned defender plays all its episodes as another
    (one policy forward per step), else one by one on a FollowEnv, as do episodes with an observer
    (``observe``) and what the engine does not play. A platoon (scenario.platoon.followers > 1)
    plays every defender on every follower, always batched, with no observer. ``progress(n)``
    hears n episodes that end (from the batched engine at every step, n >= 0)."""
    platoon = scenario.platoon.followers > 1
    if platoon:
        check_batchable(scenario)
        if observe is not None:
            raise ValueError("evaluate: episode observers (recordings, traces) watch one pair, not a platoon")
    batched = batched or platoon
    results: dict[tuple[str, str, int], EpisodeResult] = {}
    scripted: list[PairJob] = []  # the scripted defenders' episodes: one batch after the loop
    env = None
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
                scripted += [(defender_name, defender_factory, a, attackers[a], seed + i) for a in attackers for i in range(episodes)]
                continue
            if env is None:
                env = make_eval_env(scenario)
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
        for (d, _, a, _, s), res in zip(scripted, run_pairs(scenario, scripted, progress)):
            results[a, d, s] = res
    finally:
        if env is not None:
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
