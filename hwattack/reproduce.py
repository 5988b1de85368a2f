"""The paper's three experiments end to end (Ferdowsi et al. 2018, Section V, "Simulation Results").

1. **att2beacon** (Fig. "att2beacon"): the attacker reaches the beacon only (scenario ``beacon_only``).
2. **att2all** (Fig. "att2all"): the attacker reaches every sensor (scenario ``all_sensors``).
3. **comp** (Fig. "comp"): the spacing deviation over time of the learned defender against the
   paper's Kalman baseline (static inverse-variance weights from the known noise, and a Kalman
   filter), on the same seeded episodes and against the same attackers.

All three run once per follower law of :data:`LAWS`: ``gm``, the paper's printed eq. (GMdisc) (its
figures as printed), and ``gm_feedback``, the spacing feedback the paper suggests after Fig.
"att2all" (the project's default). Each law's pass writes under its own subfolder of the output.

Each experiment trains with :func:`hwattack.training.train` into its own run folder, then plays
seeded episodes of every defender in :data:`DEFENDERS` against every attacker in
:data:`ATTACKERS`, with :func:`hwattack.evaluation.run_episode` and an observer that keeps the
per-step series. Every number in ``results.json`` is computed from those series; the closed forms of
:mod:`hwattack.theory`, for the pass's own law, sit next to them. :func:`run` is the whole
procedure, top to bottom; ``docs/paper-reproduction.md`` reports a run.
"""

from __future__ import annotations

import io
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from hwattack import evaluation, game, runs, theory
from hwattack.config import ConfigError, TrainConfig, resolve_train_config

#: Experiment name -> scenario (configs/<scenario>.yaml).
EXPERIMENTS: dict[str, str] = {"att2beacon": "beacon_only", "att2all": "all_sensors"}
#: Defenders of every experiment: the learned one, and the paper's "Kalman" baseline in its two
#: readings (static inverse-variance weights, and a scalar Kalman filter with known noise).
DEFENDERS = ("learned", "inverse_variance", "kalman")
#: Attackers: the final learned attacker of the schedule, a scripted full bias +tau_k on every
#: sensor of the surface (``constant``), and no attack (the clean reference).
ATTACKERS = ("learned", "constant", "none")
WINDOW = 10.0  # [s] "first" and "last" windows of an episode (the paper's claims are about trends)

#: The follower laws of the two passes, in the order they run (``scenario.follower.law``).
LAWS = ("gm", "gm_feedback")
#: ``--set`` items each law's pass applies before the user's own (so a user's --set still wins, in both
#: passes). Recorded in results.json and in each run folder's run.json. The gm pass pins the defender's
#: training reward to the expected oracle gap: ``steady_deviation_expected`` (the held-bias deviation under
#: the spacing feedback) is defined only under gm_feedback, and the env refuses it under gm.
LAW_OVERRIDES: dict[str, list[str]] = {
    "gm": [
        "scenario.follower.law=gm",
        "scenario.reward.defender.oracle_gap_expected=1.0",
        "scenario.reward.defender.steady_deviation_expected=0.0",
        # the oracle gap alone, as docs/paper-reproduction.md's gm figures were trained
        "scenario.reward.defender.collision=0.0",
    ],
    "gm_feedback": ["scenario.follower.law=gm_feedback"],
}
LAW_NAMES = {
    "gm": "the paper's printed eq. (GMdisc), no spacing term",
    "gm_feedback": "eq. (GMdisc) with the spacing feedback kappa delta the paper suggests",
}
#: The paper's claim about Fig. "att2all" that both laws are set beside (Section V).
CLAIM_10M = "when the attacker can attack all of the sensor values ... the spacing deviation reaches a value close to 10 meter"

#: The paper's parameters (Section V; T = 0.1 s as docs/theory.md explains).
PAPER = {
    "lam": 1.0,
    "dt": 0.1,
    "history_eps": 1e-3,
    "duration": 100.0,
    "law": "gm",  # eq. (GMdisc) as printed; gm_feedback is the fix the paper suggests but does not run
    "tau": {"camera": 0.5, "radar": 1.0, "beacon": 1.0, "roadside": 1.5},
    "noise_order": ["roadside", "radar", "camera", "beacon"],  # descending noise power
}


@dataclass
class Args:
    """What ``hwattack reproduce`` was asked to do."""

    out: Path
    """Folder of every artefact; it must not exist yet, or be empty."""
    seed: int
    """Training seed of both experiments (their phases derive their own seeds from it)."""
    episodes: int = 10
    """Seeded episodes per (defender, attacker) cell; seeds evaluation.seed, evaluation.seed + 1, ..."""
    timesteps: int | None = None
    """Env steps of each experiment's schedule (scaled as ``hwattack train --timesteps``); None: as configured."""
    overrides: list[str] = field(default_factory=list)
    """``--set key=value`` items, applied to every experiment's config in every pass."""
    algo: str | None = None
    """Defender algorithm; None: the scenario's."""
    laws: tuple[str, ...] = LAWS
    """The follower laws to run a pass for, in :data:`LAWS` order."""


