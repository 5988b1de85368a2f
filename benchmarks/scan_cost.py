"""Where a best-response scan's time goes: each learned member, and the search, timed on its own.

    python benchmarks/scan_cost.py [--defender oracle] [--scenario beacon_only] [--threat beacon]
                                   [--members recurrent-ppo,ppo,ppo:gamma=0.9] [--steps 20000] [--search-trials 32]

Trains each member of the scan (``hwattack compare``'s default: RecurrentPPO, PPO and PPO at
gamma 0.9, attackers of 20,000 env steps, on the attacker's hyperparameters in configs/algos/) against a frozen scripted
defender, then runs the search, and prints the wall time of each and its share of the scan. The
comparison grid runs one scan per learned run and per baseline and seed: this says which member to
make cheaper.
"""

from __future__ import annotations

import argparse
import time

from hwattack import seeds
from hwattack.scan import DEFAULT_MEMBERS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--defender", default="oracle", help="a scripted defender spec (the frozen opponent)")
    parser.add_argument("--scenario", default="beacon_only")
    parser.add_argument("--threat", default="beacon", help="the threat model the attackers are held to")
    parser.add_argument("--members", default=",".join(DEFAULT_MEMBERS), help="scan members, as `hwattack compare --scan`")
    parser.add_argument("--steps", type=int, default=20000, help="env steps per learned member")
    parser.add_argument("--search-trials", type=int, default=32)
    args = parser.parse_args()

    from hwattack.compute import use_one_thread
    from hwattack.config import resolve_train_config
    from hwattack.players import spec_factory
    from hwattack.scan import best_response_scan, parse_members
    from hwattack.training import best_response_config

    use_one_thread()
    cfg = best_response_config(resolve_train_config(args.scenario), args.threat)
    defender = spec_factory(args.defender, "defender")
    seconds: dict[str, float] = {}
    for member in parse_members(args.members):
        started = time.perf_counter()
        best_response_scan(cfg, defender, args.steps, seeds.DEFENDER_QUALITY, [member], search_trials=0)
        seconds[f"{member.name} ({args.steps} steps)"] = time.perf_counter() - started
    if args.search_trials:
        started = time.perf_counter()
        best_response_scan(cfg, defender, args.steps, seeds.DEFENDER_QUALITY, [], search_trials=args.search_trials)
        seconds[f"search ({args.search_trials} proposals)"] = time.perf_counter() - started
    total = sum(seconds.values())
    print(f"scan of {args.defender} on {args.scenario}, threat {args.threat}: {total:.1f} s")
    for name, s in seconds.items():
        print(f"  {name:<32} {s:6.1f} s  {s / total:4.0%}")


if __name__ == "__main__":
    main()
