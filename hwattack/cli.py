"""The ``hwattack`` command line."""

from __future__ import annotations

import errno
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import typer
import typer.core
import typer.exceptions
import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from hwattack.config import ConfigError, TrainConfig, format_validation_error, load_yaml, one_line, resolve_train_config
from hwattack.interrupt import exit_code, signals_raise

#: ENOSPC and EDQUOT: the machine, not the input, is at fault (exit 1, not 2).
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


class _Boundary(typer.core.TyperGroup):
    """The one place where whatever a command raises becomes one line on stderr and an exit code:
    2 for bad input (ConfigError, a path that cannot be written), 1 for a full disk or a failure of
    the program itself (HWATTACK_TRACEBACK=1 shows its traceback), 130 / 143 for SIGINT / SIGTERM.
    The signals raise inside the command (interrupt.signals_raise), so its ``finally`` blocks end
    child processes and remove temp files first."""

    def invoke(self, ctx):
        with signals_raise():
            try:
                return super().invoke(ctx)
            except (typer.Exit, typer.Abort, typer.exceptions.TyperException):  # usage errors: typer prints them
                raise
            except Exception:
                if os.environ.get("HWATTACK_TRACEBACK"):  # for a bug report: the whole traceback
                    raise
                self._one_line(sys.exc_info()[1])
            except KeyboardInterrupt as e:  # interrupt.Signalled included
                name = getattr(e, "signal_name", "SIGINT")
                console.print(f"[bold yellow]{name}[/]: stopped", highlight=False)
                raise typer.Exit(code=exit_code(e)) from None

    @staticmethod
    def _one_line(e: Exception) -> None:
        if isinstance(e, ConfigError):
            fail(str(e))
        if isinstance(e, OSError):
            os_error(e)
        _print_error(f"unexpected {type(e).__name__}: {one_line(e, 300)} (HWATTACK_TRACEBACK=1 shows where)")
        raise typer.Exit(code=1) from None


def _flags_without_type(option_class=getattr(typer.core, "TyperOption", None)) -> None:
    """typer's rich help prints a type for every option, ``<bool>`` even for a flag that takes no
    value; a flag shows none, as in click's own help. (No setting of typer turns it off.)"""
    show = getattr(option_class, "display_type_rich", None)
    if show is None:
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) and self.metavar is None else show(self, ctx)

    option_class.display_type_rich = display_type_rich


_flags_without_type()
app = typer.Typer(cls=_Boundary, add_completion=False, no_args_is_help=True,
                  help="Attacks on AV car following, and defenders that stay safe.")
# Logs and pipes get a wide table instead of rich's 80-column default.
console = Console(stderr=True, width=None if sys.stderr.isatty() else 120)
out = Console(width=None if sys.stdout.isatty() else 120)

PICKLE_WARNING = "SB3 model files are pickles: load only files you trust."


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        out.print(f"hwattack {version('hwattack')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _single_torch_thread(
    _version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                  help="Print the version and exit."),
) -> None:
    """Every command runs torch on one thread: on these 2-core machines a second thread makes
    small-batch inference and SB3 training several times slower."""
    import torch

    torch.set_num_threads(1)


def _print_error(message: str) -> None:
    # markup off: a quoted value may hold [brackets]; one line, bounded, whatever the message holds
    console.print("[bold red]error:[/] ", end="", highlight=False)
    console.print(one_line(message, 2000), markup=False, highlight=False, soft_wrap=True)


def fail(message: str) -> None:
    _print_error(message)
    raise typer.Exit(code=2)


def os_error(e: OSError, what: str | None = None) -> None:
    """One line for a file that cannot be written or read: exit 1 for a full disk, else 2."""
    target = what or (repr(e.filename) if e.filename else None)
    _print_error(f"{target}: {e.strerror or e}" if target else f"{type(e).__name__}: {e}")
    raise typer.Exit(code=1 if e.errno in DISK_FULL else 2)


def run_script(main: Callable[[], None]) -> None:
    """Run a script's ``main`` (benchmarks/) as the CLI runs a command: a bad ``--set`` or run
    folder ends it with one line and exit code 2, not a traceback."""
    try:
        main()
    except ConfigError as e:
        try:
            fail(str(e))
        except typer.Exit as stop:
            raise SystemExit(stop.exit_code) from None
    except typer.Exit as e:  # fail() was called: the line is printed
        raise SystemExit(e.exit_code) from None


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