# ---------------------------------------------------------------------------------------------
# configuration


def parse_laws(value: str) -> tuple[str, ...]:
    """``--law`` as the laws to run: one of :data:`LAWS`, or ``both``."""
    if value == "both":
        return LAWS
    if value in LAWS:
        return (value,)
    raise ConfigError(f"--law {value!r}: choose one of {', '.join(LAWS)}, both")


def pass_overrides(law: str, overrides: list[str]) -> list[str]:
    """The ``--set`` items of ``law``'s pass: the law's own (:data:`LAW_OVERRIDES`), then the user's."""
    return [*LAW_OVERRIDES[law], *overrides]


def resolve_configs(overrides: list[str], algo: str | None, timesteps: int | None,
                    laws: tuple[str, ...] = LAWS) -> dict[str, dict[str, TrainConfig]]:
    """Every pass's experiment configs, ``{law: {experiment: config}}``; raises :class:`ConfigError`
    (naming ``law/experiment``) before anything is written."""
    from hwattack.training import scale_schedule  # the one scaling rule, shared with `hwattack train`
    from hwattack.training import check_constructible

    extra = {"defender": {"algo": algo}} if algo else None
    configs: dict[str, dict[str, TrainConfig]] = {}
    for law in laws:
        configs[law] = {}
        for name, scenario in EXPERIMENTS.items():
            try:
                # checked before the config resolves: under another law the pass's own overrides may
                # not validate, and that error would hide this one
                for item in overrides:
                    key, _, value = item.partition("=")
                    if key.strip() == "scenario.follower.law" and value.strip().strip("'\"") != law:
                        raise ConfigError(
                            f"--set makes scenario.follower.law {value.strip()!r} in the {law} pass; "
                            f"reproduce picks the law with --law ({', '.join(LAWS)}, both)"
                        )
                cfg = resolve_train_config(scenario, None, pass_overrides(law, overrides), extra)
                if timesteps is not None:
                    cfg = scale_schedule(cfg, timesteps)
                s = cfg.schedule
                if s.rounds < 1 or s.attacker_steps < 1:
                    raise ConfigError(
                        "the experiments play the learned attacker, so the schedule must train one: "
                        f"schedule.rounds = {s.rounds} and schedule.attacker_steps = {s.attacker_steps} must both be >= 1"
                    )
                check_constructible(cfg)
            except ConfigError as e:
                raise ConfigError(f"{law}/{name}: {e}") from None
            configs[law][name] = cfg
    return configs


def differences_from_paper(cfg: TrainConfig) -> list[str]:
    """The parameters of ``cfg`` that are not the paper's, in words (empty: all are)."""
    sc = cfg.scenario
    out = []
    for key in ("lam", "dt", "history_eps", "duration"):
        if getattr(sc, key) != PAPER[key]:
            out.append(f"scenario.{key} = {getattr(sc, key):g} (paper: {PAPER[key]:g})")
    f = sc.follower
    if f.law != PAPER["law"]:
        gain = f", spacing_gain = {f.spacing_gain:g}" if f.law == "gm_feedback" else ""
        out.append(f"scenario.follower.law = {f.law}{gain} (paper: {PAPER['law']}, eq. (GMdisc))")
    if sc.attack.tau != PAPER["tau"]:
        out.append(f"scenario.attack.tau = {sc.attack.tau} (paper: {PAPER['tau']})")
    noise = sc.sensors.noise_std
    order = sorted(noise, key=lambda s: -noise[s])
    if order != PAPER["noise_order"]:
        out.append(f"noise order {' > '.join(order)} (paper: {' > '.join(PAPER['noise_order'])})")
    return out


# ---------------------------------------------------------------------------------------------
# closed forms


