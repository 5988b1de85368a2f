"""BestDefenderCallback keeps the best validated defender; train() returns it."""

import json

import pytest

from hwattack.callbacks import BestDefenderCallback
from hwattack.config import ConfigError, resolve_train_config
from hwattack.training import train


class FakeLogger:
    def record(self, key, value):
        pass


class FakeModel:
    num_timesteps = 0
    logger = FakeLogger()


def drive(callback, steps_and_phase_ends):
    callback.model = FakeModel()
    callback.num_timesteps = 0
    callback._on_training_start()
    for steps, phase_end in steps_and_phase_ends:
        callback.model.num_timesteps = steps
        callback.num_timesteps = steps
        callback._on_training_end() if phase_end else callback._on_rollout_start()


def test_it_validates_every_n_steps_and_at_phase_ends_and_saves_only_improvements():
    scores = iter([3.0, 2.0, 2.5, 1.0])
    saved = []
    cb = BestDefenderCallback(score=lambda m: next(scores), save=lambda m: saved.append(m.num_timesteps), every=100)
    drive(cb, [(50, False), (100, False), (150, False), (200, False), (230, True), (230, True), (300, False),
               (330, False)])
    # validations at 100, 200, the phase end at 230 (once), then 100 steps after it
    assert [h[0] for h in cb.history] == [100, 200, 230, 330]
    assert saved == [100, 200, 330]
    assert (cb.best_step, cb.best_score) == (330, 1.0)
    resumed = BestDefenderCallback(score=lambda m: 1.5, save=lambda m: saved.append("x"), every=100, state=cb.state_dict())
    drive(resumed, [(430, False)])
    assert resumed.history[-1] == [430, 1.5]
    assert resumed.best_score == 1.0 and saved[-1] == 330  # worse than the kept best: not saved


def test_a_later_defender_within_the_tolerance_of_the_lowest_score_is_kept():
    scores = iter([1.20, 1.14, 1.28, 1.16, 1.21])
    saved = []
    cb = BestDefenderCallback(score=lambda m: next(scores), save=lambda m: saved.append(m.num_timesteps), every=100,
                              prefer_later_within=0.05)
    drive(cb, [(100, False), (200, False), (300, False), (400, False)])
    # 1.16 is within 5 % of the lowest (1.14): kept; 1.28 was not; the kept score is the kept model's
    assert saved == [100, 200, 400] and (cb.best_step, cb.best_score, cb.lowest_score) == (400, 1.16, 1.14)
    resumed = BestDefenderCallback(score=lambda m: next(scores), save=lambda m: saved.append(m.num_timesteps), every=100,
                                   prefer_later_within=0.05, state=cb.state_dict())
    drive(resumed, [(500, False)])  # 1.21 is beyond 5 % of the lowest, though close to the kept 1.16
    assert saved[-1] == 400 and resumed.best_step == 400
    plain = BestDefenderCallback(score=lambda m: 1.16 if m.num_timesteps == 200 else 1.14, save=lambda m: None, every=100)
    drive(plain, [(100, False), (200, False)])
    assert plain.best_step == 100  # no tolerance: only a lower score replaces the kept defender


def test_every_validation_is_reported_and_a_raising_report_stops_the_phase():
    heard = []
    cb = BestDefenderCallback(score=lambda m: 2.0, save=lambda m: None, every=100, report=lambda s, v: heard.append((s, v)))
    drive(cb, [(100, False), (200, False)])
    assert heard == [(100, 2.0), (200, 2.0)]

    class Pruned(Exception):
        pass

    def prune(step, value):
        raise Pruned(step)

    with pytest.raises(Pruned):  # a tuning trial's pruner ends the learn() call this way
        drive(BestDefenderCallback(score=lambda m: 9.0, save=lambda m: None, every=100, report=prune), [(100, False)])


