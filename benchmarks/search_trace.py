"""What the search's strongest attack does to a defender, step by step: replays the attack that
`benchmarks/defender_quality.py RUN` found (saved in RUN/defender_quality.json) against the run's
defender and prints, at each moment the attack changes (a sign flip, an onset), the defender's
weight on the sensors it attacks and the |deviation| over the seconds after it.

    python benchmarks/search_trace.py RUN_DIR                    # the beacon threat's search attack
    python benchmarks/search_trace.py RUN_DIR --threat switching --episodes 3 --seconds 8
    python benchmarks/search_trace.py RUN_DIR --threat switching --member ppo   # a learned attacker of the scan

With --member, the scan's learned attacker of that name is trained again (the benchmark's seed,
steps and threat model: the same attacker on the same CPU) and its play is summarised instead:
per sensor, the share of steps it attacks and its mean injection in tau, beside the defender's
mean weights.

Episodes are the benchmark's held-out ones (its --eval-seed on, 2,000,000 by default). The same
attack held at its first value (a constant bias) is played beside it, so that what the changes
cost shows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hwattack import game


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--threat", default="beacon", help="a threat model the benchmark searched (beacon, switching)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0, help="how long after each change to show")
    parser.add_argument("--changes", type=int, default=3, help="changes shown per episode")
    parser.add_argument("--member", help="a learned member of the benchmark's scan (e.g. ppo) instead of the search")
    args = parser.parse_args()

    from hwattack.compute import use_one_thread
    from hwattack.evaluation import TraceObserver, make_eval_env, run_episode
    from hwattack.players import ModelPlayer
    from hwattack.runs import RunFolder
    from hwattack.search import describe, wave_attack
    from hwattack.training import load_run_model

    use_one_thread()
    results = args.run / "defender_quality.json"
    if not results.is_file():
        sys.exit(f"error: {results} not found; run `python benchmarks/defender_quality.py {args.run}` first")
    saved = json.loads(results.read_text())
    if args.member is not None:
        return trace_member(args, saved)
    search = saved.get("search") or {}
    if args.threat not in search:
        sys.exit(f"error: no search attack for threat {args.threat!r} in {results}; searched: {sorted(search)}")
    params = search[args.threat]["params"]
    cfg = RunFolder.open(args.run).config()
    defender = ModelPlayer(load_run_model(args.run, cfg, "defender"), "defender")
    env = make_eval_env(cfg.scenario)
    dt = cfg.scenario.dt
    print(f"{args.run}: {describe(params)} ({args.threat} threat)")
    for label, attack in (("the attack", params), ("held at its start", dict(params, wave="constant"))):
        for episode in range(args.episodes):
            trace = TraceObserver()
            result = run_episode(env, defender, lambda p=attack: wave_attack(p), saved["eval_seed"] + episode, trace)
            rows = trace.arrays()
            injected, weights, deviation = rows["attack"][1:], rows["weights"][1:], np.abs(rows["deviation"][1:])
            attacked = np.flatnonzero(np.abs(injected).max(axis=0) > 0)
            print(f"  {label}, episode {episode}: mean |deviation| {result.mean_abs_deviation:.3f} m")
            if label != "the attack":
                continue
            changes = np.flatnonzero(np.any(np.sign(injected[1:]) != np.sign(injected[:-1]), axis=1)) + 1
            every = max(1, int(round(1.0 / dt)))
            for step in changes[: args.changes]:
                window = slice(max(0, step - every), min(len(deviation), step + int(args.seconds / dt)), every)
                shown = ", ".join(f"{game.SENSORS[k]} {_row(weights[window, k])}" for k in attacked)
                print(f"    change at {step * dt:.1f} s, once a second from 1 s before: weight {shown}; "
                      f"|deviation| {_row(deviation[window])} m")


def trace_member(args, saved: dict) -> None:
    """Train the scan's ``args.member`` again, as defender_quality.py did, and summarise its play."""
    from hwattack.evaluation import TraceObserver, make_eval_env, run_episode
    from hwattack.players import ModelPlayer, model_factory
    from hwattack.runs import RunFolder
    from defender_quality import scan_seed
    from hwattack.scan import member_config, member_seed, parse_member
    from hwattack.training import best_response_config, load_run_model, train_best_response

    names = [parse_member(m).name for m in saved.get("scan") or []]
    member = parse_member(args.member)
    if member.name not in names:
        sys.exit(f"error: {args.member!r} is not a learned member of this run's scan; its members: {names}")
    if args.threat not in saved.get("strongest", {}):
        sys.exit(f"error: no scan for threat {args.threat!r} in {args.run}; scanned: {sorted(saved.get('strongest', {}))}")
    cfg = RunFolder.open(args.run).config()
    model = load_run_model(args.run, cfg, "defender")
    br_cfg = best_response_config(cfg, args.threat)
    seed = member_seed(scan_seed(saved["eval_seed"], args.threat), names.index(member.name))  # as the benchmark trained it
    attacker = train_best_response(member_config(br_cfg, member), model_factory(model, "defender"), saved["br_steps"], seed, seed + 1)
    tau = np.array([br_cfg.scenario.attack.tau[s] for s in game.SENSORS])
    env = make_eval_env(br_cfg.scenario)
    print(f"{args.run}: best response {member.name} (seed {seed}, {saved['br_steps']} steps, {args.threat} threat)")
    print(f"  sensors {', '.join(game.SENSORS)}")
    for episode in range(args.episodes):
        trace = TraceObserver()
        result = run_episode(env, ModelPlayer(model, "defender"), model_factory(attacker, "attacker", member.name),
                             saved["eval_seed"] + episode, trace)
        rows = trace.arrays()
        injected, weights = rows["attack"][1:] / tau, rows["weights"][1:]
        print(f"  episode {episode}: mean |deviation| {result.mean_abs_deviation:.3f} m; share of steps attacked "
              f"{_row((np.abs(injected) > 1e-9).mean(axis=0))}; mean injection (tau) {_row(injected.mean(axis=0))}; "
              f"the defender's mean weights {_row(weights.mean(axis=0))}")


def _row(values) -> str:
    return " ".join(f"{v:.2f}" for v in values)


if __name__ == "__main__":
    main()
