"""``hwattack compare``: defender algorithms and baseline defenders on the same attacks.

The grid is (attack setting x defender x seed). Every cell of it is one self-contained job
(:func:`run_job`): train the defender algorithm with the scenario's schedule scaled to the budget
(learned defenders only), evaluate it on the same seeded episodes against the setting's scripted
attacks, then run a best-response scan against the frozen defender (:mod:`hwattack.scan`: several
learned attackers and a search-based one, in the setting's threat model) and evaluate against each
of them too. The strongest attack found decides the score (the worst case), as robust-RL papers
report exploitability (e.g. ATLA, Zhang et al. 2021). :mod:`hwattack.statistics` turns the per-episode
worst cases into rliable's interval estimates.

Jobs depend only on their own fields, so the local process pool and Ray give the same numbers.
Finished jobs are written to ``OUT/jobs/`` as they end; running the same command again reuses them.
"""

from __future__ import annotations

import os
import platform
import re
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from hwattack import seeds
from hwattack.config import ALGOS, ConfigError, TrainConfig, resolve_train_config, scenario_names
from hwattack.runs import read_json
from hwattack.scan import DEFAULT_MEMBERS, best_response_scan, check_members, check_size, parse_members
from hwattack.tables import Column, Table, percent, text

#: Short names of the paper's attack settings -> scenario YAMLs in configs/.
SETTINGS = {"beacon": "beacon_only", "all": "all_sensors", "switching": "switching"}
DEFAULT_BASELINES = ("equal", "inverse_variance", "kalman", "median", "kalman_gated", "oracle")
BACKENDS = ("local", "ray")


def algo_name(name: str) -> str:
    """``recurrent-ppo`` and ``recurrent_ppo`` are the same algorithm."""
    return name.strip().replace("-", "_")


def scenario_of(setting: str) -> str:
    return SETTINGS.get(setting, setting)


@dataclass(frozen=True)
class Job:
    """One cell of the grid. ``trained`` says whether ``defender`` is an algorithm to train or a
    baseline defender spec."""

    setting: str
    defender: str
    trained: bool
    seed: int
    timesteps: int
    br_timesteps: int
    episodes: int
    eval_seed: int
    overrides: tuple[str, ...] = ()
    out: str = "."
    scan: tuple[str, ...] = DEFAULT_MEMBERS  # best-response scan members (hwattack.scan)
    search_trials: int = 32  # proposals of the scan's search-based attacker (0: none)

    @property
    def name(self) -> str:
        return f"{self.setting}/{self.defender}/seed{self.seed}"

    @property
    def work(self) -> int:
        """The job's work in env steps, for a progress bar's ETA: its training, the scan's learned
        attackers and, at a tenth of the cost (batched episodes), the search's proposals and the
        evaluation. A weight, not a promise: a trained job takes far longer than a baseline's."""
        episode_steps = 1000  # a 100-s episode at T = 0.1 s
        played = (self.search_trials + 8) * self.episodes * episode_steps // 10
        return self.timesteps + len(self.scan) * self.br_timesteps + played

    @property
    def slug(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "-", f"{self.setting}__{self.defender}__seed{self.seed}")

    @property
    def run_dir(self) -> Path:
        return Path(self.out) / "runs" / self.setting / re.sub(r"[^A-Za-z0-9_.-]+", "-", self.defender) / f"seed{self.seed}"

    def spec(self) -> dict:
        """What decides the job's numbers (not where it writes)."""
        out = asdict(self)
        out.pop("out")
        out["overrides"] = list(self.overrides)
        out["scan"] = list(self.scan)
        return out


def scoped_overrides(overrides: Iterable[str], algo: str | None) -> list[str]:
    """``--set key=value`` applies to every run; ``--set ppo:key=value`` to the ppo runs only."""
    chosen = []
    for item in overrides:
        key = item.split("=", 1)[0]
        if ":" in key:
            scope, rest = item.split(":", 1)
            if algo_name(scope) not in ALGOS:
                raise ConfigError(f"--set {item!r}: unknown algorithm scope {scope!r}; valid choices: {list(ALGOS)}")
            if algo_name(scope) == algo:
                chosen.append(rest)
        else:
            chosen.append(item)
    return chosen


