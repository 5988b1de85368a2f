"""The platoon benchmark: a trained shared defender against the oracle and the baselines on
held-out episodes, string stability under a beacon attack, and what a platoon step costs.

    python benchmarks/platoon.py RUN_DIR [RUN_DIR ...]    # run folders of `hwattack train --scenario platoon`
    python benchmarks/platoon.py --cost                   # a platoon step (N = 8) / a follow step, side by side

Every cell plays --episodes (default 20) seeded episodes from seed 2,000,000 (used neither in
training nor in a run's own evaluation); every defender plays the same episodes. The attacks: a full
bias on the first follower's beacon (the leader's transmitter), +tau and -tau, and none.
Targets (the platoon issue): under the beacon attack the learned defender's amplification ratio
max_k ||delta_k||_2 / ||delta_1||_2 <= 1.0, every follower's mean |deviation| <= 1.5x the oracle's,
no collision. Results go to RUN_DIR/platoon.json (atomically) and the table to stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from hwattack import seeds

BASELINES = ["oracle", "inverse_variance", "median", "kalman_gated"]
RESULTS = "platoon.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--cost", action="store_true", help="time a platoon step against a follow step")
    parser.add_argument("--followers", type=int, default=8, help="--cost: the platoon's length")
    parser.add_argument("--steps", type=int, default=3000, help="--cost: steps per measurement")
    args = parser.parse_args()
    from hwattack.compute import use_one_thread

    use_one_thread()
    if args.cost:
        cost(args.followers, args.steps)
    baselines: dict[str, list] = {}  # the baselines' rows per scenario: the same episodes for every run
    for run in args.runs:
        quality(run, args.episodes, baselines)


def quality(run: Path, episodes: int, baseline_cache: dict) -> None:
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import model_factory, spec_factories
    from hwattack.runs import RunFolder, atomic_write_json
    from hwattack.training import load_model

    cfg = RunFolder.open(run).config()
    model = load_model(cfg.defender.algo, run / "defender.zip")
    start = time.perf_counter()
    rows = []
    for sign in (1, -1):
        attack = cfg.scenario.attack.model_copy(update={"sign": sign})
        sc = cfg.scenario.model_copy(update={"attack": attack})
        attackers = spec_factories(["constant:beacon"] + (["none"] if sign == 1 else []), "attacker")
        key = sc.model_dump_json() + str(episodes)
        if key not in baseline_cache:
            baseline_cache[key] = summarize(evaluate(sc, spec_factories(BASELINES, "defender"), attackers, episodes, seeds.DEFENDER_QUALITY))
        learned = summarize(evaluate(sc, {"learned": model_factory(model, "defender")}, attackers, episodes, seeds.DEFENDER_QUALITY))
        for attacker in attackers:
            for r in [r for r in learned + baseline_cache[key] if r.attacker == attacker]:
                r = dataclasses.replace(r)
                if r.attacker == "constant:beacon":
                    r.attacker = f"beacon {'+' if sign > 0 else '-'}tau"
                rows.append(r)
    cells = {(r.attacker, r.defender): r for r in rows}
    beacon = [a for a in dict.fromkeys(r.attacker for r in rows) if a.startswith("beacon")]
    worst_ratio = max(max(np.array(cells[a, "learned"].follower_mean_abs_deviation) / np.array(cells[a, "oracle"].follower_mean_abs_deviation))
                      for a in beacon)
    result = {
        "run": str(run), "episodes": episodes, "followers": cfg.scenario.platoon.followers, "seconds": round(time.perf_counter() - start, 1),
        "cells": [r.__dict__ for r in rows],
        "targets": {
            "amplification (learned, beacon attack, worst sign)": [max(cells[a, "learned"].amplification for a in beacon), 1.0],
            "worst follower: learned / oracle mean |deviation| (beacon attack)": [float(worst_ratio), 1.5],
            "learned collision rate": [max(r.collision_rate for r in rows if r.defender == "learned"), 0.0],
        },
    }
    atomic_write_json(run / RESULTS, result)
    print(f"\n{run}: {episodes} episodes per cell, {result['seconds']} s")
    print("| attack | defender | mean abs dev per follower (m) | amplification | peak (m) | collisions |")
    print("|---|---|---|---:|---:|---:|")
    for r in rows:
        per = " / ".join(f"{v:.3g}" for v in r.follower_mean_abs_deviation)
        print(f"| {r.attacker} | {r.defender} | {per} | {r.amplification:.3g} | {r.peak_abs_deviation:.3g} | {r.collision_rate:.2g} |")
    for name, (value, bound) in result["targets"].items():
        print(f"- {name}: {value:.3g} (target <= {bound:g}){'' if value <= bound else ': not met'}")


def cost(followers: int, steps: int, repeats: int = 3) -> None:
    """Env steps per second of a follow pair and of a platoon of ``followers`` (inverse variance on
    every follower, a constant beacon bias), interleaved, best of ``repeats``."""
    from hwattack.config import ScenarioConfig
    from hwattack.envs.platoon import Platoon
    from hwattack.players import spec_factory
    from hwattack.envs.pairs import step_pairs

    def rate(n: int) -> float:
        chain = Platoon(ScenarioConfig(duration=10_000.0, platoon={"followers": n}))
        chain.set_attackers([spec_factory("constant:beacon", "attacker")])
        chain.reset(0)
        defenders = [spec_factory("inverse_variance", "defender")() for _ in chain.pairs]
        for d, pair in zip(defenders, chain.pairs):
            d.reset(pair)
        start = time.perf_counter()
        for _ in range(steps):
            step_pairs(chain.pairs, [d.act(p) for d, p in zip(defenders, chain.pairs)])
        return steps / (time.perf_counter() - start)

    best = {1: 0.0, followers: 0.0}
    for _ in range(repeats):
        for n in best:
            best[n] = max(best[n], rate(n))
    ratio = best[1] / best[followers]
    print(f"follow step: {best[1]:,.0f} steps/s; platoon of {followers}: {best[followers]:,.0f} steps/s "
          f"({best[followers] * followers:,.0f} follower-steps/s); a platoon step costs {ratio:.2f} follow steps (target <= 3)")


if __name__ == "__main__":
    main()
