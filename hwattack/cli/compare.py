"""``hwattack compare``: train defender algorithms and score them, and the baselines, on the same
attacks, including a fresh best-response attacker per defender (exploitability).

:func:`register` adds the command to the main typer app (``hwattack.cli``).
"""

from __future__ import annotations

import shlex
import time
from datetime import datetime
from pathlib import Path
from typing import Optional

import typer

from hwattack import seeds
from hwattack.scan import DEFAULT_MEMBERS

DEFAULT_ALGOS = "recurrent-ppo,ppo,a2c,sac,td3,tqc,paper-dqn"
#: Far past any grid a machine runs, low enough that planning one is instant.
MAX_SEEDS = 1000


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def compare(
    algos: str = typer.Option(DEFAULT_ALGOS, "--algos", help="Defender algorithms to train, comma-separated."),
    attacks: str = typer.Option("beacon,all,switching", "--attacks", help="Attack settings: beacon, all, switching or a scenario name."),
    baselines: str = typer.Option(
        "equal,inverse_variance,kalman,median,kalman_gated,oracle", "--baselines",
        help="Baseline defenders scored on the same episodes (empty: none).",
    ),
    seeds: int = typer.Option(3, "--seeds", min=1, max=MAX_SEEDS, help="Training seeds 0..N-1 per algorithm and setting."),
    timesteps: int = typer.Option(50_000, "--timesteps", "-n", min=1, help="Training env steps per run (the schedule is scaled to it)."),
    br_timesteps: int = typer.Option(20_000, "--br-timesteps", min=1, help="Env steps of each learned attacker of the best-response scan."),
    scan: str = typer.Option(
        ",".join(DEFAULT_MEMBERS), "--scan",
        help="Learned attackers of the best-response scan, comma-separated: ALGO or ALGO:key=value:... (attacker hyperparameters).",
    ),
    search_trials: int = typer.Option(32, "--search-trials", help="Proposals of the scan's search-based attacker (0: none)."),
    bootstrap_reps: Optional[int] = typer.Option(None, "--bootstrap-reps", min=1, help="Bootstrap resamples of the confidence intervals (default 2000)."),
    episodes: int = typer.Option(10, "--episodes", min=1, max=100_000, help="Evaluation episodes per attack and defender."),
    eval_seed: int = typer.Option(seeds.COMPARE, "--eval-seed", min=0, help="First evaluation episode seed (apart from training seeds)."),
    set_: list[str] = typer.Option([], "--set", help="Override for every run, or `ALGO:key=value` for one algorithm's runs (repeatable)."),
    backend: str = typer.Option("local", "--backend", help="local (a process pool) or ray (tasks on a running cluster)."),
    address: Optional[str] = typer.Option(None, "--address", help="With --backend ray: the cluster, e.g. 127.0.0.1:6379."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, max=256, help="Local processes (default: one per core)."),
    out_dir: Optional[str] = typer.Option(None, "--out", help="Output folder (default runs/compare-DATE); re-running reuses its finished jobs."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List the runs it would make, and exit."),
) -> None:
    """Compare defender algorithms and baselines under the same attacks: scripted attacks and a
    best-response scan per defender (the strongest attack decides); IQM with 95 % bootstrap CIs
    (rliable) and mean ± std over seeds, in OUT/compare.md."""
    from hwattack import compare as cmp
    from hwattack import runs
    from hwattack.cli.common import console, fail, out, progress
    from hwattack.config import ConfigError
    from hwattack.interrupt import exit_code

    if backend not in cmp.BACKENDS:
        fail(f"--backend {backend!r}; valid choices: {list(cmp.BACKENDS)}")
    if backend == "ray" and not address:
        fail("--backend ray needs --address HOST:PORT of a running Ray cluster (e.g. from `ray start --head`)")
    if backend == "ray":
        try:
            cmp.check_reachable(address)
        except ConfigError as e:
            fail(str(e))
    if out_dir is not None and not out_dir.strip():
        fail("--out is empty; give the folder of the comparison, e.g. --out runs/comparison")
    out_path = Path(out_dir) if out_dir is not None else Path("runs") / f"compare-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    if out_path.exists() and not out_path.is_dir():
        fail(f"--out {str(out_path)!r} is a file; give a folder")
    try:
        jobs = cmp.plan(
            _split(algos), _split(attacks), list(range(seeds)), timesteps, br_timesteps, episodes, eval_seed,
            overrides=list(set_), baselines=_split(baselines), out=out_path, check=not dry_run,
            scan=_split(scan), search_trials=search_trials,
        )
    except ConfigError as e:
        fail(str(e))
    if not jobs:
        fail("the grid is empty")

    finished = cmp.load_finished(out_path, jobs) if out_path.is_dir() else {}
    if dry_run:
        from rich.table import Table

        t = Table(title=f"{len(jobs)} runs ({len(finished)} finished already) into {out_path}")
        t.add_column("run", no_wrap=True, overflow="fold")  # whole: its seed tells runs apart; the others wrap first
        for column in ("trains", "train steps", "best-response scan", "episodes", "status"):
            t.add_column(column)
        for i, job in enumerate(jobs):
            members = f"{len(job.scan)} x {job.br_timesteps} steps" + (f" + search {job.search_trials}" if job.search_trials else "")
            t.add_row(job.name, "yes" if job.trained else "baseline", str(job.timesteps), members,
                      str(job.episodes), "finished" if i in finished else "to run")
        out.print(t)
        return

    command = runs.command_line()
    (out_path / "jobs").mkdir(parents=True, exist_ok=True)
    with runs.writer_lock(out_path, "compare folder"):  # one writer at a time; finished jobs stay either way
        runs.atomic_write_text(out_path / "command.txt", command + "\n")
        runs.atomic_write_json(out_path / "run.json", {"command": command, "versions": runs.versions(),
                                                       "backend": backend, "address": address})
        todo = [job for i, job in enumerate(jobs) if i not in finished]
        n_workers = 1 if backend == "ray" else (workers or cmp.default_workers(len(todo)))
        console.print(
            f"{len(jobs)} runs into [bold]{out_path}[/] ({len(finished)} finished already); backend {backend}"
            + (f" at {address}" if backend == "ray" else f", {n_workers} process(es)"),
            highlight=False,
        )

        started = time.perf_counter()
        with progress() as bar:
            # the bar counts work (env steps), not runs: a baseline's run is far shorter than a trained one
            work = {job.name: job.work for job in jobs}
            runs_done = [len(finished)]
            task = bar.add_task(f"compare: {len(finished)}/{len(jobs)} runs", total=sum(work.values()),
                                completed=sum(work[j.name] for i, j in enumerate(jobs) if i in finished))

            def done(job, result) -> None:
                runs.atomic_write_json(cmp.job_file(out_path, job), result)
                m = cmp.job_metrics(result)
                bar.console.print(
                    f"{job.name}: worst case |dev| {m['worst_case']:.3g} m (strongest of the scan {m['best_response']:.3g} m), "
                    f"{result['seconds']['total']:.0f} s",
                    highlight=False,
                )
                runs_done[0] += 1
                bar.update(task, advance=work[job.name], description=f"compare: {runs_done[0]}/{len(jobs)} runs")

            try:
                new = cmp.run_grid(todo, backend=backend, workers=workers, address=address, on_done=done)
            except ConfigError as e:
                fail(str(e))
            except KeyboardInterrupt as e:  # SIGINT or SIGTERM; run_grid has ended the workers
                again = command if out_dir is not None else f"{command} --out {shlex.quote(str(out_path))}"
                console.print(
                    f"[bold yellow]{getattr(e, 'signal_name', 'SIGINT')}[/]: stopped; the finished runs are saved in "
                    f"{out_path / 'jobs'}; continue with: {again}",
                    highlight=False, soft_wrap=True,
                )
                raise typer.Exit(code=exit_code(e)) from None
        wall = time.perf_counter() - started

        by_name = {r["name"]: r for r in [*finished.values(), *new]}
        results = [by_name[job.name] for job in jobs]
        rows = cmp.table(jobs, results)
        caption = cmp.caption(jobs, wall, command, results, resumed=len(finished))
        console.print("statistics: rliable's stratified bootstrap ...", highlight=False)
        stats = cmp.setting_statistics(jobs, results, bootstrap_reps)
        plots = [cmp.plot_curves(jobs, results, rows, out_path / f"curves-{s}.png", s) for s in dict.fromkeys(j.setting for j in jobs)]
        plots = [p for p in plots if p is not None] + cmp.plot_statistics(stats, out_path, bootstrap_reps)
        document = cmp.document(jobs, results, rows, stats, caption, plots)
        runs.atomic_write_text(out_path / "compare.md", document)
        runs.atomic_write_text(out_path / "compare.csv", cmp.to_csv(rows))
        trained = {j.defender: j.trained for j in jobs}
        runs.atomic_write_text(out_path / "statistics.csv", cmp.statistics_table(stats, trained).csv())
        runs.atomic_write_json(out_path / "compare.json", {
            "command": command,
            "caption": caption,
            "wall_seconds": round(wall, 1),
            "table": [{"setting": r.setting, "defender": r.defender, "trained": r.trained, "seeds": r.seeds,
                       "episodes": r.episodes, "attacks": r.attacks, "values": r.values} for r in rows],
            "statistics": [{"setting": st.setting, "estimates": st.estimates, "probability_of_improvement": st.improvement}
                           for st in stats],
            "jobs": results,
        })
        out.print(document, highlight=False, markup=False)
        console.print(
            f"wrote {out_path / 'compare.md'}, compare.csv, statistics.csv, compare.json"
            + "".join(f", {p.name}" for p in plots),
            highlight=False,
        )


def register(app: typer.Typer) -> None:
    app.command()(compare)
