"""Quick screen of a trained defender, as used for the tuning tables of docs/benchmarks.md.

    python benchmarks/screen_defender.py RUN_DIR [--br-steps 30000] [--episodes 10] [--seed 2500000]

The learned defender and the oracle on --episodes seeded episodes of each of none,
constant:beacon, switching, bias:beacon and ramp:beacon (seeds from --seed: apart from the
benchmark's 2,000,000+), then a fresh best response of the run's attacker algorithm restricted to
the beacon (--br-steps env steps) against the frozen defender. Writes RUN_DIR/screen.json and prints
one line per cell and a SUMMARY line with the ratios (a), (b) of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ATTACKS = ["none", "constant:beacon", "switching", "bias:beacon", "ramp:beacon"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder of `hwattack train`")
    parser.add_argument("--br-steps", type=int, default=30_000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=2_500_000)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from hwattack.cli import _load_run_config
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import ModelPlayer, make_player
    from hwattack.training import best_response_config, frozen_player, load_model, train_best_response

    started = time.perf_counter()
    cfg = _load_run_config(args.run)
    model = load_model(cfg.defender.algo, args.run / "defender.zip")
    defenders = {"learned": lambda: ModelPlayer(model, "defender", name="learned"),
                 "oracle": lambda: make_player("oracle", "defender")}
    attackers = {a: (lambda a=a: make_player(a, "attacker")) for a in ATTACKS}
    rows = summarize(evaluate(cfg.scenario, defenders, attackers, args.episodes, args.seed))

    beacon = best_response_config(cfg, ["beacon"])
    best_response = train_best_response(beacon, frozen_player(model, "defender", "learned"), args.br_steps,
                                        args.seed + 77, args.seed + 78)
    rows += summarize(evaluate(beacon.scenario, {"learned": defenders["learned"]},
                               {"br_beacon": lambda: ModelPlayer(best_response, "attacker", name="br_beacon")},
                               args.episodes, args.seed))

    out = {f"{r.attacker}/{r.defender}": (round(r.mean_abs_deviation, 3), round(r.mean_regret, 2), r.collision_rate)
           for r in rows}
    for key, (dev, regret, collisions) in out.items():
        print(f"{key:32s} dev {dev:7.3f}  regret {regret:9.2f}  coll {collisions:.0%}")
    a = out["constant:beacon/learned"][0] / out["constant:beacon/oracle"][0]
    b = out["switching/learned"][0] / out["switching/oracle"][0]
    print(f"SUMMARY {args.run}: a={a:.2f} b={b:.2f} br_beacon_dev={out['br_beacon/learned'][0]:.2f} "
          f"({time.perf_counter() - started:.0f} s)")
    (args.run / "screen.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
