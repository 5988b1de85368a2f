"""Env speed: hwattack/follow-v0 against a bare highway-env two-vehicle env and a plain numpy loop.

    python benchmarks/env_speed.py [--steps 20000] [--repeats 3]

All three are measured in the same run, interleaved, and the best of --repeats is kept:
1. ``follow``: FollowEnv (the defender's view, the inverse-variance baseline, the default
   `constant:beacon` opponent), stepped directly (no gymnasium wrappers);
2. ``bare``: a highway-env AbstractEnv with the same road and two plain vehicles, a numpy
   observation of their positions and speeds, and highway-env's own simulation step
   (road.act / road.step at 10 Hz, collision checks included): what highway-env costs by itself;
3. ``numpy``: the same game equations (hwattack.game) in a plain Python loop over scalars: the floor.
The last lines print steps/s and the ratios follow / bare (target <= 1.25) and follow / numpy.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from hwattack import game
from hwattack.envs.follow import FollowEnv
from hwattack.players import make_player


class BareTwoVehicleEnv(AbstractEnv):
    """The smallest highway-env scenario of two vehicles with a numpy observation."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"simulation_frequency": 10, "policy_frequency": 10, "lanes_count": 3, "duration": 100.0})
        return config

    def define_spaces(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_type = self

    def observe(self) -> np.ndarray:
        a, b = self.road.vehicles
        return np.array([a.position[0], a.speed, b.position[0], b.speed], dtype=np.float32)

    def _reset(self) -> None:
        self.road = Road(network=RoadNetwork.straight_road_network(3, length=10_000.0), np_random=self.np_random)
        lane = self.road.network.get_lane(("0", "1", 1))
        self.road.vehicles = [Vehicle(self.road, lane.position(170.0, 0), 0.0, 25.0),
                              Vehicle(self.road, lane.position(200.0, 0), 0.0, 25.0)]
        self.controlled_vehicles = [self.road.vehicles[0]]

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return self.vehicle.crashed

    def _is_truncated(self) -> bool:
        return self.time >= self.config["duration"]

    def _info(self, obs, action=None) -> dict:
        return {"speed": self.vehicle.speed, "crashed": self.vehicle.crashed}


def run_follow(steps: int) -> float:
    env = FollowEnv()
    player = make_player("inverse_variance", "defender")
    env.reset(seed=0)
    player.reset(env)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(player.act(env))
        if terminated or truncated:
            env.reset()
            player.reset(env)
    return steps / (time.perf_counter() - start)


def run_bare(steps: int) -> float:
    env = BareTwoVehicleEnv()
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(None)  # no controller: the vehicles keep their speed
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def run_numpy(steps: int) -> float:
    rng = np.random.default_rng(0)
    std = np.array([0.3, 0.5, 0.1, 1.0])
    tau = np.array([0.5, 1.0, 1.0, 1.5])
    surface = game.sensor_mask(["beacon"])
    w = game.inverse_variance_weights(std)
    v_l = v_f = 25.0
    d = 24.5
    n = 0
    start = time.perf_counter()
    for _ in range(steps):
        z = game.attacked_readings(game.sensor_readings(v_l, rng.standard_normal(4) * std),
                                   game.bound_injection(tau, tau, surface))
        est = game.fuse(w, z)
        v_f = float(game.gm_follower_speed(v_f, est, 1.0, 0.1, -6.0, 3.0))
        v_l = float(game.ou_leader_speed(v_l, 25.0, 0.1, 0.3, 0.1, rng.standard_normal()))
        d = float(game.next_spacing(d, v_l, v_f, 0.1))
        _ = d - float(game.time_headway_spacing(v_l, 2.0, 0.9))
        n += 1
        if d <= 0 or n >= 1000:
            v_l = v_f = 25.0
            d, n = 24.5, 0
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    best = {"follow": 0.0, "bare": 0.0, "numpy": 0.0}
    runners = {"follow": run_follow, "bare": run_bare, "numpy": run_numpy}
    for r in range(args.repeats):
        for name, fn in runners.items():
            best[name] = max(best[name], fn(args.steps))
        print(f"repeat {r + 1}: " + ", ".join(f"{k} {v:,.0f}" for k, v in best.items()), flush=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{args.steps} steps x best of {args.repeats}")
    for name, value in best.items():
        print(f"{name:>7}: {value:10,.0f} steps/s")
    print(f"ratio follow/bare step time: {best['bare'] / best['follow']:.2f} (target <= 1.25)")
    print(f"ratio follow/numpy step time: {best['numpy'] / best['follow']:.2f}")


if __name__ == "__main__":
    main()