@app.command()
def train(
    scenario: str = typer.Option("follow", "--scenario", "-s", help="Scenario: a YAML in configs/."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML merged over the scenario's."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key, e.g. schedule.rounds=3 (repeatable)."),
    timesteps: Optional[int] = typer.Option(None, "--timesteps", "-n", min=1, help="Total env steps; the schedule is scaled to it."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**31 - 1, help="Seed; drawn and printed when not given."),
    out_dir: Path = typer.Option(Path("runs"), "--out", help="Parent folder of the numbered run folder."),
    algo: Optional[str] = typer.Option(None, "--algo", help="Defender algorithm: recurrent_ppo (default), ppo, a2c, sac, td3, tqc, ddpg, paper_dqn."),
    no_record: bool = typer.Option(False, "--no-record", help="Write no Rerun recordings during training."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue an interrupted run folder with its own config."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the resolved config and exit without training."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Also print each player's hyperparameters."),
) -> None:
    """Train a defender against a scheduled learning attacker, then evaluate it against every baseline.

    Ctrl-C (or SIGTERM) stops cleanly: the run folder keeps the models and metrics of the last
    completed phase and `hwattack train --resume RUN_DIR` continues from there.
    """
    from hwattack import evaluation, runs
    from hwattack.interrupt import Interrupted, StopFlag
    from hwattack.training import Checkpoint, check_constructible
    from hwattack.training import train as run_training

    if resume is not None:
        given = [name for name, v in (("--config", config), ("--set", set_), ("--timesteps", timesteps),
                                      ("--seed", seed), ("--algo", algo), ("--no-record", no_record)) if v]
        if given:
            fail(f"--resume continues a run with its own config.yaml and seed; drop {', '.join(given)}")
        cfg = _load_run_config(resume)
        status = runs.read_status(resume)
        if status.get("state") == "finished":
            fail(f"{str(resume)!r} finished already; nothing to resume")
        Checkpoint(resume).verify()  # a damaged or partial checkpoint is refused before anything is written
        run, seed = resume, cfg.seed
        console.print(f"resuming [bold]{run}[/] (seed {seed}, stopped during {status.get('stopped_during', '?')})")
    else:
        extra: dict = {"defender": {"algo": algo}} if algo else {}
        if no_record:
            extra["recording"] = {"enabled": False}
        try:
            cfg = resolve_train_config(scenario, config, set_, extra)
            if timesteps is not None:
                cfg = _scale_schedule(cfg, timesteps)
            check_constructible(cfg)
        except ConfigError as e:
            fail(str(e))
        if dry_run:
            out.print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="", highlight=False)
            return
        if seed is None:
            seed = cfg.seed if cfg.seed is not None else int(time.time_ns() % (2**31 - 1))
        cfg.seed = seed
        run = _new_run(out_dir, scenario, cfg, seed)
        console.print(f"run folder [bold]{run}[/]  seed [bold]{seed}[/]  (warning: {PICKLE_WARNING})")
    from hwattack.training import rollout_size, schedule_env_steps

    for role in ("defender", "attacker"):
        a = getattr(cfg, role)
        details = f", {a.hyperparams}" if verbose else f", rollouts of {rollout_size(a)} env steps"
        console.print(f"{role}: {a.algo}, n_envs={a.n_envs}{details}", highlight=False)
    s = cfg.schedule
    taken = schedule_env_steps(cfg)
    console.print(
        f"schedule: warm-up {s.warmup_steps}, {s.rounds} round(s) of attacker {s.attacker_steps} + defender "
        f"{s.defender_steps} steps; {taken} env steps in whole rollouts"
        + (f" (asked: {s.total_steps})" if taken != s.total_steps else ""),
        highlight=False,
    )

    runs.write_status(run, "running")
    started = time.perf_counter()
    stage = "training"
    try:
        with StopFlag() as stop:
            with _progress() as bar:
                task = bar.add_task("training", total=max(1, s.total_steps))
                result = run_training(
                    cfg,
                    run,
                    seed,
                    advance=lambda n: bar.advance(task, n),
                    log=bar.console.print,
                    set_total=lambda n: bar.update(task, total=max(1, n)),
                    stop=stop,
                    resume=resume is not None,
                )
            train_seconds = time.perf_counter() - started
            stage = "saving the models"
            runs.atomic_save_model(result.defender, run / "defender.zip")
            runs.atomic_save_model(result.attacker, run / "attacker.zip")
            trained_attacker = result.attacker if result.attacker_steps else None
            stage = "evaluation"
            rows, episodes, eval_seconds = _evaluate(cfg, result.defender, trained_attacker, stop=stop)
        stage = "writing the results"
        metrics = {  # deterministic for a seed; wall-clock figures go to timings.json
            "seed": seed,
            "total_steps": sum(p["steps"] for p in result.phases),
            "attacker_trained_steps": result.attacker_steps,
            "phases": result.phases,
            "validation": result.validation,
            "evaluation": evaluation.as_dicts(rows),
            "evaluation_episodes": evaluation.as_dicts(episodes),
        }
        caption = _caption(cfg, metrics["total_steps"])
        _write_tables(run, rows, caption)
        runs.atomic_write_json(run / "metrics.json", metrics)
        timings = {"train_seconds": round(train_seconds, 2), "eval_seconds": round(eval_seconds, 2), "phases": result.timings}
        runs.atomic_write_json(run / "timings.json", timings)
        runs.write_status(run, "finished")
    except Interrupted as e:
        _stop_cleanly(run, seed, e)
    except typer.Exit:
        raise
    except Exception as e:  # the boundary prints the line; the status says where it stopped
        _release(e)
        _mark_stopped(run, cfg, stage, "failed", error=_error_text(e))
        raise
    except KeyboardInterrupt as e:  # a second signal: no graceful stop, the checkpoint still holds
        _mark_stopped(run, cfg, stage, "interrupted", signal=getattr(e, "signal_name", "SIGINT"))
        raise
    short = evaluation.summary(rows)
    out.print(evaluation.to_summary_rich_table(short, title=caption) if short else evaluation.to_rich_table(rows, title=caption))
    console.print(f"the full table (every baseline, regret, final deviation): {run / 'evaluation.md'}")
    console.print(f"done in {train_seconds + eval_seconds:.0f} s; artefacts in [bold]{run}[/]")


def _new_run(out_dir: Path, scenario: str, cfg: TrainConfig, seed: int) -> Path:
    """A new numbered run folder under ``out_dir`` with its bundle; a folder that cannot be made
    or written is one line (and no half-made run folder is left)."""
    import shutil

    from hwattack import runs

    if out_dir.exists() and not out_dir.is_dir():
        fail(f"--out {str(out_dir)!r} is a file; give a folder (run folders are made inside it)")
    try:
        run = runs.new_run_dir(out_dir, scenario)
    except OSError as e:
        os_error(e, f"--out {str(out_dir)!r}")
    try:
        runs.write_bundle(run, cfg.model_dump(mode="json"), seed)
    except BaseException:
        shutil.rmtree(run, ignore_errors=True)
        raise
    return run


def _release(e: BaseException) -> None:
    """Drop the local variables of the frames ``e`` unwound: a writer that failed on a full disk
    still holds its (deleted) file open there, and the space it took comes back only when closed."""
    import gc
    import traceback

    seen = set()
    while e is not None and id(e) not in seen:  # the exceptions it was raised during, too
        seen.add(id(e))
        traceback.clear_frames(e.__traceback__)
        e = e.__context__ or e.__cause__
    gc.collect()


def _error_text(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename:
        return f"{e.filename}: {e.strerror}"
    return one_line(f"{type(e).__name__}: {e}" if not isinstance(e, ConfigError) else e, 500)


def _mark_stopped(run: Path, cfg: TrainConfig, stage: str, state: str, **details) -> None:
    """status.json after a run stopped on an error or a second signal: where, and why. Best effort:
    on a full disk even this small write can fail, and the error line says it all."""
    from hwattack import runs
    from hwattack.training import Checkpoint, schedule_plan

    if stage == "training":
        try:
            completed = Checkpoint(run).verify()[1]["completed"]
            plan = schedule_plan(cfg)
            stage = plan[completed].name if completed < len(plan) else "training"
            details["completed_phases"] = completed
        except ConfigError:  # stopped before the first checkpoint
            details["completed_phases"] = 0
    try:
        runs.write_status(run, state, stopped_during=stage, **details)
    except OSError:
        pass


def _stop_cleanly(run: Path, seed: int, e) -> None:
    """Leave the last completed phase's models and metrics in the run folder, and a status marker."""
    from hwattack import runs
    from hwattack.training import Checkpoint

    unit, state = Checkpoint(run).verify()
    for role in ("defender", "attacker"):
        runs.atomic_write_bytes(run / f"{role}.zip", (unit / f"{role}.zip").read_bytes())
    runs.atomic_write_json(
        run / "metrics.json",
        {"seed": seed, "interrupted": {"signal": e.signal_name, "during": e.where}, "phases": state["phases"]},
    )
    runs.write_status(run, "interrupted", stopped_during=e.where, signal=e.signal_name,
                      completed_phases=state["completed"])
    console.print(
        f"[bold yellow]{e.signal_name}[/] during {e.where}: saved the models and metrics of the last completed "
        f"phase ({state['completed']} done) in {run}; continue with: hwattack train --resume {run}",
        highlight=False,
    )
    raise typer.Exit(code=130 if e.signal_name == "SIGINT" else 143)


def _scale_schedule(cfg: TrainConfig, timesteps: int) -> TrainConfig:
    from hwattack.training import scale_schedule

    return scale_schedule(cfg, timesteps)


def _caption(cfg: TrainConfig, trained_steps: int | None = None) -> str:
    e = cfg.evaluation
    text = f"{e.episodes} episode(s) of {cfg.scenario.duration:g} s per cell, seeds {e.seed}..{e.seed + e.episodes - 1}"
    if trained_steps is not None:
        text += f"; training seed {cfg.seed}, {trained_steps} env steps"
    return text


def _evaluate(cfg: TrainConfig, defender_model=None, attacker_model=None, defenders=None, attackers=None, stop=None):
    from hwattack import evaluation
    from hwattack.players import ModelPlayer, make_player
    from hwattack.training import learned_player

    e = cfg.evaluation
    defender_factories: dict[str, Callable] = {}
    if defender_model is not None:
        defender_factories["learned"] = lambda: ModelPlayer(defender_model, "defender", name="learned")
    for spec in defenders if defenders is not None else e.defenders:
        defender_factories[spec] = lambda spec=spec: make_player(spec, "defender")
    attacker_factories: dict[str, Callable] = {}
    for spec in attackers if attackers is not None else e.attacks:
        attacker_factories[spec] = lambda spec=spec: make_player(spec, "attacker")
    if attacker_model is not None:
        attacker_factories["learned"] = learned_player(cfg, attacker_model, "attacker")
    total = len(defender_factories) * len(attacker_factories) * e.episodes
    start = time.perf_counter()
    def advance(n: int) -> None:
        bar.advance(task, n)
        if stop is not None:
            stop.check("evaluation")

    with _progress() as bar:
        task = bar.add_task("evaluation", total=total)
        try:
            episodes = evaluation.evaluate(cfg.scenario, defender_factories, attacker_factories, e.episodes, e.seed, advance)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    return evaluation.summarize(episodes), episodes, time.perf_counter() - start


def _write_tables(run: Path, rows, caption: str) -> None:
    from hwattack import evaluation, runs

    runs.atomic_write_text(run / "evaluation.md", evaluation.to_markdown(rows, caption=caption))
    runs.atomic_write_text(run / "evaluation.csv", evaluation.to_csv(rows))


def _load_run_config(run: Path) -> TrainConfig:
    if not run.is_dir():
        fail(f"run folder {str(run)!r} does not exist")
    path = run / "config.yaml"
    if not path.is_file():
        fail(f"{str(run)!r} is not a run folder: it has no config.yaml")
    try:
        return TrainConfig.model_validate(load_yaml(path))
    except ConfigError as e:
        fail(str(e))
    except Exception as e:  # pydantic ValidationError
        msg = format_validation_error(e) if hasattr(e, "errors") else str(e)
        fail(f"{path}: {msg}")
    raise AssertionError


@app.command()
def evaluate(
    run_dir: Optional[Path] = typer.Argument(None, help="A run folder written by `hwattack train`."),
    scenario: str = typer.Option("follow", "--scenario", "-s", help="Scenario, when no run folder is given."),
    defender: list[str] = typer.Option([], "--defender", help="Baseline spec (repeatable) or one model .zip."),
    attacker: list[str] = typer.Option([], "--attacker", help="Scripted spec (repeatable) or one model .zip."),
    algo: str = typer.Option("recurrent_ppo", "--algo", help="Algorithm of model files given with --defender/--attacker: recurrent_ppo, ppo, a2c, sac, td3, tqc, ddpg, paper_dqn."),
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1, help="Episodes per cell."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="First evaluation seed."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key (repeatable)."),
    as_json: bool = typer.Option(False, "--json", help="Print the table as JSON."),
    replay: bool = typer.Option(False, "--replay", help="Play a run folder's episodes again instead of printing its saved table."),
) -> None:
    """Print the evaluation table of a run folder (the saved one unless --replay or other players,
    episodes or settings are asked for), or of named defenders and attackers."""
    from hwattack import evaluation, runs
    from hwattack.players import validate_spec

    saved = run_dir / "metrics.json" if run_dir is not None else None
    if saved is not None and saved.is_file() and not (replay or defender or attacker or episodes or seed is not None or set_):
        cfg = _load_run_config(run_dir)
        metrics = runs.read_json(saved)
        if "evaluation" in metrics:
            try:
                rows = [evaluation.CellSummary(**r) for r in metrics["evaluation"]]
            except (TypeError, AttributeError):
                fail(f"{saved}: its evaluation table is damaged; --replay plays the episodes again")
            _print_rows(rows, as_json, _caption(cfg, metrics.get("total_steps")))
            if not as_json:
                console.print(f"the table saved in {saved}; --replay plays the episodes again")
            return
    trained = None
    try:
        if run_dir is not None:
            cfg = _override(_load_run_config(run_dir), set_)
            if (run_dir / "metrics.json").is_file():  # read before the episodes are replayed
                trained = runs.read_json(run_dir / "metrics.json").get("total_steps")
        else:
            cfg = resolve_train_config(scenario, None, set_)
    except ConfigError as e:
        fail(str(e))
    updates = {k: v for k, v in (("episodes", episodes), ("seed", seed)) if v is not None}
    if updates:
        cfg.evaluation = cfg.evaluation.model_copy(update=updates)

    models: dict[str, object] = {}
    named: dict[str, list[str] | None] = {"defender": None, "attacker": None}
    for role, specs in (("defender", defender), ("attacker", attacker)):
        if not specs:
            continue
        named[role] = []
        model_files = [spec for spec in specs if spec.endswith(".zip")]
        if len(model_files) > 1:  # the table has one "learned" row per role
            fail(f"--{role} takes one model file per run, got {len(model_files)} ({', '.join(model_files)}); "
                 "evaluate them one at a time")
        for spec in specs:
            if spec.endswith(".zip"):
                console.print(f"loading {spec} ({PICKLE_WARNING})")
                models[role] = _load_or_fail(algo, Path(spec))
                continue
            try:
                validate_spec(spec, role)
            except ValueError as e:
                fail(str(e))
            named[role].append(spec)
    if run_dir is not None and not defender and not attacker:
        console.print(f"loading the run's defender.zip and attacker.zip ({PICKLE_WARNING})")
        models["defender"] = _load_or_fail(cfg.defender.algo, run_dir / "defender.zip")
        models["attacker"] = _load_or_fail(cfg.attacker.algo, run_dir / "attacker.zip")
    rows, _, _ = _evaluate(cfg, models.get("defender"), models.get("attacker"), named["defender"], named["attacker"])
    _print_rows(rows, as_json, _caption(cfg, trained))


def _print_rows(rows, as_json: bool, caption: str) -> None:
    from hwattack import evaluation

    if as_json:
        sys.stdout.write(json.dumps(evaluation.as_dicts(rows), indent=2) + "\n")
    else:
        out.print(evaluation.to_rich_table(rows, title=caption))


def _override(cfg: TrainConfig, items: list[str]) -> TrainConfig:
    from hwattack.config import apply_overrides

    if not items:
        return cfg
    try:
        return TrainConfig.model_validate(apply_overrides(cfg.model_dump(mode="json"), items))
    except Exception as e:
        raise ConfigError(format_validation_error(e)) from None


def _load_or_fail(algo: str, path: Path):
    from hwattack.training import load_model

    try:
        return load_model(algo, path)
    except ConfigError as e:
        fail(str(e))


@app.command()
def scenarios() -> None:
    """List the scenarios (YAML files in configs/), each with what it is."""
    from hwattack.config import scenario_description, scenario_names

    names = scenario_names()
    width = max(map(len, names))
    for name in names:
        out.print(f"{name:<{width}}  {scenario_description(name)}", highlight=False, markup=False)


from hwattack import cli_compare, cli_record, cli_reproduce  # noqa: E402  (record / view, compare, reproduce)

cli_record.register(app)
cli_compare.register(app)
cli_reproduce.register(app)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
