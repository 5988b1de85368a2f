"""hwattack tune: an Optuna study in a journal file that a second call continues, its bad inputs,
and --write keeping the comments of an algorithm YAML."""

import shutil
from pathlib import Path

from typer.testing import CliRunner

from hwattack.cli import app
from hwattack.config import config_files
from test_cli import TINY_COMMON

runner = CliRunner()
SMALL = [*TINY_COMMON, "--set", "defender.n_envs=2", "--set", "attacker.n_envs=2", "--set", "attacker.hyperparams.n_steps=16",
         "--set", "attacker.hyperparams.batch_size=32", "--set", "attacker.hyperparams.n_epochs=1"]


def _error_line(result) -> str:
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    assert "unknown algorithm" in _error_line(runner.invoke(app, ["tune", "--algo", "dqn9", "--out", str(tmp_path)]))
    assert "at least 1" in _error_line(runner.invoke(app, ["tune", "--algo", "ppo", "--trials", "0", "--out", str(tmp_path)]))
    junk = tmp_path / "junk.journal"
    junk.write_text("not a study\n")
    assert "not an Optuna study" in _error_line(runner.invoke(app, ["tune", "--algo", "ppo", "--storage", str(junk)]))


def test_a_study_continues_from_its_journal(tmp_path):
    args = ["tune", "--algo", "ppo", "--trials", "1", "--timesteps", "1024", "--out", str(tmp_path), *SMALL]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    (folder,) = tmp_path.iterdir()
    journal = folder / "study.journal"
    assert journal.is_file() and (folder / "config.yaml").is_file()  # a run folder with its bundle
    again = runner.invoke(app, [*args, "--storage", str(journal)])
    assert again.exit_code == 0, again.output
    from hwattack.tuning import open_study

    study = open_study(journal, "ppo", 0)
    assert len(study.trials) == 2 and (folder / "trial_1").is_dir()
    lines = journal.read_text().count("\n")
    open_study(journal, "ppo", 0)  # joining writes nothing (create_study(load_if_exists) logged a failed create)
    assert journal.read_text().count("\n") == lines


def test_write_keeps_the_yaml_comments_and_says_where_the_values_came_from(tmp_path):
    from ruamel.yaml import YAML

    from hwattack.tuning import TUNED, write_best

    target = tmp_path / "recurrent_ppo.yaml"
    shutil.copy(Path(str(config_files() / "algos" / "recurrent_ppo.yaml")), target)
    write_best(target, {"learning_rate": 3e-4, "policy_kwargs": {"lstm_hidden_size": 32}}, "study 'x', 16 trials")
    write_best(target, {"learning_rate": 2e-4}, "study 'y', 16 trials")
    text = target.read_text()
    assert text.startswith(f"{TUNED}study 'y'") and text.count(TUNED) == 1
    assert "# the defender's reward is dense and immediate" in text  # comments survive
    assert all(ln.rstrip().endswith("}") for ln in text.splitlines() if "policy_kwargs" in ln)  # not wrapped at 80 columns
    hp = YAML(typ="safe").load(text)["defender"]["hyperparams"]
    assert hp["learning_rate"] == 2e-4 and hp["policy_kwargs"]["lstm_hidden_size"] == 32 and hp["policy_kwargs"]["net_arch"] == [64]


def test_every_algorithms_search_space_gives_a_valid_config():
    import optuna

    from hwattack.config import ALGOS, resolve_train_config
    from hwattack.tuning import SEARCH_SPACES, trial_config

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    assert set(SEARCH_SPACES) == set(ALGOS)
    for algo, space in SEARCH_SPACES.items():
        trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
        cfg = trial_config(resolve_train_config("follow", extra={"defender": {"algo": algo}}), space(trial))
        assert cfg.defender.algo == algo and cfg.defender.hyperparams["learning_rate"] == trial.params["learning_rate"]


def test_trials_report_several_validations_at_the_same_keys_for_the_pruner(tmp_path):
    # trial 0 plays the current values, set here to rollouts of 4 x 64 steps: several per phase
    result = runner.invoke(app, ["tune", "--algo", "ppo", "--trials", "2", "--timesteps", "2048", "--out", str(tmp_path), *SMALL,
                                 "--set", "defender.n_envs=4", "--set", "defender.hyperparams.n_steps=64",
                                 "--set", "defender.hyperparams.batch_size=256"])
    assert result.exit_code == 0, result.output
    from hwattack.tuning import open_study

    (folder,) = tmp_path.iterdir()
    study = open_study(folder / "study.journal", "ppo", 0)
    keys = [sorted(t.intermediate_values) for t in study.trials if t.intermediate_values]
    assert keys and max(len(k) for k in keys) >= 2, keys  # validations within a phase, not only at its end
    assert all(k == list(range(len(k))) for k in keys)  # keyed by validation number, equal across trials


