"""Training speed of the default configuration, end to end, and where the time goes.

    python benchmarks/train_speed.py [--timesteps 40000] [--scenario follow] [--seed 0] [--profile]
                                     [--no-batch-opponents] [--no-batched-pairs] [--set KEY=VALUE ...]
    python benchmarks/train_speed.py --ceiling recurrent-ppo,ppo,sac [--timesteps 20000] [--repeats 2] [--set KEY=VALUE]
    python benchmarks/train_speed.py --trim-ab sac,td3,tqc [--timesteps 20000] [--chunk 2000]

Runs the default schedule of `hwattack train --scenario follow` scaled to --timesteps (warm-up,
attacker and defender phases with their embedded opponents, rollouts and PPO updates) in a
temporary run folder without recordings, and prints env-steps/s per phase and overall (target:
>= 1,000 env-steps/s). With --profile the same run happens under cProfile (which slows it) and the
last lines give the share of the time spent in the env step, in embedded learned opponents, in
rollout collection as a whole and in the gradient updates.

With --ceiling ALGOS, per algorithm: the defender's first phase (the scenario's scripted pool) for
--timesteps env steps, with the algorithm's hyperparameters and n_envs, on the game's VecEnv and on
a zero-cost VecEnv of the same spaces (what SB3 itself costs: the ceiling), interleaved, the best
of --repeats each; the ratio game / ceiling says how much of the algorithm's speed the env leaves.
--no-batched-pairs trains on FollowEnvs in a GameVecEnv instead of the batched engine (the code
before it), for the two side by side.

With --trim-ab ALGOS, per algorithm: the same phase with SB3 as it ships and with
hwattack.compute.trim_sb3_overhead (which changes no number), trained in alternating chunks of
--chunk env steps (whole rollouts for the on-policy algorithms) in one process, so that a change
in the machine's speed hits both alike.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=40_000)
    parser.add_argument("--scenario", default="follow")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--top", type=int, default=12, help="rows of the cProfile table")
    parser.add_argument("--profile", action="store_true", help="run under cProfile and say where the time goes")
    parser.add_argument("--ceiling", metavar="ALGOS", help="comma-separated algorithms: game / zero-cost env throughput")
    parser.add_argument("--repeats", type=int, default=2, help="with --ceiling: runs per env, the best kept")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override, as `hwattack train --set` takes it (repeatable)")
    parser.add_argument("--no-batched-pairs", action="store_true",
                        help="train on FollowEnvs in a GameVecEnv instead of the batched engine (the code before it)")
    parser.add_argument("--no-batch-opponents", action="store_true",
                        help="one policy call per env for embedded learned opponents (the code before GameVecEnv batched them)")
    parser.add_argument("--trim-ab", metavar="ALGOS", help="comma-separated algorithms: SB3 as shipped / trimmed, interleaved")
    parser.add_argument("--chunk", type=int, default=2000, help="with --trim-ab: env steps per turn")
    args = parser.parse_args()
    if args.no_batched_pairs:
        from hwattack import training

        training.BATCHED_PAIRS = False
    if args.ceiling:
        ceiling(args)
        return
    if args.trim_ab:
        trim_ab(args)
        return

    from hwattack.training import scale_schedule
    from hwattack.config import resolve_train_config
    from hwattack.training import GameVecEnv, train

    GameVecEnv.batch_opponents = not args.no_batch_opponents

    cfg = scale_schedule(resolve_train_config(args.scenario, overrides=args.overrides, extra={"recording": {"enabled": False}}), args.timesteps)
    profiler = cProfile.Profile() if args.profile else None
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        if profiler:
            profiler.enable()
        result = train(cfg, Path(tmp), args.seed, log=lambda msg: None)
        if profiler:
            profiler.disable()
        total = time.perf_counter() - start
    steps = sum(p["steps"] for p in result.phases)
    inside = sum(t["seconds"] for t in result.timings)
    note = " (under cProfile)" if profiler else ""
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch threads 1; seed {args.seed}; "
          f"scenario {args.scenario}, schedule scaled to {args.timesteps} steps; "
          f"embedded opponents {'one call per env' if args.no_batch_opponents else 'batched'}"
          + (f"; --set {' '.join(args.overrides)}" if args.overrides else ""))
    if profiler:
        stats = pstats.Stats(profiler)
        stats.sort_stats("tottime").print_stats(args.top)
    for p, t in zip(result.phases, result.timings):
        print(f"{p['phase']:>18}: {p['steps']:7d} steps, {t['env_steps_per_s']:7.0f} env-steps/s{note}")
    print(f"overall: {steps} env steps in {total:.1f} s = {steps / total:.0f} env-steps/s end to end "
          f"({steps / inside:.0f} inside learn){note}; target >= 1000")
    if profiler:
        cumulative: dict[tuple[str, str], float] = {}
        for (filename, _, name), (_, _, _, ct, _) in stats.stats.items():
            key = (Path(filename).name, name)
            cumulative[key] = cumulative.get(key, 0.0) + ct

        def seconds(files: tuple[str, ...], func: str) -> float:
            return sum(v for (f, n), v in cumulative.items() if n == func and f in files)

        rows = [
            # FollowEnv.step (--no-batched-pairs) or BatchedPairs.step, which plays the opponents itself
            ("env step, embedded opponents included", seconds(("follow.py", "batched.py"), "step")
             + seconds(("vec_env.py",), "play_opponents_batched")),
            ("  of which players acting (learned ones dominate)", seconds(("players.py",), "act")
             + seconds(("players.py",), "act_batched")),
            ("rollout collection (collect_rollouts)", seconds(("ppo_recurrent.py", "on_policy_algorithm.py"), "collect_rollouts")),
            ("gradient updates (train)", seconds(("ppo_recurrent.py", "ppo.py"), "train")),
        ]
        for label, secs in rows:
            print(f"{label:>46}: {secs:7.1f} s  {100 * secs / total:5.1f} % of the run")


def zero_cost_vec_env(game_env, length: int):
    """A VecEnv of ``game_env``'s spaces and size that costs nothing: zero observations and rewards,
    every episode ``length`` steps. SB3's algorithm on it is the ceiling of its training speed."""
    import numpy as np
    from stable_baselines3.common.vec_env import VecEnv

    n, layout = game_env.num_envs, game_env.env_method("observation_layout")[0]

    class ZeroCostVecEnv(VecEnv):
        def __init__(self):
            super().__init__(n, game_env.observation_space, game_env.action_space)
            self.t = 0
            self.obs = np.zeros((n, *self.observation_space.shape), dtype=self.observation_space.dtype)
            self.rewards = np.zeros(n, dtype=np.float32)

        def reset(self):
            return self.obs.copy()

        def step_async(self, actions):
            pass

        def step_wait(self):
            self.t += 1
            done = self.t % length == 0
            infos = [{"terminal_observation": self.obs[0], "TimeLimit.truncated": True} if done else {} for _ in range(n)]
            return self.obs.copy(), self.rewards.copy(), np.full(n, done), infos

        def close(self):
            pass

        def get_attr(self, name, indices=None):
            return [None] * n

        def set_attr(self, name, value, indices=None):
            pass

        def env_method(self, name, *args, indices=None, **kwargs):  # build_model asks the paper LSTM's layout
            return [layout if name == "observation_layout" else None] * n

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * n

        def seed(self, seed=None):
            return [None] * n

    return ZeroCostVecEnv()


