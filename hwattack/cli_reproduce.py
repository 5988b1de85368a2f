"""``hwattack reproduce``: the paper's three experiments end to end (:mod:`hwattack.reproduce`).

:func:`register` adds the command to the main typer app (``hwattack.cli``). The helpers of
``hwattack.cli`` are imported inside the command, so this module can be imported from either side.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer


def reproduce(
    out_dir: Optional[Path] = typer.Option(
        None, "--out", help="Folder for every artefact; new or empty (default: a new runs/reproduce_N)."
    ),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**31 - 1, help="Training seed of both experiments; drawn and printed when not given."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Seeded episodes per (defender, attacker) cell."),
    timesteps: Optional[int] = typer.Option(
        None, "--timesteps", "-n", min=1, help="Env steps of EACH experiment's training, the schedule scaled to it (default: the scenarios' own schedule)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key in both experiments' configs, e.g. scenario.duration=20 (repeatable)."),
    algo: Optional[str] = typer.Option(None, "--algo", help="Defender algorithm (default: the scenario's, recurrent_ppo)."),
) -> None:
    """The paper's three experiments: attack on the beacon only (Fig. att2beacon), on all sensors
    (Fig. att2all), and the learned defender against the Kalman baseline (Fig. comp).

    Writes into --out: att2beacon/ and att2all/ (run folders, as `hwattack train` writes them),
    att2beacon.png, att2all.png, comp.png, att2beacon.rrd, att2all.rrd, results.json (every number,
    deterministic for a seed) and timings.json.
    """
    from hwattack import cli, runs
    from hwattack import reproduce as rp
    from hwattack.config import ConfigError
    from hwattack.interrupt import Interrupted, StopFlag

    try:
        configs = rp.resolve_configs(set_, algo, timesteps)
    except ConfigError as e:
        cli.fail(str(e))
    if out_dir is None:
        out_dir = runs.new_run_dir("runs", "reproduce")
    elif out_dir.exists() and not out_dir.is_dir():
        cli.fail(f"--out {str(out_dir)!r} is a file; give a new or empty folder")
    elif out_dir.is_dir() and any(out_dir.iterdir()):
        cli.fail(f"--out {str(out_dir)!r} already holds files and reproduce never overwrites; give a new or empty folder")
    if seed is None:
        seed = int(time.time_ns() % (2**31 - 1))
        cli.console.print(f"drew seed [bold]{seed}[/] (repeat with --seed {seed})")
    args = rp.Args(out=out_dir, seed=seed, episodes=episodes, timesteps=timesteps, overrides=list(set_), algo=algo)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs.atomic_write_text(out_dir / "command.txt", runs.command_line() + "\n")
    cli.console.print(f"reproducing into [bold]{out_dir}[/]  seed [bold]{seed}[/]  (warning: {cli.PICKLE_WARNING})")
    for name, cfg in configs.items():
        s = cfg.schedule
        cli.console.print(
            f"{name} ({rp.EXPERIMENTS[name]}): defender {cfg.defender.algo}, attacker {cfg.attacker.algo}; warm-up "
            f"{s.warmup_steps}, {s.rounds} round(s) of attacker {s.attacker_steps} + defender {s.defender_steps} steps; "
            f"{episodes} episode(s) of {cfg.scenario.duration:g} s per cell",
            highlight=False,
        )

    started = time.perf_counter()
    with StopFlag() as stop:
        try:
            with cli._progress() as bar:
                tasks: dict[str, int] = {}

                def task(description: str, total: int):
                    tasks[description] = bar.add_task(description, total=total)

                    def advance(n: int) -> None:
                        bar.advance(tasks[description], n)
                        stop.check(description)

                    return advance

                hooks = rp.Hooks(
                    log=bar.console.print,
                    task=task,
                    retotal=lambda description, total: bar.update(tasks[description], total=total),
                    stop=stop,
                )
                results = rp.run(args, configs, hooks)
        except Interrupted as e:
            for name in configs:
                if runs.read_status(out_dir / name).get("state") == "running":
                    runs.write_status(out_dir / name, "interrupted", stopped_during=e.where, signal=e.signal_name)
            cli.console.print(
                f"[bold yellow]{e.signal_name}[/] during {e.where}: stopped; {out_dir} holds what was finished. "
                "reproduce does not resume: run it again into a new folder.",
                highlight=False,
            )
            raise typer.Exit(code=130 if e.signal_name == "SIGINT" else 143)
        except (ConfigError, ValueError, OSError) as e:
            cli.fail(str(e))
    cli.out.print(_table(rp.headline(results), results))
    cli.console.print(f"done in {time.perf_counter() - started:.0f} s; results in [bold]{out_dir / 'results.json'}[/]")


def _table(rows: list[dict], results: dict):
    from rich.table import Table

    seeds = results["episode_seeds"]
    table = Table(title=f"{results['episodes']} episode(s) per cell, seeds {seeds[0]}..{seeds[1]}; training seed {results['seed']}")
    columns = [("experiment", "experiment"), ("attacker", "attacker"), ("defender", "defender"),
               ("mean_abs_deviation", "mean |dev| m"), ("final_deviation", "final dev m"),
               ("mean_regret", "regret m^2"), ("beacon_weight_first_10s", "w_beacon 0-10 s"),
               ("beacon_weight_last_10s", "w_beacon last 10 s"), ("mean_bias", "bias m/s"),
               ("collisions", "coll.")]
    for key, title in columns:
        table.add_column(title, justify="left" if key in ("experiment", "attacker", "defender") else "right")
    previous = None
    for r in rows:
        if previous is not None and (r["experiment"], r["attacker"]) != previous:
            table.add_section()
        previous = (r["experiment"], r["attacker"])
        table.add_row(*(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k, _ in columns))
    return table


def register(app: typer.Typer) -> None:
    """Add ``reproduce`` to ``app``."""
    app.command("reproduce")(reproduce)
