"""The paper's learner: action grids, the discrete wrapper, the LSTM history extractor, and a
DQN model trained, saved, loaded and embedded as a player with its own history length."""

import itertools
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from hwattack import game
from hwattack.config import ConfigError, resolve_train_config
from hwattack.envs.follow import FollowEnv
from hwattack.observation import READINGS_BLOCKS, ObservationLayout
from hwattack.paper_dqn import DiscreteGameActions, HistoryLSTM, PaperDQN, action_table
from hwattack.players import Defence, ModelPlayer, make_player
from hwattack.training import build_model, load_model, make_role_env, save_model


@pytest.mark.parametrize("resolution", [1, 2, 4, 6])
def test_simplex_grid_is_every_composition(resolution):
    grid = game.simplex_grid(resolution)
    assert grid.shape == (math.comb(resolution + 3, 3), 4)
    assert np.allclose(grid.sum(axis=1), 1.0) and (grid >= 0).all()
    assert len({tuple(row) for row in grid}) == len(grid)
    assert np.allclose(grid * resolution, np.round(grid * resolution))


def test_box_grid_spans_the_attack_box_corners_and_centre():
    grid = game.box_grid(3)
    assert grid.shape == (81, 4)
    assert set(np.unique(grid)) == {-1.0, 0.0, 1.0}
    assert [0.0, 0.0, 0.0, 0.0] in grid.tolist() and [1.0, 1.0, 1.0, 1.0] in grid.tolist()
    with pytest.raises(ValueError, match=">= 2"):
        game.box_grid(1)


def test_action_table_is_recovered_from_the_number_of_actions():
    for role, grid in (("defender", 4), ("defender", 7), ("attacker", 3), ("attacker", 5)):
        table = action_table(role, grid)
        assert np.array_equal(action_table(role, n_actions=len(table)), table)
    with pytest.raises(ValueError, match="match no attacker action grid"):
        action_table("attacker", n_actions=80)


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
def test_wrapper_plays_grid_points_in_the_game():
    env = DiscreteGameActions(FollowEnv(config={"duration": 2.0, "opponent": "none"}), "defender", 4)
    assert env.action_space == spaces.Discrete(35)
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    i = next(k for k, w in enumerate(env.table) if w[game.SENSORS.index("beacon")] == 1.0)
    _, _, _, _, info = env.step(i)
    assert np.array_equal(info["weights"], [0, 0, 1, 0])
    assert info["estimated_speed"] == info["readings"][game.SENSORS.index("beacon")]

    att = DiscreteGameActions(FollowEnv(config={"duration": 2.0, "player": "attacker", "opponent": "equal",
                                                "attack": {"surface": ["beacon"]}}), "attacker", 3)
    att.reset(seed=0)
    ones = next(k for k, p in enumerate(att.table) if (p == 1.0).all())
    _, _, _, _, info = att.step(ones)
    assert np.array_equal(info["attack"], [0.0, 0.0, 1.0, 0.0])  # tau_beacon, bounded to the surface


def test_history_lstm_reads_the_window_in_time_order():
    steps = 66
    box = spaces.Box(-10, 10, shape=(steps * 5 + 4,), dtype=np.float32)
    extractor = HistoryLSTM(box, lstm_hidden_size=8, layout=ObservationLayout(steps, ("residuals",)))
    assert extractor.features_dim == 8 + 4
    obs = torch.randn(3, steps * 5 + 4)
    features = extractor(obs)
    assert features.shape == (3, 12)
    assert torch.equal(features[:, 8:], obs[:, -4:])  # the readings pass through
    # the summary is the LSTM's last hidden state over the (steps, 5) sequence, oldest first
    _, (h, _) = extractor.lstm(obs[:, : steps * 5].reshape(3, steps, 5))
    assert torch.allclose(features[:, :8], h[-1])
    with pytest.raises(ValueError, match="not a history"):
        HistoryLSTM(spaces.Box(-1, 1, shape=(7,)))
    with pytest.raises(ValueError, match="does not match its layout"):
        HistoryLSTM(box, layout=ObservationLayout(steps))
    for blocks in ((), ("residuals",), ("residuals", "average"), READINGS_BLOCKS):
        layout = ObservationLayout(steps, blocks)
        extractor = HistoryLSTM(spaces.Box(-10, 10, shape=(layout.size,)), lstm_hidden_size=8, layout=layout)
        assert (extractor.steps, extractor.features_dim) == (steps, 8 + 4 * len(blocks))


