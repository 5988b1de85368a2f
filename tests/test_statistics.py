"""hwattack.statistics (rliable on lower-is-better deviations) and hwattack.scan (the best-response scan)."""

import numpy as np
import pytest
from scipy import stats as scipy_stats

from hwattack import scan, statistics
from hwattack.config import ConfigError, resolve_train_config
from hwattack.training import best_response_config

REPS = 200


@pytest.fixture(scope="module")
def scores():
    rng = np.random.default_rng(0)
    return {"recurrent_ppo": rng.lognormal(0.0, 0.3, (5, 20)),
            "worse": rng.lognormal(0.0, 0.3, (5, 20)) + 1.0,  # every score 1 m above a draw like the reference's
            "same": None}


def test_interval_estimates_are_the_iqm_and_median_in_metres_with_ordered_bounds(scores):
    data = {k: v for k, v in scores.items() if v is not None}
    est = statistics.interval_estimates(data, reps=REPS)
    for name, x in data.items():
        iqm, median = est[name]["iqm"], est[name]["median"]
        assert iqm[0] == pytest.approx(scipy_stats.trim_mean(x.ravel(), 0.25))
        assert median[0] == pytest.approx(np.median(x.mean(axis=0)))  # rliable: the median of the per-episode means
        for point, low, high in (iqm, median):
            assert 0 < low <= point <= high
    assert est["worse"]["iqm"][1] > est["recurrent_ppo"]["iqm"][2]  # intervals apart: 1 m apart, 100 scores each
    assert statistics.interval_estimates(data, reps=REPS, seed=3) == statistics.interval_estimates(data, reps=REPS, seed=3)


def test_probability_of_improvement_reads_lower_as_better(scores):
    ref = scores["recurrent_ppo"]
    p = statistics.probability_of_improvement({"recurrent_ppo": ref, "worse": scores["worse"], "better": ref - 10.0,
                                               "same": ref.copy()})
    assert p["better"] == pytest.approx(1.0)
    assert p["same"] == pytest.approx(0.5)
    assert p["worse"] < 0.2
    assert "recurrent_ppo" not in p
    assert statistics.probability_of_improvement({"worse": scores["worse"]}) == {}


def test_plots_are_written(tmp_path, scores):
    data = {k: v for k, v in scores.items() if v is not None}
    est = statistics.interval_estimates(data, reps=REPS)
    a = statistics.plot_interval_estimates(est, tmp_path / "intervals.png", "t")
    b = statistics.plot_performance_profile(data, tmp_path / "profile.png", "t", reps=REPS)
    for path in (a, b):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ the scan


def test_members_parse_with_yaml_values_and_name_themselves():
    m = scan.parse_member("PPO:learning_rate=3e-4:gamma=0.9".lower())
    assert m.algo == "ppo" and m.hyperparams == {"learning_rate": 3e-4, "gamma": 0.9}
    assert m.name == "ppo:learning_rate=0.0003:gamma=0.9"
    assert [x.algo for x in scan.parse_members("recurrent-ppo, ppo,sac")] == ["recurrent_ppo", "ppo", "sac"]
    assert scan.parse_members("") == []


def test_the_default_scan_is_three_learned_attackers_of_distinct_settings():
    members = scan.parse_members(list(scan.DEFAULT_MEMBERS))
    assert len(members) >= 3 and len(set(members)) == len(members)  # at least three members; no member twice
    cfg = best_response_config(resolve_train_config("beacon_only"))
    gammas = {m.name: scan.member_config(cfg, m).attacker.hyperparams.get("gamma") for m in members}
    assert gammas["ppo:gamma=0.9"] == 0.9 and gammas["ppo"] != 0.9


@pytest.mark.parametrize("text, message", [
    ("dqn", "unknown attacker algorithm 'dqn'"),
    ("paper-dqn", "unknown attacker algorithm 'paper_dqn'"),  # a defender's architecture, not an attacker
    ("ppo:gamma", "'gamma' is not key=value"),
    ("ppo:=1", "'=1' is not key=value"),
])
def test_bad_members_are_one_line_errors(text, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        scan.parse_member(text)


def test_a_scan_of_size_zero_is_refused():
    with pytest.raises(ConfigError, match="a best-response scan of size 0"):
        scan.check_size([], 0)
    scan.check_size([], 8)  # the search alone is a scan
    with pytest.raises(ConfigError, match="search trials must be >= 0"):
        scan.check_size(scan.parse_members("ppo"), -1)


def test_a_member_takes_the_runs_attacker_for_its_algorithm_else_the_yaml_and_keeps_the_threat_model():
    cfg = best_response_config(resolve_train_config("beacon_only", overrides=["attacker.n_envs=3",
                                                                             "attacker.hyperparams.n_steps=64"]))
    same = scan.member_config(cfg, scan.parse_member("recurrent-ppo:gamma=0.5"))
    assert same.attacker.n_envs == 3 and same.attacker.hyperparams["n_steps"] == 64
    assert same.attacker.hyperparams["gamma"] == 0.5
    other = scan.member_config(cfg, scan.parse_member("sac"))
    assert other.attacker.algo == "sac" and other.attacker.n_envs == 4
    assert other.attacker.hyperparams["batch_size"] == 256 and "n_steps" not in other.attacker.hyperparams
    for member in (same, other):
        assert member.scenario.attack == cfg.scenario.attack and member.defender == cfg.defender
    with pytest.raises(ConfigError, match="best-response scan member ppo:n_step=8"):
        scan.check_members(cfg, scan.parse_members("ppo:n_step=8"))
