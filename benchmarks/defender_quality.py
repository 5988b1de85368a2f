"""Defender quality: a trained defender against the oracle, the baselines and best responses, on
held-out episodes, with the project's defender-quality targets (docs/benchmarks.md).

    python benchmarks/defender_quality.py RUN_DIR [RUN_DIR ...]     # run folders of `hwattack train`
    python benchmarks/defender_quality.py --report RUN_DIR [...]     # the saved results, side by side
    python benchmarks/defender_quality.py RUN_DIR --no-scan          # (a)-(c), (e), (f) only: minutes, not an hour
    python benchmarks/defender_quality.py RUN_DIR --candidates       # every validated defender of a run trained with
                                                                     # validation.keep_candidates: which one a score keeps

Every cell plays --episodes (default 20) seeded episodes from seed 2,000,000 (used neither in
training nor in a run's own evaluation); every defender of a cell plays the same episodes. A full
bias of either sign is played in the scenario with attack.sign set to it.

  (a) a constant full bias on the beacon (+tau and -tau): learned / oracle, learned / inverse variance;
  (b) the switching-target attack (both signs): learned / oracle;
  (c) a constant full bias on every sensor (both signs): learned / static:camera, the best static choice;
  (d) exploitability, per threat model (config.THREAT_MODELS "beacon" and "switching"): the learned
      defender's mean regret under the strongest attacker of a best-response scan (hwattack.scan: the
      --scan learned attackers, --br-steps env steps each, and a search-based attacker of
      --search-trials proposals of parametric waves, found on seeds of its own), all held to the
      threat model and scored on the held-out episodes; over its mean
      regret under the strongest scripted attack of the same threat model: constant biases of every
      sensor it allows, both signs, sizes 1, 1/2, 1/5, 1/10 and 1/20 tau; ramps; switching and
      hopping when it allows any sensor. The strongest attack found, learned or scripted, decides;
  (e) no attack: learned / inverse variance;
  (f) constant biases on the beacon of size tau, tau/2 and tau/10, both signs, and on the camera and
      the radar at once (+-tau each): learned / oracle in every cell;
  (g) held biases that no training pool and no other cell names (OUTSIDE: other beacon sizes, and
      mixed signs and sizes on two or three sensors): learned / oracle in the worst cell. No bound
      of its own; it shows whether (f) holds beyond the cells it names.
With the opt-in scenario.spacing_feedback on, inverse_variance_feedback and oracle_feedback (the
mechanism alone) play every main cell too. Collisions are counted in every cell. Results go to RUN_DIR/defender_quality.json (atomically) and
the table to stdout; nothing is cached between runs of the script.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import time
from pathlib import Path

from hwattack import seeds
from hwattack.scan import DEFAULT_MEMBERS

BASELINES = ["oracle", "inverse_variance", "static:camera", "median", "kalman_gated", "spacing_rate_gated"]
# the hand-written mechanism that the learned defender's observation makes possible: scored on every
# target beside it (its (d) against the learned defender's best responses, not its own)
MECHANISM = "spacing_rate_gated"
FEEDBACK_BASELINES = ["inverse_variance_feedback", "oracle_feedback"]
SCAN_FRACTIONS = (1.0, 0.5, 0.2, 0.1, 0.05)
TARGETS = {  # name: (what, bound)
    "a": ("constant beacon bias: learned / oracle", 1.25),
    "a_iv": ("constant beacon bias: learned / inverse variance", 0.1),
    "b": ("switching: learned / oracle", 1.5),
    "c": ("all sensors: learned / static:camera", 1.1),
    "d_beacon": ("beacon threat: strongest adaptive (best response or search) regret / strongest scripted regret", 1.5),
    "d_switching": ("switching threat: strongest adaptive (best response or search) regret / strongest scripted regret", 1.5),
    "e": ("no attack: learned / inverse variance", 1.1),
    "f": ("worst of the (f) cells: learned / oracle", 1.5),
    "g": ("worst held bias outside the pools and the cells above: learned / oracle", None),
    "collisions": ("learned collision rate over every cell", 0.0),
}
# (g): fractions of tau per sensor, held all episode; none of them is a pool's attack or a cell above
OUTSIDE = [{"beacon": f} for f in (0.2, -0.2, 0.05, -0.05, 0.33, -0.33)] + [
    {"beacon": 0.1, "camera": -0.5}, {"beacon": -0.1, "camera": 0.5}, {"beacon": 0.2, "camera": 0.2},
    {"beacon": -0.2, "radar": 1.0}, {"beacon": 0.1, "radar": -0.5, "roadside": 1.0}]
RESULTS = "defender_quality.json"
CANDIDATE_RESULTS = "defender_quality-candidates.json"


def scan_seed(eval_seed: int, threat: str) -> int:
    """The seed of a threat model's best-response scan: its own per threat, off the held-out episodes'."""
    return eval_seed + (0 if threat == "beacon" else 50)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (defender.pt, config.yaml)")
    parser.add_argument("--report", action="store_true", help="print the saved results of the runs side by side")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per cell (default 20)")
    parser.add_argument("--scan-episodes", type=int, default=10, help="episodes per scripted attack of the (d) scan")
    parser.add_argument("--eval-seed", type=int, default=seeds.DEFENDER_QUALITY)
    parser.add_argument("--br-steps", type=int, default=120_000, help="env steps of each learned attacker of the scan (default 120k)")
    parser.add_argument("--scan", default=",".join(DEFAULT_MEMBERS),
                        help="learned attackers of the best-response scan: ALGO or ALGO:key=value:..., comma-separated "
                             f"(default {','.join(DEFAULT_MEMBERS)})")
    parser.add_argument("--search-trials", type=int, default=96,
                        help="proposals of the search-based attacker per threat model (default 96; 0: no search)")
    parser.add_argument("--defender", default=None, metavar="SPEC",
                        help="score a baseline (e.g. spacing_rate_gated) in the learned defender's place, best responses "
                             "trained against it; the run folder gives only the config; results go to "
                             "RUN/defender_quality-SPEC.json")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the run's config (repeatable)")
    parser.add_argument("--no-scan", action="store_true",
                        help="the main cells only, no (d) scan; results go to RUN/defender_quality-no-scan.json")
    parser.add_argument("--candidates", action="store_true",
                        help="score every validated defender in RUN/candidates (train with --set validation.keep_candidates=true) "
                             "on the main cells and on alternation between every sensor pair (alternate and seesaw), no scan, one row each; results "
                             "go to RUN/defender_quality-candidates.json")
    args = parser.parse_args()
    if args.search_trials < 0:
        parser.error("--search-trials must be >= 0")
    for name in ("episodes", "scan_episodes", "br_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    from hwattack.config import ConfigError
    from hwattack.scan import check_size, parse_members

    try:
        args.members = parse_members(args.scan)
        check_size(args.members, args.search_trials)
    except ConfigError as e:
        parser.error(str(e))
    if args.defender is not None:
        from hwattack.players import validate_spec

        try:
            validate_spec(args.defender, "defender")
        except ValueError as e:
            parser.error(f"--defender: {e}")
    results = RESULTS if args.defender is None else f"defender_quality-{args.defender.replace(':', '_')}.json"
    if args.no_scan:
        results = results.replace(".json", "-no-scan.json")
    if args.candidates:
        if args.defender is not None:
            parser.error("--candidates scores a run's saved learned defenders; it takes no --defender")
        from hwattack.training import CANDIDATES

        args.no_scan, results = True, CANDIDATE_RESULTS
        for run in args.runs:
            if not sorted((run / CANDIDATES).glob("step_*.pt")):
                parser.error(f"{run}: no candidates/step_*.pt; train it with --set validation.keep_candidates=true")
    if args.report:
        loaded = [json.loads((run / results).read_text()) for run in args.runs]
        if args.candidates:
            for result in loaded:
                report_candidates(result)
        else:
            report(loaded)
        return
    if args.candidates:
        from hwattack.runs import atomic_write_json

        for run in args.runs:
            result = measure_candidates(run, args)
            atomic_write_json(run / results, result)
            report_candidates(result)
        return
    for run in args.runs:
        result = measure(run, args)
        from hwattack.runs import atomic_write_json

        atomic_write_json(run / results, result)
        report([result])


def measure_candidates(run: Path, args) -> dict:
    """Every saved validation candidate of ``run`` on the main cells and the alternation cells, with
    the validation score training gave it and whether it was kept."""
    from hwattack.runs import RunFolder, read_json
    from hwattack.training import CANDIDATES

    validation = read_json(run / "metrics.json").get("validation") or {}
    scores = {int(step): score for step, score in validation.get("history", [])}
    paths = sorted((run / CANDIDATES).glob("step_*.pt"), key=lambda p: int(p.stem.removeprefix("step_")))
    rows, baseline_rows = [], {}
    for path in paths:
        step = int(path.stem.removeprefix("step_"))
        result = measure(run, args, model_path=path, alternation=True, baseline_rows=baseline_rows)
        rows.append({"step": step, "validation_score": scores.get(step), "kept": step == validation.get("kept_step"),
                     "targets": result["targets"], "seconds": result["seconds"]})
    return {"run": str(run), "training_seed": result["training_seed"], "episodes": args.episodes, "eval_seed": args.eval_seed,
            "aggregate": RunFolder.open(run).config().validation.aggregate, "candidates": rows}


def report_candidates(result: dict) -> None:
    from hwattack.tables import Column, Table, text

    keys = ["a", "b", "c", "e", "f", "g", "alternate", "collisions"]
    rows = [{"step": f"{r['step']:,}" + (" (kept)" if r["kept"] else ""),
             "score": "-" if r["validation_score"] is None else f"{r['validation_score']:.3f}",
             **{k: _target(r["targets"][k], k, TARGETS.get(k, ("", None))[1]) for k in keys}} for r in result["candidates"]]
    unit = "m" if result["aggregate"] == "mean" else "x the best reference"
    print(Table([text("step"), Column("score", f"validation ({result['aggregate']}, {unit})"),
                 *(Column(k, f"({k})" if k != "alternate" else "worst alternate / oracle") for k in keys)], rows,
                title=f"seed {result['training_seed']}: every validated defender, {result['episodes']} episodes per cell "
                      f"from seed {result['eval_seed']}").markdown())


def measure(run: Path, args, model_path: Path | None = None, alternation: bool = False, baseline_rows: dict | None = None) -> dict:
    """The cells and targets of the defender in ``model_path`` (default RUN/defender.pt); with
    ``alternation`` also alternate and seesaw attacks on every sensor pair. ``baseline_rows`` caches the
    baselines' rows between calls on one run."""
    from rich.progress import Progress

    from hwattack.compute import use_one_thread
    from hwattack.config import THREAT_MODELS, override_config
    from hwattack.runs import RunFolder

    use_one_thread()
    from hwattack.evaluation import evaluate, evaluate_batched, summarize
    from hwattack.players import FixedBiasAttack, ModelPlayer, model_factory, spec_factories, spec_factory
    from hwattack.scan import SEARCH, best_response_scan
    from hwattack.training import best_response_config, load_model, load_run_model

    started = time.perf_counter()
    cfg = override_config(RunFolder.open(run).config(), args.set)
    if args.defender is None:
        model = load_model(cfg, "defender", model_path) if model_path else load_run_model(run, cfg, "defender")
        learned, learned_factory = ModelPlayer(model, "defender", name="learned"), model_factory(model, "defender")
    else:  # a baseline in the learned slot: every cell and best response scores it as "learned"
        learned, learned_factory = None, spec_factory(args.defender, "defender")
    # with the opt-in spacing feedback the learned defender plays it: the mechanism alone plays beside it
    specs = BASELINES + (FEEDBACK_BASELINES if cfg.scenario.spacing_feedback.gain > 0 else [])
    baselines = spec_factories(specs, "defender")
    cells: dict[str, dict] = {}
    baseline_rows = {} if baseline_rows is None else baseline_rows
    progress = Progress()

    def scenario(sign: int, threat: str | None = None):
        attack = {"sign": sign, **(THREAT_MODELS[threat] if threat else {})}
        return cfg.scenario.model_copy(update={"attack": cfg.scenario.attack.model_copy(update=attack)})

    def play(name: str, attacker, sc, defenders: dict | None = None, episodes: int | None = None) -> None:
        """One cell: the learned defender (batched) and ``defenders`` on the same episodes."""
        episodes = episodes or args.episodes
        rows = summarize(evaluate_batched(sc, learned, {name: attacker}, episodes, args.eval_seed) if learned else
                         evaluate(sc, {"learned": learned_factory}, {name: attacker}, episodes, args.eval_seed))
        if defenders:
            key = (name, tuple(defenders), episodes)
            if key not in baseline_rows:  # the baselines play the same episodes for every candidate of a run
                baseline_rows[key] = summarize(evaluate(sc, defenders, {name: attacker}, episodes, args.eval_seed))
            rows += baseline_rows[key]
        cells[name] = {r.defender: {"mean_abs_deviation": r.mean_abs_deviation, "mean_regret": r.mean_regret,
                                    "collision_rate": r.collision_rate, "episodes": r.episodes} for r in rows}
        progress.advance(task)

    def spec(text: str):
        return spec_factory(text, "attacker")

    def bias(fraction: float, *sensors: str):
        return lambda: FixedBiasAttack(fraction, sensors)

    table = [("none", spec("none"), 1)]
    for sign in (1, -1):
        table += [(f"constant:beacon ({sign:+d})", spec("constant:beacon"), sign),
                  (f"switching ({sign:+d})", spec("switching"), sign),
                  (f"constant, all sensors ({sign:+d})", spec("constant"), sign),
                  (f"beacon {0.5 * sign:+g} tau", bias(0.5 * sign, "beacon"), sign),
                  (f"beacon {0.1 * sign:+g} tau", bias(0.1 * sign, "beacon"), sign),
                  (f"camera+radar {sign:+d} tau", bias(sign, "camera", "radar"), sign)]
    table += [("outside: " + ", ".join(f"{s} {f:+g}" for s, f in fractions.items()) + " tau",
               lambda fractions=fractions: FixedBiasAttack(fractions), 1) for fractions in OUTSIDE]
    if alternation:  # one sensor per step in turn, at full bias, of one sign or opposite: where switching best responses converge
        pairs = list(itertools.combinations(cfg.scenario.attack.surface, 2))
        table += [(f"{kind}:{a}+{b} ({sign:+d})", spec(f"{kind}:{a}+{b}"), sign)
                  for kind in ("alternate", "seesaw") for a, b in pairs for sign in (1, -1)]
    scan = {} if args.no_scan else {"beacon": [], "switching": []}
    for threat, sensors in (("beacon", ["beacon"]), ("switching", list(cfg.scenario.attack.surface))):
        if threat not in scan:
            continue
        for sign in (1, -1):
            scan[threat] += [(f"{threat} scan: {s} {f * sign:+g} tau", bias(f * sign, s), sign)
                             for s in sensors for f in SCAN_FRACTIONS if not (f == 1.0 and s == "beacon")]
            scan[threat] += [(f"{threat} scan: ramp:{s} ({sign:+d})", spec(f"ramp:{s}"), sign) for s in sensors]
        if threat == "switching":
            scan[threat] += [(f"{threat} scan: {k} ({sign:+d})", spec(k), sign) for k in ("switching", "hopping")
                             for sign in (1, -1)]
    n_adaptive = len(args.members) + (1 if args.search_trials else 0)
    with progress:
        task = progress.add_task("defender quality", total=len(table) + sum(map(len, scan.values())) + 2 * len(scan) * n_adaptive)
        for name, attacker, sign in table:
            play(name, attacker, scenario(sign), baselines)
        for threat, entries in scan.items():
            for name, attacker, sign in entries:
                play(name, attacker, scenario(sign, threat), {d: baselines[d] for d in ("oracle", MECHANISM)}, args.scan_episodes)
        scan_seconds = time.perf_counter()
        adaptive, found = {}, {}
        for threat in scan:
            br_cfg = best_response_config(cfg, threat)
            members = best_response_scan(br_cfg, learned_factory, args.br_steps,
                                         scan_seed(args.eval_seed, threat), args.members,
                                         args.search_trials, progress=lambda: progress.advance(task))
            adaptive[threat] = [f"{threat} {m.name}" for m in members]
            for m in members:
                # scored on the held-out episodes, not on the ones a search found it on
                play(f"{threat} {m.name}", m.attacker, br_cfg.scenario, {d: baselines[d] for d in ("oracle", "inverse_variance", MECHANISM)})
                if m.name == SEARCH:
                    found[threat] = m.info
        scan_seconds = time.perf_counter() - scan_seconds

    def targets_of(defender: str) -> tuple[dict, dict]:
        def ratio(attack, over):
            return cells[attack][defender]["mean_abs_deviation"] / cells[attack][over]["mean_abs_deviation"]

        targets = {}
        targets["a"] = max(ratio(f"constant:beacon ({s:+d})", "oracle") for s in (1, -1))
        targets["a_iv"] = max(ratio(f"constant:beacon ({s:+d})", "inverse_variance") for s in (1, -1))
        targets["b"] = max(ratio(f"switching ({s:+d})", "oracle") for s in (1, -1))
        targets["c"] = max(ratio(f"constant, all sensors ({s:+d})", "static:camera") for s in (1, -1))
        strongest = {}
        for threat in scan:
            scripted = [n for n, _, _ in scan[threat]] + [n for n, _, _ in table if _in_threat(n, threat)]
            worst_scripted = max(scripted, key=lambda n: cells[n][defender]["mean_regret"])
            worst_br = max(adaptive[threat], key=lambda n: cells[n][defender]["mean_regret"])
            strongest[threat] = {"scripted": worst_scripted, "best_response": worst_br}
            targets[f"d_{threat}"] = cells[worst_br][defender]["mean_regret"] / cells[worst_scripted][defender]["mean_regret"]
        targets["e"] = ratio("none", "inverse_variance")
        f_cells = [n for n, _, _ in table if n.startswith(("constant:beacon", "beacon ", "camera+radar"))]
        targets["f"] = max(ratio(n, "oracle") for n in f_cells)
        targets["g"] = max(ratio(n, "oracle") for n, _, _ in table if n.startswith("outside: "))
        if alternation:
            targets["alternate"] = max(ratio(n, "oracle") for n, _, _ in table if n.startswith(("alternate:", "seesaw:")))
        targets["collisions"] = max(c[defender]["collision_rate"] for c in cells.values() if defender in c)
        return targets, strongest

    targets, strongest = targets_of("learned")
    mechanism_targets, _ = targets_of(MECHANISM)
    return {
        "run": str(run), "training_seed": cfg.seed, "defender": args.defender or "learned", "overrides": args.set, "episodes": args.episodes,
        "scan_episodes": args.scan_episodes, "eval_seed": args.eval_seed, "br_steps": args.br_steps,
        "scan": [m.name for m in args.members],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, no GPU",
        "seconds": round(time.perf_counter() - started), "scan_seconds": round(scan_seconds),
        "search_trials": args.search_trials, "search": found, "no_scan": args.no_scan,
        "targets": targets, "strongest": strongest, "cells": cells,
        "mechanism": MECHANISM, "mechanism_targets": mechanism_targets,
    }


