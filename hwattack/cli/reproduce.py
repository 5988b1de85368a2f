"""``hwattack reproduce``: the paper's three experiments end to end (:mod:`hwattack.reproduce`).

:func:`register` adds the command to the main typer app (``hwattack.cli``).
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
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**31 - 1, help="Training seed of every experiment of every pass; drawn and printed when not given."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Seeded episodes per (defender, attacker) cell."),
    timesteps: Optional[int] = typer.Option(
        None, "--timesteps", "-n", min=1, help="Env steps of EACH experiment's training, the schedule scaled to it (default: the scenarios' own schedule)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key in every experiment's config, in every pass, e.g. scenario.duration=20 (repeatable)."),
    algo: Optional[str] = typer.Option(None, "--algo", help="Defender algorithm (default: the scenario's, recurrent_ppo)."),
    law: str = typer.Option("both", "--law", help="Follower law of the pass(es): gm (the paper's printed model), gm_feedback (its suggested fix, the default scenarios'), or both."),
) -> None:
    """The paper's three experiments: attack on the beacon only (Fig. att2beacon), on all sensors
    (Fig. att2all), and the learned defender against the Kalman baseline (Fig. comp), once per
    follower law (--law): gm, the paper's printed model, and gm_feedback, the fix it suggests.

    Writes into --out, per law: LAW/att2beacon/ and LAW/att2all/ (run folders, as `hwattack train`
    writes them), LAW/att2beacon.png, LAW/att2all.png, LAW/comp.png, LAW/att2beacon.rrd,
    LAW/att2all.rrd; and for all passes results.json (every number, deterministic for a seed, with
    the paper's "close to 10 m" beside each law) and timings.json.
    """
    from hwattack import runs
    from hwattack.cli import common as cli
    from hwattack import reproduce as rp
    from hwattack.config import ConfigError
    from hwattack.interrupt import Interrupted, StopFlag

    try:
        laws = rp.parse_laws(law)
        configs = rp.resolve_configs(set_, algo, timesteps, laws)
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
    args = rp.Args(out=out_dir, seed=seed, episodes=episodes, timesteps=timesteps, overrides=list(set_), algo=algo, laws=laws)
    out_dir.mkdir(parents=True, exist_ok=True)
    with runs.writer_lock(out_dir, "reproduce folder"):  # one writer at a time
        runs.atomic_write_text(out_dir / "command.txt", runs.command_line() + "\n")
        cli.console.print(f"reproducing into [bold]{out_dir}[/]  seed [bold]{seed}[/]")
        for law_name, law_configs in configs.items():
            for name, cfg in law_configs.items():
                s = cfg.schedule
                cli.console.print(
                    f"{law_name}/{name} ({rp.EXPERIMENTS[name]}): defender {cfg.defender.algo}, attacker {cfg.attacker.algo}; warm-up "
                    f"{s.warmup_steps}, {s.rounds} round(s) of attacker {s.attacker_steps} + defender {s.defender_steps} steps; "
                    f"{episodes} episode(s) of {cfg.scenario.duration:g} s per cell",
                    highlight=False,
                )

        started = time.perf_counter()
        with StopFlag() as stop:
            try:
                with cli.progress() as bar:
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
                for law_name, law_configs in configs.items():
                    for name in law_configs:
                        run = out_dir / law_name / name
                        if runs.read_status(run).get("state") == "running":
                            runs.write_status(run, "interrupted", stopped_during=e.where, signal=e.signal_name)
                cli.console.print(
                    f"[bold yellow]{e.signal_name}[/] during {e.where}: stopped; {out_dir} holds what was finished. "
                    "reproduce does not resume: run it again into a new folder.",
                    highlight=False,
                )
                raise typer.Exit(code=130 if e.signal_name == "SIGINT" else 143)
            except (ConfigError, ValueError, OSError) as e:
                cli.fail(str(e))
        rows = rp.headline(results)
        for law_name in results["laws"]:  # one table per law: eleven columns fit no wider terminal
            cli.out.print(_table([r for r in rows if r["law"] == law_name], results, law_name))
        cli.out.print(_claim_table(results["claim_10m"]))
        cli.console.print(f"done in {time.perf_counter() - started:.0f} s; results in [bold]{out_dir / 'results.json'}[/]")


def _table(rows: list[dict], results: dict, law: str):
    from hwattack.tables import Column, Table, text

    seeds = results["episode_seeds"]
    columns = [text("experiment"), text("attacker"), text("defender"),
               Column("mean_abs_deviation", "mean |dev| m"), Column("final_deviation", "final dev m"),
               Column("mean_regret", "regret m^2"), Column("beacon_weight_first_10s", "w_beacon 0-10 s"),
               Column("beacon_weight_last_10s", "w_beacon last 10 s"), Column("mean_bias", "bias m/s"),
               Column("collisions", "coll.")]
    title = (f"follower law {law}: {results['episodes']} episode(s) per cell, seeds {seeds[0]}..{seeds[1]}; "
             f"training seed {results['seed']}")
    return Table(columns, rows, title=title, group_by=("experiment", "attacker")).rich()


def _claim_table(claim: dict):
    """The paper's "close to 10 m" under the all-sensor attack beside each law: final deviation [m]."""
    from hwattack.tables import Column, Table, text

    measured_names = [f"{m['defender']} vs {m['attacker']}" for m in claim["rows"][0]["measured"]]
    columns = [text("law"), Column("s"), Column("closed", "closed form w_iv^T tau"), *(Column(n) for n in measured_names)]
    rows = []
    for r in claim["rows"]:
        cf = r["closed_form_inverse_variance"]
        closed = f"{cf['deviation_at_end']:.3g}" + (f" (coll. {cf['collision_time']:g} s)" if cf["collision_time"] is not None else "")
        measured = {n: f"{m['final_deviation']:.3g} ({m['collisions']}/{m['episodes']})" for n, m in zip(measured_names, r["measured"])}
        rows.append({"law": r["law"], "s": f"{r['seconds']:g}", "closed": closed, **measured})
    title = (f"att2all: the paper's deviation \"close to {claim['paper_deviation_m']:g} m\" after 100 s, per law "
             "(final deviation m, collisions)")
    return Table(columns, rows, title=title).rich()


def register(app: typer.Typer) -> None:
    """Add ``reproduce`` to ``app``."""
    app.command("reproduce")(reproduce)
