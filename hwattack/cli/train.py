"""``hwattack train``: a defender trained against the scheduled learning attacker, then evaluated."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Optional

import typer
import yaml

from hwattack.cli.common import caption, console, evaluate_cells, fail, os_error, out, progress
from hwattack.config import ConfigError, TrainConfig, one_line, resolve_train_config

def train(
    scenario: str = typer.Option("follow", "--scenario", "-s", help="Scenario: a YAML in configs/."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML merged over the scenario's."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key, e.g. schedule.rounds=3 (repeatable)."),
    timesteps: Optional[int] = typer.Option(None, "--timesteps", "-n", min=1, help="Total env steps, give or take one rollout; the schedule is scaled to it."),
    eval_episodes: Optional[int] = typer.Option(None, "--eval-episodes", min=1, help="Evaluation episodes per cell (default: evaluation.episodes, 5)."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**31 - 1, help="Seed; drawn and printed when not given."),
    out_dir: str = typer.Option("runs", "--out", help="Parent folder of the numbered run folder."),
    algo: Optional[str] = typer.Option(None, "--algo", help="Defender algorithm: recurrent_ppo (default), ppo, a2c, sac, td3, tqc, ddpg, paper_dqn (or recurrent-ppo, paper-dqn)."),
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
    from hwattack.training import Checkpoint, check_constructible, rollout_size, save_run_models, scale_schedule
    from hwattack.training import train as run_training

    with contextlib.ExitStack() as held:  # the run folder's writer lock, from when the folder is known
        if resume is not None:
            given = [name for name, v in (("--config", config), ("--set", set_), ("--timesteps", timesteps),
                                          ("--eval-episodes", eval_episodes), ("--seed", seed), ("--algo", algo),
                                          ("--no-record", no_record)) if v]
            if given:
                fail(f"--resume continues a run with its own config.yaml and seed; drop {', '.join(given)}")
            folder = runs.RunFolder.open(resume)
            cfg = folder.config()
            status = folder.status()
            if status.get("state") == "finished":
                fail(f"{str(resume)!r} finished already; nothing to resume")
            held.enter_context(folder.writer_lock())  # a second writer is refused before it reads the checkpoint
            completed = Checkpoint(resume).verify()[1]["completed"]  # a damaged checkpoint is refused before any write
            run, seed = folder, cfg.seed
            removed = runs.remove_stale_temporaries(run.path)
            console.print(f"resuming [bold]{run}[/] (seed {seed}, {_how_it_stopped(cfg, status, completed)}"
                          + (f"; removed {len(removed)} temporary file(s) it left" if removed else "") + ")",
                          soft_wrap=True)
        else:
            if not out_dir.strip():
                fail("--out is empty; give the folder the run folders go in, e.g. --out runs")
            extra: dict = {"defender": {"algo": algo}} if algo else {}
            if no_record:
                extra["recording"] = {"enabled": False}
            if eval_episodes is not None:
                extra["evaluation"] = {"episodes": eval_episodes}
            cfg = resolve_train_config(scenario, config, set_, extra)
            check_constructible(cfg)  # the hyperparameters first: the rollouts the budget is counted in are theirs
            if timesteps is not None:
                cfg = scale_schedule(cfg, timesteps)
            if dry_run:
                out.print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="", highlight=False)
                return
            if seed is None:
                seed = cfg.seed if cfg.seed is not None else int(time.time_ns() % (2**31 - 1))
            cfg.seed = seed
            run = _new_run(Path(out_dir), scenario, cfg, seed)
            held.enter_context(run.writer_lock())
            console.print(f"run folder [bold]{run}[/]  seed [bold]{seed}[/]")

        for role in ("defender", "attacker"):
            a = getattr(cfg, role)
            details = f", {a.hyperparams}" if verbose else f", rollouts of {rollout_size(a)} env steps"
            console.print(f"{role}: {a.algo}, n_envs={a.n_envs}{details}", highlight=False)
        s = cfg.schedule
        console.print(schedule_line(cfg, timesteps if resume is None else None), highlight=False)

        run.set_status("running")
        started = time.perf_counter()
        stage = "training"
        try:
            with StopFlag() as stop:
                with progress() as bar:
                    task = bar.add_task("training", total=max(1, s.total_steps))
                    result = run_training(
                        cfg,
                        run.path,
                        seed,
                        advance=lambda n: bar.advance(task, n),
                        log=bar.console.print,
                        set_total=lambda n: bar.update(task, total=max(1, n)),
                        stop=stop,
                        resume=resume is not None,
                    )
                train_seconds = time.perf_counter() - started
                stage = "saving the models"
                save_run_models(run.path, cfg, result.defender, result.attacker)
                trained_attacker = result.attacker if result.attacker_steps else None
                stage = "evaluation"
                rows, episodes, eval_seconds = evaluate_cells(cfg, result.defender, trained_attacker, stop=stop)
            stage = "writing the results"
            total_steps = sum(p["steps"] for p in result.phases)
            title = caption(cfg, total_steps)
            write_results(run, rows, title)
            run.write_training(result, seed, train_seconds, timings={"eval_seconds": round(eval_seconds, 2)}, metrics={
                "validation": result.validation,
                **({"searched_attacks": result.searched} if result.searched else {}),
                "evaluation": evaluation.as_dicts(rows),
                "evaluation_episodes": evaluation.as_dicts(episodes),
            })
            run.set_status("finished")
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
        out.print(evaluation.to_summary_rich_table(short, title=title) if short else evaluation.to_rich_table(rows, title=title))
        console.print(f"the full table (every baseline, regret, final deviation): {run / 'evaluation.md'}")
        console.print(f"done in {train_seconds + eval_seconds:.0f} s; artefacts in [bold]{run}[/]")


def _new_run(out_dir: Path, scenario: str, cfg: TrainConfig, seed: int):
    """A new numbered run folder under ``out_dir`` with its bundle; a folder that cannot be made
    or written is one line (and no half-made run folder is left)."""
    from hwattack import runs

    if out_dir.exists() and not out_dir.is_dir():
        fail(f"--out {str(out_dir)!r} is a file; give a folder (run folders are made inside it)")
    try:
        path = runs.new_run_dir(out_dir, scenario)
    except OSError as e:
        os_error(e, f"--out {str(out_dir)!r}")
    return runs.RunFolder.with_bundle(path, cfg.model_dump(mode="json"), seed)


def _how_it_stopped(cfg: TrainConfig, status: dict, completed: int) -> str:
    """Where the previous process of a run stopped: what its status says, or, when it died without
    a word (SIGKILL, a crash, a power cut: status ``running``), the phase after its checkpoint."""
    from hwattack.training import schedule_plan

    if status.get("stopped_during"):
        return f"stopped during {status['stopped_during']}"
    plan = schedule_plan(cfg)
    phase = plan[completed].name if completed < len(plan) else "the evaluation"
    return f"its process died during {phase}, after {completed} completed phase(s)"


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


def _mark_stopped(run, cfg: TrainConfig, stage: str, state: str, **details) -> None:
    """status.json after a run stopped on an error or a second signal: where, and why. Best effort:
    on a full disk even this small write can fail, and the error line says it all."""
    from hwattack.training import Checkpoint, schedule_plan

    if stage == "training":
        try:
            completed = Checkpoint(run.path).verify()[1]["completed"]
            plan = schedule_plan(cfg)
            stage = plan[completed].name if completed < len(plan) else "training"
            details["completed_phases"] = completed
        except ConfigError:  # stopped before the first checkpoint
            details["completed_phases"] = 0
    try:
        run.set_status(state, stopped_during=stage, **details)
    except OSError:
        pass


def _stop_cleanly(run, seed: int, e) -> None:
    """Leave the last completed phase's models and metrics in the run folder, and a status marker."""
    from hwattack import runs
    from hwattack.training import Checkpoint

    unit, state = Checkpoint(run.path).verify()
    for role in ("defender", "attacker"):
        runs.atomic_write_bytes(run / f"{role}.pt", (unit / f"{role}.pt").read_bytes())
    runs.atomic_write_json(
        run / "metrics.json",
        {"seed": seed, "interrupted": {"signal": e.signal_name, "during": e.where}, "phases": state["phases"]},
    )
    run.set_status("interrupted", stopped_during=e.where, signal=e.signal_name, completed_phases=state["completed"])
    console.print(
        f"[bold yellow]{e.signal_name}[/] during {e.where}: saved the models and metrics of the last completed "
        f"phase ({state['completed']} done) in {run}; continue with: hwattack train --resume {run}",
        highlight=False,
    )
    raise typer.Exit(code=130 if e.signal_name == "SIGINT" else 143)


def schedule_line(cfg: TrainConfig, timesteps: int | None) -> str:
    """What the schedule trains, in whole rollouts, and what was asked when that differs: the
    schedule's own total, or ``--timesteps`` (which it trains give or take one rollout:
    training.scale_schedule refuses anything else)."""
    from hwattack.training import schedule_env_steps

    s = cfg.schedule
    taken = schedule_env_steps(cfg)
    asked = s.total_steps if timesteps is None else timesteps
    return (f"schedule: warm-up {s.warmup_steps}, {s.rounds} round(s) of attacker {s.attacker_steps} + defender "
            f"{s.defender_steps} steps; {taken} env steps in whole rollouts" + (f" (asked: {asked})" if taken != asked else ""))


def write_results(run, rows, title: str) -> None:
    """The evaluation tables of a finished run (a seam of the kill -9 tests: results come last)."""
    run.write_table(rows, title)


def register(app: typer.Typer) -> None:
    app.command()(train)
