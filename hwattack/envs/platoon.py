"""The ``platoon`` scenario: a leader and N followers on one road, each follower a ``follow`` pair.

Follower k measures its predecessor k-1 (vehicle 0 is the leader) with the four sensors, fuses the
readings and drives with the scenario's law, so the string is a chain of pairs in which pair k's
leader speed is pair k-1's follower speed. Every equation, the sensors, the attack bounds,
observations and rewards are the pair's: :mod:`hwattack.envs.batched` steps all the pairs as arrays,
and a platoon of one is the ``follow`` game step for step (tests/test_platoon.py, which also checks
a longer string against FollowEnv pairs chained front to back). The attacker reaches the
followers of ``scenario.platoon.attacked``: an attack on vehicle k's beacon transmitter is follower
k+1's beacon reading.

:class:`Platoon` is one or more strings in one batch; :class:`PlatoonEnv` is the gymnasium /
highway-env face of one (``hwattack/platoon-v0``): observation and action one row per follower, the
whole string drawn on one road. The training views (one slot per follower, or per platoon for the
attacker) are in :mod:`hwattack.vec_env`; the PettingZoo view in :mod:`hwattack.envs.platoon_parallel`."""

from __future__ import annotations

from typing import Callable

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import ObservationType
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from hwattack import game
from hwattack.config import ConfigError, ScenarioConfig, validate_scenario
from hwattack.envs.batched import BatchedPairs
from hwattack.envs.follow import OBS_CLIP, CRASH_COLOR, FOLLOWER_COLOR, LEADER_COLOR, configure_scenario, headless_sdl
from hwattack.players import Player, spec_factory

ATTACKED_COLOR = (200, 40, 200)  # magenta: a follower whose readings the attacker reaches


def pair_seeds(seed: int, followers: int) -> list[int]:
    """Each pair's episode seed from the platoon's: the first pair's is the platoon's own (so that a
    platoon of one plays the ``follow`` episode of that seed), the others are drawn from it."""
    rest = np.random.SeedSequence(seed).generate_state(max(followers - 1, 1), dtype=np.uint32)
    return [int(seed)] + [int(s) for s in rest[: followers - 1]]


class Platoon:
    """``count`` platoons of ``scenario.platoon.followers`` followers, all of one learner role, as
    one :class:`~hwattack.envs.batched.BatchedPairs` (platoon j's pairs are j N .. j N + N - 1,
    front to back; follower k's leader is follower k-1, the first's the leader's own process).

    ``role="defender"``: each pair's learner move is its follower's fusion; the attacker pool
    (:meth:`set_attackers`) plays on the attacked followers, the others meet ``none``.
    ``role="attacker"``: each pair's learner move is the injection on its follower's readings; the
    defender pool (:meth:`set_defenders`) drives every follower."""

    def __init__(self, scenario: ScenarioConfig, role: str = "defender", pair_config: dict | None = None, count: int = 1):
        """``pair_config``: the pairs' FollowEnv config (training.role_env_config's: the learner's own
        threat model and history), by default ``scenario``."""
        params = scenario if pair_config is None else validate_scenario({k: pair_config[k] for k in ScenarioConfig.model_fields})
        self.scenario, self.role, self.count = params, role, count
        self.render_mode = None  # SB3's VecEnv asks; the training views draw nothing
        self.followers = n = params.platoon.followers
        self.attacked = [k - 1 for k in params.platoon.attacked]  # pair indices within a platoon
        predecessors = [j * n + k - 1 if k else -1 for j in range(count) for k in range(n)]
        self.batch = BatchedPairs(params.model_copy(update={"player": role}), predecessors, role)
        self.pairs = self.batch.views

    def observation_layout(self, role: str | None = None, steps: int | None = None):
        """FollowEnv.observation_layout: where each part of ``role``'s observation sits."""
        return self.batch._layout(role or self.role, steps)

    def slots(self, j: int = 0) -> range:
        return range(j * self.followers, (j + 1) * self.followers)

    def set_attackers(self, pool: list[Callable[[], Player]], probabilities=None, j: int | None = None) -> None:
        """The attacker pool of the attacked followers of platoon ``j`` (None: of every platoon)."""
        if self.role != "defender":
            raise ValueError("set_attackers: the attacker is this platoon's learner (role 'attacker')")
        none = [spec_factory("none", "attacker")]
        for i in range(self.batch.size) if j is None else self.slots(j):
            attacked = i % self.followers in self.attacked
            self.batch.set_opponents(i, pool if attacked else none, probabilities if attacked else None)

    def set_defenders(self, pool: list[Callable[[], Player]], probabilities=None) -> None:
        if self.role != "attacker":
            raise ValueError("set_defenders: the defender is this platoon's learner (role 'defender')")
        for i in range(self.batch.size):
            self.batch.set_opponents(i, pool, probabilities)

    def reset(self, seed: int | list[int | None] | None = None, j: int = 0) -> np.ndarray:
        """Reset platoon ``j``: one seed for it (:func:`pair_seeds`), a seed per pair, or None (each
        pair continues its own random stream). Returns its pairs' observations."""
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = None if seed is None else pair_seeds(int(seed), self.followers)
        else:
            seeds = list(seed)
        slots = self.slots(j)
        self.batch.reset(slots, seeds)
        return self.batch.observe(self.role, idx=np.asarray(slots))

    def reset_strings(self, seeds: list[int]) -> None:
        """Reset every platoon, platoon j with ``seeds[j]`` (:func:`pair_seeds`), in one batch reset:
        each pair as :meth:`reset` of its platoon alone leaves it (a pair's draws are its own)."""
        if len(seeds) != self.count:
            raise ValueError(f"reset_strings: {len(seeds)} seeds for {self.count} platoons")
        self.batch.reset(range(self.batch.size), [s for seed in seeds for s in pair_seeds(int(seed), self.followers)])

    def step(self, moves):
        """Every pair's learner move (all platoons): (observations, rewards, terminated, truncated, infos)."""
        return self.batch.step(moves)

    def close(self) -> None:
        """Nothing to release: the batch holds arrays only."""


