"""``hwattack tune``: Optuna's search of the defender's hyperparameters for one algorithm."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Optional

import typer

from hwattack.cli.common import console, fail, out
from hwattack.config import ALGOS
from hwattack.tuning import TIE_WITHIN

ALGO_CHOICES = ", ".join(ALGOS)


def tune(
    algo: str = typer.Option(..., "--algo", help=f"Defender algorithm: {ALGO_CHOICES}."),
    scenario: str = typer.Option("follow", "--scenario", "-s", help="Scenario: a YAML in configs/."),
    trials: int = typer.Option(16, "--trials", help="Trials to run now (a joined study keeps its earlier ones)."),
    timesteps: int = typer.Option(50_000, "--timesteps", "-n", min=1, help="Env steps per trial (the schedule scaled to it)."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key of the scenario (repeatable)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**31 - 1, help="Seed of the sampler; trial k trains with seed + k."),
    out_dir: str = typer.Option("runs", "--out", help="Parent folder of the numbered study folder."),
    storage: Optional[Path] = typer.Option(None, "--storage", help="A study journal to join or continue (its folder holds the trials)."),
    write: bool = typer.Option(False, "--write", help="Write the chosen trial's hyperparameters into configs/algos/<algo>.yaml."),
    tie_within: float = typer.Option(TIE_WITHIN, "--tie-within", min=0.0, max=1.0,
                                     help="Scores within this fraction of the best tie; --write takes the fastest of them (0: the best)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Check every setting, print the first trial's config, and exit."),
) -> None:
    """Tune the defender's hyperparameters of one algorithm (TPE, median pruning on the validation score).

    The study lives in a journal file in its folder: run the same command with --storage FILE to
    continue it after an interruption, or from a second process to join it.
    """
    from hwattack import runs, tuning
    from hwattack.config import config_files, resolve_train_config
    from hwattack.tables import Column, Table, text

    algo = algo.replace("-", "_")
    if algo not in ALGOS:
        fail(f"--algo {algo!r}: unknown algorithm; valid: {ALGO_CHOICES}")
    if trials < 1:
        fail(f"--trials {trials}: give at least 1")
    if not out_dir.strip():
        fail("--out is empty; give the folder the study folder goes in, e.g. --out runs")
    cfg = resolve_train_config(scenario, None, set_, {"defender": {"algo": algo}, "recording": {"enabled": False}})
    from hwattack.training import check_constructible, scale_schedule

    check_constructible(cfg)
    first = scale_schedule(cfg, timesteps)  # what every trial trains: refused here, before any study folder
    if dry_run:
        import yaml

        out.print(yaml.safe_dump(first.model_dump(mode="json"), sort_keys=False), end="", highlight=False)
        return
    if storage is not None:
        if not storage.is_file():
            fail(f"--storage {str(storage)!r} does not exist; leave it out to start a new study")
        tuning.check_journal(storage)
        folder = storage.parent
    else:
        folder = runs.RunFolder.create(Path(out_dir), f"tune_{algo}", cfg.model_dump(mode="json"), seed).path
        storage = folder / tuning.STUDY_FILE
    console.print(f"study [bold]{storage}[/] ({algo}, {trials} trial(s) of {timesteps} env steps)", highlight=False)
    study = tuning.tune(cfg, algo, trials, timesteps, folder, seed, log=lambda m: console.print(m, highlight=False, markup=False),
                        study_path=storage)
    done = tuning.completed_trials(study)
    if not done:
        fail("no trial completed (all were pruned or failed); nothing to report")
    rows = [{"trial": t.number, "validation": t.value, "seconds": tuning.trial_seconds(t), "params": ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                                                          for k, v in t.params.items())} for t in done[:10]]
    out.print(Table([Column("trial"), Column("validation", "validation score"), Column("seconds", "s", show=lambda v: f"{v:.0f}"), text("params")], rows,
                    title=f"{algo} on {scenario}: the best of {len(done)} completed trials "
                          f"({len(study.trials) - len(done)} pruned or failed)").rich())
    if write:
        with resources.as_file(config_files() / "algos" / f"{algo}.yaml") as path:
            chosen = tuning.chosen_trial(study, tie_within)
            tuning.write_best(Path(path), tuning.best_params(study, chosen), tuning.best_comment(study, timesteps, scenario, tie_within))
        console.print(f"wrote trial {chosen.number}'s hyperparameters into {path}")


def register(app: typer.Typer) -> None:
    app.command()(tune)