def job_config(job: Job) -> TrainConfig:
    """The resolved training config of a job (for a baseline: its scenario, for the attacker)."""
    from hwattack.training import scale_schedule

    algo = job.defender if job.trained else None
    extra: dict = {"recording": {"enabled": False}, "seed": job.seed}
    if algo:
        extra["defender"] = {"algo": algo}
    cfg = resolve_train_config(scenario_of(job.setting), overrides=scoped_overrides(job.overrides, algo), extra=extra)
    if job.trained:
        cfg = scale_schedule(cfg, job.timesteps)
    return cfg


def plan(
    algos: list[str],
    settings: list[str],
    seeds: list[int],
    timesteps: int,
    br_timesteps: int,
    episodes: int,
    eval_seed: int,
    overrides: list[str] = (),
    baselines: list[str] = DEFAULT_BASELINES,
    out: str | Path = ".",
    check: bool = True,
    scan: list[str] = DEFAULT_MEMBERS,
    search_trials: int = 32,
) -> list[Job]:
    """The grid of jobs, after checking every name and that every config resolves (and, with
    ``check``, that every model can be built) before anything runs."""
    from hwattack.players import validate_spec
    from hwattack.training import best_response_config, check_constructible, check_hyperparams

    algos = [algo_name(a) for a in algos]
    unknown = [a for a in algos if a not in ALGOS]
    if unknown:
        raise ConfigError(f"--algos: unknown algorithm(s) {unknown}; valid choices: {[a.replace('_', '-') for a in ALGOS]}")
    valid_settings = [*SETTINGS, *(s for s in scenario_names() if s not in SETTINGS.values())]
    unknown = [s for s in settings if scenario_of(s) not in scenario_names()]
    if unknown:
        raise ConfigError(f"--attacks: unknown attack setting(s) {unknown}; valid choices: {valid_settings}")
    for spec in baselines:
        try:
            validate_spec(spec, "defender")
        except ValueError as e:
            raise ConfigError(f"--baselines: {e}") from None
    for what, values in (("--algos", algos), ("--attacks", settings), ("--baselines", list(baselines))):
        if len(set(values)) != len(values):
            raise ConfigError(f"{what}: duplicate entries in {values}")
    if not algos and not baselines:
        raise ConfigError("--algos and --baselines are both empty: nothing to compare")
    if not seeds:
        raise ConfigError("--seeds must be >= 1")
    members = parse_members(list(scan))
    check_size(members, search_trials)
    scan = tuple(m.name for m in members)

    out = str(Path(out).resolve())  # Ray workers do not share our working directory
    jobs = []
    for setting in settings:
        for defender, trained in [*((a, True) for a in algos), *((b, False) for b in baselines)]:
            for seed in seeds:
                jobs.append(Job(setting, defender, trained, seed, timesteps if trained else 0, br_timesteps,
                                episodes, eval_seed, tuple(overrides), str(out), scan, search_trials))
    checked, checked_scan = set(), set()
    for job in jobs:
        key = (job.setting, job.defender if job.trained else None)
        if key in checked:
            continue
        checked.add(key)
        try:
            cfg = job_config(job)
            for role in ("defender", "attacker"):  # what the run refuses, a dry run refuses too (no model built)
                agent = getattr(cfg, role)
                check_hyperparams(agent.algo, agent.hyperparams, role, agent.n_envs)
            if check:
                check_constructible(cfg)
                if job.setting not in checked_scan:
                    checked_scan.add(job.setting)
                    check_members(best_response_config(cfg), members)
        except ConfigError as e:
            raise ConfigError(f"{job.setting}/{job.defender}: {e}") from None
    return jobs




