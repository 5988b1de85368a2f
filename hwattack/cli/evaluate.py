"""``hwattack evaluate``: the evaluation table of a run folder, or of named defenders and attackers."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from hwattack.cli.common import (TRUST_PICKLE_HELP, caption, console, evaluate_cells, fail, load_model, load_run_model,
                                 print_rows)
from hwattack.config import ALGOS, override_config, resolve_train_config


def evaluate(
    run_dir: Optional[Path] = typer.Argument(None, help="A run folder written by `hwattack train`."),
    scenario: str = typer.Option("follow", "--scenario", "-s", help="Scenario, when no run folder is given."),
    defender: list[str] = typer.Option([], "--defender", help="Baseline spec (repeatable) or one model file (.pt; .zip with --trust-pickle)."),
    attacker: list[str] = typer.Option([], "--attacker", help="Scripted spec (repeatable) or one model file (.pt; .zip with --trust-pickle)."),
    algo: str = typer.Option("recurrent_ppo", "--algo", help="Algorithm of SB3 .zip files given with --defender/--attacker (a .pt file names its own): recurrent_ppo, ppo, a2c, sac, td3, tqc, ddpg, paper_dqn (or recurrent-ppo, paper-dqn)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1, help="Episodes per cell."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="First evaluation seed."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key (repeatable)."),
    as_json: bool = typer.Option(False, "--json", help="Print the table as JSON."),
    replay: bool = typer.Option(False, "--replay", help="Play a run folder's episodes again instead of printing its saved table."),
    trust_pickle: bool = typer.Option(False, "--trust-pickle", help=TRUST_PICKLE_HELP),
) -> None:
    """Print the evaluation table of a run folder (the saved one unless --replay or other players,
    episodes or settings are asked for), or of named defenders and attackers."""
    from hwattack import evaluation, runs
    from hwattack.players import validate_spec

    saved = run_dir / "metrics.json" if run_dir is not None else None
    if saved is not None and saved.is_file() and not (replay or defender or attacker or episodes or seed is not None or set_):
        cfg = runs.RunFolder.open(run_dir).config()
        metrics = runs.read_json(saved)
        if "evaluation" in metrics:
            try:
                rows = [evaluation.CellSummary(**r) for r in metrics["evaluation"]]
            except (TypeError, AttributeError):
                fail(f"{saved}: its evaluation table is damaged; --replay plays the episodes again")
            print_rows(rows, as_json, caption(cfg, metrics.get("total_steps")))
            if not as_json:
                console.print(f"the table saved in {saved}; --replay plays the episodes again")
            return
    trained = None
    if run_dir is not None:
        folder = runs.RunFolder.open(run_dir)
        cfg = override_config(folder.config(), set_)
        if folder.has_metrics():  # read before the episodes are replayed
            trained = folder.metrics().get("total_steps")
    else:
        cfg = resolve_train_config(scenario, None, set_)
    updates = {k: v for k, v in (("episodes", episodes), ("seed", seed)) if v is not None}
    if updates:
        cfg.evaluation = cfg.evaluation.model_copy(update=updates)

    models: dict[str, object] = {}
    named: dict[str, list[str] | None] = {"defender": None, "attacker": None}
    for role, specs in (("defender", defender), ("attacker", attacker)):
        if not specs:
            continue
        named[role] = []
        model_files = [spec for spec in specs if spec.endswith((".zip", ".pt"))]
        if len(model_files) > 1:  # the table has one "learned" row per role
            fail(f"--{role} takes one model file per run, got {len(model_files)} ({', '.join(model_files)}); "
                 "evaluate them one at a time")
        for spec in specs:
            if spec.endswith((".zip", ".pt")):
                if spec.endswith(".zip") and not trust_pickle:
                    fail(f"--{role} {spec}: an SB3 .zip model file is a pickle, and loading it runs the code it holds; "
                         "pass --trust-pickle to load it, only if you trust where it came from")
                if spec.endswith(".zip"):
                    if algo.replace("-", "_") not in ALGOS:
                        fail(f"--algo {algo!r}; valid choices: {list(ALGOS)}")
                    role_cfg = getattr(cfg, role).model_copy(update={"algo": algo.replace("-", "_")})
                    cfg = cfg.model_copy(update={role: role_cfg})
                models[role] = load_model(cfg, role, Path(spec), trust_pickle)
                continue
            try:
                validate_spec(spec, role)
            except ValueError as e:
                fail(str(e))
            named[role].append(spec)
    if run_dir is not None and not defender and not attacker:
        models["defender"] = load_run_model(run_dir, cfg, "defender", trust_pickle)
        models["attacker"] = load_run_model(run_dir, cfg, "attacker", trust_pickle)
    rows, _, _ = evaluate_cells(cfg, models.get("defender"), models.get("attacker"), named["defender"], named["attacker"])
    print_rows(rows, as_json, caption(cfg, trained))


def register(app: typer.Typer) -> None:
    app.command()(evaluate)
