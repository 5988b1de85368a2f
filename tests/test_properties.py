"""Property-based checks of bad input: generated configs, overrides and actions.

Every generated config either resolves or stops with exit code 2 and one readable line that names
the key; never a traceback, never a run folder. Every generated action is either played (bounded as
documented) or refused with a ValueError that says why.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from typer.testing import CliRunner

from hwattack import game
from hwattack.cli import app
from hwattack.config import TrainConfig
from hwattack.envs.follow import FollowAttackerEnv, FollowEnv

runner = CliRunner()


def _dotted_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    keys = []
    for name, field in model.model_fields.items():
        key = f"{prefix}{name}"
        keys.append(key)
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            keys += _dotted_keys(ann, key + ".")
    return keys


KEYS = _dotted_keys(TrainConfig)
SENSOR_KEYS = [f"scenario.{group}.{s}" for group in ("sensors.noise_std", "attack.tau") for s in game.SENSORS]
TYPOS = [k[:-1] + "z" for k in KEYS[::7]] + ["bogus", "scenario.bogus", "schedule.rounds.deeper"]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**9), 10**9),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 0.0, -0.5, 1e-9, 1e9, ".nan", ".inf", "-.inf", "", "[]", "{}"]),
    st.text(max_size=12),
)
values = st.one_of(
    scalars,
    st.lists(st.one_of(st.sampled_from(list(game.SENSORS) + ["lidar"]), scalars), max_size=5),
    st.dictionaries(st.sampled_from(list(game.SENSORS) + ["x"]), scalars, max_size=5),
)


def _invoke(*args: str):
    result = runner.invoke(app, ["train", "--dry-run", *args])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    return result


def _assert_one_line_error(result, key: str | None = None) -> None:
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    message = lines[0]
    if key is not None:
        parts = [p for p in key.split(".") if p]
        assert any(p in message for p in parts), (key, message)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS + SENSOR_KEYS + TYPOS), value=values)
def test_generated_overrides_resolve_or_fail_in_one_line(tmp_path_factory, key, value):
    out = tmp_path_factory.mktemp("runs")
    text = value if isinstance(value, str) else yaml.safe_dump(value, default_flow_style=True).strip()
    text = text.removesuffix("...").strip()
    result = _invoke("--out", str(out), "--set", f"{key}={text}")
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_one_line_error(result, key)
    assert not any(out.iterdir()), "a dry run or a rejected config never makes a run folder"


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tree=st.recursive(values, lambda kids: st.dictionaries(st.sampled_from(KEYS[:12] + ["x", "leader", "tau"]),
                                                             kids, max_size=4), max_leaves=12))
def test_generated_yaml_files_resolve_or_fail_in_one_line(tmp_path_factory, tree):
    folder = tmp_path_factory.mktemp("cfg")
    path = folder / "c.yaml"
    path.write_text(yaml.safe_dump(tree))
    result = _invoke("--config", str(path), "--out", str(folder / "runs"))
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_one_line_error(result)
    assert not (folder / "runs").exists()


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(alphabet=st.sampled_from(list(":-[]{}#&*!|>'\"%@` \n\tab01.")), max_size=40))
def test_malformed_yaml_text_fails_in_one_line(tmp_path_factory, text):
    folder = tmp_path_factory.mktemp("cfg")
    path = folder / "c.yaml"
    path.write_text(text)
    result = _invoke("--config", str(path), "--out", str(folder / "runs"))
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_one_line_error(result)


@pytest.mark.parametrize(
    "override,key",
    [
        ("scenario.sensors.noise_std.camera=.nan", "noise_std"),
        ("scenario.sensors.noise_std.radar=-0.1", "noise_std"),
        ("scenario.attack.tau.beacon=0", "tau"),
        ("scenario.attack.tau.roadside=-2", "tau"),
        ("scenario.attack.surface=[]", "surface"),
        ("scenario.dt=2.5", "dt"),
        ("scenario.lam=0", "lam"),
        ("scenario.duration=0.05", "duration"),
        ("scenario.leader=7", "leader"),
        ("schedule.rounds=two", "rounds"),
    ],
)
def test_bad_value_categories_fail_in_one_line(tmp_path, override, key):
    result = _invoke("--out", str(tmp_path), "--set", override)
    _assert_one_line_error(result, key)
    assert not any(tmp_path.iterdir())


actions = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=0, max_size=6),
    st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4),
)


@settings(max_examples=200, deadline=None)
@given(action=actions, role_cls=st.sampled_from([FollowEnv, FollowAttackerEnv]))
def test_generated_actions_are_played_within_bounds_or_refused(action, role_cls):
    env = _ENVS[role_cls]
    env.reset(seed=0)
    arr = np.asarray(action, dtype=float)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        with pytest.raises(ValueError, match="must have shape|NaN or inf"):
            env.step(arr)
        return
    _, reward, _, _, info = env.step(arr)
    assert math.isfinite(reward)
    assert np.all(np.abs(info["attack"]) <= env.tau + 1e-12)
    assert np.all(info["weights"] >= 0) and math.isclose(float(np.sum(info["weights"])), 1.0)
    if role_cls is FollowAttackerEnv:
        assert np.allclose(info["attack"], np.clip(arr, -1, 1) * env.tau)


_ENVS = {cls: cls(config={"duration": 1.0}) for cls in (FollowEnv, FollowAttackerEnv)}


# ---------------------------------------------------------------------------------------------
# Reliability: each class of input that once ended in a traceback, a hang or a crash mid-run is
# generated here, not listed.

from hwattack import config as config_module  # noqa: E402
from hwattack.config import ScenarioConfig  # noqa: E402
from hwattack.training import HYPERPARAM_RANGES  # noqa: E402


def _numeric_keys(model: type[BaseModel], prefix: str = "", skip: tuple = ()) -> list[str]:
    """Every int or float field below ``model``, as dotted keys (nested models followed)."""
    keys = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            if ann not in skip:
                keys += _numeric_keys(ann, f"{prefix}{name}.", skip)
        elif ann in (int, float) or ann == (int | None):
            keys.append(f"{prefix}{name}")
    return keys


RUN_NUMERIC_KEYS = (
    _numeric_keys(TrainConfig, skip=(ScenarioConfig,))
    + [f"{role}.hyperparams.{k}" for role in ("defender", "attacker") for k in HYPERPARAM_RANGES]
    + [f"{role}.hyperparams.policy_kwargs.{k}" for role in ("defender", "attacker") for k in ("lstm_hidden_size", "n_lstm_layers")]
)
SCENARIO_NUMERIC_KEYS = ["scenario." + k for k in _numeric_keys(ScenarioConfig)]
assert {"schedule.rounds", "validation.every", "defender.n_envs", "recording.frame_every"} <= set(RUN_NUMERIC_KEYS)
assert {"scenario.duration", "scenario.leader.mean_speed"} <= set(SCENARIO_NUMERIC_KEYS)

extremes = st.one_of(
    st.sampled_from([0, 1, -1, 2, 2**31, 2**63, 10**12, 10**100, 0.5, 1.5, 1e-300, 5e-324, 1.0e308, -1.0e308, 1e300]),
    st.integers(-(10**40), 10**40),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(1, 4000).map(lambda n: int("9" * n)),  # up to 4000 digits: YAML reads them
)


def _yaml_text(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _assert_bounded_error(result, key: str | None = None) -> None:
    _assert_one_line_error(result, key)
    assert len(result.stderr) < 2200, f"an error line of {len(result.stderr)} characters"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(RUN_NUMERIC_KEYS), value=extremes)
def test_numeric_extremes_are_refused_in_one_line_or_playable(tmp_path_factory, key, value):
    """An accepted value is one the run can play: a dry run builds both models with it, and the
    schedule it gives has no phase of zero steps in a round and no empty pool."""
    out = tmp_path_factory.mktemp("runs")
    result = _invoke("--out", str(out), "--set", f"{key}={_yaml_text(value)}")
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_bounded_error(result, key)
        return
    cfg = TrainConfig.model_validate(yaml.safe_load(result.stdout))
    s = cfg.schedule
    assert s.rounds == 0 or s.defender_steps >= 1
    assert s.total_steps <= 10**14 and cfg.evaluation.episodes <= 10**5
    assert not s.warmup_steps or s.warmup_pool
    assert not cfg.validation.every or cfg.validation.attacks


SCENARIO_EXTREMES = [1.0e308, -1.0e308, 1.0e300, 10**12, 5e-324, 10**400]


@pytest.mark.parametrize("key", SCENARIO_NUMERIC_KEYS + SENSOR_KEYS)
def test_scenario_extremes_are_refused_or_play_a_finite_episode(tmp_path, key):
    for value in SCENARIO_EXTREMES:
        result = _invoke("--out", str(tmp_path), "--set", f"{key}={_yaml_text(value)}")
        assert result.exit_code in (0, 2), result.output
        if result.exit_code == 2:
            _assert_bounded_error(result, key)
            continue
        scenario = TrainConfig.model_validate(yaml.safe_load(result.stdout)).scenario
        assert scenario.steps <= 10**6, f"{key}={value}: an episode of {scenario.steps} steps never ends"
        env = FollowEnv(config=scenario.model_dump())
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            obs, reward, terminated, truncated, info = env.step(np.zeros(4))
            assert np.all(np.isfinite(obs)) and math.isfinite(reward), (key, value)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.one_of(
    st.binary(max_size=200),
    st.tuples(st.sampled_from(["utf-16", "utf-16-be", "utf-32", "latin-1", "cp1252", "utf-8-sig"]),
              st.text(alphabet="seduchl: \n0123.é€", max_size=40)).map(lambda t: t[1].encode(t[0], errors="replace")),
))
def test_byte_level_garbage_in_a_yaml_file_fails_in_one_line(tmp_path_factory, raw):
    folder = tmp_path_factory.mktemp("cfg")
    (folder / "c.yaml").write_bytes(raw)
    result = _invoke("--config", str(folder / "c.yaml"), "--out", str(folder / "runs"))
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_bounded_error(result)
    assert not (folder / "runs").exists()


def _alias_bomb(levels: int, width: int, key: str) -> str:
    """``levels`` anchors, each a list of ``width`` aliases of the one before: width**(levels - 1)
    strings under ``key``, written in a few lines."""
    lines = ["a0: &a0 [constant]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]")
    *parents, last = key.split(".")
    body = f"{last}: *a{levels - 1}"
    for depth, part in enumerate(reversed(parents)):
        body = f"{part}:\n" + "\n".join("  " + ln for ln in body.splitlines())
    return "\n".join(lines) + "\n" + body + "\n"


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(levels=st.integers(2, 12), width=st.integers(2, 12),
       key=st.sampled_from(["schedule.warmup_attackers", "scenario.attack.surface", "evaluation.attacks",
                            "defender.hyperparams.policy_kwargs", "scenario.leader", "bogus"]))
def test_yaml_alias_bombs_fail_fast_in_one_short_line(tmp_path_factory, levels, width, key):
    import time

    folder = tmp_path_factory.mktemp("cfg")
    (folder / "c.yaml").write_text(_alias_bomb(levels, width, key))
    started = time.perf_counter()
    result = _invoke("--config", str(folder / "c.yaml"), "--out", str(folder / "runs"))
    assert time.perf_counter() - started < 20
    assert result.exit_code == 2, result.output  # a0..a{n} are unknown top-level keys, whatever the size
    _assert_bounded_error(result)
    if width ** (levels - 1) > config_module.MAX_VALUES:
        assert "more than" in result.stderr and "values" in result.stderr


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["schedule.rounds", "scenario.attack.tau.beacon", "defender.hyperparams.policy_kwargs",
                            "evaluation.attacks"]),
       value=st.one_of(
           st.tuples(st.sampled_from("[{"), st.integers(1, 8000)).map(lambda t: t[0] * t[1]),
           st.integers(1, 8000).map(lambda n: "[" * n + "]" * n),
           st.integers(1, 8000).map(lambda n: "7" * n),
           st.integers(1, 30_000).map(lambda n: "x" * n),
       ))
def test_pathological_set_values_fail_in_one_short_line(tmp_path, key, value):
    result = _invoke("--out", str(tmp_path), "--set", f"{key}={value}")
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_bounded_error(result, key)


_STRUCTURE = {
    "schedule.warmup_attackers": st.sampled_from(["[]", "[none]"]),
    "schedule.pool_scripted": st.sampled_from(["[]", "[constant]"]),
    "schedule.pool_snapshots": st.sampled_from(["0", "1"]),
    "schedule.attacker_steps": st.sampled_from(["0", "32"]),
    "schedule.warmup_steps": st.sampled_from(["0", "32"]),
    "schedule.rounds": st.sampled_from(["0", "1"]),
    "evaluation.attacks": st.sampled_from(["[]", "[none]"]),
    "evaluation.defenders": st.sampled_from(["[]", "[equal]"]),
    "validation.attacks": st.sampled_from(["[]", "[none]"]),
    "validation.every": st.sampled_from(["0", "32"]),
}


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(choice=st.fixed_dictionaries(_STRUCTURE))
def test_an_accepted_schedule_trains_to_the_end(tmp_path_factory, choice):
    """Empty lists and zero counts, combined: refused before any run folder exists, or a real
    (tiny) training run that finishes; never a crash that leaves the folder saying running."""
    out = tmp_path_factory.mktemp("runs")
    sets = [a for k, v in choice.items() for a in ("--set", f"{k}={v}")]
    tiny = [a for role in ("defender", "attacker") for a in (
        "--set", f"{role}.n_envs=1", "--set", f"{role}.hyperparams.n_steps=16", "--set", f"{role}.hyperparams.batch_size=16",
        "--set", f"{role}.hyperparams.n_epochs=1", "--set", f"{role}.hyperparams.policy_kwargs.lstm_hidden_size=4",
        "--set", f"{role}.hyperparams.policy_kwargs.net_arch=[4]")]
    result = runner.invoke(app, ["train", "--seed", "1", "--out", str(out), "--no-record", "--set", "scenario.duration=1",
                                 "--set", "evaluation.episodes=1", "--set", "schedule.defender_steps=32",
                                 "--set", "validation.episodes=1", *tiny, *sets])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_bounded_error(result)
        assert not any(out.iterdir())
    else:
        (run,) = out.iterdir()
        assert json.loads((run / "status.json").read_text())["state"] == "finished"


# ------------------------------------------------------------------ hyperparameters and the other commands' flags

HYPERPARAMS = ["n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "learning_rate", "ent_coef", "clip_range",
               "normalize_advantage", "max_grad_norm", "target_kl", "use_sde", "policy", "bogus",
               "policy_kwargs.net_arch", "policy_kwargs.activation_fn", "policy_kwargs.ortho_init",
               "policy_kwargs.lstm_hidden_size", "policy_kwargs.optimizer_class", "policy_kwargs.optimizer_kwargs",
               "policy_kwargs.enable_critic_lstm", "policy_kwargs.bogus"]
# small numbers: a valid width or rollout of 10^5 builds (slowly) a model of gigabytes
small = st.one_of(st.none(), st.booleans(), st.integers(-3, 256), st.floats(-2, 300, allow_nan=False), st.text(max_size=8))
hyper_values = st.one_of(small, st.lists(small, max_size=3), st.dictionaries(st.sampled_from(["pi", "vf", "qf", "x"]), small, max_size=2),
                         st.sampled_from(["ReLU", "nn.Tanh", "relu", "torch.optim.Adam", "Adam", "MlpLstmPolicy",
                                                  "lin_1e-3", "[64, 64]", "{pi: [8], vf: [8]}", "[a]", "1.5", "true"]))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(role=st.sampled_from(["defender", "attacker"]), key=st.sampled_from(HYPERPARAMS), value=hyper_values)
def test_generated_hyperparameters_build_or_fail_in_one_line_naming_the_key(tmp_path_factory, role, key, value):
    """Checked against the algorithm's (and its policy's) signature and types before any run folder:
    never SB3's TypeError, which names no key."""
    out = tmp_path_factory.mktemp("runs")
    text = value if isinstance(value, str) else yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    result = _invoke("--out", str(out), "--set", f"{role}.hyperparams.{key}={text}")
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_one_line_error(result, key)
        assert "TypeError" not in result.stderr, result.stderr
    assert not any(out.iterdir())


