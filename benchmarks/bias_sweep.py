"""A trained defender against a constant bias on one sensor, by size and sign.

    python benchmarks/bias_sweep.py RUN_DIR [--sensor beacon] [--episodes 6] [--seed 2600000] [--set KEY=VALUE]

The attack `bias` draws its size and sign per episode; this holds each one fixed for the whole
episode, from a few hundredths of tau (hidden in the noise) to the full tau, in both directions
(+: the follower closes in, -: it falls back), and prints the mean |deviation| of the run's
learned defender and of the oracle (and of oracle_feedback when the run plays the spacing
feedback) for each. It is what the best-response attackers of
docs/benchmarks.md search through. Seeds apart from the benchmark's 2,000,000+; the last line
prints the worst bias of each sign.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder of `hwattack train`")
    parser.add_argument("--sensor", default="beacon")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--seed", type=int, default=2_600_000)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the run's config (repeatable), e.g. scenario.spacing_feedback.gain=3")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from hwattack.cli import _load_run_config, _override
    from hwattack.evaluation import evaluate, summarize
    from hwattack.game import SENSORS
    from hwattack.players import SWEEP_FRACTIONS, FixedBiasAttack, ModelPlayer, make_player
    from hwattack.training import load_model

    if args.sensor not in SENSORS:
        parser.error(f"--sensor {args.sensor!r}: valid sensors: {list(SENSORS)}")

    started = time.perf_counter()
    cfg = _override(_load_run_config(args.run), args.set)
    model = load_model(cfg.defender.algo, args.run / "defender.zip")
    defenders = {"learned": lambda: ModelPlayer(model, "defender", name="learned"),
                 "oracle": lambda: make_player("oracle", "defender")}
    if cfg.scenario.spacing_feedback.gain > 0:  # the learned defender plays the feedback: so does this oracle
        defenders["oracle_feedback"] = lambda: make_player("oracle_feedback", "defender")
    fractions = [s * f for s in (1.0, -1.0) for f in SWEEP_FRACTIONS]
    attackers = {f"{f:+.2f}": (lambda f=f: FixedBiasAttack(f, (args.sensor,))) for f in fractions}
    rows = summarize(evaluate(cfg.scenario, defenders, attackers, args.episodes, args.seed))
    cell = {(r.attacker, r.defender): r for r in rows}

    tau = cfg.scenario.attack.tau[args.sensor]
    overrides = f" (with {', '.join(args.set)})" if args.set else ""
    print(f"{args.run}{overrides}: constant bias on the {args.sensor} (tau {tau:g} m/s), {args.episodes} episodes each, "
          f"seeds {args.seed}..{args.seed + args.episodes - 1}")
    others = [d for d in defenders if d != "learned"]
    print("| bias [m/s] | learned | " + " | ".join(others) + " | learned collisions |")
    print("|---:|---:|" + "---:|" * len(others) + "---:|")
    for f in fractions:
        c = cell[(f"{f:+.2f}", "learned")]
        print(f"| {f * tau:+.2f} | {c.mean_abs_deviation:.2f} | "
              + " | ".join(f"{cell[(f'{f:+.2f}', d)].mean_abs_deviation:.2f}" for d in others)
              + f" | {c.collision_rate:.0%} |")
    worst = {}
    for sign in (1.0, -1.0):
        keys = [f"{f:+.2f}" for f in fractions if np.sign(f) == sign]
        key = max(keys, key=lambda k: cell[(k, "learned")].mean_abs_deviation)
        worst[sign] = (float(key) * tau, cell[(key, "learned")].mean_abs_deviation, cell[(key, "oracle")].mean_abs_deviation)
    print(f"SUMMARY {args.run}: worst positive bias {worst[1.0][0]:+.2f} m/s -> {worst[1.0][1]:.2f} m "
          f"(oracle {worst[1.0][2]:.2f}); worst negative {worst[-1.0][0]:+.2f} m/s -> {worst[-1.0][1]:.2f} m "
          f"(oracle {worst[-1.0][2]:.2f}); {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    from hwattack.cli import run_script

    run_script(main)
