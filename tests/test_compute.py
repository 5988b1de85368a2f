"""trim_sb3_overhead changes SB3's speed, not its numbers: trained weights, optimizer states and
training-mode flags equal those of SB3's own code, bit for bit, for every algorithm."""

import copy
import pickle
import warnings

import pytest
import torch

from hwattack import training
from hwattack.config import ALGOS, resolve_train_config
from hwattack.training import build_model, make_role_env, scripted, set_pool

# tiny budgets that still reach several gradient steps of every algorithm
SMALL = {"off_policy": {"learning_starts": 40, "batch_size": 16},
         "on_policy": {"n_steps": 32, "batch_size": 32, "n_epochs": 2},
         "a2c": {"n_steps": 8}}


def small_hyperparams(algo: str, hyperparams: dict) -> dict:
    kind = "a2c" if algo == "a2c" else "on_policy" if "n_steps" in hyperparams or algo in ("ppo", "recurrent_ppo") else "off_policy"
    return {**hyperparams, **SMALL[kind]}


def trained(algo: str, trim: bool, monkeypatch) -> tuple:
    monkeypatch.setattr(training, "TRIM_SB3_OVERHEAD", trim)
    cfg = resolve_train_config("follow", extra={"recording": {"enabled": False}, "defender": {"algo": algo}})
    env = make_role_env(cfg, "defender", cfg.defender.n_envs, 0)
    set_pool(env, scripted(cfg.schedule.pool_scripted))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = build_model(algo, small_hyperparams(algo, cfg.defender.hyperparams), env, 0, None)
    model.learn(160)
    env.close()
    return model, model.get_parameters()


def flat(tree, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(tree, dict):
        return [leaf for k in sorted(tree, key=str) for leaf in flat(tree[k], f"{prefix}.{k}")]
    if isinstance(tree, (list, tuple)):
        return [leaf for i, x in enumerate(tree) for leaf in flat(x, f"{prefix}.{i}")]
    return [(prefix, tree)]


@pytest.mark.parametrize("algo", ALGOS)
def test_trimmed_training_is_bit_identical(algo, monkeypatch):
    plain_model, plain = trained(algo, False, monkeypatch)
    trimmed_model, trimmed = trained(algo, True, monkeypatch)
    assert "set_training_mode" in vars(trimmed_model.policy), "the trim was not installed"
    assert "set_training_mode" not in vars(plain_model.policy)
    a, b = flat(plain), flat(trimmed)
    assert [name for name, _ in a] == [name for name, _ in b]
    for (name, x), (_, y) in zip(a, b):
        if name.endswith(".foreach"):  # the one setting that differs: how torch loops, not what it computes
            assert y is True
        elif isinstance(x, torch.Tensor):
            assert torch.equal(x, y), f"{algo}: {name} differs"
        else:
            assert x == y, f"{algo}: {name}: {x!r} != {y!r}"
    for mode in (True, False):
        plain_model.policy.set_training_mode(mode)
        trimmed_model.policy.set_training_mode(mode)
        assert [m.training for m in plain_model.policy.modules()] == [m.training for m in trimmed_model.policy.modules()]


@pytest.mark.parametrize("copy_of", [copy.deepcopy, lambda policy: pickle.loads(pickle.dumps(policy))])
def test_a_copy_of_a_trimmed_policy_switches_its_own_modules(copy_of, monkeypatch):
    model, _ = trained("td3", True, monkeypatch)
    policy = model.policy
    policy.set_training_mode(True)
    twin = copy_of(policy)
    twin.set_training_mode(False)
    assert not twin.actor.training and not twin.critic.training and not twin.training
    assert policy.actor.training and policy.critic.training and policy.training  # the original untouched