def test_train_keeps_the_best_validated_defender_and_reports_it(tmp_path, monkeypatch):
    import torch

    from hwattack import training

    cfg = resolve_train_config("follow", overrides=[
        "schedule.warmup_steps=1024", "schedule.rounds=1", "schedule.attacker_steps=256", "schedule.defender_steps=1024",
        "scenario.duration=5", "validation.every=512", "validation.episodes=1", "recording.enabled=false",
        "validation.candidates=all", "validation.keep_candidates=true", "defender.n_envs=2", "defender.hyperparams.n_steps=128",
        "defender.hyperparams.batch_size=128", "attacker.n_envs=2", "attacker.hyperparams.n_steps=64", "attacker.hyperparams.batch_size=64",
    ])
    # a score that is best at the second validation: the run must return that defender, not the last
    scores, seen = iter([3.0, 1.0, 2.0, 2.5, 2.5, 2.5, 2.5]), []

    def fake_score(cfg, model, worst=None):
        seen.append([p.detach().clone() for p in model.policy.parameters()])
        return next(scores)

    monkeypatch.setattr(training, "validation_score", fake_score)
    result = train(cfg, tmp_path, seed=0, log=lambda s: None)
    v = result.validation
    assert len(v["history"]) >= 4 and v["best_score"] == 1.0 and v["kept_step"] == v["history"][1][0]
    returned = [p.detach() for p in result.defender.policy.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(returned, seen[1]))
    assert not all(torch.equal(a, b) for a, b in zip(returned, seen[-1]))
    state = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    assert state["validation"]["best_score"] == 1.0
    # keep_candidates: every validated defender, as it was validated, under its step
    kept = sorted((tmp_path / training.CANDIDATES).glob("step_*.pt"), key=lambda p: int(p.stem[5:]))
    assert [int(p.stem[5:]) for p in kept] == [step for step, _ in v["history"]]
    for path, params in zip(kept, seen):
        loaded = training.load_model(cfg, "defender", path)
        assert all(torch.equal(a, b) for a, b in zip(loaded.policy.parameters(), params))


def _validated_steps(tmp_path, monkeypatch, candidates: str, rounds: int):
    """A tiny schedule whose validation score is the defender's step count (the first validation
    is best): the steps validated, and the one kept."""
    from hwattack import training

    cfg = resolve_train_config("follow", overrides=[
        "schedule.warmup_steps=1024", f"schedule.rounds={rounds}", "schedule.attacker_steps=256",
        "schedule.defender_steps=1024", "scenario.duration=5", "validation.every=512", "validation.episodes=1",
        "recording.enabled=false", f"validation.candidates={candidates}", "defender.n_envs=2",
        "defender.hyperparams.n_steps=128", "defender.hyperparams.batch_size=128", "attacker.n_envs=2",
        "attacker.hyperparams.n_steps=64", "attacker.hyperparams.batch_size=64",
    ])
    monkeypatch.setattr(training, "validation_score", lambda cfg, model, worst=None: float(model.num_timesteps))
    v = train(cfg, tmp_path, seed=0, log=lambda s: None).validation
    return (None, None) if v is None else ([h[0] for h in v["history"]], v["kept_step"])


def test_without_the_warmup_only_round_defenders_are_validated(tmp_path, monkeypatch):
    steps, kept = _validated_steps(tmp_path, monkeypatch, "rounds", rounds=1)
    # the first validation comes 512 steps into round 1, not at the first rollout after the warm-up
    assert steps[0] >= 1024 + 512 and steps == sorted(steps) and kept == steps[0]
    # with no rounds nothing is validated and the last defender is kept
    (tmp_path / "warmup_only").mkdir()
    assert _validated_steps(tmp_path / "warmup_only", monkeypatch, "rounds", rounds=0) == (None, None)


def test_run_folders_that_say_include_warmup_still_load():
    from hwattack.config import ValidationConfig

    assert ValidationConfig.model_validate({"include_warmup": False}).candidates == "rounds"
    assert ValidationConfig.model_validate({"include_warmup": True}).candidates == "all"
    with pytest.raises(ValueError, match="candidates"):
        ValidationConfig.model_validate({"candidates": "best"})