class PlatoonObservation(ObservationType):
    """Every follower's defender observation, one row each."""

    def __init__(self, env: PlatoonEnv) -> None:
        super().__init__(env)

    def space(self) -> spaces.Space:
        size = self.env.platoon.batch.layout["defender"].size
        return spaces.Box(-OBS_CLIP, OBS_CLIP, shape=(self.env.followers, size), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self.env.observation


class PlatoonEnv(AbstractEnv):
    """The platoon as one gymnasium env: observation (N, d) and action (N, 4), row k for follower
    k+1; the reward is the mean of the followers' defender rewards; the episode ends at the first
    collision anywhere (terminated) or at ``duration`` (truncated). ``info["followers"]`` holds
    every pair's own info. The embedded attacker is ``opponent`` (a spec) on the attacked followers,
    or a pool given with :meth:`set_opponents`."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "simulation_frequency": 10, "policy_frequency": 10,
            "screen_width": 1200, "screen_height": 200, "centering_position": [0.5, 0.5], "scaling": 3.0,
            **ScenarioConfig(platoon={"followers": 4}).model_dump(),
        })
        return config

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self.platoon: Platoon | None = None
        self._pool: list[Callable[[], Player]] | None = None
        self._pool_probs = None
        super().__init__(config, render_mode)

    def configure(self, config: dict | None) -> None:
        self.config, self.params = configure_scenario(self.config, config)
        if self.params.player != "defender":
            raise ConfigError("platoon-v0 is the defenders' view (player: defender); the attacker's is "
                              "hwattack.vec_env.PlatoonAttackerVecEnv")
        super().configure(None)
        self.followers = self.params.platoon.followers
        if "scaling" not in (config or {}):  # [px/m] the whole string in the picture
            p = self.params
            string = (self.followers + 1) * (p.spacing.standstill + p.spacing.headway * p.leader.mean_speed + Vehicle.LENGTH)
            self.config["scaling"] = min(6.0, 0.9 * self.config["screen_width"] / string)
        self.platoon = Platoon(self.params, "defender")
        self.set_opponents(self._pool or [spec_factory(self.params.opponent, "attacker")], self._pool_probs)

    def set_opponents(self, pool: list[Callable[[], Player]], probabilities=None) -> None:
        self._pool, self._pool_probs = list(pool), probabilities
        self.platoon.set_attackers(self._pool, probabilities)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A seeded reset plays the platoon episode of ``seed`` (:func:`pair_seeds`), the one that
        :func:`hwattack.evaluation.run_platoon_episode` plays with that seed."""
        self._episode_seed = seed
        return super().reset(seed=seed, options=options)

    def define_spaces(self) -> None:
        self.observation_type = PlatoonObservation(self)
        self.observation_space = self.observation_type.space()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.followers, game.N_SENSORS), dtype=np.float32)

    def _reset(self) -> None:
        seed = getattr(self, "_episode_seed", None)
        self.observation = self.platoon.reset(int(self.np_random.integers(2**31 - 1)) if seed is None else seed)
        self.pair_infos = [self.platoon.batch.info(i) for i in range(self.followers)]
        self.rewards = [0.0] * self.followers
        self.crashed = False
        self._create_scene()

    def _create_scene(self) -> None:
        p = self.params
        length = max(10_000.0, 2.0 * p.leader.mean_speed * p.duration + 1_000.0)
        self.road = Road(network=RoadNetwork.straight_road_network(p.lanes_count, length=length, speed_limit=None),
                         np_random=self.np_random, record_history=self.config["show_trajectories"])
        self.lane = self.road.network.get_lane(("0", "1", min(1, p.lanes_count - 1)))
        self.vehicles = [Vehicle(self.road, self.lane.position(0.0, 0), self.lane.heading_at(0.0), 0.0)
                         for _ in range(self.followers + 1)]
        self.vehicles[0].color = LEADER_COLOR
        for k, v in enumerate(self.vehicles[1:]):
            v.color = ATTACKED_COLOR if k in self.platoon.attacked else FOLLOWER_COLOR
        self.road.vehicles = list(self.vehicles)
        # highway-env centres the picture on the first controlled vehicle: the middle of the string
        middle = self.vehicles[(self.followers + 1) // 2]
        self.controlled_vehicles = [middle] + [v for v in self.vehicles[1:] if v is not middle]
        # where the first pair's own leader starts (FollowEnv puts it at 200 m), ahead of the string
        self.x_offset = self.followers * (p.spacing.standstill + p.spacing.headway * p.leader.mean_speed + Vehicle.LENGTH)
        self.place_vehicles()

    def place_vehicles(self) -> None:
        """Put the picture's vehicles where the chain's state says (the pairs' spacings and speeds)."""
        batch = self.platoon.batch
        x = 200.0 + self.x_offset + float(batch.leader_position[0])  # FollowEnv puts its leader at 200 m
        positions = [x]
        for spacing in batch.spacing:
            x = x - spacing - Vehicle.LENGTH
            positions.append(x)
        speeds = [batch.leader_speed[0], *batch.follower_speed]
        for v, x, speed in zip(self.vehicles, positions, speeds):
            v.position = self.lane.position(x, 0)
            v.speed = float(speed)
        for k, crashed in enumerate(batch.crashed):
            if crashed:
                self.vehicles[k].color = self.vehicles[k + 1].color = CRASH_COLOR
                self.vehicles[k].crashed = self.vehicles[k + 1].crashed = True

    def step(self, action):
        if not (isinstance(action, (list, tuple)) and all(isinstance(a, game.Defence) for a in action)):
            action = np.asarray(action)
            if action.shape != (self.followers, game.N_SENSORS):
                raise ValueError(f"platoon action must have shape ({self.followers}, {game.N_SENSORS}): one row per "
                                 f"follower (or a list of {self.followers} Defence moves)")
        obs, rewards, terminated, truncated, self.pair_infos = self.platoon.step(action if isinstance(action, list) else np.asarray(action, dtype=float))
        self.time += self.params.dt
        self.observation = obs
        self.crashed = bool(terminated.any())
        self.place_vehicles()
        self.rewards = [float(r) for r in rewards]
        reward = float(np.mean(self.rewards))
        truncated = not self.crashed and bool(truncated.any())
        info = self._info(self.observation, action)
        if self.render_mode == "human":
            self.render()
        return self.observation, reward, self.crashed, truncated, info

    def _reward(self, action) -> float:  # AbstractEnv's abstract method; step computes the reward
        return 0.0

    def _is_terminated(self) -> bool:
        return self.crashed

    def _is_truncated(self) -> bool:
        return self.platoon.pairs[0].step_count >= self.params.steps

    def _info(self, obs, action=None) -> dict:
        deviations = [float(i["deviation"]) for i in self.pair_infos]
        return {"followers": self.pair_infos, "deviation": deviations, "crashed": self.crashed,
                "rewards": list(getattr(self, "rewards", [0.0] * self.followers)),
                "time": self.platoon.pairs[0].step_count * self.params.dt}

    def render(self):
        if self.render_mode is not None:
            headless_sdl()
        return super().render()