def _in_threat(name: str, threat: str) -> bool:
    """Cells of the main table that also lie in a threat model's scan."""
    if threat == "beacon":
        return name.startswith(("constant:beacon", "beacon "))
    return name.startswith(("constant:beacon", "beacon ", "switching"))


def _target(value: float, key: str, bound: float | None) -> str:
    met = bound is None or value <= bound + 1e-12
    return (f"{value:.0%}" if key == "collisions" else f"{value:.2f}") + ("" if met else " (not met)")


def report(results: list[dict]) -> None:
    from hwattack.tables import Column, Table, text

    seeds = [str(r["training_seed"]) for r in results]
    first = results[0]

    def scanned(r: dict) -> str:
        if r.get("no_scan"):
            return "no (d) scan"
        scan = ", ".join(r["scan"]) if "scan" in r else f"{r['br_seeds']} x {r['attacker_algo']}"
        return (f"{r['scan_episodes']} per scan attack; best-response scan per threat model: {scan}, {r['br_steps']} "
                f"steps each, and a search of {r['search_trials']} proposals")

    scans = [scanned(r) for r in results]
    scan_text = scans[0] if len(set(scans)) == 1 else "; ".join(f"seed {r['training_seed']}: {t}" for r, t in zip(results, scans))
    print(f"\n{first['episodes']} episodes per cell from seed {first['eval_seed']} ({scan_text}); {first['machine']}; "
          f"{', '.join(str(r['seconds']) + ' s' for r in results)}\n")
    rows = []
    for key, (what, bound) in TARGETS.items():
        row = {"target": f"({key}) {what}", "bound": "-" if bound is None else f"<= {bound:g}"}
        for i, r in enumerate(results):  # keyed by position: two runs may share a training seed
            row[f"run {i}"] = _target(r["targets"][key], key, bound) if key in r["targets"] else "not run"
        mechanisms = [r["mechanism_targets"][key] for r in results
                      if "mechanism_targets" in r and r.get("defender") != r["mechanism"] and key in r["mechanism_targets"]]
        if mechanisms:  # the same episodes for every run: one column, the worst over the runs' best responses
            row["mechanism"] = _target(max(mechanisms), key, bound)
        rows.append(row)
    labels = [f"learned, seed {s}" if r.get("defender", "learned") == "learned" else r["defender"] for r, s in zip(results, seeds)]
    columns = [text("target"), *(Column(f"run {i}", label) for i, label in enumerate(labels))]
    if any("mechanism_targets" in r and r.get("defender") != r["mechanism"] for r in results):
        columns.append(Column("mechanism", f"{results[0]['mechanism']} (no learning)"))
    print(Table([*columns, Column("bound")], rows).markdown())
    if len(results) > 1:
        print(side_by_side(results, labels))
    for r in results:
        names = ["learned", *[d for d in (*BASELINES, *FEEDBACK_BASELINES) if d in r["cells"]["none"]]]
        cells = [{"attack": attack, **{d: f"{row[d]['mean_abs_deviation']:.3g} ({row[d]['collision_rate']:.0%})" for d in names if d in row}}
                 for attack, row in r["cells"].items() if " scan: " not in attack]
        print(Table([text("attack"), *(Column(d) for d in names)], cells,
                    title=f"seed {r['training_seed']}: mean |deviation| in m (collision rate)").markdown())
        for threat, found in r.get("search", {}).items():
            held = r["cells"][f"{threat} search"]["learned"]
            print(f"{threat} threat: the search ({r['search_trials']} proposals, {found['seconds']:.0f} s) found {found['attack']}: "
                  f"{held['mean_abs_deviation']:.3g} m on the held-out episodes")
        for threat, which in r["strongest"].items():
            br, sc = (r["cells"][which[k]]["learned"] for k in ("best_response", "scripted"))
            print(f"{threat} threat: strongest scripted {which['scripted']!r} (regret {sc['mean_regret']:.3g} m^2, "
                  f"{sc['mean_abs_deviation']:.3g} m), strongest adaptive attack {which['best_response']!r} "
                  f"(regret {br['mean_regret']:.3g} m^2, {br['mean_abs_deviation']:.3g} m)")


