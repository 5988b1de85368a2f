"""Configuration: precedence, validation and the one-line errors."""

import pytest

from hwattack.config import (
    ConfigError,
    load_yaml,
    parse_override,
    resolve_train_config,
    scenario_names,
)


def test_packaged_scenarios_are_found_each_with_a_one_line_description():
    from hwattack.config import scenario_description

    assert {"follow", "beacon_only", "all_sensors", "switching"} <= set(scenario_names())
    for name in scenario_names():
        text = scenario_description(name)
        assert 20 < len(text) <= 100 and "\n" not in text, (name, text)


@pytest.mark.parametrize("name", ["follow", "beacon_only", "all_sensors"])
def test_every_packaged_scenario_resolves(name):
    cfg = resolve_train_config(name)
    assert cfg.defender.algo == "recurrent_ppo"
    assert cfg.defender.hyperparams["policy"] == "MlpLstmPolicy"  # from configs/algos/recurrent_ppo.yaml


def test_precedence_scenario_then_file_then_set(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("schedule: {rounds: 5, warmup_steps: 7}\nscenario: {leader: {mean_speed: 20.0}}\n")
    cfg = resolve_train_config("follow", f, ["schedule.rounds=3", "defender.hyperparams.learning_rate=0.01"])
    assert cfg.schedule.rounds == 3  # --set beats --config
    assert cfg.schedule.warmup_steps == 7  # --config beats the scenario YAML
    assert cfg.scenario.leader.mean_speed == 20.0
    assert cfg.scenario.leader.ou_sigma == 0.3  # untouched nested keys keep their defaults
    assert cfg.defender.hyperparams["learning_rate"] == 0.01  # beats configs/algos
    assert cfg.defender.hyperparams["n_steps"] == 128


def test_algo_flag_pulls_that_algorithms_hyperparameters():
    cfg = resolve_train_config("follow", extra={"defender": {"algo": "ppo"}})
    assert cfg.defender.algo == "ppo" and "policy" not in cfg.defender.hyperparams
    assert cfg.attacker.algo == "recurrent_ppo"


@pytest.mark.parametrize(
    "override,pattern",
    [
        ("schedule.roundz=3", r"unknown key 'schedule.roundz' \(did you mean 'rounds'\?\); valid keys here: \[.*'rounds'"),
        ("bogus=1", r"unknown key 'bogus'; valid keys here: \['attacker', 'defender'"),
        ("scenario.attack.surface=[]", r"scenario.attack.surface: the attack surface is empty"),
        ("scenario.attack.surface=[lidar]", r"unknown sensor\(s\) \['lidar'\]; valid sensors"),
        ("scenario.dt=5", r"Theorem 1 needs 0 < lam\*dt < 2"),
        ("scenario.duration=0.01", r"duration = 0.01 s is shorter than one step"),
        ("scenario.sensors.noise_std.radar=-1", r"noise std of radar is -1.0"),
        ("scenario.sensors.noise_std.radar=1e-200", r"noise std of radar is 1e-200; it must be finite and > 0"),
        ("scenario.leader.process=jumpy", r"scenario.leader.process: Input should be 'ou' or 'constant' \(got 'jumpy'\)"),
        ("defender.algo=dqnn", r"unknown algorithm 'dqnn'; valid choices"),
        ("evaluation.attacks=[laser]", r"unknown attacker 'laser'; valid attackers"),
        ("schedule.rounds=-1", r"schedule.rounds: Input should be greater than or equal to 0 \(got -1\)"),
        ("scenario.leader.mean_speed=.nan", r"scenario.leader.mean_speed"),
        ("scenario.observation.readings=residual_to_fused", r"readings: Input should be 'none', 'residual_to_median' or 'residual_to_spacing_rate'"),
        ("scenario.observation.readings_smoothing=-1", r"readings_smoothing: Input should be greater than or equal to 0"),
    ],
)
def test_bad_values_give_one_line_naming_the_key(override, pattern):
    with pytest.raises(ConfigError, match=pattern) as err:
        resolve_train_config("follow", overrides=[override])
    assert "\n" not in str(err.value)


def test_attack_target_outside_the_surface_is_rejected():
    with pytest.raises(ConfigError, match=r"evaluation.attacks: 'constant:beacon' targets \['beacon'\], outside"):
        resolve_train_config("follow", overrides=["scenario.attack.surface=[radar]", "schedule.warmup_attackers=[constant]",
                                                  "schedule.pool_scripted=[constant]"])


def test_unknown_scenario_lists_the_choices():
    with pytest.raises(ConfigError, match=r"unknown scenario 'folow' \(did you mean 'follow'\?\); valid scenarios: \["):
        resolve_train_config("folow")


def test_override_parsing():
    assert parse_override("a.b.c=3") == {"a": {"b": {"c": 3}}}
    assert parse_override("a=[x, y]") == {"a": ["x", "y"]}
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_override("novalue")


def test_yaml_is_read_safely(tmp_path):
    f = tmp_path / "evil.yaml"
    f.write_text("scenario: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(f)
    f.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_yaml(f)
    with pytest.raises(ConfigError, match="does not exist"):
        load_yaml(tmp_path / "missing.yaml")


def test_a_partial_per_sensor_table_keeps_the_other_defaults():
    cfg = resolve_train_config("beacon_only", overrides=["scenario.attack.tau.beacon=0.25",
                                                         "scenario.sensors.noise_std.camera=0.2"])
    assert cfg.scenario.attack.tau == {"camera": 0.5, "radar": 1.0, "beacon": 0.25, "roadside": 1.5}
    assert cfg.scenario.sensors.noise_std == {"camera": 0.2, "radar": 0.5, "beacon": 0.1, "roadside": 1.0}


@pytest.mark.parametrize(
    "override, pattern",
    [
        ("schedule.attacker_surface=[beacon]", r"^schedule: attacker_surface = \['beacon'\] is no longer a setting: the code always behaves as attacker_surface = None$"),
        ("scenario.observation.readings_normalize=scale", r"^scenario.observation: readings_normalize = 'scale' is no longer a setting"),
        ("scenario.defender_prior=none", r"^scenario: defender_prior = 'none' is no longer a setting"),
        ("scenario.reward.defender.estimation_error=1", r"^scenario.reward.defender: estimation_error = 1 is no longer a setting"),
    ],
)
def test_a_retired_key_asking_for_a_gone_behaviour_fails_in_one_line(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        resolve_train_config("follow", overrides=[override])


def test_a_config_written_with_retired_keys_at_their_kept_values_loads_as_today():
    """Run folders written before the keys went still load: each at the value the code keeps."""
    from hwattack.config import TrainConfig

    today = resolve_train_config("follow")
    old = today.model_dump(mode="json")
    old["schedule"]["attacker_surface"] = None
    old["scenario"]["defender_prior"] = "inverse_variance"
    old["scenario"]["observation"].update(readings_normalize="standard_error", readings_scale=0.15)
    old["scenario"]["reward"]["defender"]["estimation_error"] = 0.0
    assert TrainConfig.model_validate(old) == today


def test_a_partial_reward_override_keeps_the_roles_other_terms():
    cfg = resolve_train_config("follow", overrides=["scenario.reward.defender.collision=5", "scenario.reward.attacker.collision=2"])
    assert cfg.scenario.reward.defender.steady_deviation_expected == 1.0 and cfg.scenario.reward.defender.collision == 5.0
    assert cfg.scenario.reward.attacker.regret == 1.0 and cfg.scenario.reward.attacker.collision == 2.0


def test_schedule_attack_sign_reaches_only_the_defender_training_env():
    from hwattack.training import role_env_config

    cfg = resolve_train_config("follow", overrides=["schedule.attack_sign=random"])
    assert role_env_config(cfg, "defender")["attack"]["sign"] == "random"
    # the learning attacker draws its own signs; validation and evaluation run cfg.scenario
    assert role_env_config(cfg, "attacker")["attack"]["sign"] == 1
    assert cfg.scenario.attack.sign == 1
    scenario_sign = resolve_train_config("follow", overrides=["schedule.attack_sign=scenario"])
    assert role_env_config(scenario_sign, "defender")["attack"]["sign"] == 1
    with pytest.raises(ConfigError, match="attack_sign") as err:
        resolve_train_config("follow", overrides=["schedule.attack_sign=both"])
    assert "scenario" in str(err.value) and "random" in str(err.value)


def test_linear_learning_rate_decays_to_zero_and_a_bad_schedule_is_named():
    from hwattack.training import build_model, check_hyperparams, make_role_env

    cfg = resolve_train_config("follow", overrides=["defender.hyperparams.learning_rate=lin_1e-3"])
    env = make_role_env(cfg, "defender", 1, 0)
    model = build_model("recurrent_ppo", cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
    assert model.lr_schedule(1.0) == pytest.approx(1e-3) and model.lr_schedule(0.25) == pytest.approx(2.5e-4)
    for bad in ("lin_fast", "lin_-1", "cosine_1e-3"):
        with pytest.raises(ConfigError, match=r"defender.hyperparams.learning_rate = .*lin_<number > 0>"):
            check_hyperparams("recurrent_ppo", {"learning_rate": bad}, "defender")


def test_a_model_without_tensorboard_leaves_no_sb3_folder_in_the_temp_dir(tmp_path, monkeypatch):
    """SB3's learn() makes an empty $TMPDIR/SB3-<time> folder when it has no log folder; build_model
    gives such models a logger without outputs."""
    import tempfile

    from hwattack.training import build_model, make_role_env

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    cfg = resolve_train_config("follow", overrides=["scenario.duration=2", "defender.hyperparams.n_steps=32",
                                                    "defender.hyperparams.batch_size=32"])
    env = make_role_env(cfg, "defender", 1, 0)
    build_model("recurrent_ppo", cfg.defender.hyperparams, env, seed=0, tensorboard_log=None).learn(32)
    assert tempfile.gettempdir() == str(tmp_path) and not list(tmp_path.glob("SB3-*"))


def test_algorithm_names_take_compares_spelling_too():
    """`train --algo recurrent-ppo` is `compare --algos recurrent-ppo`'s name: the same config as
    recurrent_ppo, its configs/algos/ defaults included; an unknown name keeps its own spelling."""
    for hyphen, underscore in (("recurrent-ppo", "recurrent_ppo"), ("paper-dqn", "paper_dqn")):
        given = resolve_train_config("follow", extra={"defender": {"algo": hyphen}, "attacker": {"algo": hyphen}})
        expected = resolve_train_config("follow", extra={"defender": {"algo": underscore}, "attacker": {"algo": underscore}})
        assert given.model_dump() == expected.model_dump()
    with pytest.raises(ConfigError, match="unknown algorithm 'foo-bar'"):
        resolve_train_config("follow", extra={"defender": {"algo": "foo-bar"}})
