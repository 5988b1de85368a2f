"""Search-based attackers: the parametric wave attack, and the search that tunes it against a defender."""

import numpy as np
import pytest

from hwattack import evaluation
from hwattack.config import ScenarioConfig
from hwattack.envs.follow import FollowEnv
from hwattack.players import FixedBiasAttack, WaveAttack, make_player
from hwattack.search import describe, search_attack, wave_attack

TAU = np.array([0.5, 1.0, 1.0, 1.5])


def _injections(wave: WaveAttack, steps: int, **config) -> np.ndarray:
    env = FollowEnv(config={"duration": steps * 0.1, "opponent": "none", **config})
    env.set_opponents([lambda: wave])
    env.reset(seed=0)
    out = []
    for _ in range(steps):
        _, _, _, _, info = env.step(np.zeros(4))
        out.append(info["attack"])
    return np.array(out)


def test_wave_shapes_in_time():
    amp = np.array([1.0, -0.5, 0.0, 0.0])
    const = _injections(WaveAttack(amp, "constant"), 5)
    assert np.allclose(const, amp * TAU)
    square = _injections(WaveAttack(amp, "square", period=2.0), 40)  # sign flips every 10 steps
    assert np.allclose(square[:10, 0], 0.5) and np.allclose(square[10:20, 0], -0.5)
    ramp = _injections(WaveAttack(amp, "ramp", period=10.0), 150)
    assert ramp[50, 0] == pytest.approx(0.25) and np.allclose(ramp[100:, 0], 0.5)  # step k plays at t = k dt
    # disjoint pulse windows take turns: one sensor at a time, as the switching threat allows
    turns = _injections(WaveAttack([1, 1, 0, 0], "pulse", period=4.0, phase=[0.0, 0.5, 0, 0], duty=0.5), 40,
                        attack={"max_attacked": 1})
    assert (np.count_nonzero(turns, axis=1) == 1).all() and set(np.flatnonzero(turns[:, :2].any(axis=0))) == {0, 1}
    with pytest.raises(ValueError, match="unknown wave"):
        WaveAttack(amp, "sine")
    with pytest.raises(ValueError, match="amplitude must be 4 values"):
        WaveAttack([2.0, 0, 0, 0])


def test_search_is_held_to_the_threat_model_deterministic_and_finds_a_strong_attack():
    scenario = ScenarioConfig(duration=20.0, attack={"surface": ["beacon"], "max_attacked": 1})
    defender = lambda: make_player("inverse_variance", "defender")  # noqa: E731
    found = search_attack(scenario, defender, trials=16, batch=8, episodes=1, seed=7)
    again = search_attack(scenario, defender, trials=16, batch=8, episodes=1, seed=7)
    assert found.params == again.params and found.regret == again.regret
    assert set(k for k in found.params if k.startswith("amplitude_")) == {"amplitude_beacon"}
    assert "beacon" in describe(found.params)
    # its score is the regret of its attack on the same episode
    (replayed,) = evaluation.evaluate(scenario, {"iv": defender}, {"found": found.attacker()}, 1, 7)
    assert replayed.mean_regret == pytest.approx(found.regret, rel=1e-12)
    (half,) = evaluation.evaluate(scenario, {"iv": defender}, {"half": lambda: FixedBiasAttack(0.5, ("beacon",))}, 1, 7)
    assert found.regret >= half.mean_regret  # 16 proposals already beat a half-tau bias on the beacon
    assert isinstance(wave_attack(found.params), WaveAttack)
    with pytest.raises(ValueError, match="must be >= 1"):
        search_attack(scenario, defender, trials=0)