def _runs_or_refuses_in_one_line(args: list[str]):
    result = runner.invoke(app, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        _assert_one_line_error(result)
    return result


def _flag_values(*choices):
    return st.one_of(st.sampled_from(list(choices)), st.integers(-3, 300).map(str), st.sampled_from(["10000000", "99999"]),
                     st.text(max_size=8),
                     st.sampled_from(["", "-1", "0", "1e9", "nan", "abc", "2.5", "[]", "sac:defender.gamma=2"]))


COMPARE_FLAGS = {
    "--algos": _flag_values("ppo", "sac,td3", "recurrent-ppo", "dqnn", ",", "ppo,ppo"),
    "--attacks": _flag_values("beacon", "all,switching", "platoon", "lidar"),
    "--baselines": _flag_values("oracle", "median,kalman", "oracle:beacon", ""),
    "--seeds": _flag_values("1", "2"),
    "--timesteps": _flag_values("300", "64"),
    "--br-timesteps": _flag_values("16"),
    "--scan": _flag_values("ppo", "recurrent_ppo:gamma=0.9", "ppo:bogus=1", "dqn"),
    "--search-trials": _flag_values("0", "8"),
    "--episodes": _flag_values("1"),
    "--set": _flag_values("scenario.duration=2", "ppo:defender.hyperparams.gamma=2", "sac:defender.hyperparams.n_steps=1.5",
                          "defender.hyperparams.policy_kwargs.activation_fn=relu", "bogus=1"),
    "--backend": _flag_values("local", "ray", "dask"),
    "--workers": _flag_values("1", "2"),
}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flags=st.dictionaries(st.sampled_from(sorted(COMPARE_FLAGS)), st.just(None), min_size=1, max_size=4).flatmap(
    lambda keys: st.fixed_dictionaries({k: COMPARE_FLAGS[k] for k in keys})))