def _train_command(job: Job, cfg: TrainConfig) -> list[str]:
    """The `hwattack train` command that trains the same defender (the job adds the evaluation)."""
    argv = ["hwattack", "train", "--scenario", scenario_of(job.setting), "--algo", job.defender,
            "--seed", str(job.seed), "--timesteps", str(job.timesteps), "--no-record"]
    for item in scoped_overrides(job.overrides, job.defender):
        argv += ["--set", item]
    return argv


def run_job(job: Job) -> dict:
    """Train (learned defenders), evaluate against the scripted attacks, run the best-response scan
    against the frozen defender and evaluate against each of its attackers. Returns every raw number."""
    from hwattack import evaluation, runs
    from hwattack.compute import use_one_thread
    from hwattack.players import model_factory, spec_factories, spec_factory
    from hwattack.training import best_response_config, phase_seed, save_run_models, train

    use_one_thread()
    started = time.perf_counter()
    cfg = job_config(job)
    out: dict = {"job": job.spec(), "name": job.name}

    train_seconds = 0.0
    if job.trained:
        # a job interrupted before it finished starts again from nothing
        run = runs.RunFolder.create_at(job.run_dir, cfg.model_dump(mode="json"), job.seed,
                                       argv=_train_command(job, cfg), replace=True)
        run.set_status("running")
        result = train(cfg, run.path, job.seed, log=lambda message: None)
        save_run_models(run.path, cfg, result.defender, result.attacker)
        train_seconds = time.perf_counter() - started
        run.write_training(result, job.seed, train_seconds)
        run.set_status("finished")
        defender = model_factory(result.defender, "defender", job.defender)

        curve = [point for p in result.phases if p["role"] == "defender" for point in p["curve"]]
        out |= {"train_steps": sum(p["steps"] for p in result.phases), "curve": curve, "run_dir": str(run)}
    else:
        defender = spec_factory(job.defender, "defender")
        out |= {"train_steps": 0, "curve": [], "run_dir": None}

    scripted = spec_factories(cfg.evaluation.attacks, "attacker")
    episodes = evaluation.evaluate(cfg.scenario, {job.defender: defender}, scripted, job.episodes, job.eval_seed)

    # Exploitability: the scan's attackers learn (or search) against this frozen defender only, in
    # the setting's threat model, and are scored on the same held-out episodes as the scripted ones.
    br_start = time.perf_counter()
    adaptive = best_response_scan(best_response_config(cfg), defender, job.br_timesteps,
                                  phase_seed(job.seed, seeds.BEST_RESPONSE_PHASE), parse_members(list(job.scan)),
                                  job.search_trials)
    br_seconds = time.perf_counter() - br_start
    episodes += evaluation.evaluate(cfg.scenario, {job.defender: defender}, {a.name: a.attacker for a in adaptive},
                                    job.episodes, job.eval_seed)

    out |= {
        "adaptive": [a.name for a in adaptive],
        "scan": [{"name": a.name, **a.info} for a in adaptive],
        "episodes": evaluation.as_dicts(episodes),
        "seconds": {"train": round(train_seconds, 2), "best_response": round(br_seconds, 2),
                    "total": round(time.perf_counter() - started, 2)},
    }
    return out


# ------------------------------------------------------------------ running the grid


def run_grid(
    jobs: list[Job],
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    on_done: Callable[[Job, dict], None] = lambda job, result: None,
) -> list[dict]:
    """Run ``jobs`` (results in job order). ``local``: a process pool sized to the machine
    (``workers=1`` runs in this process); ``ray``: Ray tasks of one CPU each on the cluster at
    ``address``."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend {backend!r}; valid choices: {list(BACKENDS)}")
    results: dict[int, dict] = {}

    def finish(i: int, result: dict) -> None:
        results[i] = result
        on_done(jobs[i], result)

    if backend == "ray":
        _run_on_ray(jobs, address, finish)
    elif (workers or default_workers(len(jobs))) <= 1:
        for i, job in enumerate(jobs):
            finish(i, run_job(job))
    else:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        # spawn: a forked child would inherit torch's and the progress bar's state
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=workers or default_workers(len(jobs)), mp_context=context,
                                   initializer=_die_with_parent)
        try:
            pending = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    finish(pending.pop(future), future.result())
        except BaseException:
            _end_workers(pool)
            raise
        pool.shutdown()
    return [results[i] for i in range(len(jobs))]


def _die_with_parent() -> None:
    """Worker start (Linux): the kernel SIGKILLs this worker when the compare process dies, even of
    a SIGKILL, which no handler of its own can answer by ending the workers."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() == 1:  # the parent died before the line above
        os._exit(1)


