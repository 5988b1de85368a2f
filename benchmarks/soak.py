"""Soak test: many env steps (optionally with a learned opponent) while sampling memory.

    python benchmarks/soak.py                      # 10^6 steps of hwattack/follow-v0, baselines
    python benchmarks/soak.py --steps 200000 --every 20000

Plays the defender's view with the inverse-variance baseline against a pool of scripted attackers
(resets included), and samples the resident set size (RSS, from /proc/self/statm) and the Python
heap (tracemalloc, with --trace-heap) every --every steps. The last lines print the growth between the first sample
after warm-up and the last one; it should stay flat.
"""

from __future__ import annotations

import argparse
import os
import time
import tracemalloc

import numpy as np


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--every", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trace-heap", action="store_true", help="also trace the Python heap (about 4x slower)")
    args = parser.parse_args()

    from hwattack.envs.follow import FollowEnv
    from hwattack.players import make_player, spec_factories

    env = FollowEnv()
    specs = ["constant:beacon", "switching", "ramp:beacon", "random", "constant", "none"]
    env.set_opponents(list(spec_factories(specs, "attacker").values()))
    defender = make_player("inverse_variance", "defender")
    if args.trace_heap:
        tracemalloc.start()
    env.reset(seed=args.seed)
    defender.reset(env)
    samples = []
    episodes = 0
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        _, _, terminated, truncated, _ = env.step(defender.act(env))
        if terminated or truncated:
            episodes += 1
            env.reset()
            defender.reset(env)
        if step % args.every == 0:
            heap = tracemalloc.get_traced_memory()[0] if args.trace_heap else float("nan")
            samples.append((step, rss_mib(), heap / 2**20))
            heap_text = f", Python heap {samples[-1][2]:7.2f} MiB" if args.trace_heap else ""
            print(f"step {step:>9}: RSS {samples[-1][1]:8.1f} MiB{heap_text}, "
                  f"{episodes} episodes, {step / (time.perf_counter() - start):.0f} steps/s", flush=True)
    if len(samples) < 2:
        print("too few samples: raise --steps or lower --every")
        return
    first, last = samples[0], samples[-1]
    rss_slope = np.polyfit([s[0] for s in samples], [s[1] for s in samples], 1)[0] * 1e6
    print(f"machine: {os.cpu_count()} cores; seed {args.seed}; {args.steps} steps, {episodes} episodes")
    print(f"RSS growth from step {first[0]} to {last[0]}: {last[1] - first[1]:+.2f} MiB ({last[1] / first[1]:.4f}x); "
          f"fitted slope {rss_slope:+.3f} MiB per 10^6 steps")
    if args.trace_heap:
        print(f"Python heap growth: {last[2] - first[2]:+.3f} MiB")


if __name__ == "__main__":
    main()
