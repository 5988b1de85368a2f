"""What a Rerun recording costs: file size and env steps per second for one 1000-step episode.

    python benchmarks/recording_cost.py [--repeats 3] [--seed 1000000]

Plays the default ``follow`` scenario (100 s at dt = 0.1 s = 1000 steps), defender ``kalman_gated``
against attacker ``switching`` (no collision at the default seed, so all 1000 steps are played), in
these modes:

* no recording: ``hwattack.evaluation.run_episode`` on ``make_eval_env``, nothing rendered;
* render only: the same loop calling ``env.render()`` every step, nothing logged (the picture's share);
* recording without pictures (``frame_every=0``), with a picture every 10 steps, and every step.

Each mode runs ``--repeats`` times; the median wall time is reported. The last lines print the
figures and the ratios to the unrecorded episode.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from hwattack import evaluation, recording, seeds
from hwattack.config import ScenarioConfig
from hwattack.players import make_player

DEFENDER, ATTACKER = "kalman_gated", "switching"


def defender():
    return make_player(DEFENDER, "defender")


def attacker():
    return make_player(ATTACKER, "attacker")


def plain(scenario: ScenarioConfig, seed: int, render: bool) -> tuple[float, int]:
    env = evaluation.make_eval_env(scenario)
    if render:
        env.render_mode = "rgb_array"
        env.reset(seed=seed)
        env.render()  # open the offscreen viewer outside the timed part, as the recorder's first frame does not
    started = time.perf_counter()
    if render:
        env.set_opponents([attacker])
        env.reset(seed=seed)
        player = defender()
        player.reset(env)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(player.act(env))
            env.render()
            done = terminated or truncated
        steps = env.step_count
    else:
        steps = evaluation.run_episode(env, defender(), attacker, seed).steps
    seconds = time.perf_counter() - started
    env.close()
    return seconds, steps


def recorded(scenario: ScenarioConfig, seed: int, frame_every: int, folder: Path) -> tuple[float, int, int]:
    path = folder / f"every{frame_every}.rrd"
    started = time.perf_counter()
    summary = recording.record_episodes(path, scenario, defender, attacker, episodes=1, seed=seed, frame_every=frame_every)
    seconds = time.perf_counter() - started  # includes writing and closing the file
    size = path.stat().st_size
    path.unlink()
    return seconds, summary.steps, size


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=seeds.EVALUATION)
    args = parser.parse_args()
    scenario = ScenarioConfig(duration=100.0)

    import rerun  # imported once, outside the timings

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        recorded(ScenarioConfig(duration=1.0), args.seed, 1, folder)  # warm-up: viewer, rerun's threads
        for name, run in (
            ("no recording", lambda: (*plain(scenario, args.seed, False), 0)),
            ("render only, every step", lambda: (*plain(scenario, args.seed, True), 0)),
            ("recording, no frames", lambda: recorded(scenario, args.seed, 0, folder)),
            ("recording, frame every 10", lambda: recorded(scenario, args.seed, 10, folder)),
            ("recording, frame every step", lambda: recorded(scenario, args.seed, 1, folder)),
        ):
            results = [run() for _ in range(args.repeats)]
            seconds = statistics.median(r[0] for r in results)
            steps, size = results[0][1], results[0][2]
            rows.append((name, steps, seconds, size))

    base = rows[0][2]
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, rerun-sdk {rerun.__version__}"
    )
    print(f"episode: follow, {DEFENDER} vs {ATTACKER}, seed {args.seed}, median of {args.repeats}")
    print(f"{'mode':30s} {'steps':>6s} {'seconds':>8s} {'steps/s':>9s} {'x time':>7s} {'file MB':>8s}")
    for name, steps, seconds, size in rows:
        print(f"{name:30s} {steps:6d} {seconds:8.3f} {steps / seconds:9.0f} {seconds / base:7.1f} {size / 1e6:8.2f}")


if __name__ == "__main__":
    main()