def _end_workers(pool) -> None:
    """Stop a process pool now: cancelling futures leaves running jobs running (and shutdown()
    would wait for them), so its worker processes are terminated and reaped; none is orphaned."""
    processes = list((pool._processes or {}).values())  # the executor has no public handle on them
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
            p.join()


def default_workers(n_jobs: int) -> int:
    return max(1, min(os.cpu_count() or 1, n_jobs))


def _run_on_ray(jobs: list[Job], address: str | None, finish: Callable[[int, dict], None]) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'hwattack[ray]'") from None
    if not address:
        raise ConfigError("--backend ray needs --address HOST:PORT of a running Ray cluster (e.g. from `ray start --head`)")
    check_reachable(address)
    try:
        ray.init(address=address, log_to_driver=False, logging_level="ERROR")
    except Exception as e:  # ConnectionError and Ray's own errors: say where it looked
        raise ConfigError(f"cannot connect to a Ray cluster at {address!r}: {type(e).__name__}: {e}") from None
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        pending = {task.remote(job): i for i, job in enumerate(jobs)}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    finish(pending.pop(ref), ray.get(ref))
        except BaseException:
            for ref in pending:  # tasks outlive the driver on a cluster unless cancelled
                ray.cancel(ref, force=True)
            raise
    finally:
        ray.shutdown()


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast when nothing listens at HOST:PORT (ray.init retries for minutes otherwise)."""
    import socket

    host, sep, port = address.rpartition(":")
    if address == "auto" or address.startswith("ray://") or not sep or not port.isdigit():
        return  # Ray resolves these itself
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise ConfigError(f"cannot connect to a Ray cluster at {address!r}: {e}") from None


# ------------------------------------------------------------------ finished jobs on disk


def job_file(out: Path, job: Job) -> Path:
    return out / "jobs" / f"{job.slug}.json"


def load_finished(out: Path, jobs: list[Job]) -> dict[int, dict]:
    """Results of jobs that an earlier run of the same grid finished (same spec)."""
    found = {}
    for i, job in enumerate(jobs):
        path = job_file(out, job)
        if path.is_file():
            try:
                data = read_json(path)
            except ConfigError:  # truncated, not UTF-8, not an object: the job is run again
                continue
            if data.get("job") == job.spec() and _complete(data):
                found[i] = data
    return found


def _complete(result: dict) -> bool:
    """Holds every field the table reads (a damaged file is a job to run again)."""
    seconds = result.get("seconds")
    return (isinstance(result.get("episodes"), list) and all(isinstance(e, dict) for e in result["episodes"])
            and isinstance(result.get("adaptive"), list)
            and isinstance(result.get("curve"), list) and isinstance(result.get("train_steps"), int)
            and isinstance(seconds, dict) and isinstance(seconds.get("total"), (int, float)))


# ------------------------------------------------------------------ the table


@dataclass
class Row:
    setting: str
    defender: str
    trained: bool
    seeds: int
    episodes: int  # per attack per seed
    attacks: list[str]
    values: dict[str, list[float]] = field(default_factory=dict)  # metric -> one value per seed

    def mean_std(self, key: str) -> tuple[float, float]:
        v = np.asarray(self.values[key], dtype=float)
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


METRICS = (  # no "|" in titles: they are markdown table cells
    ("clean", "no attack: mean abs dev (m)"),
    ("scripted", "scripted: mean abs dev (m)"),
    ("worst_scripted", "worst scripted (m)"),
    ("best_response", "strongest of the scan (m)"),
    ("worst_case", "worst case (m)"),
    ("exploitability", "scan regret / strongest scripted regret"),
    ("collisions", "collision rate"),
    ("seconds", "wall s / run"),
)


def episodes_by_attack(result: dict) -> dict[str, list[dict]]:
    """A job's episodes grouped by attacker, in the order they were played."""
    by_attack: dict[str, list[dict]] = {}
    for e in result["episodes"]:
        by_attack.setdefault(e["attacker"], []).append(e)
    return by_attack