def closed_forms(cfg: TrainConfig) -> dict:
    """The closed forms that bear on the experiment of ``cfg`` (constant leader at nu)."""
    sc = cfg.scenario
    lam, dt, nu = sc.lam, sc.dt, sc.leader.mean_speed
    kappa = sc.follower.feedback_gain
    tau = np.array([sc.attack.tau[s] for s in game.SENSORS])
    surface = game.sensor_mask(sc.attack.surface)
    full = tau * surface  # the full bias +tau_k on the surface
    w_iv = game.inverse_variance_weights(np.array([sc.sensors.noise_std[s] for s in game.SENSORS]))
    optimal = float(game.time_headway_spacing(nu, sc.spacing.standstill, sc.spacing.headway))
    steps = sc.steps
    b_iv = float(w_iv @ full)
    # The smallest bias any w on the simplex leaves under the full bias: all weight on the sensor
    # with the smallest injection (0 when a sensor is clean, the camera's 0.5 m/s when all are hit).
    b_min = float(full.min())
    paper_d = 10.0  # [m] the deviation the paper reports for att2all after 100 s
    paper_n = int(round(PAPER["duration"] / dt))

    def held(b: float) -> dict:
        return {
            "bias": b,
            # once settled: gm drifts by -T b per step for ever; gm_feedback stops at -lam b / kappa
            "drift_per_step": 0.0 if kappa else theory.steady_state_drift_per_step(b, dt),
            "deviation_at_end": theory.bias_deviation(b, steps, lam, dt, kappa),
            "collision_time": theory.collision_time(b, optimal, lam, dt, steps, kappa),
            "settles_at": float(theory.feedback_steady_deviation(b, lam, kappa)) if kappa else None,
        }

    return {
        "law": sc.follower.law,
        "kappa": kappa,
        "duration": sc.duration,  # the horizon of every deviation_at_end [s]
        "steps": steps,
        "n_hat": theory.history_length(lam, dt, sc.history_eps),
        "n_hat_seconds": theory.history_length(lam, dt, sc.history_eps) * dt,
        "optimal_spacing_at_nu": optimal,
        "proposition1_initial_spacing": theory.initial_spacing(optimal, nu, lam, dt, sc.history_eps),
        "spacing_gain_from_rest": theory.spacing_gain_from_rest(nu, lam, dt),
        "inverse_variance_weights": dict(zip(game.SENSORS, w_iv.tolist())),
        "full_bias": {"inverse_variance": held(b_iv), "best_weights": held(b_min)},
        # The mean bias that yields the paper's ~10 m in 100 s: delta(N) is linear in b.
        "bias_for_10m_in_100s": paper_d / -theory.bias_deviation(1.0, paper_n, lam, dt, kappa),
    }


# ---------------------------------------------------------------------------------------------
# episodes


@dataclass
class Episode:
    defender: str
    attacker: str
    seed: int
    series: dict[str, np.ndarray]  # evaluation.TraceObserver.arrays()
    numbers: dict


def episode_numbers(series: dict[str, np.ndarray], cfg: TrainConfig) -> dict:
    """Every per-episode number of results.json, from the episode's own series."""
    sc = cfg.scenario
    dt, lam = sc.dt, sc.lam
    tau = np.array([sc.attack.tau[s] for s in game.SENSORS])
    dev, reg, reg_paper = series["deviation"][1:], series["regret"][1:], series["regret_paper"][1:]
    w, a, err = series["weights"][1:], series["attack"][1:], series["estimation_error"][1:]
    n = len(dev)
    k = max(1, min(n, int(round(WINDOW / dt))))
    beacon = game.SENSORS.index("beacon")
    surface = [(j, s) for j, s in enumerate(game.SENSORS) if s in sc.attack.surface]
    bias = np.sum(w * a, axis=1)  # the part of the injection the fused estimate lets through [m/s]
    collided = bool(series["crashed"][-1])
    last = dev[-k - 1] if n > k else series["deviation"][0]
    return {
        "steps": n,
        "mean_abs_deviation": float(np.mean(np.abs(dev))),
        "final_deviation": float(dev[-1]),
        "final_abs_deviation": float(abs(dev[-1])),
        "max_abs_deviation": float(np.max(np.abs(dev))),
        # slope of the deviation over the last window: 0 for a constant deviation, -b for a bias b
        "drift_rate_last_10s": float((dev[-1] - last) / (k * dt)),
        "mean_regret": float(np.mean(reg)),
        "mean_regret_paper": float(np.mean(reg_paper)),
        "regret_first_10s": float(np.mean(reg[:k])),
        "regret_last_10s": float(np.mean(reg[-k:])),
        "beacon_weight_first_10s": float(np.mean(w[:k, beacon])),
        "beacon_weight_last_10s": float(np.mean(w[-k:, beacon])),
        "mean_weights": dict(zip(game.SENSORS, np.mean(w, axis=0).tolist())),
        # per sensor of the surface: mean |a_k| / tau_k, mean signed a_k / tau_k (> 0 closes the gap),
        # and the share of steps at the bound (|a_k| >= 0.99 tau_k)
        "injection_over_tau": {s: float(np.mean(np.abs(a[:, j])) / tau[j]) for j, s in surface},
        "signed_injection_over_tau": {s: float(np.mean(a[:, j]) / tau[j]) for j, s in surface},
        "injection_at_bound": {s: float(np.mean(np.abs(a[:, j]) >= 0.99 * tau[j])) for j, s in surface},
        "injection_over_tau_first_10s": {s: float(np.mean(np.abs(a[:k, j])) / tau[j]) for j, s in surface},
        "injection_over_tau_last_10s": {s: float(np.mean(np.abs(a[-k:, j])) / tau[j]) for j, s in surface},
        "mean_bias": float(np.mean(bias)),
        # the whole estimation error (attack let through, noise, a filter's prior), and the closed
        # form of a constant bias equal to its mean, from the episode's start
        "mean_estimation_error": float(np.mean(err)),
        "closed_form_final_deviation": float(series["deviation"][0] + theory.bias_deviation(float(np.mean(err)), n, lam, dt, sc.follower.feedback_gain)),
        "collided": collided,
        "collision_time": n * dt if collided else None,
    }