@pytest.mark.parametrize("algo", ["recurrent_ppo", "ppo"])
def test_batched_validation_plays_the_same_episodes_as_evaluate(algo):
    from hwattack.envs.follow import FollowEnv
    from hwattack.evaluation import evaluate, evaluate_batched, mean_abs_deviation_batched, summarize
    from hwattack.players import ModelPlayer, make_player
    from hwattack.training import build_model
    from hwattack.config import ScenarioConfig
    from stable_baselines3.common.env_util import make_vec_env

    scenario = ScenarioConfig(duration=4.0, observation={"readings_smoothing": 5, "readings_gated_slow": 4.0})
    hp = {"n_steps": 32, "batch_size": 32}
    hp["policy_kwargs"] = {"lstm_hidden_size": 8, "net_arch": [8]} if algo == "recurrent_ppo" else {"net_arch": [8]}
    vec = make_vec_env(FollowEnv, n_envs=1, env_kwargs={"config": scenario.model_dump()})
    model = build_model(algo, hp, vec, seed=0, tensorboard_log=None)
    model.learn(64)  # weights away from their initialisation
    attackers = {s: (lambda s=s: make_player(s, "attacker")) for s in ("none", "switching", "constant")}
    batched = mean_abs_deviation_batched(scenario, ModelPlayer(model, "defender"), attackers, 3, 500)
    rows = summarize(evaluate(scenario, {"learned": lambda: ModelPlayer(model, "defender")}, attackers, 3, 500, batched=False))
    in_lockstep = summarize(evaluate(scenario, {"learned": lambda: ModelPlayer(model, "defender")}, attackers, 3, 500))
    cells = {r.attacker: r for r in summarize(evaluate_batched(scenario, ModelPlayer(model, "defender"), attackers, 3, 500))}
    assert [(r.defender, r.attacker) for r in in_lockstep] == [(r.defender, r.attacker) for r in rows]
    for r, lockstep in zip(rows, in_lockstep):
        assert lockstep.mean_abs_deviation == pytest.approx(r.mean_abs_deviation, rel=1e-6)
        assert batched[r.attacker] == pytest.approx(r.mean_abs_deviation, rel=1e-6)
        for key in ("mean_abs_deviation", "final_abs_deviation", "mean_regret", "collision_rate"):
            assert getattr(cells[r.attacker], key) == pytest.approx(getattr(r, key), rel=1e-6, abs=1e-12)


def _worst_config(*extra: str):
    return resolve_train_config("follow", overrides=[
        "scenario.duration=20", "validation.episodes=1", "validation.aggregate=worst",
        "validation.attacks=[none, constant, piecewise]", "validation.held_biases=[1.0, 0.1]", *extra])


def test_worst_validation_plays_signed_attacks_both_ways_and_held_biases_on_every_sensor():
    from hwattack.training import validation_cells

    groups = validation_cells(_worst_config())
    assert [scenario.attack.sign for scenario, _ in groups] == [1, -1]
    names = [set(attackers) for _, attackers in groups]
    sensors = ("camera", "radar", "beacon", "roadside")
    assert names[0] == {"none (+1)", "constant (+1)", "piecewise (+1)", *(f"{s} +{f:g} tau" for s in sensors for f in (1, 0.1))}
    assert names[1] == {"constant (-1)", *(f"{s} -{f:g} tau" for s in sensors for f in (1, 0.1))}  # none and piecewise draw no sign


def test_the_worst_validation_reference_is_the_lowest_of_the_oracle_and_each_sensor_alone():
    from hwattack.evaluation import evaluate, summarize
    from hwattack.players import spec_factories
    from hwattack.training import _validation_reference, validation_cells

    cfg = _worst_config()
    reference = _validation_reference(cfg)
    scenario, attackers = validation_cells(cfg)[0]
    defenders = ["oracle", "static:camera", "static:radar", "static:beacon", "static:roadside"]
    cells = ("constant (+1)", "beacon +1 tau")
    rows = summarize(evaluate(scenario, spec_factories(defenders, "defender"), {k: attackers[k] for k in cells}, 1, cfg.validation.seed))
    by = {(r.attacker, r.defender): r.mean_abs_deviation for r in rows}
    assert by["constant (+1)", "static:camera"] < by["constant (+1)", "oracle"]  # every sensor biased: no clean one
    for cell in cells:
        assert reference[cell] == pytest.approx(min(by[cell, d] for d in defenders))


