"""Hyperparameter tuning of the defender with Optuna, as rl-baselines3-zoo's ``--optimize`` does: a
search space per algorithm, TPE proposals, a median pruner on the validation score that training
reports at every validation, and the study in an Optuna journal file in the run folder, so that
an interrupted study continues and a second process (or a machine sharing the file) joins it.

Each trial trains the scenario's schedule scaled to ``timesteps`` env steps with the proposed
defender hyperparameters (the attacker keeps its own) and scores the defender it keeps on the
validation episodes (``validation.aggregate``: the worst cell over the best reference, by default; lower is better).
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from typing import Callable

from hwattack.config import ALGOS, ConfigError, TrainConfig, deep_merge

STUDY_FILE = "study.journal"


def _shared(trial, batch_sizes: list[int] | None) -> dict:
    """What every algorithm's search has: the learning rate, the discount and the batch size (none
    for A2C, which learns from each whole rollout)."""
    hp = {"learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
          "gamma": trial.suggest_categorical("gamma", [0.5, 0.9, 0.99])}
    if batch_sizes:
        hp["batch_size"] = trial.suggest_categorical("batch_size", batch_sizes)
    return hp


def _ppo_family(trial, recurrent: bool) -> dict:
    hp = _shared(trial, [256, 512, 1024]) | {
        "n_steps": trial.suggest_categorical("n_steps", [64, 128, 256]),
        "n_epochs": trial.suggest_categorical("n_epochs", [3, 5, 10]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98]),
        "ent_coef": trial.suggest_categorical("ent_coef", [0.0, 1e-4, 1e-3, 1e-2]),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
    }
    if recurrent:
        hp["policy_kwargs"] = {"lstm_hidden_size": trial.suggest_categorical("lstm_hidden_size", [32, 64, 128])}
    return hp


def _a2c(trial) -> dict:
    return _shared(trial, None) | {"n_steps": trial.suggest_categorical("n_steps", [5, 8, 16, 32, 64]),
                                   "ent_coef": trial.suggest_categorical("ent_coef", [0.0, 1e-4, 1e-3, 1e-2])}


def _off_policy(trial) -> dict:
    # One gradient step per train_freq vector steps of 4 envs: 1/4 (the values set by hand before
    # tuning) down to 1/32 per env step. Never above 1/4: the gradient steps are the off-policy runs'
    # whole cost (docs/benchmarks.md), and the comparison grid must fit its time budget.
    return _shared(trial, [64, 128, 256]) | {
        "buffer_size": trial.suggest_categorical("buffer_size", [10_000, 100_000, 200_000]),
        "tau": trial.suggest_categorical("tau", [0.005, 0.01, 0.02]),
        "train_freq": trial.suggest_categorical("train_freq", [1, 2, 4, 8]),
        "gradient_steps": 1,
    }


def _dqn(trial) -> dict:
    # 1/16 (set by hand before tuning) down to 1/64 gradient steps per env step, as for _off_policy
    return _shared(trial, [32, 64, 128]) | {
        "target_update_interval": trial.suggest_categorical("target_update_interval", [500, 2000, 5000]),
        "exploration_fraction": trial.suggest_float("exploration_fraction", 0.05, 0.5),
        "train_freq": trial.suggest_categorical("train_freq", [4, 8, 16]),
    }


#: algorithm -> trial -> defender hyperparameters merged over configs/algos/<algo>.yaml
SEARCH_SPACES: dict[str, Callable] = {
    "recurrent_ppo": lambda t: _ppo_family(t, recurrent=True),
    "ppo": lambda t: _ppo_family(t, recurrent=False),
    "a2c": _a2c,
    "sac": _off_policy,
    "td3": _off_policy,
    "tqc": _off_policy,
    "ddpg": _off_policy,
    "paper_dqn": _dqn,
}
assert set(SEARCH_SPACES) == set(ALGOS)


class _CurrentValues:
    """Stands in for an Optuna trial and answers each suggestion with the algorithm's current value
    (its YAML, else the SB3 class's default): the hand-set hyperparameters, as the study's first trial."""

    def __init__(self, cfg: TrainConfig):
        import inspect

        from hwattack.training import algo_class

        hp = cfg.defender.hyperparams
        signature = inspect.signature(algo_class(cfg.defender.algo).__init__).parameters
        self.values = {name: p.default for name, p in signature.items() if p.default is not inspect.Parameter.empty}
        self.values |= {k: v for k, v in hp.items() if k != "policy_kwargs"} | dict(hp.get("policy_kwargs") or {})
        self.params: dict = {}
        self.outside: list[str] = []  # searched keys whose current value the space cannot propose

    def _take(self, name, valid: bool):
        value = self.values.get(name)
        if not valid:
            self.outside.append(f"{name}={value!r}")
        self.params[name] = value
        return value

    def suggest_float(self, name, low, high, log=False):
        value = self.values.get(name)
        return self._take(name, isinstance(value, (int, float)) and low <= value <= high)

    def suggest_categorical(self, name, choices):
        return self._take(name, self.values.get(name) in choices)


def current_params(cfg: TrainConfig) -> tuple[dict, list[str]]:
    """The defender's current hyperparameters as a point of its algorithm's search space (Optuna's
    flat parameter names), and the searched keys whose current value lies outside the space."""
    probe = _CurrentValues(cfg)
    SEARCH_SPACES[cfg.defender.algo](probe)
    return probe.params, probe.outside


def open_study(path: Path, name: str, seed: int):
    """The study ``name`` in the journal file ``path`` (made if new, joined if it exists); a file
    that is not an Optuna journal is a ConfigError."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    # ERROR: a trial stopped by Ctrl-C or SIGTERM is marked failed without a logged traceback
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    check_journal(path)
    try:
        storage = JournalStorage(JournalFileBackend(str(path)))
        sampler = optuna.samplers.TPESampler(seed=seed)
        pruner = optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=0)
        # load an existing study: create_study(load_if_exists=True) logs a failed create on every join
        if name in optuna.study.get_all_study_names(storage):
            return optuna.load_study(study_name=name, storage=storage, sampler=sampler, pruner=pruner)
        return optuna.create_study(study_name=name, storage=storage, direction="minimize", sampler=sampler, pruner=pruner)
    except (ValueError, KeyError, TypeError) as e:  # a damaged journal
        raise ConfigError(f"--storage {str(path)!r} is not an Optuna study journal ({type(e).__name__}: {e})") from None


