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