def side_by_side(results: list[dict], labels: list[str]) -> str:
    """Mean |deviation| per cell: the learned defender of every run, then the baselines of the first
    (they play the same episodes for every run); the scan rows give each run's strongest adaptive
    attack, with the mechanism against that same attacker in brackets."""
    from hwattack.tables import Column, Table, text

    first = results[0]["cells"]
    shared = [a for a in first if " scan: " not in a and " best response " not in a and not a.endswith(" search")
              and all(a in r["cells"] for r in results)]
    baselines = [d for d in (*BASELINES, *FEEDBACK_BASELINES) if d in first["none"]]
    rows = [{"attack": a, **{f"run {i}": f"{r['cells'][a]['learned']['mean_abs_deviation']:.3g}" for i, r in enumerate(results)},
             **{d: f"{first[a][d]['mean_abs_deviation']:.3g}" for d in baselines if d in first[a]}} for a in shared]
    for threat in [t for t in results[0].get("strongest", {}) if all(t in r.get("strongest", {}) for r in results)]:
        row = {"attack": f"{threat} threat, strongest adaptive attack"}
        for i, r in enumerate(results):
            cell = r["cells"][r["strongest"][threat]["best_response"]]
            mechanism = r.get("mechanism", MECHANISM)
            row[f"run {i}"] = f"{cell['learned']['mean_abs_deviation']:.3g}" + (
                f" ({cell[mechanism]['mean_abs_deviation']:.3g})" if mechanism in cell else "")
        rows.append(row)
    columns = [text("attack"), *(Column(f"run {i}", label) for i, label in enumerate(labels)), *(Column(d) for d in baselines)]
    return Table(columns, rows, title="mean |deviation| in m; scan rows: the run's strongest adaptive attack "
                 "(the mechanism against the same attacker)").markdown()


if __name__ == "__main__":
    from hwattack.cli.common import run_script

    run_script(main)