def check_journal(path: Path) -> None:
    """A ConfigError unless ``path`` is missing, empty, or starts as an Optuna journal (JSON lines)."""
    if path.exists() and path.stat().st_size and path.read_bytes()[:1] != b"{":
        raise ConfigError(f"--storage {str(path)!r} is not an Optuna study journal")


def trial_config(cfg: TrainConfig, params: dict) -> TrainConfig:
    merged = deep_merge(cfg.model_dump(mode="json"), {"defender": {"hyperparams": params}})
    return TrainConfig.model_validate(merged)


#: Validations per trial, about: the pruner's reports.
VALIDATIONS = 8


def tune(cfg: TrainConfig, algo: str, trials: int, timesteps: int, out: Path, seed: int,
         log: Callable[[str], None] = print, study_path: Path | None = None):
    """Run ``trials`` more trials of the study in ``study_path`` (default ``out/study.journal``);
    returns the study. ``cfg`` is the scenario's config with ``algo`` as the defender."""
    import optuna

    from hwattack.training import check_constructible, scale_schedule, train, validation_score

    if algo not in SEARCH_SPACES:
        raise ConfigError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    if trials < 1:
        raise ConfigError(f"--trials {trials}: give at least 1")
    out.mkdir(parents=True, exist_ok=True)
    study = open_study(study_path or out / STUDY_FILE, f"{algo}", seed)
    base = scale_schedule(cfg, timesteps)
    # A validation every eighth of the budget (the run's own validation.every is sized for a full
    # run, longer than a trial): the pruner needs several reports per trial to stop the bad ones.
    base = base.model_copy(update={"validation": base.validation.model_copy(update={"every": max(1, timesteps // VALIDATIONS)})})

    if not study.trials:
        # The current values compete as trial 0 (hand-tuned defaults would otherwise meet only TPE's
        # random first proposals): --write then never writes worse than what was there.
        params, outside = current_params(base)
        if outside:
            log(f"the current hyperparameters are outside the search space ({', '.join(outside)}): not a trial")
        else:
            study.enqueue_trial(params)

    def objective(trial) -> float:
        params = SEARCH_SPACES[algo](trial)
        try:
            trial_cfg = trial_config(base, params)
            check_constructible(trial_cfg)
        except ConfigError as e:  # a proposal the algorithm refuses (e.g. a batch larger than a rollout)
            raise optuna.TrialPruned(str(e)) from None

        reports = itertools.count()

        def report(step: int, score: float) -> None:
            # reported by validation number, not env step: trials whose rollout sizes differ validate
            # at different steps, and the median pruner compares trials at equal step keys
            trial.report(score, next(reports))
            if trial.should_prune():
                raise optuna.TrialPruned(f"validation {score:.3f} at step {step}")

        started = time.perf_counter()
        trial_dir = out / f"trial_{trial.number}"  # numbers never repeat within a study
        trial_dir.mkdir(parents=True, exist_ok=True)
        try:
            result = train(trial_cfg, trial_dir, seed + trial.number, log=lambda m: None, on_validation=report)
        except optuna.TrialPruned as e:
            log(f"trial {trial.number}: pruned, {e}, after {time.perf_counter() - started:.0f} s")
            raise
        score = validation_score(trial_cfg, result.defender)
        log(f"trial {trial.number}: validation {score:.3f} in {time.perf_counter() - started:.0f} s, {params}")
        return score

    study.optimize(objective, n_trials=trials, catch=())
    return study


TUNED = "# tuned: "  # the first line of an algorithm YAML that `hwattack tune --write` wrote


#: Completed trials whose scores are within this fraction of the best are a tie, and the fastest of
#: them is written: two validation episodes per cell move the worst-cell score by a few percent
#: (validation.prefer_later_within), and a trial that trains in half the time halves every run of it.
TIE_WITHIN = 0.01


def trial_seconds(trial) -> float:
    return (trial.datetime_complete - trial.datetime_start).total_seconds()


def chosen_trial(study, tie_within: float = TIE_WITHIN):
    """The trial ``--write`` writes: the fastest completed trial scoring within ``tie_within`` of the best."""
    done = completed_trials(study)
    if not done:
        raise ConfigError(f"study {study.study_name!r} has no completed trial")
    tied = [t for t in done if t.value <= done[0].value * (1 + tie_within)]
    return min(tied, key=trial_seconds)


def best_params(study, trial=None) -> dict:
    """The hyperparameters of ``trial`` (default: the chosen trial), nested as the algorithm YAML holds them."""
    import optuna

    algo = study.study_name
    trial = trial or chosen_trial(study)
    return SEARCH_SPACES[algo](optuna.trial.FixedTrial(trial.params))


def completed_trials(study) -> list:
    """The study's trials that ran their whole budget, best first (a pruned trial also has a value:
    Optuna keeps its last report, from part of the budget)."""
    from optuna.trial import TrialState

    done = [t for t in study.trials if t.state == TrialState.COMPLETE and math.isfinite(t.value)]
    return sorted(done, key=lambda t: t.value)


def best_comment(study, timesteps: int, scenario: str, tie_within: float = TIE_WITHIN) -> str:
    from optuna.trial import TrialState

    pruned = sum(t.state == TrialState.PRUNED for t in study.trials)
    best, chosen = completed_trials(study)[0], chosen_trial(study, tie_within)
    text = (f"defender by `hwattack tune --scenario {scenario}`: study {study.study_name!r}, {len(completed_trials(study))} completed "
            f"and {pruned} pruned of {len(study.trials)} trials of {timesteps} env steps, ")
    if chosen.number == best.number:
        return text + f"best validation score {best.value:.3f} (trial {best.number})"
    return (text + f"trial {chosen.number}: validation score {chosen.value:.3f} in {trial_seconds(chosen):.0f} s, within "
            f"{tie_within:.0%} of the best ({best.value:.3f}, trial {best.number}, {trial_seconds(best):.0f} s) and the fastest of those")


def write_best(algo_yaml: Path, params: dict, comment: str) -> None:
    """Merge ``params`` into the defender's hyperparameters of ``algo_yaml``, keeping its comments
    (ruamel.yaml's round trip; pyyaml would drop them), under a first line that says where they came from."""
    from io import StringIO

    from ruamel.yaml import YAML

    from hwattack.runs import atomic_write_text

    yaml = YAML()
    yaml.width = 4096  # keep each flow mapping on its line, as written (ruamel wraps at 80 by default)
    data = yaml.load(algo_yaml.read_text())
    hp = data["defender"]["hyperparams"]
    for key, value in params.items():
        if isinstance(value, dict) and key in hp:
            hp[key].update(value)
        else:
            hp[key] = value
    buf = StringIO()
    yaml.dump(data, buf)
    kept = [line for line in buf.getvalue().splitlines(keepends=True) if not line.startswith(TUNED)]
    atomic_write_text(algo_yaml, f"{TUNED}{comment}\n" + "".join(kept))
