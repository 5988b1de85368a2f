"""The defender's sign symmetry: the mirror of an observation negates the deviations and the
readings blocks only, and a RecurrentPPO defender built on SignInvariantExtractor plays the same
weights and values on an episode and on its mirror."""

import numpy as np
import pytest
import torch

from hwattack.config import ConfigError, resolve_train_config
from hwattack.observation import FEATURES_PER_STEP, ObservationLayout
from hwattack.symmetry import sign_flip
from hwattack.training import build_model, make_role_env

SYMMETRIC = ["defender.n_envs=1", "defender.hyperparams.policy_kwargs.features_extractor_class=SignInvariantExtractor"]


def test_the_mirror_negates_deviations_and_readings_and_keeps_own_actions():
    layout = ObservationLayout(3, ("residuals", "average"))
    flip = sign_flip(layout).numpy()
    rows = flip[: layout.history_size].reshape(3, FEATURES_PER_STEP)
    assert (rows[:, :-1] == 1).all() and (rows[:, -1] == -1).all()
    assert (flip[layout.history_size:] == -1).all() and flip.size == layout.size


@pytest.mark.parametrize("extractor", ["SignInvariantExtractor", "FlattenExtractor"])
def test_a_sign_invariant_defender_plays_the_same_weights_on_the_mirrored_episode(extractor):
    cfg = resolve_train_config("follow", overrides=[
        "defender.n_envs=1", f"defender.hyperparams.policy_kwargs.features_extractor_class={extractor}"])
    env = make_role_env(cfg, "defender", 1, 0)
    model = build_model(cfg.defender.algo, cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
    flip = sign_flip(env.env_method("observation_layout")[0]).numpy()
    rng = np.random.default_rng(0)
    episode = rng.normal(0.0, 3.0, size=(12, 1, flip.size)).astype(np.float32)
    assert not np.allclose(episode, episode * flip)

    def play(observations):
        state, start, actions, values = None, np.ones(1, dtype=bool), [], []
        for obs in observations:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            start = np.zeros(1, dtype=bool)
            actions.append(action)
        with torch.no_grad():  # the value of the last step, with the state the episode left
            values.append(model.policy.predict_values(torch.as_tensor(observations[-1]),
                                                      (torch.as_tensor(state[0]), torch.as_tensor(state[1])),
                                                      torch.zeros(1)).numpy())
        return np.array(actions), np.array(values)

    (actions, values), (mirrored, mirrored_values) = play(episode), play(episode * flip)
    env.close()
    assert np.ptp(actions) > 0  # not a constant policy, which would pass any symmetry test
    if extractor == "FlattenExtractor":  # SB3's default sees the sign, so the test can tell them apart
        assert not np.allclose(actions, mirrored, atol=1e-3)
        return
    np.testing.assert_allclose(actions, mirrored, atol=1e-6)
    np.testing.assert_allclose(values, mirrored_values, atol=1e-6)


def test_an_unknown_features_extractor_names_the_valid_ones():
    cfg = resolve_train_config("follow", overrides=["defender.n_envs=1",
                                                    "defender.hyperparams.policy_kwargs.features_extractor_class=Nope"])
    env = make_role_env(cfg, "defender", 1, 0)
    with pytest.raises(ConfigError, match="features_extractor_class = 'Nope'; valid: \\['FlattenExtractor', 'SignInvariantExtractor'\\]"):
        build_model(cfg.defender.algo, cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
    env.close()


def test_features_extractor_kwargs_that_are_not_a_mapping_are_a_config_error():
    cfg = resolve_train_config("follow", overrides=SYMMETRIC + ["defender.hyperparams.policy_kwargs.features_extractor_kwargs=3"])
    env = make_role_env(cfg, "defender", 1, 0)
    with pytest.raises(ConfigError, match="features_extractor_kwargs = 3; give a mapping"):
        build_model(cfg.defender.algo, cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
    env.close()
