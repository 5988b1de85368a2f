"""Stepping FollowEnv pairs together: the embedded opponents' policy calls batched across them.

Used by the training VecEnvs (:mod:`hwattack.vec_env`), the platoon (:mod:`hwattack.envs.platoon`)
and the platoon's evaluation.
"""

from __future__ import annotations

import gymnasium as gym
from stable_baselines3.common.monitor import Monitor

from hwattack.envs.follow import FollowEnv
from hwattack.players import ModelPlayer


def action_path(env) -> list | None:
    """The ActionWrappers between a VecEnv's env and its FollowEnv, outermost first, or None when
    another kind of wrapper (other than SB3's Monitor, which only keeps statistics) is in between."""
    path = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ActionWrapper):
            path.append(env)
        elif not isinstance(env, Monitor):
            return None
        env = env.env
    return path if isinstance(env, FollowEnv) else None


def play_opponents_batched(envs, actions, paths) -> None:
    """Start every env's step up to its opponent's move (FollowEnv.step_to_opponent), then play the
    embedded models' moves, one forward pass per model. The envs are started in order: a platoon's
    pairs come front to back, so that each pair's follower has moved before the pair behind reads it."""
    groups: dict[tuple, list] = {}
    for env, action, path in zip(envs, actions, paths):
        if path is None:
            continue  # a wrapper we cannot see through: the env steps on its own
        game_env = env.unwrapped
        for wrapper in path:
            action = wrapper.action(action)
        game_env.step_to_opponent(action)
        if game_env.awaiting_opponent and isinstance(game_env.opponent, ModelPlayer):
            groups.setdefault(game_env.opponent.batch_key, []).append(game_env)
    for game_envs in groups.values():
        if len(game_envs) > 1:  # a lone env makes the same call inside its own step
            moves = ModelPlayer.act_batched([e.opponent for e in game_envs], game_envs)
            for game_env, move in zip(game_envs, moves):
                game_env.set_opponent_move(move)


def step_pairs(envs, actions, paths=None, batch: bool = True) -> list[tuple]:
    """``[env.step(a) for env, a in zip(envs, actions)]``, in order, with the embedded opponents
    batched (``batch``)."""
    if batch:
        play_opponents_batched(envs, actions, paths if paths is not None else [action_path(e) for e in envs])
    return [env.step(action) for env, action in zip(envs, actions)]
