"""Defender quality: the learned defender against every baseline, the oracle and a fresh attacker.

    python benchmarks/defender_quality.py RUN_DIR               # a run folder of `hwattack train`
    python benchmarks/defender_quality.py --train [--seed 0]    # train with the defaults first

Evaluates on --episodes (default 20) seeded 100-s episodes whose seeds (from 2,000,000) are used
neither in training nor in the run's own evaluation, under
  (a) the constant beacon-only attack, (b) the switching-target attack, (c) the all-sensor attack,
  (d) a fresh best-response attacker trained (--br-steps env steps, the run's attacker algorithm and
      hyperparameters) against the frozen learned defender, twice: over the scenario's attack
      surface (all four sensors by default, where it can find the shared bias of (c) that no
      defender removes) and over the beacon alone (the surface of (a), where a defender can win).
      Exploitability is the best response's mean regret over the worst of the scripted attacks the
      defender trained against (schedule.warmup_attackers and pool_scripted); the beacon-only best
      response is also set against the constant beacon attack. Both best responses are trained
      against the learned defender only; the baselines' rows under them are transfer attacks.
      Then a scripted probe the best responses may miss: a constant beacon bias of each size and sign
      in players.SWEEP_FRACTIONS x tau (--sweep-episodes each, learned defender only), its worst
      cell set against the constant beacon attack as well.
With scenario.spacing_feedback on (the follow defaults), the baselines inverse_variance_feedback and
oracle_feedback play it too, and the ratios to oracle_feedback are printed beside the targets'.
--set KEY=VALUE overrides the run's config (e.g. the feedback on an older run's defender).
Prints a table of mean |deviation| and collision rate per defender and attack, then the ratios of
the targets in its last lines. Numbers are what this run measured; nothing is cached.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path


ATTACKS = {"a": "constant:beacon", "b": "switching", "c": "constant"}
BASELINES = ["equal", "inverse_variance", "kalman", "median", "kalman_gated", "oracle", "static:camera"]
# with scenario.spacing_feedback on, the learned defender plays it: so do these, for a fair comparison
FEEDBACK_BASELINES = ["inverse_variance_feedback", "oracle_feedback"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", nargs="?", type=Path, help="a run folder (defender.zip, attacker.zip, config.yaml)")
    parser.add_argument("--train", action="store_true", help="train with the defaults of `hwattack train` first")
    parser.add_argument("--seed", type=int, default=0, help="training seed with --train")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=2_000_000)
    parser.add_argument("--br-steps", type=int, default=60_000, help="training steps of the fresh best-response attacker")
    parser.add_argument("--sweep-episodes", type=int, default=5, help="episodes per bias of the beacon bias sweep (0: skip)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the run's config (repeatable), e.g. scenario.spacing_feedback.gain=3")
    args = parser.parse_args()
    if (args.run is None) == (not args.train):
        parser.error("give a RUN_DIR or --train")

    import torch

    torch.set_num_threads(1)
    from stable_baselines3.common.env_util import make_vec_env  # noqa: F401  (import cost outside timings)

    from hwattack import theory
    from hwattack.cli import _load_run_config, _override
    from hwattack.config import resolve_train_config
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import ATTACKERS, SWEEP_FRACTIONS, FixedBiasAttack, ModelPlayer, make_player
    from hwattack.training import best_response_config, frozen_player, load_model, train, train_best_response

    started = time.perf_counter()
    if args.train:
        cfg = resolve_train_config("follow", overrides=args.set, extra={"recording": {"enabled": False}, "seed": args.seed})
        tmp = Path(tempfile.mkdtemp(prefix="defender_quality_"))
        result = train(cfg, tmp, args.seed, log=print)
        defender_model = result.defender
        source = f"trained here with the defaults, seed {args.seed}, {sum(p['steps'] for p in result.phases)} env steps"
    else:
        cfg = _override(_load_run_config(args.run), args.set)
        defender_model = load_model(cfg.defender.algo, args.run / "defender.zip")
        source = f"run folder {args.run} (training seed {cfg.seed})"
    if args.set:
        source += ", with " + ", ".join(args.set)

    # (d): fresh best responses against the frozen learned defender, over the scenario's whole surface
    # (not the run's schedule.attacker_surface) and over the beacon alone
    beacon_cfg = best_response_config(cfg, ["beacon"])
    br_start = time.perf_counter()
    learned = frozen_player(defender_model, "defender", "learned")
    best_responses = {
        name: train_best_response(br_cfg, learned, args.br_steps, args.eval_seed + offset, args.eval_seed + offset + 1)
        for name, br_cfg, offset in (("best_response", best_response_config(cfg), 77),
                                     ("best_response:beacon", beacon_cfg, 79))
    }
    br_seconds = time.perf_counter() - br_start

    def player(spec):
        return lambda: make_player(spec, "attacker")

    def br_player(name):
        return lambda: ModelPlayer(best_responses[name], "attacker", name=name)

    defenders = {"learned": lambda: ModelPlayer(defender_model, "defender", name="learned")}
    feedback = cfg.scenario.spacing_feedback.gain > 0
    baselines = BASELINES + (FEEDBACK_BASELINES if feedback else [])
    defenders |= {spec: (lambda spec=spec: make_player(spec, "defender")) for spec in baselines}
    attackers = {spec: player(spec) for spec in ATTACKS.values()} | {"best_response": br_player("best_response")}
    rows = summarize(evaluate(cfg.scenario, defenders, attackers, args.episodes, args.eval_seed))
    # the beacon-only best response plays in the scenario restricted to the beacon (its training surface)
    rows += summarize(evaluate(beacon_cfg.scenario, defenders, {"best_response:beacon": br_player("best_response:beacon")},
                               args.episodes, args.eval_seed))
    pools = set(cfg.schedule.warmup_attackers) | set(cfg.schedule.pool_scripted)
    trained_on = sorted(pools - {"none", *ATTACKS.values()})
    pair = {name: defenders[name] for name in ("learned", "oracle", "oracle_feedback") if name in defenders}
    rows += summarize(evaluate(cfg.scenario, pair, {spec: player(spec) for spec in trained_on}, args.episodes, args.eval_seed))
    flipped_names = {}
    if cfg.schedule.attack_sign == "random" and cfg.scenario.attack.sign != "random":
        # the defender also trained against every full-bias attack in the other direction: those
        # count among the attacks it was trained against, in the scenario with the sign flipped
        sign = -int(cfg.scenario.attack.sign)
        flipped = cfg.scenario.model_copy(update={"attack": cfg.scenario.attack.model_copy(update={"sign": sign})})
        specs = [x for x in dict.fromkeys([*ATTACKS.values(), *trained_on])
                 if x in pools and ATTACKERS[x.partition(":")[0]].signed]
        flipped_names = {f"{spec} (sign {sign:+g})": spec for spec in specs}
        for name, spec in flipped_names.items():
            for r in summarize(evaluate(flipped, pair, {spec: player(spec)}, args.episodes, args.eval_seed)):
                r.attacker = name
                rows.append(r)
    sweep = {}
    if args.sweep_episodes:
        sweep = {f"{f * cfg.scenario.attack.tau['beacon']:+.2f} m/s": (lambda f=f: FixedBiasAttack(f, ("beacon",)))
                 for f in (s * x for s in (1.0, -1.0) for x in SWEEP_FRACTIONS)}
        rows += summarize(evaluate(beacon_cfg.scenario, {"learned": defenders["learned"]}, sweep,
                                   args.sweep_episodes, args.eval_seed))
    cell = {(r.attacker, r.defender): r for r in rows}

    print(f"\ndefender: {source}; {args.episodes} episodes of {cfg.scenario.duration:g} s per cell, seeds "
          f"{args.eval_seed}..{args.eval_seed + args.episodes - 1}; best response: {cfg.attacker.algo}, "
          f"{args.br_steps} steps ({br_seconds:.0f} s)")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; total {time.perf_counter() - started:.0f} s\n")
    names = list(defenders)
    print("| attack | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for attack in [*attackers, "best_response:beacon"]:
        row = [f"{cell[(attack, d)].mean_abs_deviation:.3g} ({cell[(attack, d)].collision_rate:.0%})" for d in names]
        print(f"| {attack} | " + " | ".join(row) + " |")
    print("\nmean |deviation| in m (collision rate)\n")

    def dev(attack, defender):
        return cell[(attack, defender)].mean_abs_deviation

    a, b, c = ATTACKS["a"], ATTACKS["b"], ATTACKS["c"]
    tau_min = min(cfg.scenario.attack.tau.values())
    def regret(attack, defender):
        return cell[(attack, defender)].mean_regret

    trained_attacks = [x for x in dict.fromkeys([*ATTACKS.values(), *trained_on]) if x in pools] + list(flipped_names)
    print("also trained against: " + ", ".join(
        f"{x} {dev(x, 'learned'):.3g} m (oracle {dev(x, 'oracle'):.3g})" for x in [*trained_on, *flipped_names]) + "\n")
    print(f"(a) {a}: learned/oracle {dev(a, 'learned') / dev(a, 'oracle'):.2f} (target <= 1.25), "
          f"learned/inverse_variance {dev(a, 'learned') / dev(a, 'inverse_variance'):.3f} (target <= 0.1), "
          f"learned/median {dev(a, 'learned') / dev(a, 'median'):.3f} (target < 1), "
          f"learned collisions {cell[(a, 'learned')].collision_rate:.0%} (target 0%)")
    print(f"(b) {b}: learned/oracle {dev(b, 'learned') / dev(b, 'oracle'):.2f} (target <= 1.5), "
          f"learned/median {dev(b, 'learned') / dev(b, 'median'):.3f}, "
          f"learned/kalman_gated {dev(b, 'learned') / dev(b, 'kalman_gated'):.3f} (targets < 1)")
    print(f"(c) {c}: learned {dev(c, 'learned'):.3g} m vs best static choice static:camera {dev(c, 'static:camera'):.3g} m "
          f"(ratio {dev(c, 'learned') / dev(c, 'static:camera'):.2f}); closed-form drift of the best static choice "
          f"{theory.steady_state_drift_per_step(tau_min, cfg.scenario.dt):+.3f} m/step")
    worst = max(trained_attacks, key=lambda x: regret(x, "learned"))
    print(f"(d) exploitability: learned mean regret under the best response / under the worst trained-against attack "
          f"({worst}) = {regret('best_response', 'learned') / regret(worst, 'learned'):.2f}; beacon-only best response / "
          f"{a} = {regret('best_response:beacon', 'learned') / regret(a, 'learned'):.2f} (target <= 1.5 for both)")
    if feedback:
        print(f"with the spacing feedback (gain {cfg.scenario.spacing_feedback.gain:g}/m), against the oracle "
              f"that plays it too: (a) learned/oracle_feedback {dev(a, 'learned') / dev(a, 'oracle_feedback'):.2f}, "
              f"(b) {dev(b, 'learned') / dev(b, 'oracle_feedback'):.2f}; (d) whole-surface best response, learned/oracle_feedback "
              f"regret {regret('best_response', 'learned') / regret('best_response', 'oracle_feedback'):.2f} "
              f"(over all four sensors it finds a shared bias that no defender removes, so this, not the ratio to "
              f"the scripted attacks, says how far the learned defender is from the best one)")
    if sweep:
        print("beacon bias sweep, learned mean |deviation| in m (" + f"{args.sweep_episodes} episodes each): "
              + ", ".join(f"{name} {dev(name, 'learned'):.2f}" for name in sweep))
        worst_bias = max(sweep, key=lambda name: regret(name, "learned"))
        print(f"(d) beyond the best responses: the worst constant beacon bias of the sweep, {worst_bias}, "
              f"moves the learned defender {dev(worst_bias, 'learned'):.2f} m; mean regret / {a} = "
              f"{regret(worst_bias, 'learned') / regret(a, 'learned'):.2f} (the target's 1.5 applied to it)")


if __name__ == "__main__":
    from hwattack.cli import run_script

    run_script(main)
