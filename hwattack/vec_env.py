"""The game's vectorised envs for SB3: the ``follow`` pair's, and the platoon's two views.

- :class:`GameVecEnv`: one FollowEnv per slot (every scenario with one follower);
- :class:`PlatoonVecEnv`: the defender's view of a platoon, one slot per follower, so that one
  policy with shared parameters plays every follower, each with its own observation and LSTM
  state (SB3 keeps a recurrent state per slot);
- :class:`PlatoonAttackerVecEnv`: the attacker's view, one slot per platoon, the shared defender
  embedded in every follower.

All three step their FollowEnvs with :func:`step_pairs`, which batches the embedded opponents'
policy calls across the envs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from hwattack.envs.pairs import action_path, step_pairs
from hwattack.players import Player

if TYPE_CHECKING:
    from hwattack.envs.platoon import Platoon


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


class PlatoonVecEnv(GameVecEnv):
    """The defender's view of ``platoons``: one slot per follower, the platoons' pairs in order.

    A platoon's episode ends for all its followers at once (a collision anywhere is the end of the
    game for every one of them: a termination, not a time limit), and its pairs are reset together.
    Set the attacker pool with :meth:`set_pool`: it reaches the attacked followers only."""

    def __init__(self, platoons: list[Platoon], batch_opponents: bool | None = None):
        self.platoons = platoons
        super().__init__([(lambda env=env: env) for p in platoons for env in p.pairs], batch_opponents)
        self._slots = []
        i = 0
        for p in platoons:
            self._slots.append(range(i, i + len(p.pairs)))
            i += len(p.pairs)

    def set_pool(self, pool, probabilities=None) -> None:
        for p in self.platoons:
            p.set_attackers(pool, probabilities)

    def reset(self):
        for p, slots in zip(self.platoons, self._slots):
            for i, (obs, info) in zip(slots, p.reset([self._seeds[i] for i in slots])):
                self._save_obs(i, obs)
                self.reset_infos[i] = info
        self._reset_seeds()
        self._reset_options()
        return self._obs_from_buf()

    def step_wait(self):
        results = step_pairs(self.envs, self.actions, self._action_paths, self.batch_opponents)
        for p, slots in zip(self.platoons, self._slots):
            crashed = any(results[i][2] for i in slots)
            done = crashed or any(results[i][3] for i in slots)
            for i in slots:
                obs, self.buf_rews[i], _, truncated, info = results[i]
                self.buf_infos[i] = info
                self.buf_dones[i] = done
                info["TimeLimit.truncated"] = done and not crashed
                if done:
                    info["terminal_observation"] = obs
                self._save_obs(i, obs)
            if done:
                for i, (obs, info) in zip(slots, p.reset()):
                    self._save_obs(i, obs)
                    self.reset_infos[i] = info
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


class PlatoonAttackerVecEnv(VecEnv):
    """The attacker's view of ``platoons`` (attacker-role pairs): one slot per platoon. Its move is
    the injection on every attacked follower (the others get none); its observation is the first
    attacked follower's; its reward the mean of every follower's attacker reward (the damage to the
    string). The embedded defenders are set with :meth:`set_pool` and move in one batched forward."""

    def __init__(self, platoons: list[Platoon]):
        self.platoons = platoons
        self.pairs = [env for p in platoons for env in p.pairs]
        self._paths = [action_path(env) for env in self.pairs]
        first = platoons[0].pairs[0]
        super().__init__(len(platoons), first.observation_space, first.action_space)
        self._seeds_given: list[int | None] = [None] * len(platoons)
        self._actions = None

    def set_pool(self, pool, probabilities=None) -> None:
        for p in self.platoons:
            p.set_defenders(pool, probabilities)

    def seed(self, seed: int | None = None):
        self._seeds_given = [None if seed is None else seed + j for j in range(self.num_envs)]
        return self._seeds_given

    def _obs(self, platoon: Platoon, observations) -> np.ndarray:
        return observations[platoon.attacked[0]]

    def reset(self):
        out = []
        for j, p in enumerate(self.platoons):
            out.append(self._obs(p, [obs for obs, _ in p.reset(self._seeds_given[j])]))
        self._seeds_given = [None] * self.num_envs
        return np.stack(out)

    def step_async(self, actions) -> None:
        self._actions = actions

    def step_wait(self):
        moves = []
        for p, action in zip(self.platoons, self._actions):
            moves += [action if k in p.attacked else np.zeros_like(action) for k in range(len(p.pairs))]
        results = step_pairs(self.pairs, moves, self._paths, True)
        obs, rewards, dones, infos = [], np.zeros(self.num_envs, dtype=np.float32), np.zeros(self.num_envs, dtype=bool), []
        i = 0
        for j, p in enumerate(self.platoons):
            mine = results[i : i + len(p.pairs)]
            i += len(p.pairs)
            crashed = any(r[2] for r in mine)
            done = crashed or any(r[3] for r in mine)
            rewards[j] = float(np.mean([r[1] for r in mine]))
            dones[j] = done
            info = dict(mine[p.attacked[0]][4])
            info["TimeLimit.truncated"] = done and not crashed
            info["platoon"] = platoon_step_summary([r[4] for r in mine])
            observation = self._obs(p, [r[0] for r in mine])
            if done:
                info["terminal_observation"] = observation
                observation = self._obs(p, [o for o, _ in p.reset()])
            obs.append(observation)
            infos.append(info)
        return np.stack(obs), rewards, dones, infos

    def close(self) -> None:
        for env in self.pairs:
            env.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.platoons[j], attr_name) for j in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        for j in self._get_indices(indices):
            setattr(self.platoons[j], attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.platoons[j], method_name)(*method_args, **method_kwargs) for j in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]


def platoon_step_summary(infos: list[dict]) -> dict:
    """One platoon step's per-follower deviations and crashes, from its pairs' infos."""
    return {"deviation": [float(i["deviation"]) for i in infos], "crashed": [bool(i["crashed"]) for i in infos]}