def job_metrics(result: dict) -> dict[str, float]:
    """The table's numbers for one job, computed from its episodes."""
    by_attack = episodes_by_attack(result)

    def mean(attack: str, key: str) -> float:
        return float(np.mean([e[key] for e in by_attack[attack]]))

    adaptive = result["adaptive"]
    attacks = [a for a in by_attack if a != "none" and a not in adaptive]
    out = {
        "clean": mean("none", "mean_abs_deviation") if "none" in by_attack else float("nan"),
        "scripted": float(np.mean([mean(a, "mean_abs_deviation") for a in attacks])) if attacks else float("nan"),
        "worst_scripted": max((mean(a, "mean_abs_deviation") for a in attacks), default=float("nan")),
        "best_response": max(mean(a, "mean_abs_deviation") for a in adaptive),
        "collisions": float(np.mean([e["collided"] for e in result["episodes"]])),
        "seconds": float(result["seconds"]["total"]),
    }
    out["worst_case"] = max(out["best_response"], out["worst_scripted"]) if attacks else out["best_response"]
    worst_regret = max((mean(a, "mean_regret") for a in attacks), default=float("nan"))
    scan_regret = max(mean(a, "mean_regret") for a in adaptive)
    out["exploitability"] = scan_regret / worst_regret if worst_regret > 0 else float("nan")
    return out


def worst_case_episodes(result: dict) -> tuple[str, np.ndarray]:
    """The attack (scripted or of the scan) with the largest mean |deviation| for this job, and the
    mean |deviation| of each of its episodes in episode-seed order."""
    by_attack = {a: e for a, e in episodes_by_attack(result).items() if a != "none"}
    worst = max(by_attack, key=lambda a: np.mean([e["mean_abs_deviation"] for e in by_attack[a]]))
    ordered = sorted(by_attack[worst], key=lambda e: e["seed"])
    return worst, np.array([e["mean_abs_deviation"] for e in ordered], dtype=float)


def table(jobs: list[Job], results: list[dict]) -> list[Row]:
    rows: dict[tuple[str, str], Row] = {}
    for job, result in zip(jobs, results):
        row = rows.get((job.setting, job.defender))
        if row is None:
            attacks = list(dict.fromkeys(e["attacker"] for e in result["episodes"]))
            row = rows[(job.setting, job.defender)] = Row(job.setting, job.defender, job.trained, 0, job.episodes, attacks)
        row.seeds += 1
        for key, value in job_metrics(result).items():
            row.values.setdefault(key, []).append(value)
    return list(rows.values())


def _pm(mean: float, std: float) -> str:
    if not np.isfinite(mean):
        return "n/a"
    digits = ".2f" if abs(mean) < 100 else ".0f"
    return f"{mean:{digits}} ± {std:{digits}}"


def row_table(rows: list[Row], caption: str = "") -> Table:
    """mean +- std over seeds per (setting, defender); the CSV keeps the raw means and stds."""
    columns = [text("setting", "attack setting"), text("defender"), Column("seeds"),
               *(Column(k, title, show=_mean_percent if k == "collisions" else _pm_text) for k, title in METRICS)]
    records = []
    for r in rows:
        record = {"setting": r.setting, "defender": r.defender.replace("_", "-") if r.trained else f"{r.defender} (baseline)",
                  "raw_defender": r.defender, "trained": r.trained, "seeds": r.seeds, "episodes": r.episodes}
        for k, _ in METRICS:
            record[k] = r.mean_std(k)
        records.append(record)

    def raw(record: dict) -> dict:
        return {"setting": record["setting"], "defender": record["raw_defender"], "trained": record["trained"],
                "seeds": record["seeds"], "episodes": record["episodes"],
                **{f"{k}_{s}": f"{x:.6g}" for k, _ in METRICS for s, x in zip(("mean", "std"), record[k])}}

    return Table(columns, records, title=caption, csv_values=raw)