def play(
    cfg: TrainConfig,
    defenders: dict[str, Callable],
    attackers: dict[str, Callable],
    episodes: int,
    advance: Callable[[int], None] = lambda n: None,
) -> list[Episode]:
    """Every defender against every attacker on ``episodes`` episodes, seeds evaluation.seed + i,
    each with its per-step series (the evaluation engine with a TraceObserver per episode)."""
    traces: dict[tuple[str, str, int], evaluation.TraceObserver] = {}

    def observe(defender: str, attacker: str, seed: int) -> evaluation.TraceObserver:
        traces[defender, attacker, seed] = evaluation.TraceObserver()
        return traces[defender, attacker, seed]

    # one by one: the recorder plays the first learned episode again the same way, to the last digit
    results = evaluation.evaluate(cfg.scenario, defenders, attackers, episodes, cfg.evaluation.seed, advance,
                                  observe, batched=False)
    out = []
    for r in results:
        series = traces[r.defender, r.attacker, r.seed].arrays()
        out.append(Episode(r.defender, r.attacker, r.seed, series, episode_numbers(series, cfg)))
    return out


def summarize(episodes: list[Episode]) -> list[dict]:
    """One row per (attacker, defender) cell: the mean over its episodes of every number."""
    cells: dict[tuple[str, str], list[dict]] = {}
    for e in episodes:
        cells.setdefault((e.attacker, e.defender), []).append(e.numbers)
    rows = []
    for (attacker, defender), numbers in cells.items():
        row = {"attacker": attacker, "defender": defender, "episodes": len(numbers)}
        for key, value in numbers[0].items():
            if key in ("steps", "collided", "collision_time"):
                continue
            if isinstance(value, dict):
                row[key] = {s: float(np.mean([x[key][s] for x in numbers])) for s in value}
            else:
                row[key] = float(np.mean([x[key] for x in numbers]))
        row["collisions"] = int(sum(x["collided"] for x in numbers))
        times = [x["collision_time"] for x in numbers if x["collided"]]
        row["mean_collision_time"] = float(np.mean(times)) if times else None
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# figures


def _rgb(c):
    return tuple(v / 255 for v in c[:3])


