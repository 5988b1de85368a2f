"""Seeded evaluation of defenders against attackers, and the table that reports it.

Every (defender, attacker) cell plays the same episode seeds (evaluation.seed, seed+1, ...), which
are kept apart from the training seeds. Metrics are computed from the env's own ``info``.
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass
from typing import Callable, Iterable, Protocol

import numpy as np
import torch

from hwattack.config import ScenarioConfig
from hwattack.envs.follow import FollowEnv
from hwattack.players import ModelPlayer, Player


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
class CellSummary:
    defender: str
    attacker: str
    episodes: int
    mean_abs_deviation: float
    final_abs_deviation: float
    mean_regret: float
    collision_rate: float


def make_eval_env(scenario: ScenarioConfig) -> FollowEnv:
    return FollowEnv(config={**scenario.model_dump(), "player": "defender", "opponent": "none"})


class EpisodeObserver(Protocol):
    """Sees every reset and step of an evaluation episode (e.g. a recorder)."""

    def on_reset(self, info: dict) -> None: ...

    def on_step(self, info: dict, done: bool) -> None: ...


def run_episode(
    env: FollowEnv,
    defender: Player,
    attacker: Callable[[], Player],
    seed: int,
    observer: EpisodeObserver | None = None,
) -> EpisodeResult:
    env.set_opponents([attacker])
    _, info = env.reset(seed=seed)
    if observer is not None:
        observer.on_reset(info)
    defender.reset(env)
    abs_dev_sum = regret_sum = 0.0
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(defender.act(env))
        abs_dev_sum += abs(info["deviation"])
        regret_sum += info["regret"]
        done = terminated or truncated
        if observer is not None:
            observer.on_step(info, done)
    n = env.step_count
    return EpisodeResult(
        defender=defender.name,
        attacker=env.opponent.name,
        seed=seed,
        steps=n,
        mean_abs_deviation=abs_dev_sum / n,
        final_abs_deviation=abs(info["deviation"]),
        mean_regret=regret_sum / n,
        collided=bool(info["crashed"]),
    )


def evaluate_batched(
    scenario: ScenarioConfig,
    defender: ModelPlayer,
    attackers: dict[str, Callable[[], Player]],
    episodes: int,
    seed: int,
) -> list[EpisodeResult]:
    """A learned defender against each attacker on ``episodes`` seeded episodes, all of them played in
    lockstep with one batched policy forward per step: the same episodes as :func:`evaluate` (one env
    per episode, seeds seed, seed+1, ...; a test checks it), at a fraction of its cost. Finished
    episodes stop stepping."""
    jobs = [(name, seed + i) for name in attackers for i in range(episodes)]
    envs = [make_eval_env(scenario) for _ in jobs]
    steps = None
    for env, (name, episode_seed) in zip(envs, jobs):
        env.set_opponents([attackers[name]])
        env.reset(seed=episode_seed)
        defender.reset(env)  # the model's history length; the batch keeps the LSTM state below
        steps = defender.steps
    abs_dev, regret = np.zeros(len(jobs)), np.zeros(len(jobs))
    results: list[EpisodeResult | None] = [None] * len(jobs)
    alive = np.ones(len(jobs), dtype=bool)
    state, start = None, torch.ones(len(jobs))
    obs = np.stack([env.observe("defender", steps) for env in envs])
    while alive.any():
        actions, state = defender.forward(obs, state, start)
        start = torch.zeros(len(jobs))
        for i in np.flatnonzero(alive):
            env = envs[i]
            _, _, terminated, truncated, info = env.step(defender.game_move(env, actions[i]))
            abs_dev[i] += abs(info["deviation"])
            regret[i] += info["regret"]
            if terminated or truncated:
                alive[i] = False
                n = env.step_count
                results[i] = EpisodeResult(defender.name, jobs[i][0], jobs[i][1], n, abs_dev[i] / n,
                                           abs(info["deviation"]), regret[i] / n, bool(info["crashed"]))
            else:
                obs[i] = env.observe("defender", steps)
    for env in envs:
        env.close()
    return results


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
) -> list[EpisodeResult]:
    """Play every defender against every attacker on ``episodes`` seeded episodes."""
    env = make_eval_env(scenario)
    results = []
    for attacker_name, attacker in attackers.items():
        for defender_name, defender_factory in defenders.items():
            for i in range(episodes):
                defender = defender_factory()
                defender.name = defender_name
                res = run_episode(env, defender, attacker, seed + i)
                res.attacker = attacker_name
                results.append(res)
                if progress is not None:
                    progress(1)
    env.close()
    return results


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
            )
        )
    return out


COLUMNS = (
    ("attacker", "attacker"),
    ("defender", "defender"),
    ("episodes", "episodes"),
    ("mean_abs_deviation", "mean abs dev (m)"),
    ("final_abs_deviation", "final abs dev (m)"),
    ("mean_regret", "mean regret (m^2)"),
    ("collision_rate", "collisions"),
)


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def to_markdown(rows: list[CellSummary], caption: str = "") -> str:
    header = "| " + " | ".join(title for _, title in COLUMNS) + " |"
    rule = "|" + "|".join("---" if k in ("attacker", "defender") else "---:" for k, _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(getattr(r, k)) for k, _ in COLUMNS) + " |" for r in rows]
    text = "\n".join([header, rule, *body]) + "\n"
    return (caption + "\n\n" + text) if caption else text


def to_csv(rows: list[CellSummary]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[k for k, _ in COLUMNS])
    writer.writeheader()
    for r in rows:
        writer.writerow({k: getattr(r, k) for k, _ in COLUMNS})
    return buf.getvalue()


def to_rich_table(rows: list[CellSummary], title: str = ""):
    from rich.table import Table

    table = Table(title=title or None, show_lines=False)
    for key, name in COLUMNS:
        table.add_column(name, justify="left" if key in ("attacker", "defender") else "right")
    previous = None
    for r in rows:
        if previous is not None and r.attacker != previous:
            table.add_section()
        previous = r.attacker
        table.add_row(*(_fmt(getattr(r, k)) for k, _ in COLUMNS))
    return table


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
    from rich.table import Table

    table = Table(title=title or None, caption=SUMMARY_LEGEND, caption_justify="left")
    for key in rows[0]:
        table.add_column(key, justify="left" if key in ("attack", "best baseline") else "right")
    for r in rows:
        table.add_row(*(_fmt(v) for v in r.values()))
    return table


def as_dicts(rows) -> list[dict]:
    return [asdict(r) for r in rows]