def test_scan_cost_times_each_member_and_the_search():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "scan_cost.py"
    proc = subprocess.run([sys.executable, str(script), "--members", "ppo:n_steps=64", "--steps", "256", "--search-trials", "2"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("scan of oracle on beacon_only, threat beacon:")
    assert [ln.split()[0] for ln in lines[1:]] == ["ppo:n_steps=64", "search"]
    assert sum(int(ln.rstrip("%").split()[-1]) for ln in lines[1:]) in (99, 100, 101)  # the shares of one scan


# ------------------------------------------------------------------ the schedule's search


def test_a_wave_holds_itself_to_its_own_threat_model_in_a_wider_game():
    # overlapping pulses: where both are on, the larger relative injection (the radar's) is kept
    args = ([0.6, 1.0, 0.0, 0.0], "pulse", 4.0, [0.0, 0.5, 0.0, 0.0], 0.75)
    injections = _injections(WaveAttack(*args, max_attacked=1), 60)  # the env allows all four at once
    unbound = _injections(WaveAttack(*args), 60)
    assert (np.count_nonzero(unbound, axis=1) == 2).any()
    assert (np.count_nonzero(injections, axis=1) <= 1).all()
    both = np.count_nonzero(unbound, axis=1) == 2
    assert np.allclose(injections[both], unbound[both] * [0, 1, 0, 0])
    assert np.allclose(injections[~both], unbound[~both])
    with pytest.raises(ValueError, match="max_attacked must be in 1..4"):
        WaveAttack([1, 0, 0, 0], max_attacked=0)


def test_the_pool_gives_each_group_its_share_and_an_empty_one_gives_its_share_away():
    from hwattack.training import attacker_pool

    searched = [lambda: WaveAttack([1, 0, 0, 0]), lambda: WaveAttack([0, 1, 0, 0])]
    pool, probs = attacker_pool(["none", "constant", "random"], [], 0.5, searched=searched, search_probability=0.2)
    assert len(pool) == 5 and np.allclose(probs, [0.8 / 3] * 3 + [0.1, 0.1])
    pool, probs = attacker_pool([], [], 0.5, searched=searched, search_probability=0.2)
    assert len(pool) == 2 and probs is None
    pool, probs = attacker_pool(["none"], [], 0.5)
    assert len(pool) == 1 and probs is None


def test_the_search_share_and_the_snapshot_share_cannot_exceed_the_pool():
    from pydantic import ValidationError

    from hwattack.config import ScheduleConfig

    ScheduleConfig(snapshot_probability=0.9, search_probability=0.5)  # no search: its share is unused
    with pytest.raises(ValidationError, match="snapshot_probability \\+ search_probability"):
        ScheduleConfig(snapshot_probability=0.9, search_probability=0.5, search_trials=8)


def _tiny_search_config():
    from hwattack.config import resolve_train_config

    sets = ["scenario.duration=3", "schedule.warmup_steps=64", "schedule.rounds=2", "schedule.attacker_steps=64",
            "schedule.defender_steps=64", "schedule.search_trials=8", "validation.every=0"]
    for role in ("defender", "attacker"):
        sets += [f"{role}.n_envs=2", f"{role}.hyperparams.n_steps=16", f"{role}.hyperparams.batch_size=32",
                 f"{role}.hyperparams.n_epochs=1", f"{role}.hyperparams.policy_kwargs.lstm_hidden_size=8",
                 f"{role}.hyperparams.policy_kwargs.net_arch=[8]"]
    return resolve_train_config("follow", overrides=sets)


def test_each_round_searches_its_defender_in_the_learning_attackers_threat_model_and_resume_keeps_it(tmp_path):
    from hwattack.interrupt import Interrupted, StopFlag
    from hwattack.training import train

    cfg = _tiny_search_config()
    assert cfg.learned_attacker_max_attacked == 1 < cfg.scenario.attack.max_attacked  # follow's
    (tmp_path / "whole").mkdir()
    whole = train(cfg, tmp_path / "whole", seed=3, log=lambda line: None)
    assert [x["round"] for x in whole.searched] == [1, 2]
    for found in whole.searched:
        assert found["trials"] == 8 and found["search_regret"] > 0
        assert {k for k in found["params"] if k.startswith("amplitude_")} == {"amplitude_camera", "amplitude_radar",
                                                                              "amplitude_beacon", "amplitude_roadside"}
    assert [t["phase"] for t in whole.timings].count("round 2 search") == 1

    # stopped in round 2's defender phase: round 1's search comes back from the checkpoint
    stop = StopFlag()
    run = tmp_path / "stopped"
    run.mkdir()

    def log(line: str) -> None:
        if line.startswith("round 2 search"):
            stop.requested = "SIGTERM"

    with pytest.raises(Interrupted):
        train(cfg, run, seed=3, log=log, stop=stop)
    resumed = train(cfg, run, seed=3, log=lambda line: None, resume=True)
    assert resumed.searched == whole.searched
    assert resumed.phases == whole.phases