def _pm_text(mean_std: tuple[float, float]) -> str:
    return _pm(*mean_std)


def _mean_percent(mean_std: tuple[float, float]) -> str:
    return percent(mean_std[0])


def to_markdown(rows: list[Row], caption: str) -> str:
    return row_table(rows, caption).markdown()


def to_csv(rows: list[Row]) -> str:
    return row_table(rows).csv()


def caption(jobs: list[Job], wall_seconds: float, command: str, results: list[dict], resumed: int = 0) -> str:
    """``resumed``: how many of the jobs an earlier call had finished."""
    from hwattack.runs import versions

    j = jobs[0]
    seeds = sorted({x.seed for x in jobs})
    cfg = job_config(j)
    trained = [r for r in results if r["job"]["trained"]]
    steps = sorted({r["train_steps"] for r in trained})
    search = f"a search of {j.search_trials} proposals" if j.search_trials else ""
    scan = " and ".join(part for part in (", ".join(j.scan), search) if part)
    packages = ", ".join(f"{k} {v}" for k, v in versions().items())
    job_seconds = sum(r["seconds"]["total"] for r in results)
    return (
        f"`{command}`\n\n"
        f"Budget: {j.timesteps if any(x.trained for x in jobs) else 0} env steps of training per learned run "
        f"(schedule scaled, learning attacker included; {', '.join(map(str, steps)) or 'none'} taken). "
        f"Best-response scan per defender and seed, in the setting's threat model: {scan or 'none'}"
        f"{f' ({j.br_timesteps} env steps per learned attacker)' if j.scan else ''}. "
        f"Training seeds {seeds}; {j.episodes} evaluation episode(s) of {cfg.scenario.duration:g} s per attack, "
        f"seeds {j.eval_seed}..{j.eval_seed + j.episodes - 1}, the same for every defender. "
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU. The runs took {job_seconds:.0f} s, summed "
        f"over runs; {_who_ran(len(jobs), resumed, wall_seconds)}. "
        f"Versions: {packages}."
    )


def _who_ran(n_jobs: int, resumed: int, wall_seconds: float) -> str:
    if not resumed:
        return f"this call ran them in {wall_seconds:.0f} s"
    if resumed == n_jobs:
        return "an earlier call of the same command ran them all"
    return f"this call ran {n_jobs - resumed} of the {n_jobs} in {wall_seconds:.0f} s, an earlier call the others"


DEFINITIONS = """\
- **Score**: a defender's mean |deviation| (spacing - o(v)) per evaluation episode, in metres.
- **Worst case** of one training run: its scores under the attack that hurt it most, scripted or
  found by the best-response scan.
- **Best-response scan**: learned attackers (algorithm x hyperparameters x seed) trained against the
  frozen defender, and a search over parametric attacks (constant, square, pulse, ramp per sensor);
  every one held to the setting's threat model (hwattack.scan). The strongest decides.
- **scan regret / strongest scripted regret**: the defender's mean regret (spacing - o)^2 under the
  strongest attacker of the scan over that under the strongest scripted attack of the setting; above
  1, learning found an attack that the scripted ones miss.
- **IQM [95 % CI]**: rliable's interquartile mean over the (training seeds x episodes) worst-case
  scores, with a stratified bootstrap over training seeds within each episode (hwattack.statistics);
  the **median** is rliable's too: the median over episodes of the mean over training seeds.
- **P(better than recurrent-ppo)**: rliable's probability of improvement, the chance that a random run
  of the defender scores lower than a random run of RecurrentPPO on the same episode, averaged over
  episodes (a point estimate).
"""


FIGURES = {"intervals": "interval estimates", "profile": "performance profile", "curves": "training curves"}


