"""The training VecEnv skips the info deepcopy; it must give what SB3's DummyVecEnv gives."""

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from hwattack.envs.follow import FollowEnv
from hwattack.training import GameVecEnv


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