def first_phase(args, algos: str):
    """Per algorithm of ``algos`` (comma-separated): its config and a function that builds a
    defender model for the first phase (the scenario's scripted pool) on the game's VecEnv, or on
    ``wrap(env)`` instead."""
    import warnings

    from hwattack.compute import use_one_thread
    from hwattack.config import resolve_train_config
    from hwattack.training import build_model, make_role_env, scripted, set_pool

    use_one_thread()
    for algo in [a.strip().replace("-", "_") for a in algos.split(",") if a.strip()]:
        cfg = resolve_train_config(args.scenario, overrides=args.overrides,
                                   extra={"recording": {"enabled": False}, "defender": {"algo": algo}})

        def model(wrap=None, cfg=cfg, algo=algo):
            env = make_role_env(cfg, "defender", cfg.defender.n_envs, args.seed)
            set_pool(env, scripted(cfg.schedule.pool_scripted))
            if wrap is not None:
                game_env, env = env, wrap(env)
                game_env.close()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                return build_model(algo, cfg.defender.hyperparams, env, args.seed, None)

        yield algo, cfg, model


def ceiling(args) -> None:
    for algo, cfg, build in first_phase(args, args.ceiling):
        length = int(round(cfg.scenario.duration / cfg.scenario.dt))
        best = {"game": 0.0, "zero-cost": 0.0}
        env_ms = float("inf")  # the game's VecEnv step inside training, per step of all its envs
        for _ in range(args.repeats):
            for kind in best:  # interleaved, so that a change in the machine's speed hits both
                model = build(None if kind == "game" else lambda env: zero_cost_vec_env(env, length))
                vec_env, in_env = model.get_env(), [0.0, 0]
                n_envs = vec_env.num_envs
                step_wait = vec_env.step_wait

                def timed_step_wait(step_wait=step_wait, in_env=in_env):
                    t = time.perf_counter()
                    out = step_wait()
                    in_env[0] += time.perf_counter() - t
                    in_env[1] += 1
                    return out

                vec_env.step_wait = timed_step_wait
                start = time.perf_counter()
                model.learn(args.timesteps)
                best[kind] = max(best[kind], model.num_timesteps / (time.perf_counter() - start))
                if kind == "game":
                    env_ms = min(env_ms, 1e3 * in_env[0] / max(in_env[1], 1))
                vec_env.close()
        print(f"{algo:>14}: game {best['game']:7.0f} env-steps/s, zero-cost env {best['zero-cost']:7.0f}, "
              f"ratio {best['game'] / best['zero-cost']:.2f}; per step of its {n_envs} envs: SB3 alone "
              f"{1e3 * n_envs / best['zero-cost']:.3f} ms, the game's step {env_ms:.3f} ms", flush=True)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch threads 1; {args.timesteps} env steps per run, "
          f"best of {args.repeats}; scenario {args.scenario}; target ratio >= 0.75")