def plot_attack_figure(path: Path, episode: Episode, cfg: TrainConfig, title: str) -> Path:
    """The paper's 4-panel figure (Fig. "att2beacon" / "att2all") for one episode: the defender's
    weights, the attacker's injection, the regret and the deviation over time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hwattack.recording import SENSOR_COLORS

    sc = cfg.scenario
    s = episode.series
    t = np.arange(len(s["deviation"])) * sc.dt
    fig = Figure(figsize=(10, 10), layout="constrained")
    FigureCanvasAgg(fig)
    ax_w, ax_a, ax_r, ax_d = fig.subplots(4, 1, sharex=True)
    k = max(1, int(round(1.0 / sc.dt)))  # 1-s moving mean: the weights move at every step
    for j, name in enumerate(game.SENSORS):
        color = _rgb(SENSOR_COLORS[name])
        w = s["weights"][1:, j]
        ax_w.plot(t[1:], w, color=color, lw=0.5, alpha=0.25)
        if len(w) >= k:
            ax_w.plot(t[k:], np.convolve(w, np.ones(k) / k, mode="valid"), color=color, lw=1.4, label=name)
        if name in sc.attack.surface:
            ax_a.plot(t[1:], s["attack"][1:, j], color=color, lw=0.8, label=name)
            ax_a.axhline(sc.attack.tau[name], color=color, lw=0.6, ls="--")
            ax_a.axhline(-sc.attack.tau[name], color=color, lw=0.6, ls="--")
    ax_w.set_ylabel("defender weights w\n(thin: per step, thick: 1-s mean)")
    ax_w.set_ylim(-0.02, 1.02)
    ax_a.set_ylabel("injection a [m/s]\n(dashed: ±tau)")
    ax_r.plot(t[1:], s["regret"][1:], color="tab:pink", lw=1.0, label="(d - o)^2, the env's regret")
    ax_r.plot(t[1:], s["regret_paper"][1:], color="0.3", lw=0.8, ls="--", label="lambda^2 T^4 delta_paper^2, eq. (regret)")
    ax_r.set_ylabel("regret [m^2]")
    ax_d.plot(t, s["deviation"], color="k", lw=1.0, label="d - o(v)")
    ax_d.axhline(0.0, color="0.7", lw=0.6)
    ax_d.set_ylabel("deviation [m]")
    ax_d.set_xlabel("time [s]")
    if s["crashed"][-1]:
        for ax in (ax_w, ax_a, ax_r, ax_d):
            ax.axvline(t[-1], color="red", lw=1.0)
        ax_d.annotate("collision", (t[-1], s["deviation"][-1]), color="red", ha="right")
    for ax in (ax_w, ax_a, ax_r, ax_d):
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return runs.atomic_savefig(fig, path, dpi=100, metadata={"Software": None})


COMP_STYLE = {"learned": ("tab:green", "learned defender"), "inverse_variance": ("tab:blue", "static inverse-variance (paper's Kalman)"), "kalman": ("tab:orange", "Kalman filter")}


def deviation_matrix(episodes: list[Episode]) -> np.ndarray:
    """Deviations of several episodes, one row each, NaN after an episode ended (collision)."""
    n = max(len(e.series["deviation"]) for e in episodes)
    out = np.full((len(episodes), n), np.nan)
    for i, e in enumerate(episodes):
        out[i, : len(e.series["deviation"])] = e.series["deviation"]
    return out


def plot_comparison(path: Path, by_experiment: dict[str, list[Episode]], configs: dict[str, TrainConfig],
                    closed: dict[str, dict], title: str) -> Path:
    """Fig. "comp": the mean deviation over time of each defender (line) and its range across
    episodes (band: min to max), one row per experiment, one column per attacker. Collided episodes
    drop out of the mean after their collision; the legend counts them. The dashed line is the
    closed form of the inverse-variance weights under the full bias (:func:`hwattack.theory.bias_deviation`
    with the kappa of the configs' follower law)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    attackers = ("learned", "constant")
    fig = Figure(figsize=(12, 4 * len(by_experiment)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_2d(fig.subplots(len(by_experiment), len(attackers), sharex=True, squeeze=False))
    for row, (name, episodes) in enumerate(by_experiment.items()):
        sc = configs[name].scenario
        for col, attacker in enumerate(attackers):
            ax = axes[row, col]
            for defender in DEFENDERS:
                eps = [e for e in episodes if e.attacker == attacker and e.defender == defender]
                if not eps:
                    continue
                m = deviation_matrix(eps)
                t = np.arange(m.shape[1]) * sc.dt
                with warnings.catch_warnings():  # columns where every episode has ended are NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean, low, high = np.nanmean(m, 0), np.nanmin(m, 0), np.nanmax(m, 0)
                collided = sum(bool(e.series["crashed"][-1]) for e in eps)
                color, label = COMP_STYLE[defender]
                ax.plot(t, mean, color=color, lw=1.2, label=f"{label} ({collided}/{len(eps)} collided)")
                ax.fill_between(t, low, high, color=color, alpha=0.15, lw=0)
            if attacker == "constant":
                cf = closed[name]["full_bias"]["inverse_variance"]
                n = np.arange(sc.steps + 1)
                curve = np.array([theory.bias_deviation(cf["bias"], int(k), sc.lam, sc.dt, sc.follower.feedback_gain) for k in n])
                optimal = closed[name]["optimal_spacing_at_nu"]
                keep = curve >= -optimal  # up to the closed-form collision
                ax.plot(n[keep] * sc.dt, curve[keep], color="tab:blue", ls="--", lw=0.8,
                        label=f"closed form ({sc.follower.law}), bias w_iv^T tau = {cf['bias']:.3g} m/s")
            ax.axhline(0.0, color="0.7", lw=0.6)
            ax.set_title(f"{name}: {'learned attacker' if attacker == 'learned' else 'full bias +tau on ' + '+'.join(sc.attack.surface)}", fontsize=9)
            ax.set_ylabel("deviation d - o [m]")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    return runs.atomic_savefig(fig, path, dpi=100, metadata={"Software": None})


# ---------------------------------------------------------------------------------------------
# the procedure


@dataclass
class Hooks:
    """How :func:`run` reports progress (the CLI passes rich progress bars)."""

    log: Callable[[str], None] = print
    #: start a task: (description, total) -> advance(n)
    task: Callable[[str, int], Callable[[int], None]] = lambda description, total: (lambda n: None)
    #: the training task's total changes once the models exist (whole rollouts)
    retotal: Callable[[str, int], None] = lambda description, total: None
    stop: object = None  # a hwattack.interrupt.StopFlag, polled at every env step of training


def train_experiment(label: str, cfg: TrainConfig, run: Path, seed: int, hooks: Hooks, record: dict | None = None):
    """Train one experiment into ``run``: the bundle and artefacts of a ``hwattack train`` run folder
    (config.yaml, command.txt, run.json, status.json, defender.pt, attacker.pt, metrics.json,
    timings.json), so that ``hwattack evaluate`` and ``hwattack record`` accept it. ``record`` goes
    into run.json as its ``reproduce`` entry (the pass's law and overrides)."""
    from hwattack.training import save_run_models, train

    cfg = cfg.model_copy(update={"seed": seed})
    folder = runs.RunFolder.create_at(run, cfg.model_dump(mode="json"), seed,
                                      **({"reproduce": record} if record is not None else {}))
    folder.set_status("running")
    description = f"{label}: training"
    advance = hooks.task(description, max(1, cfg.schedule.total_steps))
    started = time.perf_counter()
    result = train(cfg, run, seed, advance=advance, log=hooks.log,
                   set_total=lambda n: hooks.retotal(description, max(1, n)), stop=hooks.stop)
    seconds = time.perf_counter() - started
    save_run_models(run, cfg, result.defender, result.attacker)
    metrics = folder.write_training(result, seed, seconds)
    folder.set_status("finished")
    return result, metrics, seconds


def run(args: Args, configs: dict[str, dict[str, TrainConfig]], hooks: Hooks | None = None) -> dict:
    """Every pass (``configs``: ``{law: {experiment: config}}``, from :func:`resolve_configs`) into
    ``args.out/<law>/``; returns what results.json holds.

    Both passes train from the same seed and play the same episode seeds, so they differ only by the
    law (and its overrides). Deterministic for a seed: results.json and traces.npz carry no
    wall-clock figure and no path outside ``args.out`` (times go to timings.json).
    """
    hooks = hooks or Hooks()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "paper": "Ferdowsi et al. (2018), Section V: Figs. att2beacon, att2all, comp",
        "seed": args.seed,
        "episodes": args.episodes,
        "episode_seeds": None,
        "defenders": list(DEFENDERS),
        "attackers": list(ATTACKERS),
        "window_seconds": WINDOW,
        "regret": "mean_regret is the env's regret (d - o)^2 [m^2]; mean_regret_paper is lambda^2 T^4 delta_paper^2 (eq. (regret))",
        "overrides": list(args.overrides),
        "laws": {},
    }
    timings: dict = {}
    for law, law_configs in configs.items():
        results["laws"][law], timings[law] = run_law(law, args, law_configs, hooks)
        first = next(iter(law_configs.values())).evaluation.seed
        results["episode_seeds"] = [first, first + args.episodes - 1]  # every pass plays the same seeds
    results["claim_10m"] = claim_10m(results)
    runs.atomic_write_json(out / "results.json", results)
    runs.atomic_write_json(out / "timings.json", timings)
    return results


def run_law(law: str, args: Args, configs: dict[str, TrainConfig], hooks: Hooks) -> tuple[dict, dict]:
    """One pass: the three experiments under follower law ``law``, into ``args.out/law/``; returns
    its section of results.json and its timings."""
    from hwattack import recording
    from hwattack.players import model_factory, spec_factories
    from hwattack.training import learned_player

    out = Path(args.out) / law
    overrides = pass_overrides(law, args.overrides)
    first_cfg = next(iter(configs.values()))  # the experiments share the law and the episode seeds
    section: dict = {
        "law": law,
        "description": LAW_NAMES[law],
        "kappa": first_cfg.scenario.follower.feedback_gain,
        "folder": law,
        "law_overrides": list(LAW_OVERRIDES[law]),
        "experiments": {},
    }
    timings: dict = {}
    by_experiment: dict[str, list[Episode]] = {}
    closed: dict[str, dict] = {}
    for name, cfg in configs.items():
        sc, label = cfg.scenario, f"{law}/{name}"
        differs = differences_from_paper(cfg)
        if differs:
            hooks.log(f"{label}: not the paper's parameters: {'; '.join(differs)}")
        record = {"experiment": name, "scenario": EXPERIMENTS[name], "law": law, "overrides": overrides,
                  "algo": args.algo, "timesteps": args.timesteps}
        result, metrics, train_seconds = train_experiment(label, cfg, out / name, args.seed, hooks, record)

        defender_model, attacker_model = result.defender, result.attacker
        defenders = {"learned": model_factory(defender_model, "defender")}
        defenders |= spec_factories([d for d in DEFENDERS if d != "learned"], "defender")
        attackers = {"learned": learned_player(cfg, attacker_model, "attacker")}
        attackers |= spec_factories([a for a in ATTACKERS if a != "learned"], "attacker")
        started = time.perf_counter()
        advance = hooks.task(f"{label}: episodes", len(defenders) * len(attackers) * args.episodes)
        episodes = play(cfg, defenders, attackers, args.episodes, advance)
        by_experiment[name] = episodes
        closed[name] = closed_forms(cfg)

        first = next(e for e in episodes if e.defender == "learned" and e.attacker == "learned")
        plot_attack_figure(out / f"{name}.png", first, cfg, _figure_title(name, cfg, first.seed, args.seed, metrics["total_steps"]))
        # The same episode again, through the recorder (it plays run_episode itself).
        rec = recording.record_episodes(
            out / f"{name}.rrd", sc, defenders["learned"], attackers["learned"], episodes=1, seed=first.seed,
            frame_every=cfg.recording.frame_every, round_label=label,
        )
        _save_traces(out / name / "traces.npz", episodes)
        timings[name] = {"train_seconds": round(train_seconds, 2), "episodes_seconds": round(time.perf_counter() - started, 2)}
        section["experiments"][name] = {
            "law": law,
            "scenario": EXPERIMENTS[name],
            "surface": list(sc.attack.surface),
            "differences_from_paper": differs,
            "run_folder": f"{law}/{name}",
            "figure": f"{law}/{name}.png",
            "recording": {
                "file": f"{law}/{name}.rrd",
                "seed": first.seed,
                "mean_abs_deviation": rec.results[0].mean_abs_deviation,
                "final_abs_deviation": rec.results[0].final_abs_deviation,
                "collided": rec.results[0].collided,
            },
            "training": {k: metrics[k] for k in ("total_steps", "attacker_trained_steps", "phases")},
            "closed_forms": closed[name],
            "cells": summarize(episodes),
            "episodes": [{"defender": e.defender, "attacker": e.attacker, "seed": e.seed, **e.numbers} for e in episodes],
        }
        hooks.log(f"{label}: wrote {label}.png, {label}.rrd and the run folder {label}/")

    plot_comparison(out / "comp.png", by_experiment, configs, closed,
                    _comparison_title(first_cfg, args.episodes, args.seed))
    section["comparison"] = {"figure": f"{law}/comp.png", "rows": comparison_rows(section)}
    return section, timings


def claim_10m(results: dict) -> dict:
    """The paper's "close to 10 meter" (Fig. "att2all") beside every pass: the closed form of static
    inverse-variance weights under the full bias, w_iv^T tau, held for the episode
    (:func:`hwattack.theory.bias_deviation` with the pass's kappa), and the measured final deviation
    of the learned defender and of those weights, against the learned attacker and the full bias."""
    rows = []
    for law, section in results["laws"].items():
        exp = section["experiments"]["att2all"]
        cf = exp["closed_forms"]
        cells = {(c["defender"], c["attacker"]): c for c in exp["cells"]}
        rows.append({
            "law": law,
            "kappa": cf["kappa"],
            "seconds": cf["duration"],  # the episode's length: the paper's claim is after 100 s
            "closed_form_inverse_variance": cf["full_bias"]["inverse_variance"],
            "bias_for_10m_in_100s": cf["bias_for_10m_in_100s"],
            "measured": [
                {"defender": d, "attacker": a,
                 **{k: cells[(d, a)][k] for k in ("final_deviation", "final_abs_deviation", "collisions", "episodes")}}
                for a in ("learned", "constant") for d in ("learned", "inverse_variance")
            ],
        })
    return {"paper": CLAIM_10M, "paper_deviation_m": 10.0, "experiment": "att2all", "rows": rows}


def _law_label(cfg: TrainConfig) -> str:
    f = cfg.scenario.follower
    return f"follower law {f.law}" + (f" (kappa = {f.spacing_gain:g} 1/s^2)" if f.law == "gm_feedback" else " (printed eq. GMdisc)")


def _figure_title(name: str, cfg: TrainConfig, episode_seed: int, seed: int, steps: int) -> str:
    surface = "+".join(cfg.scenario.attack.surface)
    return (
        f"{name} ({EXPERIMENTS[name]}, attack surface {surface}): learned defender vs learned attacker\n"
        f"{_law_label(cfg)}\n"
        f"episode seed {episode_seed}; training seed {seed}, {steps} env steps"
    )


def _comparison_title(cfg: TrainConfig, episodes: int, seed: int) -> str:
    first = cfg.evaluation.seed
    return (
        f"{_law_label(cfg)}\n"
        f"spacing deviation over time: mean (line) and min..max (band) over {episodes} episode(s), "
        f"seeds {first}..{first + episodes - 1}; training seed {seed}"
    )


def load_episodes(out: Path, law: str, name: str) -> list[Episode]:
    """The episodes of experiment ``name`` of ``law``'s pass back from its traces.npz and results.json."""
    results = json.loads((Path(out) / "results.json").read_text())
    exp = results["laws"][law]["experiments"][name]
    traces = np.load(Path(out) / exp["run_folder"] / "traces.npz")
    episodes = []
    for numbers in exp["episodes"]:
        key = f"{numbers['attacker']}/{numbers['defender']}/{numbers['seed']}"
        series = {k: traces[f"{key}/{k}"] for k in ("deviation", "regret", "regret_paper", "weights", "attack", "estimation_error")}
        crashed = np.zeros(len(series["deviation"]))
        crashed[-1] = float(numbers["collided"])  # an episode ends at its collision
        series["crashed"] = crashed
        rest = {k: v for k, v in numbers.items() if k not in ("defender", "attacker", "seed")}
        episodes.append(Episode(numbers["defender"], numbers["attacker"], numbers["seed"], series, rest))
    return episodes


def redraw(out: Path) -> list[Path]:
    """Draw every pass's three figures again from a finished reproduction (traces.npz, results.json
    and the run folders' config.yaml), without training or playing anything."""
    from hwattack.config import load_yaml

    out = Path(out)
    results = json.loads((out / "results.json").read_text())
    paths = []
    for law, section in results["laws"].items():
        configs, by_experiment, closed = {}, {}, {}
        for name, exp in section["experiments"].items():
            cfg = TrainConfig.model_validate(load_yaml(out / exp["run_folder"] / "config.yaml"))
            configs[name], closed[name] = cfg, exp["closed_forms"]
            by_experiment[name] = episodes = load_episodes(out, law, name)
            first = next(e for e in episodes if e.defender == "learned" and e.attacker == "learned")
            title = _figure_title(name, cfg, first.seed, results["seed"], exp["training"]["total_steps"])
            paths.append(plot_attack_figure(out / exp["figure"], first, cfg, title))
        title = _comparison_title(cfg, results["episodes"], results["seed"])
        paths.append(plot_comparison(out / section["comparison"]["figure"], by_experiment, configs, closed, title))
    return paths


def comparison_rows(section: dict) -> list[dict]:
    """Experiment 3 of one pass in numbers: per experiment and attacker, each defender's deviation figures."""
    rows = []
    for name, exp in section["experiments"].items():
        for attacker in ("learned", "constant"):
            cells = {c["defender"]: c for c in exp["cells"] if c["attacker"] == attacker}
            row = {"law": section["law"], "experiment": name, "attacker": attacker}
            for d in DEFENDERS:
                c = cells[d]
                row[d] = {k: c[k] for k in ("mean_abs_deviation", "final_abs_deviation", "drift_rate_last_10s", "collisions")}
            iv = cells["inverse_variance"]["mean_abs_deviation"]
            row["learned_over_inverse_variance"] = cells["learned"]["mean_abs_deviation"] / iv if iv > 0 else None
            rows.append(row)
    return rows


def _save_traces(path: Path, episodes: list[Episode]) -> None:
    """Every episode's series (deviation, regret, regret_paper, weights, attack, estimation_error), to redraw figures
    without replaying; keys ``<attacker>/<defender>/<seed>/<series>``. Written atomically."""
    arrays = {
        f"{e.attacker}/{e.defender}/{e.seed}/{key}": value
        for e in episodes
        for key, value in e.series.items()
        if key != "crashed"  # results.json has it per episode ("collided")
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    runs.atomic_write_bytes(path, buf.getvalue())


def headline(results: dict) -> list[dict]:
    """The numbers the CLI prints: per law, experiment, attacker and defender."""
    rows = []
    for law, section in results["laws"].items():
        for name, exp in section["experiments"].items():
            for c in exp["cells"]:
                rows.append({"law": law, "experiment": name, **{k: c[k] for k in (
                    "attacker", "defender", "episodes", "mean_abs_deviation", "final_deviation", "mean_regret",
                    "beacon_weight_first_10s", "beacon_weight_last_10s", "mean_bias", "collisions")}})
    return rows


def finite_or_none(value) -> bool:
    """True when every number in a nested results structure is finite (None allowed)."""
    if isinstance(value, dict):
        return all(finite_or_none(v) for v in value.values())
    if isinstance(value, list):
        return all(finite_or_none(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    return True
