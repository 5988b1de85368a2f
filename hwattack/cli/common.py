"""What every ``hwattack`` command shares: the consoles, the one-line errors, the progress bar, the
evaluation of a config's cells and the table printer. Commands import this module only, never
each other or the package, so the CLI has no import circle."""

from __future__ import annotations

import errno
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from hwattack.config import ConfigError, TrainConfig, one_line

#: ENOSPC and EDQUOT: the machine, not the input, is at fault (exit 1, not 2).
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)

def _width(stream) -> int | None:
    """A terminal's own width, or COLUMNS where it is set (rich reads it); logs and pipes without
    it get 120 columns instead of rich's 80."""
    return None if stream.isatty() or os.environ.get("COLUMNS", "").isdigit() else 120


# messages on stderr are log lines, never wrapped mid-sentence (a table or a bar still fits the width)
console = Console(stderr=True, width=_width(sys.stderr), soft_wrap=True)
out = Console(width=_width(sys.stdout))

PICKLE_WARNING = "warning: SB3 .zip model files are pickles, and loading one runs the code it holds: load only files you trust"
#: The one flag that lets a command unpickle an SB3 .zip (hwattack.model_files).
TRUST_PICKLE_HELP = "Also load SB3 .zip model files (an earlier version's run folders, models from elsewhere): they are pickles, and loading one runs the code it holds."


def print_error(message: str) -> None:
    # markup off: a quoted value may hold [brackets]; one line, bounded, whatever the message holds
    console.print("[bold red]error:[/] ", end="", highlight=False)
    console.print(one_line(message, 2000), markup=False, highlight=False, soft_wrap=True)


def fail(message: str) -> None:
    print_error(message)
    raise typer.Exit(code=2)


def os_error(e: OSError, what: str | None = None) -> None:
    """One line for a file that cannot be written or read: exit 1 for a full disk, else 2."""
    target = what or (repr(e.filename) if e.filename else None)
    print_error(f"{target}: {e.strerror or e}" if target else f"{type(e).__name__}: {e}")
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


def progress() -> Progress:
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


def caption(cfg: TrainConfig, trained_steps: int | None = None) -> str:
    e = cfg.evaluation
    text = f"{e.episodes} episode(s) of {cfg.scenario.duration:g} s per cell, seeds {e.seed}..{e.seed + e.episodes - 1}"
    if trained_steps is not None:
        text += f"; training seed {cfg.seed}, {trained_steps} env steps"
    return text


def evaluate_cells(cfg: TrainConfig, defender_model=None, attacker_model=None, defenders=None, attackers=None, stop=None):
    """Every (defender, attacker) cell of ``cfg.evaluation`` (or of the given specs), with a progress
    bar: (rows, episodes, seconds). A learned model plays as ``learned``."""
    from hwattack import evaluation
    from hwattack.players import model_factory, spec_factories
    from hwattack.training import learned_player

    e = cfg.evaluation
    defender_factories: dict[str, Callable] = {}
    if defender_model is not None:
        defender_factories["learned"] = model_factory(defender_model, "defender")
    defender_factories |= spec_factories(defenders if defenders is not None else e.defenders, "defender")
    attacker_factories = spec_factories(attackers if attackers is not None else e.attacks, "attacker")
    if attacker_model is not None:
        attacker_factories["learned"] = learned_player(cfg, attacker_model, "attacker")
    total = len(defender_factories) * len(attacker_factories) * e.episodes
    start = time.perf_counter()

    def advance(n: int) -> None:
        bar.advance(task, n)
        if stop is not None:
            stop.check("evaluation")

    with progress() as bar:
        task = bar.add_task("evaluation", total=total)
        try:
            episodes = evaluation.evaluate(cfg.scenario, defender_factories, attacker_factories, e.episodes, e.seed, advance)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    return evaluation.summarize(episodes), episodes, time.perf_counter() - start


def print_rows(rows, as_json: bool, title: str) -> None:
    """An evaluation table on stdout: the terminal table, or JSON for scripts."""
    from hwattack import evaluation

    if as_json:
        sys.stdout.write(json.dumps(evaluation.as_dicts(rows), indent=2) + "\n")
    else:
        out.print(evaluation.to_rich_table(rows, title=title))


def load_model(cfg: TrainConfig, role: str, path: Path, trust_pickle: bool = False):
    """``role``'s model file at ``path`` rebuilt on ``cfg``'s scenario; a file that is not one of this
    package's (an SB3 .zip without ``trust_pickle``, a planted pickle, a damaged file) is one line."""
    from hwattack.training import load_model as load

    if trust_pickle and path.suffix == ".zip":
        console.print(f"loading {path} ({PICKLE_WARNING})", highlight=False, soft_wrap=True)
    try:
        return load(cfg, role, path, trust_pickle=trust_pickle)
    except ConfigError as e:
        fail(str(e))


def load_run_model(run_dir: Path, cfg: TrainConfig, role: str, trust_pickle: bool = False):
    """A run folder's trained model of ``role`` (an earlier version's SB3 .zip with ``trust_pickle``)."""
    from hwattack.training import load_run_model as load

    if trust_pickle and not (run_dir / f"{role}.pt").is_file():
        console.print(f"loading {run_dir / f'{role}.zip'} ({PICKLE_WARNING})", highlight=False, soft_wrap=True)
    try:
        return load(run_dir, cfg, role, trust_pickle)
    except ConfigError as e:
        fail(str(e))