def trim_ab(args) -> None:
    from hwattack import training

    for algo, _, build in first_phase(args, args.trim_ab):
        models, seconds = {}, {"as shipped": 0.0, "trimmed": 0.0}
        for kind in seconds:
            training.TRIM_SB3_OVERHEAD = kind == "trimmed"
            models[kind] = build()
        training.TRIM_SB3_OVERHEAD = True
        turn = 0
        while any(m.num_timesteps < args.timesteps for m in models.values()):
            for kind in (list(seconds) if turn % 2 == 0 else list(seconds)[::-1]):  # alternate who goes first
                model = models[kind]
                start = time.perf_counter()
                model.learn(min(args.chunk, args.timesteps - model.num_timesteps), reset_num_timesteps=False)
                seconds[kind] += time.perf_counter() - start
            turn += 1
        rate = {kind: models[kind].num_timesteps / seconds[kind] for kind in seconds}
        for model in models.values():
            model.get_env().close()
        print(f"{algo:>14}: as shipped {rate['as shipped']:7.0f} env-steps/s, trimmed {rate['trimmed']:7.0f}, "
              f"ratio {rate['trimmed'] / rate['as shipped']:.3f}", flush=True)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, torch threads 1; {args.timesteps} env steps per model "
          f"in turns of {args.chunk}; scenario {args.scenario}")


if __name__ == "__main__":
    main()