def document(jobs: list[Job], results: list[dict], rows: list[Row], stats: list[SettingStatistics], caption: str,
             figures: Iterable[Path] = ()) -> str:
    """compare.md: the statistics first, then the details, then what the figures mean. ``figures``
    (files beside compare.md, named KIND-SETTING.png) are linked under their setting."""
    trained = {j.defender: j.trained for j in jobs}
    parts = ["# Defender comparison", caption, "## Worst case: IQM and median with 95 % CIs (rliable)",
             "\n".join(winners(stats, trained)), statistics_table(stats, trained).markdown()]
    names = {Path(f).name for f in figures}
    for st in stats:
        links = [f"![{st.setting}: {what}]({kind}-{st.setting}.png)" for kind, what in FIGURES.items()
                 if f"{kind}-{st.setting}.png" in names]
        if links:
            parts.append("\n".join(links))
    parts += ["## Per attack: mean ± std over training seeds", row_table(rows).markdown(), "## Definitions", DEFINITIONS]
    return "\n\n".join(p.strip("\n") for p in parts if p) + "\n"


def plot_curves(jobs: list[Job], results: list[dict], rows: list[Row], path: Path, setting: str) -> Path | None:
    """Mean |deviation| per training step (in chunks of 2048 of the defender's steps, against the
    schedule's attackers) over the defender's env steps: mean over seeds, band ± std; the
    baselines' scripted mean |dev| in evaluation as dashed lines."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hwattack.runs import atomic_savefig

    curves: dict[str, list[np.ndarray]] = {}
    for job, result in zip(jobs, results):
        if job.setting == setting and job.trained and len(result["curve"]) >= 2:
            curves.setdefault(job.defender, []).append(np.asarray(result["curve"], dtype=float))
    if not curves:
        return None
    fig = Figure(figsize=(7, 4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for algo, runs in curves.items():
        grid = np.linspace(max(c[0, 0] for c in runs), min(c[-1, 0] for c in runs), 60)
        values = np.array([np.interp(grid, c[:, 0], c[:, 1]) for c in runs])
        m, s = values.mean(axis=0), values.std(axis=0)
        (line,) = ax.plot(grid, m, label=f"{algo.replace('_', '-')} ({len(runs)} seeds)")
        ax.fill_between(grid, m - s, m + s, color=line.get_color(), alpha=0.2)
    for r in rows:
        if r.setting == setting and not r.trained and r.defender in ("oracle", "inverse_variance", "median"):
            y = r.mean_std("scripted")[0]
            ax.axhline(y, ls="--", lw=1, color="gray")
            ax.annotate(f"{r.defender} (scripted attacks, evaluation)", (ax.get_xlim()[0], y), fontsize=7, color="gray", va="bottom")
    ax.set_xlabel("defender env steps")
    ax.set_ylabel("mean |deviation| per training step (m)")
    ax.set_yscale("log")
    ax.set_title(f"{setting}: training against the schedule's attackers (chunks of 2048 steps)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return atomic_savefig(fig, path)


# ------------------------------------------------------------------ few-run statistics (rliable)


@dataclass
class SettingStatistics:
    setting: str
    scores: dict[str, np.ndarray]  # defender -> (training seeds x episodes) worst-case mean |deviation|
    estimates: dict[str, dict]  # statistics.interval_estimates
    improvement: dict[str, float]  # statistics.probability_of_improvement over the reference


def worst_case_scores(jobs: list[Job], results: list[dict]) -> dict[str, dict[str, np.ndarray]]:
    """setting -> defender -> its (seeds x episodes) scores under each run's own worst case."""
    out: dict[str, dict[str, list[np.ndarray]]] = {}
    for job, result in zip(jobs, results):
        out.setdefault(job.setting, {}).setdefault(job.defender, []).append(worst_case_episodes(result)[1])
    return {s: {d: np.vstack(rows) for d, rows in by.items()} for s, by in out.items()}


