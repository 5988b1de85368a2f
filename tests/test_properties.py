"""Property-based checks of bad input: generated configs, overrides and actions.

Every generated config either resolves or stops with exit code 2 and one readable line that names
the key; never a traceback, never a run folder. Every generated action is either played (bounded as
documented) or refused with a ValueError that says why.
"""

from __future__ import annotations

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
def test_the_issue_categories_fail_in_one_line(tmp_path, override, key):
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