def test_every_valid_observation_config_builds_and_runs_the_papers_lstm():
    # the layout, not a guess from the size, decides where the history ends
    built = 0
    readings_choices = ("none", "residual_to_median", "residual_to_spacing_rate")
    for readings, fast, slow, gated in itertools.product(readings_choices, (0.0, 5.0), (0.0, 50.0), (0.0, 4.0)):
        try:
            cfg = resolve_train_config("follow", overrides=[
                "defender.algo=paper_dqn", "defender.n_envs=1", f"scenario.observation.readings={readings}",
                f"scenario.observation.readings_smoothing={fast}", f"scenario.observation.readings_smoothing_slow={slow}",
                f"scenario.observation.readings_gated_slow={gated}"])
        except ConfigError:  # a slow average without the fast one, a gated one without the slow one
            continue
        built += 1
        env = make_role_env(cfg, "defender", 1, 0)
        model = build_model("paper_dqn", cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
        layout = env.env_method("observation_layout")[0]
        assert model.policy.q_net.features_extractor.layout == layout
        assert env.observation_space.shape == (layout.size,)
        model.predict(env.reset(), deterministic=True)
        env.close()
    assert built == 12  # 3 references x 4 valid block sets


def test_paper_dqn_config_observes_n_hat_steps_on_a_discrete_grid():
    cfg = resolve_train_config("follow", extra={"defender": {"algo": "paper_dqn"}, "attacker": {"algo": "paper_dqn"}})
    assert cfg.defender.history == 66 and cfg.attacker.history == 66
    env = make_role_env(cfg, "defender", 1, 0)
    assert env.action_space == spaces.Discrete(35)
    assert env.observation_space.shape == (66 * 5 + 4 * 4,)  # history; residuals, fast, slow and gated slow averages
    env.close()
    assert make_role_env(cfg, "attacker", 1, 0).action_space == spaces.Discrete(81)
    with pytest.raises(ConfigError, match="action_grid applies to the discrete algorithms"):
        resolve_train_config("follow", overrides=["defender.action_grid=4"])


def test_a_trained_model_plays_as_an_embedded_opponent_with_its_own_history(tmp_path):
    cfg = resolve_train_config(
        "follow",
        overrides=["defender.algo=paper_dqn", "defender.n_envs=2", "defender.hyperparams.learning_starts=50",
                   "defender.hyperparams.policy_kwargs.features_extractor_kwargs.lstm_hidden_size=4",
                   "scenario.duration=3"],
    )
    env = make_role_env(cfg, "defender", 2, 0)
    model = build_model("paper_dqn", cfg.defender.hyperparams, env, seed=0, tensorboard_log=None)
    assert isinstance(model, PaperDQN)
    model.learn(200)
    save_model(cfg, "defender", model, tmp_path / "dqn.pt")
    loaded = load_model(cfg, "defender", tmp_path / "dqn.pt")

    # the attacker's env observes 1 step of history; the embedded defender reads its 66
    attacker_view = FollowEnv(config={**cfg.scenario.model_dump(), "player": "attacker", "opponent": "equal"})
    attacker_view.set_opponents([lambda: ModelPlayer(loaded, "defender")])
    attacker_view.reset(seed=1)
    assert attacker_view.observation_space.shape == (5,)
    for _ in range(10):
        _, _, _, _, info = attacker_view.step(np.ones(4))
        assert any(np.array_equal(info["weights"], w) for w in action_table("defender", 4))

    # its actions are the greedy grid points of model.predict
    player = ModelPlayer(loaded, "defender")
    defender_view = FollowEnv(config={**cfg.scenario.model_dump(), "opponent": "constant:beacon"})
    defender_view.reset(seed=2)
    player.reset(defender_view)
    obs66 = defender_view.observe("defender", 66)
    index, _ = loaded.predict(obs66, deterministic=True)
    played = player.act(defender_view)
    assert isinstance(played, Defence) and np.array_equal(played.weights, action_table("defender", 4)[int(index)])


def test_a_model_whose_observation_does_not_fit_is_a_clear_error(tmp_path):
    env = FollowEnv(config={"observation": {"readings": "none"}, "duration": 2.0, "opponent": "none"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="does not fit this scenario"):
        env.history_steps("defender", 66 * 5 + 4)
    assert env.history_steps("defender", 66 * 5) == 66
    assert make_player("equal", "defender")  # the env still plays
