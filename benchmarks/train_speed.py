"""Training speed of the default configuration, end to end, and where the time goes.

    python benchmarks/train_speed.py [--timesteps 40000] [--scenario follow] [--seed 0] [--profile]
                                     [--no-batch-opponents]

Runs the default schedule of `hwattack train --scenario follow` scaled to --timesteps (warm-up,
attacker and defender phases with their embedded opponents, rollouts and PPO updates) in a
temporary run folder without recordings, and prints env-steps/s per phase and overall (target:
>= 1,000 env-steps/s). With --profile the same run happens under cProfile (which slows it) and the
last lines give the share of the time spent in the env step, in embedded learned opponents, in
rollout collection as a whole and in the gradient updates.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=40_000)
    parser.add_argument("--scenario", default="follow")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--top", type=int, default=12, help="rows of the cProfile table")
    parser.add_argument("--profile", action="store_true", help="run under cProfile and say where the time goes")
    parser.add_argument("--no-batch-opponents", action="store_true",
                        help="one policy call per env for embedded learned opponents (the code before GameVecEnv batched them)")
    args = parser.parse_args()

    from hwattack.training import scale_schedule
    from hwattack.config import resolve_train_config
    from hwattack.training import GameVecEnv, train

    GameVecEnv.batch_opponents = not args.no_batch_opponents

    cfg = scale_schedule(resolve_train_config(args.scenario, extra={"recording": {"enabled": False}}), args.timesteps)
    profiler = cProfile.Profile() if args.profile else None
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        if profiler:
            profiler.enable()
        result = train(cfg, Path(tmp), args.seed, log=lambda msg: None)
        if profiler:
            profiler.disable()
        total = time.perf_counter() - start
    steps = sum(p["steps"] for p in result.phases)
    inside = sum(t["seconds"] for t in result.timings)
    note = " (under cProfile)" if profiler else ""
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch threads 1; seed {args.seed}; "
          f"scenario {args.scenario}, schedule scaled to {args.timesteps} steps; "
          f"embedded opponents {'one call per env' if args.no_batch_opponents else 'batched'}")
    if profiler:
        stats = pstats.Stats(profiler)
        stats.sort_stats("tottime").print_stats(args.top)
    for p, t in zip(result.phases, result.timings):
        print(f"{p['phase']:>18}: {p['steps']:7d} steps, {t['env_steps_per_s']:7.0f} env-steps/s{note}")
    print(f"overall: {steps} env steps in {total:.1f} s = {steps / total:.0f} env-steps/s end to end "
          f"({steps / inside:.0f} inside learn){note}; target >= 1000")
    if profiler:
        cumulative: dict[tuple[str, str], float] = {}
        for (filename, _, name), (_, _, _, ct, _) in stats.stats.items():
            key = (Path(filename).name, name)
            cumulative[key] = cumulative.get(key, 0.0) + ct

        def seconds(files: tuple[str, ...], func: str) -> float:
            return sum(v for (f, n), v in cumulative.items() if n == func and f in files)

        rows = [
            ("env step, embedded opponents included", seconds(("follow.py",), "step")
             + seconds(("training.py",), "_play_opponents_batched")),
            ("  of which players acting (learned ones dominate)", seconds(("players.py",), "act")
             + seconds(("players.py",), "act_batched")),
            ("rollout collection (collect_rollouts)", seconds(("ppo_recurrent.py", "on_policy_algorithm.py"), "collect_rollouts")),
            ("gradient updates (train)", seconds(("ppo_recurrent.py", "ppo.py"), "train")),
        ]
        for label, secs in rows:
            print(f"{label:>46}: {secs:7.1f} s  {100 * secs / total:5.1f} % of the run")


if __name__ == "__main__":
    main()