def test_generated_compare_flags_plan_or_fail_in_one_line(tmp_path_factory, flags):
    """compare --dry-run refuses what the run would refuse, in one line, and writes nothing."""
    out = tmp_path_factory.mktemp("cmp") / "out"
    args = ["compare", "--dry-run", "--out", str(out), "--algos", "ppo", "--attacks", "beacon", "--seeds", "1",
            "--baselines", "oracle"]
    for flag, value in flags.items():
        args += [flag, value]
    result = _runs_or_refuses_in_one_line(args)
    assert not out.exists(), "a dry run or a refusal writes nothing"


TUNE_FLAGS = {
    "--algo": _flag_values("ppo", "sac", "recurrent-ppo", "dqnn"),
    "--scenario": _flag_values("follow", "switching", "nope"),
    "--trials": _flag_values("1", "16"),
    "--timesteps": _flag_values("50000", "4096", "64"),
    "--set": _flag_values("scenario.duration=3", "schedule.rounds=true", "defender.hyperparams.gamma=2"),
    "--seed": _flag_values("0", "7"),
    "--tie-within": _flag_values("0.01", "0.5", "2"),
    "--storage": _flag_values("missing.journal"),
}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flags=st.dictionaries(st.sampled_from(sorted(TUNE_FLAGS)), st.just(None), max_size=4).flatmap(
    lambda keys: st.fixed_dictionaries({k: TUNE_FLAGS[k] for k in keys})))