def test_the_worst_validation_score_is_the_largest_ratio_to_the_reference(monkeypatch):
    from hwattack import evaluation, training

    cfg = _worst_config()
    names = [name for _, attackers in training.validation_cells(cfg) for name in attackers]
    reference = {name: 0.2 for name in names}
    monkeypatch.setattr(training, "_validation_reference", lambda cfg: reference)
    monkeypatch.setattr(training, "ModelPlayer", lambda model, role: None)
    monkeypatch.setattr(evaluation, "mean_abs_deviation_batched", lambda scenario, learned, attackers, episodes, seed:
                        {name: 0.5 if name == "radar -0.1 tau" else 0.2 for name in attackers})
    assert training.validation_score(cfg, model=None) == pytest.approx(2.5)
    worst = []
    training.validation_score(cfg, None, worst)
    assert worst == [("radar -0.1 tau", pytest.approx(2.5))]


def test_held_biases_need_the_worst_aggregate():
    with pytest.raises(ConfigError, match="held_biases"):
        resolve_train_config("follow", overrides=["validation.aggregate=mean"])  # follow's held biases, unplayed


def test_a_validated_step_names_the_same_defender_whatever_every_is(tmp_path, monkeypatch):
    """Validation leaves training alone, and step S is the defender after the update on S steps
    whatever validation.every is: every=640 validates the phase's end at learn()'s end, every=256
    also had a rollout ending there (before its update) and used to score that policy instead."""
    import hashlib

    from hwattack import training

    def run(every: int) -> dict[int, str]:
        cfg = resolve_train_config("follow", overrides=[
            "schedule.warmup_steps=1024", "schedule.rounds=1", "schedule.attacker_steps=256", "schedule.defender_steps=1024",
            "scenario.duration=5", f"validation.every={every}", "validation.episodes=1", "recording.enabled=false",
            "defender.n_envs=2", "defender.hyperparams.n_steps=128", "defender.hyperparams.batch_size=128",
            "attacker.n_envs=2", "attacker.hyperparams.n_steps=64", "attacker.hyperparams.batch_size=64",
        ])
        seen = {}

        def fake_score(cfg, model, worst=None):
            h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in model.policy.parameters()))
            seen[int(model.num_timesteps)] = h.hexdigest()
            return 1.0

        monkeypatch.setattr(training, "validation_score", fake_score)
        (tmp_path / str(every)).mkdir()
        train(cfg, tmp_path / str(every), seed=0, log=lambda s: None)
        return seen

    often, rarely = run(256), run(640)
    common = sorted(set(often) & set(rarely))
    assert common == [1792, 2048]  # a validation inside the phase and the phase's end
    assert all(often[s] == rarely[s] for s in common)


def test_the_log_names_the_kept_defenders_worst_validation_cell_and_warns_when_it_is_weak(tmp_path, monkeypatch):
    from hwattack import training

    cfg = resolve_train_config("follow", overrides=[
        "schedule.warmup_steps=1024", "schedule.rounds=1", "schedule.attacker_steps=256",
        "schedule.defender_steps=1024", "scenario.duration=5", "validation.every=512", "validation.episodes=1",
        "recording.enabled=false", "defender.n_envs=2", "defender.hyperparams.n_steps=128",
        "defender.hyperparams.batch_size=128", "attacker.n_envs=2", "attacker.hyperparams.n_steps=64",
        "attacker.hyperparams.batch_size=64",
    ])
    cells = iter([("alternate:camera+beacon (-1)", 2.9), ("beacon +0.1 tau", 1.2)] + [("none", 1.4)] * 20)

    def fake_score(cfg, model, worst=None):
        cell = next(cells)
        worst.append(cell)
        return cell[1]

    monkeypatch.setattr(training, "validation_score", fake_score)
    lines: list[str] = []
    v = train(cfg, tmp_path, seed=0, log=lines.append).validation
    kept = next(line for line in lines if line.startswith("validation: kept"))
    assert "in beacon +0.1 tau" in kept and v["best_label"] == "beacon +0.1 tau"
    assert not any(line.startswith("warning") for line in lines)  # 1.2x: within the bound

    cells = iter([("alternate:camera+beacon (-1)", 2.9)] * 20)
    lines.clear()
    (tmp_path / "weak").mkdir()
    train(cfg, tmp_path / "weak", seed=0, log=lines.append)
    assert any(line.startswith("warning") and "alternate:camera+beacon (-1) is 2.90x" in line for line in lines)
