"""The platoon benchmark: a trained shared defender against the oracle and the baselines on
held-out episodes, string stability under a beacon attack, and what a platoon step costs.

    python benchmarks/platoon.py RUN_DIR [RUN_DIR ...]    # run folders of `hwattack train --scenario platoon`
    python benchmarks/platoon.py --cost                   # a platoon step (N = 8) / a follow step, and training, side by side
    python benchmarks/platoon.py --train-cost             # hwattack's training of both scenarios, validation included

Every cell plays --episodes (default 20) seeded episodes from seed 2,000,000 (used neither in
training nor in a run's own evaluation); every defender plays the same episodes. The attacks: a full
bias on the first follower's beacon (the leader's transmitter), +tau and -tau, and none.
Targets: under the beacon attack the learned defender's amplification ratio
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
    parser.add_argument("--beyond", action="store_true",
                        help="attacks outside the targets instead: camera+radar and switching on follower 1, "
                             "a beacon bias on follower 3 (the second follower's transmitter)")
    parser.add_argument("--followers", type=int, default=8, help="--cost: the platoon's length")
    parser.add_argument("--steps", type=int, default=3000, help="--cost: steps per measurement")
    parser.add_argument("--train-steps", type=int, default=16384, help="--cost: env steps of each training measurement (0: none)")
    parser.add_argument("--train-cost", action="store_true",
                        help="time hwattack's training (validation included) of follow and platoon on one budget")
    parser.add_argument("--timesteps", type=int, default=20_000, help="--train-cost: the budget (hwattack train --timesteps)")
    parser.add_argument("--repeats", type=int, default=2, help="--train-cost: runs of each scenario, interleaved; the best counts")
    parser.add_argument("--seed", type=int, default=1, help="--train-cost: the training seed")
    args = parser.parse_args()
    from hwattack.compute import use_one_thread

    use_one_thread()
    if args.cost:
        cost(args.followers, args.steps, args.train_steps)
    if args.train_cost:
        train_cost(args.timesteps, args.repeats, args.seed)
    baselines: dict[str, list] = {}  # the baselines' rows per scenario: the same episodes for every run
    for run in args.runs:
        (beyond if args.beyond else quality)(run, args.episodes, baselines)


def quality(run: Path, episodes: int, baseline_cache: dict) -> None:
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import model_factory, spec_factories
    from hwattack.runs import RunFolder, atomic_write_json
    from hwattack.training import load_run_model

    cfg = RunFolder.open(run).config()
    model = load_run_model(run, cfg, "defender")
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
    print("| attack | defender | mean abs dev per follower (m) | amplification | downstream ratio | peak (m) | collisions |")
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        per = " / ".join(f"{v:.3g}" for v in r.follower_mean_abs_deviation)
        print(f"| {r.attacker} | {r.defender} | {per} | {r.amplification:.3g} | {r.downstream_ratio:.3g} | "
              f"{r.peak_abs_deviation:.3g} | {r.collision_rate:.2g} |", flush=True)
    for name, (value, bound) in result["targets"].items():
        print(f"- {name}: {value:.3g} (target <= {bound:g}){'' if value <= bound else ': not met'}")


def beyond(run: Path, episodes: int, baseline_cache: dict) -> None:
    """The learned defender beside the baselines under attacks outside the targets (and outside its
    training's threat model for the follower-3 cell): written to RUN_DIR/platoon_beyond.json."""
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import model_factory, spec_factories
    from hwattack.runs import RunFolder, atomic_write_json
    from hwattack.training import load_run_model

    cfg = RunFolder.open(run).config()
    model = load_run_model(run, cfg, "defender")
    start = time.perf_counter()
    rows = []
    n = cfg.scenario.platoon.followers
    cells = [("camera+radar +tau, follower 1", [1], "constant:camera+radar"), ("switching, follower 1", [1], "switching"),
             (f"beacon +tau, follower {min(3, n)}", [min(3, n)], "constant:beacon")]
    for label, attacked, spec in cells:
        sc = cfg.scenario.model_copy(update={"platoon": cfg.scenario.platoon.model_copy(update={"attacked": attacked})})
        attackers = spec_factories([spec], "attacker")
        key = sc.model_dump_json() + spec + str(episodes)
        if key not in baseline_cache:
            baseline_cache[key] = summarize(evaluate(sc, spec_factories(BASELINES, "defender"), attackers, episodes, seeds.DEFENDER_QUALITY))
        learned = summarize(evaluate(sc, {"learned": model_factory(model, "defender")}, attackers, episodes, seeds.DEFENDER_QUALITY))
        for r in learned + baseline_cache[key]:
            r = dataclasses.replace(r, attacker=label)
            rows.append(r)
    atomic_write_json(run / "platoon_beyond.json", {"run": str(run), "episodes": episodes, "seconds": round(time.perf_counter() - start, 1),
                                                    "cells": [r.__dict__ for r in rows]})
    print(f"\n{run}: beyond the targets, {episodes} episodes per cell")
    print("| attack | defender | mean abs dev per follower (m) | amplification | collisions |")
    print("|---|---|---|---:|---:|")
    for r in rows:
        per = " / ".join(f"{v:.3g}" for v in r.follower_mean_abs_deviation)
        print(f"| {r.attacker} | {r.defender} | {per} | {r.amplification:.3g} | {r.collision_rate:.2g} |", flush=True)


def cost(followers: int, steps: int, train_steps: int = 0, repeats: int = 3) -> None:
    """Steps per second of a follow pair (FollowEnv.step) and of a platoon of ``followers``
    (BatchedPairs.step), interleaved, best of ``repeats``; inverse variance on every follower, a
    constant beacon bias on the first."""
    from hwattack.config import ScenarioConfig
    from hwattack.envs.platoon import Platoon
    from hwattack.evaluation import make_eval_env
    from hwattack.players import spec_factory

    def pair_rate() -> float:
        env = make_eval_env(ScenarioConfig(duration=10_000.0))
        env.set_opponents([spec_factory("constant:beacon", "attacker")])
        env.reset(seed=0)
        defender = spec_factory("inverse_variance", "defender")()
        defender.reset(env)
        start = time.perf_counter()
        for _ in range(steps):
            env.step(defender.act(env))
        return steps / (time.perf_counter() - start)

    def platoon_rate() -> float:
        chain = Platoon(ScenarioConfig(duration=10_000.0, platoon={"followers": followers}))
        chain.set_attackers([spec_factory("constant:beacon", "attacker")])
        chain.reset(0)
        defenders = [spec_factory("inverse_variance", "defender")() for _ in chain.pairs]
        for d, pair in zip(defenders, chain.pairs):
            d.reset(pair)
        start = time.perf_counter()
        for _ in range(steps):
            chain.step([d.act(p) for d, p in zip(defenders, chain.pairs)])
        return steps / (time.perf_counter() - start)

    def training_rate(scenario: str) -> float:
        """RecurrentPPO's defaults learning the defender's warm-up pool, env steps (one per follower) per second."""
        from hwattack.config import resolve_train_config
        from hwattack.training import build_model, make_role_env, scripted, set_pool

        cfg = resolve_train_config(scenario, None, ["recording.enabled=false"])
        env = make_role_env(cfg, "defender", cfg.defender.n_envs, 0)
        set_pool(env, scripted(cfg.schedule.warmup_pool))
        model = build_model(cfg.defender.algo, cfg.defender.hyperparams, env, 0, None)
        start = time.perf_counter()
        model.learn(train_steps)
        return model.num_timesteps / (time.perf_counter() - start)

    best = {"pair": 0.0, "platoon": 0.0, "train follow": 0.0, "train platoon": 0.0}
    for _ in range(repeats):
        best["pair"] = max(best["pair"], pair_rate())
        best["platoon"] = max(best["platoon"], platoon_rate())
        if train_steps:
            best["train follow"] = max(best["train follow"], training_rate("follow"))
            best["train platoon"] = max(best["train platoon"], training_rate("platoon"))
    ratio = best["pair"] / best["platoon"]
    print(f"follow step: {best['pair']:,.0f} steps/s; platoon of {followers}: {best['platoon']:,.0f} steps/s "
          f"({best['platoon'] * followers:,.0f} follower-steps/s); a platoon step costs {ratio:.2f} follow steps (target <= 3)")
    if train_steps:
        print(f"training (RecurrentPPO defaults, {train_steps} env steps, best of {repeats}): follow {best['train follow']:,.0f} "
              f"env-steps/s, platoon of 4 {best['train platoon']:,.0f} follower-steps/s "
              f"({best['train platoon'] / best['train follow']:.2f} of the pair's; target >= 1)")


def train_cost(timesteps: int, repeats: int, seed: int) -> None:
    """``hwattack train``'s training of ``follow`` and of ``platoon`` on the same ``--timesteps``
    budget and seed (the schedule scaled by scale_schedule, validation and its reference included;
    no recording, no final evaluation), interleaved, best of ``repeats``. Follow's throughput is in
    env steps per second; the platoon's in follower-steps per second: a defender step is one
    follower's, an attacker step (its view drives a whole platoon) counts N. Prints both, the
    defender phases' rates and the ratio (target >= 0.8). Every run computes its own validation
    reference, as a fresh ``hwattack train`` process does."""
    import tempfile

    from hwattack import training
    from hwattack.config import resolve_train_config

    def run(scenario: str) -> dict:
        cfg = training.scale_schedule(resolve_train_config(scenario, None, ["recording.enabled=false"]), timesteps)
        cfg.seed = seed
        training._VALIDATION_REFERENCE.clear()
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            result = training.train(cfg, Path(tmp), seed, log=lambda line: None)
            seconds = time.perf_counter() - start
        n = cfg.scenario.platoon.followers
        steps = sum(p["steps"] * (n if p["role"] == "attacker" else 1) for p in result.phases)
        phases = {t["phase"]: t for t in result.timings}
        return {"seconds": seconds, "steps": steps, "rate": steps / seconds, "phases": phases}

    best: dict[str, dict] = {}
    for _ in range(repeats):
        for scenario in ("follow", "platoon"):
            out = run(scenario)
            if scenario not in best or out["seconds"] < best[scenario]["seconds"]:
                best[scenario] = out
    follow, platoon = best["follow"], best["platoon"]
    print(f"training on --timesteps {timesteps} (seed {seed}, validation included, best of {repeats}):")
    for name, unit in (("follow", "env steps"), ("platoon", "follower-steps")):
        r = best[name]
        rounds = ", ".join(f"{p} {t['seconds']:.1f} s ({t['env_steps_per_s']} env-steps/s)"
                           for p, t in r["phases"].items() if "defender" in p)
        print(f"  {name}: {r['steps']} {unit} in {r['seconds']:.1f} s, {r['rate']:,.0f}/s; {rounds}")
    print(f"platoon follower-steps/s / follow env-steps/s: {platoon['rate'] / follow['rate']:.2f} (target >= 0.8); "
          f"the same schedule's wall time, follow / platoon: {follow['seconds'] / platoon['seconds']:.2f}")


if __name__ == "__main__":
    main()