def setting_statistics(jobs: list[Job], results: list[dict], reps: int | None = None) -> list[SettingStatistics]:
    from hwattack import statistics

    reps = reps or statistics.BOOTSTRAP_REPS
    out = []
    for setting, scores in worst_case_scores(jobs, results).items():
        out.append(SettingStatistics(setting, scores, statistics.interval_estimates(scores, reps),
                                     statistics.probability_of_improvement(scores)))
    return out


def _interval(estimate: tuple[float, float, float]) -> str:
    point, low, high = estimate
    return f"{point:.3g} [{low:.3g}, {high:.3g}]"


def statistics_table(stats: list[SettingStatistics], trained: dict[str, bool]) -> Table:
    """Per setting and defender: IQM and median [95 % CI] of the worst-case mean |deviation| and
    the probability of improvement over the reference, best IQM first."""
    from hwattack.statistics import REFERENCE

    records = []
    for st in stats:
        for defender in sorted(st.estimates, key=lambda d: st.estimates[d]["iqm"][0]):
            e = st.estimates[defender]
            shown = defender.replace("_", "-") if trained.get(defender) else f"{defender} (baseline)"
            records.append({"setting": st.setting, "defender": shown, "raw_defender": defender,
                            "runs": f"{st.scores[defender].shape[0]} x {st.scores[defender].shape[1]}",
                            "iqm": e["iqm"], "median": e["median"],
                            "improvement": st.improvement.get(defender, float("nan"))})

    def raw(r: dict) -> dict:
        return {"setting": r["setting"], "defender": r["raw_defender"], "runs": r["runs"],
                **{f"{k}_{part}": f"{v:.6g}" for k in ("iqm", "median") for part, v in zip(("point", "low", "high"), r[k])},
                "probability_of_improvement": f"{r['improvement']:.6g}"}

    reference = REFERENCE.replace("_", "-")
    return Table([text("setting"), text("defender"), Column("runs", "seeds x episodes"),
                  Column("iqm", "IQM [95 % CI] (m)", show=_interval), Column("median", "median [95 % CI] (m)", show=_interval),
                  Column("improvement", f"P(better than {reference})", show=lambda p: "-" if not np.isfinite(p) else f"{p:.2f}")],
                 records, csv_values=raw)


def winners(stats: list[SettingStatistics], trained: dict[str, bool]) -> list[str]:
    """One line per setting: the learned defender with the lowest IQM, and its probability of improvement."""
    from hwattack.statistics import REFERENCE

    lines = []
    for st in stats:
        learned = [d for d in st.estimates if trained.get(d)]
        if not learned:
            continue
        best = min(learned, key=lambda d: st.estimates[d]["iqm"][0])
        line = f"- **{st.setting}**: {best.replace('_', '-')} has the lowest IQM of the learned defenders ({_interval(st.estimates[best]['iqm'])} m)"
        if best != REFERENCE and best in st.improvement:
            line += f"; P(better than {REFERENCE.replace('_', '-')}) = {st.improvement[best]:.2f}"
        elif best == REFERENCE and st.improvement:
            runner = max((d for d in learned if d != best), key=lambda d: st.improvement.get(d, 0), default=None)
            if runner is not None:
                line += (f"; of the others, {runner.replace('_', '-')} comes closest: P({runner.replace('_', '-')} better "
                         f"than {REFERENCE.replace('_', '-')}) = {st.improvement[runner]:.2f}")
        lines.append(line + ".")
    return lines


def plot_statistics(stats: list[SettingStatistics], out: Path, reps: int | None = None) -> list[Path]:
    from hwattack import statistics

    paths = []
    for st in stats:
        paths.append(statistics.plot_interval_estimates(st.estimates, out / f"intervals-{st.setting}.png",
                                                        f"{st.setting}: worst-case mean |deviation|, 95 % CIs"))
        paths.append(statistics.plot_performance_profile(st.scores, out / f"profile-{st.setting}.png",
                                                         f"{st.setting}: performance profile under the worst case",
                                                         reps=reps or statistics.BOOTSTRAP_REPS))
    return paths