def test_generated_tune_flags_check_or_fail_in_one_line(tmp_path_factory, flags):
    out = tmp_path_factory.mktemp("tune") / "out"
    args = ["tune", "--dry-run", "--out", str(out), *(["--algo", "ppo"] if "--algo" not in flags else [])]
    for flag, value in flags.items():
        args += [flag, value]
    result = _runs_or_refuses_in_one_line(args)
    assert not out.exists(), "a dry run or a refusal makes no study folder"


RECORD_FLAGS = {
    "--defender": _flag_values("kalman", "oracle", "static:camera", "learned", "oracle:beacon", "model.pt", "model.zip"),
    "--attacker": _flag_values("switching", "constant:beacon", "flip:radar", "learned", "seesaw:camera+camera"),
    "--scenario": _flag_values("follow", "platoon", "nope"),
    "--set": _flag_values("scenario.duration=1", "scenario.duration=0", "scenario.dt=2.5", "bogus=1"),
    "--episodes": _flag_values("1"),
    "--seed": _flag_values("0", "5"),
    "--frame-every": _flag_values("0", "50"),
    "--out": _flag_values("x.rrd", "x.txt", "."),
}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flags=st.dictionaries(st.sampled_from(sorted(RECORD_FLAGS)), st.just(None), max_size=4).flatmap(
    lambda keys: st.fixed_dictionaries({k: RECORD_FLAGS[k] for k in keys})))
def test_generated_record_flags_record_or_fail_in_one_line(tmp_path_factory, flags):
    folder = tmp_path_factory.mktemp("rec")
    flags = dict(flags)
    flags.setdefault("--defender", "kalman")
    flags.setdefault("--attacker", "switching")
    flags.setdefault("--frame-every", "0")
    if flags.get("--out") in ("x.rrd", "x.txt"):
        flags["--out"] = str(folder / flags["--out"])
    args = ["record", "--set", "scenario.duration=1", "--episodes", "1"]
    for flag, value in flags.items():
        args += [flag, value]
    here = os.getcwd()
    os.chdir(folder)  # the default --out is recordings/ of the working directory
    try:
        result = _runs_or_refuses_in_one_line(args)
    finally:
        os.chdir(here)
    if result.exit_code == 2:
        assert not [p for p in folder.rglob("*") if p.suffix == ".rrd"], "a refusal writes no recording"
