"""The platoon as a PettingZoo ParallelEnv: one agent per follower (``follower_1`` behind the
leader, ...), each with its own defender observation, fusion action and reward, the attacker
embedded as in :class:`~hwattack.envs.platoon.PlatoonEnv`, which it wraps. Every agent leaves at
the same step: the first collision anywhere, or the end of the episode."""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hwattack import game
from hwattack.envs.platoon import PlatoonEnv


class PlatoonParallelEnv(ParallelEnv):
    metadata = {"name": "hwattack_platoon_v0", "render_modes": ["rgb_array"]}

    def __init__(self, config: dict | None = None, render_mode: str | None = None):
        self.platoon_env = PlatoonEnv(config, render_mode)
        self.render_mode = render_mode
        self.possible_agents = [f"follower_{k}" for k in range(1, self.platoon_env.followers + 1)]
        self.agents: list[str] = []

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        space = self.platoon_env.observation_space
        return spaces.Box(space.low[0], space.high[0], shape=space.shape[1:], dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(game.N_SENSORS,), dtype=np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self.platoon_env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return ({a: obs[k] for k, a in enumerate(self.agents)},
                {a: info["followers"][k] for k, a in enumerate(self.agents)})

    def step(self, actions: dict):
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step: no action for {missing}; every follower moves at every step")
        agents = self.agents
        obs, _, terminated, truncated, info = self.platoon_env.step(np.stack([actions[a] for a in agents]))
        out = ({a: obs[k] for k, a in enumerate(agents)},
               {a: info["rewards"][k] for k, a in enumerate(agents)},
               {a: bool(terminated) for a in agents},
               {a: bool(truncated) for a in agents},
               {a: info["followers"][k] for k, a in enumerate(agents)})
        if terminated or truncated:
            self.agents = []
        return out

    def render(self):
        return self.platoon_env.render()

    def close(self) -> None:
        self.platoon_env.close()

    def state(self) -> np.ndarray:
        return self.platoon_env.observation