def test_every_algorithms_current_hyperparameters_are_a_point_of_its_search_space():
    from hwattack.config import ALGOS, resolve_train_config
    from hwattack.tuning import current_params

    for algo in ALGOS:
        cfg = resolve_train_config("beacon_only", extra={"defender": {"algo": algo}})
        params, outside = current_params(cfg)
        assert not outside, (algo, outside)  # so that each study's trial 0 plays them
        hp = cfg.defender.hyperparams
        for key, value in hp.items():
            if key in params:
                assert params[key] == value, (algo, key)


def test_study_starts_from_the_current_values(tmp_path):
    result = runner.invoke(app, ["tune", "--algo", "ppo", "--trials", "1", "--timesteps", "1024", "--out", str(tmp_path), *SMALL,
                                 "--set", "defender.hyperparams.learning_rate=0.00042"])
    assert result.exit_code == 0, result.output
    from hwattack.tuning import open_study

    (folder,) = tmp_path.iterdir()
    (first,) = open_study(folder / "study.journal", "ppo", 0).trials
    from hwattack.config import resolve_train_config

    ppo = resolve_train_config("follow", extra={"defender": {"algo": "ppo"}}).defender.hyperparams
    assert first.params["learning_rate"] == 0.00042 and first.params["n_steps"] == ppo["n_steps"]


def test_the_off_policy_search_never_takes_more_gradient_steps_per_env_step_than_the_hand_set_values():
    """At most one gradient step per vector step of 4 envs (1/4 per env step, the hand-set values
    before tuning) for SAC, TD3, TQC and DDPG, and one per 4 vector steps (1/16) for paper-DQN."""
    import optuna

    from hwattack.config import resolve_train_config
    from hwattack.tuning import SEARCH_SPACES

    for algo, most, least in (("sac", 1, 1 / 8), ("td3", 1, 1 / 8), ("tqc", 1, 1 / 8), ("ddpg", 1, 1 / 8), ("paper_dqn", 1 / 4, 1 / 16)):
        assert resolve_train_config("follow", extra={"defender": {"algo": algo}}).defender.n_envs == 4
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        ratios = set()
        for _ in range(40):
            proposal = SEARCH_SPACES[algo](study.ask())
            ratios.add(proposal.get("gradient_steps", 1) / proposal["train_freq"])
        assert max(ratios) == most and min(ratios) == least, (algo, ratios)


def test_write_takes_the_fastest_trial_of_those_tied_with_the_best():
    import datetime

    import optuna
    from optuna.distributions import CategoricalDistribution, FloatDistribution
    from optuna.trial import FrozenTrial, TrialState

    from hwattack.tuning import best_comment, best_params, chosen_trial

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="tqc")
    start = datetime.datetime(2026, 1, 1)
    fixed = {"gamma": 0.9, "batch_size": 128, "buffer_size": 100_000, "tau": 0.005, "train_freq": 4}
    spaces = {"learning_rate": FloatDistribution(1e-5, 1e-2, log=True)} | {k: CategoricalDistribution([v]) for k, v in fixed.items()}
    # (score, seconds, state): trial 1 is the best, trial 2 ties it at 0.9 % and is 2x faster,
    # trial 3 is faster still but 3 % worse, trial 4 was pruned early with a better partial score
    for number, (value, seconds, state) in enumerate([(1.10, 60, TrialState.COMPLETE), (1.000, 120, TrialState.COMPLETE),
                                                      (1.009, 60, TrialState.COMPLETE), (1.03, 30, TrialState.COMPLETE),
                                                      (0.9, 10, TrialState.PRUNED)]):
        study.add_trial(FrozenTrial(
            number=number, state=state, value=value, values=None, datetime_start=start,
            datetime_complete=start + datetime.timedelta(seconds=seconds), params={"learning_rate": 1e-3 * (number + 1)} | fixed,
            distributions=spaces, user_attrs={}, system_attrs={},
            intermediate_values={}, trial_id=number))
    assert chosen_trial(study).number == 2
    assert chosen_trial(study, tie_within=0.0).number == 1
    assert chosen_trial(study, tie_within=0.05).number == 3
    assert best_params(study)["learning_rate"] == 3e-3 and best_params(study)["train_freq"] == 4
    comment = best_comment(study, 50_000, "beacon_only")
    assert "trial 2: validation score 1.009 in 60 s, within 1% of the best (1.000, trial 1, 120 s)" in comment
    assert "best validation score 1.000 (trial 1)" in best_comment(study, 50_000, "beacon_only", tie_within=0.0)
