"""Property-based checks of bad input: generated configs, overrides and actions.

Every generated config either resolves or stops with exit code 2 and one readable line that names
the key; never a traceback, never a run folder. Every generated action is either played (bounded as
documented) or refused with a ValueError that says why.
"""

from __future__ import annotations

import json
import math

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
