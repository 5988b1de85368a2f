"""The training VecEnv skips the info deepcopy; it must give what SB3's DummyVecEnv gives."""

import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from hwattack.envs.follow import FollowEnv
from hwattack.players import ModelPlayer, make_player
from hwattack.training import GameVecEnv, frozen_player


def test_game_vec_env_matches_dummy_vec_env_and_hands_out_independent_infos():
    config = {"duration": 2.0, "opponent": "random"}
    ours = make_vec_env(FollowEnv, n_envs=2, seed=5, env_kwargs={"config": config}, vec_env_cls=GameVecEnv)
    sb3 = make_vec_env(FollowEnv, n_envs=2, seed=5, env_kwargs={"config": config}, vec_env_cls=DummyVecEnv)
    assert np.array_equal(ours.reset(), sb3.reset())
    rng = np.random.default_rng(0)
    kept = []
    for _ in range(45):  # past the end of the 20-step episodes: automatic resets
        action = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
        o1, r1, d1, i1 = ours.step(action)
        o2, r2, d2, i2 = sb3.step(action)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
        for a, b in zip(i1, i2):
            assert a.keys() == b.keys()
            for key in ("deviation", "spacing", "regret", "crashed"):
                assert a[key] == b[key]
            for key in ("readings", "attack", "weights"):
                assert np.array_equal(a[key], b[key])
        kept.append((i1, [dict(i, readings=i["readings"].copy()) for i in i1]))
    # infos handed out earlier are never changed by later steps
    for infos, snapshot in kept:
        for a, b in zip(infos, snapshot):
            assert np.array_equal(a["readings"], b["readings"]) and a["deviation"] == b["deviation"]
    assert any(d1) or any("terminal_observation" in i for infos, _ in kept for i in infos)


def _opponent_model(role: str, config: dict):
    """An untrained, tiny RecurrentPPO of ``role``: deterministic, non-trivial moves, an LSTM state."""
    from sb3_contrib import RecurrentPPO

    kwargs = {"lstm_hidden_size": 8, "net_arch": [8], "enable_critic_lstm": False, "log_std_init": 0.0}
    model = RecurrentPPO("MlpLstmPolicy", FollowEnv({**config, "player": role,
                                                           "opponent": "median" if role == "attacker" else "random"}), n_steps=8, batch_size=8,
                         policy_kwargs=kwargs, seed=1, device="cpu")
    with torch.no_grad():  # larger weights than the init, so that the moves differ visibly per env
        for p in model.policy.parameters():
            p.mul_(3.0)
    return model


@pytest.mark.parametrize("learner, wrapped", [("defender", False), ("attacker", False), ("attacker", True)])
def test_batched_opponents_play_the_moves_of_one_by_one_opponents(learner, wrapped, monkeypatch):
    """One batched forward pass for all envs' embedded models gives the trajectories that one call
    per env gives (up to float rounding), through automatic resets and an action wrapper."""
    from hwattack.paper_dqn import DiscreteGameActions

    opponent_role = "attacker" if learner == "defender" else "defender"
    config = {"duration": 2.0, "observation": {"readings_smoothing": 5}}
    model = _opponent_model(opponent_role, config)
    wrapper = {"wrapper_class": DiscreteGameActions, "wrapper_kwargs": {"role": learner}} if wrapped else {}
    calls = {"n": 0}
    forward = ModelPlayer.forward

    def counted(self, *args, **kwargs):
        calls["n"] += 1
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(ModelPlayer, "forward", counted)
    runs = {}
    for batched in (True, False):
        vec = make_vec_env(FollowEnv, n_envs=3, seed=7, env_kwargs={"config": {**config, "player": learner, "opponent": "random" if learner == "defender" else "median"}},
                           vec_env_cls=GameVecEnv, vec_env_kwargs={"batch_opponents": batched}, **wrapper)
        for env in vec.envs:  # the opponent pool: the model, and a scripted player for one env in three
            env.unwrapped.set_opponents([frozen_player(model, opponent_role, "model"),
                                         lambda: make_player("random" if learner == "defender" else "median", opponent_role)],
                                        [0.8, 0.2])
        rng = np.random.default_rng(0)
        out = [vec.reset()]
        calls["n"] = 0
        for _ in range(50):  # 20-step episodes: resets inside
            action = rng.integers(0, vec.action_space.n, 3) if wrapped else rng.uniform(-1, 1, (3, 4)).astype(np.float32)
            obs, rewards, dones, infos = vec.step(action)
            out.append(np.concatenate([obs.ravel(), rewards, dones, [i["attack"].sum() + i["weights"][2] for i in infos]]))
        runs[batched] = (np.concatenate([o.ravel() for o in out]), calls["n"], [i["opponent"] for i in infos])
    (batched_out, batched_calls, _), (single_out, single_calls, _) = runs[True], runs[False]
    np.testing.assert_allclose(batched_out, single_out, rtol=1e-5, atol=1e-5)
    assert np.abs(single_out).sum() > 0
    assert batched_calls < 0.6 * single_calls  # most steps: one call for the envs that meet the model


def test_split_step_equals_step_and_refuses_a_move_nobody_waits_for():
    """step_to_opponent + set_opponent_move + step is the same step as step alone, bit for bit."""
    whole, split = FollowEnv({"duration": 2.0}), FollowEnv({"duration": 2.0})
    whole.reset(seed=4), split.reset(seed=4)
    with pytest.raises(RuntimeError, match="step_to_opponent first"):
        split.set_opponent_move(np.zeros(4))
    rng = np.random.default_rng(1)
    for _ in range(20):  # to the end of the episode: the last step waits for no attacker move
        action = rng.uniform(-1, 1, 4)
        expected = whole.step(action)
        split.step_to_opponent(action)
        if split.awaiting_opponent:
            split.set_opponent_move(split.opponent.act(split))
        got = split.step(action)
        assert np.array_equal(got[0], expected[0]) and got[1:4] == expected[1:4]
    assert not split.awaiting_opponent and got[3]
