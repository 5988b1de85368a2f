"""How long a trained defender keeps trusting a sensor after the switching attack moves onto it.

    python benchmarks/switch_lag.py RUN_DIR [--episodes 10] [--seed 2000000] [--attack switching] [--threshold 0.05]

Plays the run's defender against ``--attack`` (``switching`` or ``hopping``) on seeded episodes and,
for every time the attack lands on a sensor, prints the steps until the defender's weight on that
sensor falls below ``--threshold`` and the change in spacing deviation over those steps: it is where
the learned defender loses to the oracle, which drops the sensor at once. The last line sums it up
per sensor.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hwattack import seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder of `hwattack train`")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=seeds.DEFENDER_QUALITY)
    parser.add_argument("--attack", default="switching", choices=["switching", "hopping"])
    parser.add_argument("--threshold", type=float, default=0.05, help="weight below which the sensor counts as dropped")
    args = parser.parse_args()

    from hwattack.compute import use_one_thread
    from hwattack.evaluation import TraceObserver, evaluate
    from hwattack.game import SENSORS
    from hwattack.players import model_factory, spec_factory
    from hwattack.runs import RunFolder
    from hwattack.training import load_run_model

    use_one_thread()

    cfg = RunFolder.open(args.run).config()
    model = load_run_model(args.run, cfg, "defender")
    traces = {}

    def observe(defender: str, attacker: str, seed: int) -> TraceObserver:
        return traces.setdefault(seed, TraceObserver())

    print(f"defender {args.run}, attack {args.attack}, {args.episodes} episodes from seed {args.seed}, threshold {args.threshold}")
    evaluate(cfg.scenario, {"learned": model_factory(model, "defender")}, {args.attack: spec_factory(args.attack, "attacker")},
             args.episodes, args.seed, observe=observe)
    lags: dict[str, list[tuple[int, float]]] = {s: [] for s in SENSORS}
    for episode in range(args.episodes):
        series = traces[args.seed + episode].arrays()
        weights, attacks, deviations = series["weights"][1:], series["attack"][1:], series["deviation"][1:]
        attacked = attacks != 0
        for k in range(len(attacked)):
            for sensor in np.flatnonzero(attacked[k] & (~attacked[k - 1] if k else True)):
                dropped = np.flatnonzero(weights[k:, sensor] < args.threshold)
                lag = int(dropped[0]) if len(dropped) else len(weights) - k
                before = deviations[k - 1] if k else 0.0
                change = float(deviations[min(k + lag, len(deviations) - 1)] - before)
                lags[SENSORS[sensor]].append((lag, change))
                print(f"episode {episode} step {k:4d}: attack onto {SENSORS[sensor]:8s} weight {weights[k, sensor]:.2f} at once, "
                      f"below {args.threshold} after {lag:3d} steps, deviation {change:+.2f} m over them")
    summary = [f"{s} {len(v)} switches, lag mean {np.mean([x[0] for x in v]):.1f} steps, "
               f"deviation change mean {np.mean([x[1] for x in v]):+.2f} m" for s, v in lags.items() if v]
    print("SUMMARY " + "; ".join(summary))


if __name__ == "__main__":
    main()
