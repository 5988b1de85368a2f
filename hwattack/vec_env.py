"""The game's vectorised envs for SB3: the ``follow`` pair's, and the platoon's two views.

- :class:`GameVecEnv`: one FollowEnv per slot (every scenario with one follower);
- :class:`PlatoonVecEnv`: the defender's view of a platoon, one slot per follower, so that one
  policy with shared parameters plays every follower, each with its own observation and LSTM
  state (SB3 keeps a recurrent state per slot);
- :class:`PlatoonAttackerVecEnv`: the attacker's view, one slot per platoon, the shared defender
  embedded in every follower.

The pair's steps its FollowEnvs with :func:`step_pairs`, which batches the embedded opponents'
policy calls across the envs; the platoon's step one :class:`~hwattack.envs.batched.BatchedPairs`
of all their followers.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import gymnasium as gym
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from hwattack import game
from hwattack.game import Defence
from hwattack.envs.follow import OBS_CLIP, FollowEnv
from hwattack.envs.platoon import Platoon
from hwattack.players import ModelPlayer, Player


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


class GameVecEnv(DummyVecEnv):
    """SB3's DummyVecEnv for the game, with two savings measured on these machines:

    - embedded opponents that are the same saved model (a frozen defender in the attacker's
      phases, an attacker snapshot in the defender's) move with one batched policy call per vec
      step instead of one per env (``batch_opponents``; the LSTM call is most of an env step);
    - no deepcopy of the info dicts at every step (about 8 % of a training step): FollowEnv builds
      a fresh info dict, with copied arrays, at every step, so the dicts handed out are never
      touched again by the env.
    """

    batch_opponents = True  # class default; benchmarks/train_speed.py --no-batch-opponents turns it off

    def __init__(self, env_fns, batch_opponents: bool | None = None):
        super().__init__(env_fns)
        if batch_opponents is not None:
            self.batch_opponents = batch_opponents
        self._action_paths = [action_path(env) for env in self.envs]

    def set_pool(self, pool: list[Callable[[], Player]], probabilities=None) -> None:
        for env in self.envs:
            env.unwrapped.set_opponents(pool, probabilities)

    def step_wait(self):
        results = step_pairs(self.envs, self.actions, self._action_paths, self.batch_opponents)
        for i, (env, (obs, reward, terminated, truncated, info)) in enumerate(zip(self.envs, results)):
            self.buf_rews[i], self.buf_infos[i] = reward, info
            self.buf_dones[i] = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                info["terminal_observation"] = obs
                obs, self.reset_infos[i] = env.reset()
            self._save_obs(i, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


class _PlatoonViews(VecEnv):
    """What the platoon's two training views share: one :class:`~hwattack.envs.platoon.Platoon` of
    ``count`` platoons stepped as one batch; a platoon's episode ends for all its followers at once
    (a collision anywhere is the end of the game for every one of them: a termination, not a time
    limit), and its pairs are reset together."""

    def __init__(self, platoon: Platoon, num_envs: int):
        self.platoon = platoon
        size = platoon.batch.layout[platoon.role].size
        observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, shape=(size,), dtype=np.float32)
        super().__init__(num_envs, observation_space, spaces.Box(-1.0, 1.0, shape=(game.N_SENSORS,), dtype=np.float32))
        self._actions = None

    def step_async(self, actions) -> None:
        self._actions = actions

    def _step_platoons(self, moves):
        """Step every pair; per platoon (done, crashed), boolean arrays (platoon j's pairs are the
        j-th row of the (count, followers) view). The caller resets the done platoons."""
        obs, rewards, terminated, truncated, infos = self.platoon.step(moves)
        shape = (self.platoon.count, self.platoon.followers)
        crashed = terminated.reshape(shape).any(axis=1)
        return obs, rewards, infos, crashed | truncated.reshape(shape).any(axis=1), crashed

    def close(self) -> None:
        self.platoon.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.platoon, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.platoon, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.platoon, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]


class PlatoonVecEnv(_PlatoonViews):
    """The defender's view of ``count`` platoons: one slot per follower, the platoons' pairs in
    order, one shared policy for all of them (SB3 keeps an LSTM state per slot). Set the attacker
    pool with :meth:`set_pool`: it reaches the attacked followers only."""

    def __init__(self, platoon: Platoon):
        super().__init__(platoon, platoon.batch.size)

    def set_pool(self, pool, probabilities=None) -> None:
        self.platoon.set_attackers(pool, probabilities)

    def reset(self):
        obs = np.zeros((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        for j in range(self.platoon.count):
            slots = self.platoon.slots(j)
            obs[slots.start:slots.stop] = self.platoon.reset([self._seeds[i] for i in slots], j)
        self._reset_seeds()
        return obs

    def step_wait(self):
        moves = self._actions if isinstance(self._actions, Defence) else np.asarray(self._actions, dtype=float)
        obs, rewards, infos, done, crashed = self._step_platoons(moves)
        dones = np.repeat(done, self.platoon.followers)
        for j in done.nonzero()[0].tolist():
            slots = self.platoon.slots(j)
            for i in slots:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = not crashed[j]
            obs[slots.start:slots.stop] = self.platoon.reset(None, j)
        for info in infos:
            info.setdefault("TimeLimit.truncated", False)
        return obs, rewards.astype(np.float32), dones, infos


class PlatoonAttackerVecEnv(_PlatoonViews):
    """The attacker's view of ``count`` platoons (an attacker-role Platoon): one slot per platoon.
    Its move is the injection on every attacked follower (the others get none); its observation is
    the first attacked follower's; its reward the mean of every follower's attacker reward (the
    damage to the string). The embedded defenders (:meth:`set_pool`) move in one batched forward."""

    def __init__(self, platoon: Platoon):
        super().__init__(platoon, platoon.count)
        self.first = [self.platoon.slots(j).start + platoon.attacked[0] for j in range(platoon.count)]
        self._attacked = sorted(set(platoon.attacked))

    def set_pool(self, pool, probabilities=None) -> None:
        self.platoon.set_defenders(pool, probabilities)

    def reset(self):
        out = [self.platoon.reset(self._seeds[j], j)[self.platoon.attacked[0]] for j in range(self.num_envs)]
        self._reset_seeds()
        return np.stack(out)

    def step_wait(self):
        n, actions = self.platoon.followers, np.asarray(self._actions)
        if actions.shape == (self.num_envs, game.N_SENSORS):  # the injection on the attacked pairs, zeros elsewhere
            moves = np.zeros((self.num_envs, n, game.N_SENSORS))
            moves[:, self._attacked] = actions[:, None]
            moves = moves.reshape(-1, game.N_SENSORS)
        else:  # let the batch say what is wrong with them
            zero = np.zeros(game.N_SENSORS)
            moves = [action if k in self.platoon.attacked else zero for action in self._actions for k in range(n)]
        obs, rewards, infos, done, crashed = self._step_platoons(moves)
        out_obs = obs[self.first]
        # the mean of each platoon's rewards, row by row as the mean of its slice
        out_rewards = rewards.reshape(self.num_envs, n).mean(axis=1).astype(np.float32)
        out_infos = []
        for j, (done_j, crashed_j) in enumerate(zip(done.tolist(), crashed.tolist())):
            info = dict(infos[self.first[j]])
            info["TimeLimit.truncated"] = done_j and not crashed_j
            slot_infos = infos[j * n:(j + 1) * n]
            info["platoon"] = {"deviation": [i["deviation"] for i in slot_infos], "crashed": [i["crashed"] for i in slot_infos]}
            if done_j:
                info["terminal_observation"] = out_obs[j].copy()
                out_obs[j] = self.platoon.reset(None, j)[self.platoon.attacked[0]]
            out_infos.append(info)
        return out_obs, out_rewards, done, out_infos
