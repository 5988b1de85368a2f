"""Validated configuration: the scenario (environment) and the training run.

Configs are YAML read with ``yaml.safe_load`` only. Every model forbids unknown keys, and
:func:`format_validation_error` turns pydantic's report into one line that names the key, the
value and what is allowed.
"""

from __future__ import annotations

import copy
import difflib
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from hwattack import seeds
from hwattack.game import SENSORS


class ConfigError(ValueError):
    """A configuration problem, stated in one line."""


def _spec_validator(role: str):
    def check(spec: str) -> str:
        from hwattack.players import validate_spec

        validate_spec(spec, role)
        return spec

    return AfterValidator(check)


AttackerSpec = Annotated[str, _spec_validator("attacker")]
DefenderSpec = Annotated[str, _spec_validator("defender")]


_ANY = object()


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    # Keys a model no longer has, each with the value the code now always behaves as (_ANY: every value
    # did nothing here): a run folder or YAML written before they went still loads when it gave that
    # value, and fails in one line naming the key when it asked for a behaviour that is gone.
    _retired: ClassVar[dict[str, Any]] = {}

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_not_booleans(cls, data):
        # pydantic reads true as 1 for an int field; a YAML boolean where a count belongs is a mistake
        if isinstance(data, dict):
            for name, field in cls.model_fields.items():
                if isinstance(data.get(name), bool) and _takes_numbers_only(field.annotation):
                    raise ValueError(f"{name} = {str(data[name]).lower()}: a boolean, where a number belongs")
        return data

    @model_validator(mode="before")
    @classmethod
    def _drop_retired(cls, data):
        if not cls._retired or not isinstance(data, dict) or not any(k in data for k in cls._retired):
            return data
        data = dict(data)
        for key, kept in cls._retired.items():
            if key in data:
                value = data.pop(key)
                if kept is not _ANY and value != kept:
                    raise ValueError(f"{key} = {value!r} is no longer a setting: the code always behaves as {key} = {kept!r}")
        return data


def _takes_numbers_only(annotation) -> bool:
    """``int``, ``float`` or an optional one: no bool among the types it accepts."""
    import types
    import typing

    union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
    accepted = [t for t in typing.get_args(annotation) if t is not type(None)] if union else [annotation]
    return bool(accepted) and all(t in (int, float) for t in accepted)


def _per_sensor(default: dict[str, float]):
    return Field(default_factory=lambda: dict(default))


def _check_per_sensor(value: dict[str, float], what: str, strictly_positive: bool, default: dict[str, float]) -> dict[str, float]:
    """Validate a per-sensor table; sensors it leaves out keep their default (so that
    ``--set scenario.attack.tau.beacon=0.5`` changes one value whatever the scenario YAML lists)."""
    unknown = [s for s in value if s not in SENSORS]
    if unknown:
        raise ValueError(f"unknown sensor(s) {unknown}; valid sensors: {list(SENSORS)}")
    value = {**default, **value}
    for name, v in value.items():
        # 1/v^2 must stay finite too: inverse-variance weights divide by it
        if not math.isfinite(v) or v < 0 or v > 1000 or (strictly_positive and (v * v == 0 or not math.isfinite(1.0 / (v * v)))):
            bound = "> 0 (at least 1e-150) and <= 1000" if strictly_positive else ">= 0 and <= 1000"
            raise ValueError(f"{what} of {name} is {v}; it must be finite and {bound}")
    return {s: float(value[s]) for s in SENSORS}


class LeaderConfig(_Strict):
    mean_speed: float = Field(25.0, gt=0, le=70, allow_inf_nan=False)  # nu [m/s]
    process: Literal["ou", "constant"] = "ou"  # leader speed: Ornstein-Uhlenbeck or constant
    ou_theta: float = Field(0.1, ge=0, le=100, allow_inf_nan=False)  # mean reversion [1/s]
    ou_sigma: float = Field(0.3, ge=0, le=20, allow_inf_nan=False)  # diffusion [m/s/sqrt(s)]
    braking_rate: float = Field(0.0, ge=0, le=100, allow_inf_nan=False)  # braking events [1/s]
    braking_decel: float = Field(3.0, ge=0, le=50, allow_inf_nan=False)  # [m/s^2]
    braking_duration: float = Field(2.0, ge=0, le=3600, allow_inf_nan=False)  # [s]


class FollowerConfig(_Strict):
    accel_min: float = Field(-6.0, ge=-1e6, le=0, allow_inf_nan=False)  # [m/s^2]
    accel_max: float = Field(3.0, ge=0, le=1e6, allow_inf_nan=False)  # [m/s^2]
    # optimal: start at o(nu), at speed nu. proposition1: start from rest at the paper's d*(nu).
    # convergent: start from rest at the spacing that the GM model (law gm) really converges from to o(nu).
    initial_spacing: Literal["optimal", "proposition1", "convergent"] = "optimal"
    # The car-following law (one function each, docs/theory.md): gm is the paper's eq. (GMdisc), which
    # has no spacing term; gm_feedback adds spacing_gain * (spacing - o), the paper's suggested fix
    # (Section V, after Fig. "att2all"); idm is highway-env's IDM driving on the true gap with the fused
    # estimate as the leader speed it perceives, its desired gap set from o(v).
    law: Literal["gm", "gm_feedback", "idm"] = "gm_feedback"
    # kappa [1/s^2] of gm_feedback: lambda^2 / 4 = 0.25 is the critically damped gain for lambda = 1;
    # below 0.01 a bias leaves lambda / kappa > 100 times itself in the spacing (use law gm for none)
    spacing_gain: float = Field(0.25, ge=0.01, le=1e4, allow_inf_nan=False)
    idm_target_speed: float = Field(50.0, gt=0, le=200, allow_inf_nan=False)  # v0 of idm [m/s]

    @property
    def feedback_gain(self) -> float:
        """kappa of the spacing term in play: spacing_gain under gm_feedback, 0 under the others."""
        return self.spacing_gain if self.law == "gm_feedback" else 0.0


NOISE_STD = {"camera": 0.3, "radar": 0.5, "beacon": 0.1, "roadside": 1.0}  # [m/s]
TAU = {"camera": 0.5, "radar": 1.0, "beacon": 1.0, "roadside": 1.5}  # [m/s]


class SensorConfig(_Strict):
    # Noise powers descend roadside > radar > camera > beacon (paper, Section V) [m/s].
    noise_std: dict[str, float] = _per_sensor(NOISE_STD)

    @field_validator("noise_std")
    @classmethod
    def _noise(cls, v):
        return _check_per_sensor(v, "noise std", strictly_positive=True, default=NOISE_STD)


def check_surface(sensors: list[str]) -> list[str]:
    """A non-empty list of known sensors, in :data:`SENSORS` order."""
    if not sensors:
        raise ValueError(f"the attack surface is empty; give a non-empty subset of {list(SENSORS)}")
    unknown = [s for s in sensors if s not in SENSORS]
    if unknown:
        raise ValueError(f"unknown sensor(s) {unknown}; valid sensors: {list(SENSORS)}")
    return [s for s in SENSORS if s in sensors]


class AttackConfig(_Strict):
    surface: list[str] = Field(default_factory=lambda: list(SENSORS))  # sensors the attacker can reach
    # Thresholds of the paper's simulation section [m/s].
    tau: dict[str, float] = _per_sensor(TAU)
    switch_period: float = Field(25.0, gt=0, le=36_000, allow_inf_nan=False)  # switching attacker [s]
    ramp_duration: float = Field(50.0, gt=0, le=36_000, allow_inf_nan=False)  # ramp attacker reaches tau [s]
    # +1: the follower over-estimates the leader speed and closes in (collision risk); -1: it falls
    # back (lost capacity); random: +1 or -1 drawn per episode. The full bias of constant,
    # switching, hopping and ramp; bias and random draw their own signs.
    sign: Literal[1, -1, "random"] = 1
    # At most this many sensors carry an injection at once: 1 is the switching threat model (one sensor
    # at a time, wherever on the surface); an injection with more is projected onto it (game.bound_injection).
    max_attacked: int = Field(len(SENSORS), ge=1, le=len(SENSORS))

    @field_validator("surface")
    @classmethod
    def _surface(cls, v):
        return check_surface(v)

    @field_validator("tau")
    @classmethod
    def _tau(cls, v):
        return _check_per_sensor(v, "tau", strictly_positive=True, default=TAU)


class SpacingConfig(_Strict):
    standstill: float = Field(2.0, ge=0, le=1000, allow_inf_nan=False)  # s0 [m]
    # h [s]; 0.9 s = (1 - lambda T)/lambda is the headway the GM model holds by itself.
    headway: float = Field(0.9, ge=0, le=20, allow_inf_nan=False)


class ObservationConfig(_Strict):
    history: int = Field(1, ge=1, le=1000)  # steps stacked; Theorem 1's n_hat (66) for MLP policies
    # Defender only: its readings relative to a reference: the median reading, or the leader speed
    # that the spacing's rate implies (game.spacing_rate_speed: the follower's own speed and the
    # spacing, which no injection reaches). Each residual is in its sensor's noise stds, each average
    # also over its own noise factor (1 / sqrt(2 W - 1), game.exponential_average_std): every block of
    # a clean sensor is ~N(0, 1), so a bias of any size on any sensor reads as how many standard
    # errors it is, the statistic spacing_rate_gated thresholds.
    readings: Literal["none", "residual_to_median", "residual_to_spacing_rate"] = "residual_to_spacing_rate"
    # [m] deviation / scale: gm_feedback holds deviations of centimetres to a few metres
    deviation_scale: float = Field(1.0, ge=1e-3, le=1e4, allow_inf_nan=False)
    # Defender only: also its residuals averaged over this many steps (exponential average), the
    # statistic that exposes a bias smaller than one reading's noise; short, so that it follows a
    # switch within a few steps. 0: off.
    readings_smoothing: float = Field(5.0, ge=0, le=1000, allow_inf_nan=False)  # [steps]
    # Defender only, with readings_smoothing: a second, slower average over this many steps (a
    # bias too small for the first one's window shows in it, a switch still shows in the first). 0: off.
    # 20, not 50: a beacon bias of one noise std reads 6.2 in it, under the clip at 10, where a full
    # bias that has just left reads 10 for 3.6 s, not for 11.4 s as in a 50-step average, which
    # could not tell the two apart (docs/benchmarks.md, "How the defaults were chosen").
    readings_smoothing_slow: float = Field(20.0, ge=0, le=1000, allow_inf_nan=False)  # [steps]
    # Defender only, with readings_smoothing_slow: a fourth block, the slow average of the steps whose
    # residual is within this many noise stds (game.gated_exponential_average). Between the attacked
    # steps of an alternation it reads what a sensor's clean steps say, where the ungated average reads
    # "biased" as under a small held bias; the defender needs both to tell the two apart
    # (docs/benchmarks.md, "The gated fourth block"). 0: off.
    readings_gated_slow: float = Field(4.0, ge=0, le=100, allow_inf_nan=False)  # [noise std]
    _retired: ClassVar[dict[str, Any]] = {"readings_normalize": "standard_error", "readings_scale": _ANY}

    @model_validator(mode="after")
    def _slow_needs_fast(self):
        for name in ("readings_smoothing", "readings_smoothing_slow"):
            if 0 < getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name):g}: an average over fewer than 1 step; give 0 (off) or >= 1")
        if self.readings_smoothing_slow and not self.readings_smoothing:
            raise ValueError("readings_smoothing_slow needs readings_smoothing > 0 (the slow average is the second one)")
        if self.readings_gated_slow and not self.readings_smoothing_slow:
            raise ValueError("readings_gated_slow gates the slow average; it needs readings_smoothing_slow > 0")
        return self


class RewardWeights(_Strict):
    regret: float = Field(0.0, ge=-1e6, le=1e6, allow_inf_nan=False)  # (deviation / scale)^2
    # E[(v_hat - the oracle's estimate)^2 | weights, attack] over the sensor noise
    # (game.expected_oracle_gap), privileged: zero exactly when the defender fuses like the oracle
    oracle_gap_expected: float = Field(0.0, ge=-1e6, le=1e6, allow_inf_nan=False)
    # sqrt(E[delta^2]) if this step's weights and attack were held (game.expected_steady_regret),
    # privileged, gm_feedback only: the RMS deviation [m] the fusion would settle at, bias and noise
    # weighed as the spacing weighs them, on the scale of the mean |deviation| a defender is judged by
    steady_deviation_expected: float = Field(0.0, ge=-1e6, le=1e6, allow_inf_nan=False)
    collision: float = Field(0.0, ge=-1e6, le=1e6, allow_inf_nan=False)  # 1 on the crash step
    _retired: ClassVar[dict[str, Any]] = {"estimation_error": 0.0}


# Each role's defaults are its class's field defaults (not a factory's arguments), so that a partial
# --set such as reward.defender.collision=5 keeps the other terms.
class DefenderRewardWeights(RewardWeights):
    steady_deviation_expected: float = Field(1.0, ge=-1e6, le=1e6, allow_inf_nan=False)
    collision: float = Field(10.0, ge=-1e6, le=1e6, allow_inf_nan=False)


class AttackerRewardWeights(RewardWeights):
    regret: float = Field(1.0, ge=-1e6, le=1e6, allow_inf_nan=False)
    collision: float = Field(10.0, ge=-1e6, le=1e6, allow_inf_nan=False)


class RewardConfig(_Strict):
    deviation_scale: float = Field(10.0, ge=1e-3, le=1e4, allow_inf_nan=False)  # [m]
    # Costs; the defender receives -sum(w * cost), the attacker +sum(w * cost).
    defender: DefenderRewardWeights = Field(default_factory=DefenderRewardWeights)
    attacker: AttackerRewardWeights = Field(default_factory=AttackerRewardWeights)


class SpacingFeedbackConfig(_Strict):
    """An opt-in defender mechanism, off in every scenario: a spacing feedback through the weights
    (game.spacing_feedback_weights). Moving weight onto the highest reading when the follower has
    fallen back (the lowest when too close) biases the estimate, and so the follower's speed,
    against the deviation: a second spacing controller, inside the fusion. Played on the learned
    defender's weights and by the ``*_feedback`` baselines; the privileged rewards score the weights
    before it. docs/benchmarks.md measures what it adds on top of gm_feedback."""

    gain: float = Field(0.0, ge=0, le=1000, allow_inf_nan=False)  # [1/m] weight share per m of |deviation|; 0: off
    max_share: float = Field(1.0, gt=0, le=1, allow_inf_nan=False)  # the share's cap
    # the pick is among this many of the defender's most-weighted sensors: the ones it trusts, so
    # that an attacked sensor it has dropped cannot be picked
    candidates: int = Field(3, ge=1, le=4)


class BaselineConfig(_Strict):
    kalman_gate: float = Field(6.635, gt=0, le=1e6, allow_inf_nan=False)  # chi2(1 dof) 99% quantile
    # spacing_rate_gated: a sensor is dropped while its residual to the spacing-rate speed, averaged
    # over reference_window steps, is more than reference_gate of that average's noise std from 0
    reference_window: float = Field(20.0, ge=1, le=1000, allow_inf_nan=False)  # [steps]
    reference_gate: float = Field(4.0, gt=0, le=1e3, allow_inf_nan=False)  # [std]


MAX_FOLLOWERS = 16


class PlatoonConfig(_Strict):
    """A string of followers behind the leader (the ``platoon`` scenario); 1 is the ``follow`` pair.

    Follower k measures its predecessor k-1 (vehicle 0 is the leader) with the four sensors; its
    beacon reading is what k-1 broadcasts. ``attacked`` are the followers whose readings the attacker
    reaches, on ``attack.surface``: an attack on vehicle k's beacon transmitter is follower k+1 with
    surface [beacon]. Each attacked follower meets its own draw of the attacker pool."""

    followers: int = Field(1, ge=1, le=MAX_FOLLOWERS)
    attacked: list[int] = Field(default_factory=lambda: [1])  # follower numbers, 1 = behind the leader

    @field_validator("attacked")
    @classmethod
    def _sorted(cls, v):
        return sorted(set(v))

    @model_validator(mode="after")
    def _in_the_string(self):
        outside = sorted({k for k in self.attacked if not 1 <= k <= self.followers})
        if outside:
            raise ValueError(f"platoon.attacked: follower(s) {outside} outside the string of {self.followers} "
                             f"follower(s) (valid: 1..{self.followers}; vehicle k's beacon transmitter is follower k+1)")
        if not self.attacked:
            raise ValueError(f"platoon.attacked is empty; give follower numbers in 1..{self.followers}")
        return self


class ScenarioConfig(_Strict):
    """The ``follow`` scenario: every parameter of the game and the picture."""

    duration: float = Field(100.0, gt=0, le=36_000, allow_inf_nan=False)  # episode length [s] (up to 10 h)
    dt: float = Field(0.1, gt=0, allow_inf_nan=False)  # sampling period T [s] (policy frequency 1/T)
    lam: float = Field(1.0, gt=0, le=1000, allow_inf_nan=False)  # GM reaction parameter lambda [1/s]
    history_eps: float = Field(1e-3, gt=0, lt=1)  # epsilon of Theorem 1
    lanes_count: int = Field(3, ge=1, le=8)
    player: Literal["defender", "attacker"] = "defender"  # which role the gym action controls
    opponent: str = "constant:beacon"  # embedded opponent (a player spec)
    leader: LeaderConfig = Field(default_factory=LeaderConfig)
    follower: FollowerConfig = Field(default_factory=FollowerConfig)
    sensors: SensorConfig = Field(default_factory=SensorConfig)
    attack: AttackConfig = Field(default_factory=AttackConfig)
    spacing: SpacingConfig = Field(default_factory=SpacingConfig)
    observation: ObservationConfig = Field(default_factory=ObservationConfig)
    # w = softmax(log 1/sigma_k^2 + temperature * action), action in [-1, 1]^4: a = 0 is the static
    # inverse-variance weighting; 5 lets a policy drop a sensor to ~1e-4
    defender_temperature: float = Field(5.0, gt=0, le=100, allow_inf_nan=False)
    spacing_feedback: SpacingFeedbackConfig = Field(default_factory=SpacingFeedbackConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    baselines: BaselineConfig = Field(default_factory=BaselineConfig)
    platoon: PlatoonConfig = Field(default_factory=PlatoonConfig)
    _retired: ClassVar[dict[str, Any]] = {"defender_prior": "inverse_variance"}

    @model_validator(mode="after")
    def _consistent(self):
        if not (0.0 < self.lam * self.dt < 2.0):
            raise ValueError(
                f"lam*dt = {self.lam}*{self.dt} = {self.lam * self.dt:g}; Theorem 1 needs 0 < lam*dt < 2"
            )
        if self.duration < self.dt:
            raise ValueError(f"duration = {self.duration} s is shorter than one step dt = {self.dt} s")
        f = self.follower
        if f.law == "gm_feedback" and not f.spacing_gain * self.dt**2 < 4.0 - 2.0 * self.lam * self.dt:
            bound = (4.0 - 2.0 * self.lam * self.dt) / self.dt**2
            raise ValueError(f"follower.spacing_gain = {f.spacing_gain:g} 1/s^2 makes gm_feedback unstable at dt = "
                             f"{self.dt:g} s: it needs kappa < (4 - 2 lam dt) / dt^2 = {bound:g} (docs/theory.md)")
        for role in ("defender", "attacker"):
            if f.law != "gm_feedback" and getattr(self.reward, role).steady_deviation_expected:
                raise ValueError(f"reward.{role}.steady_deviation_expected needs follower.law gm_feedback (got {f.law!r}): "
                                 f"without the spacing term a held bias never settles; set it to 0 and weigh "
                                 f"reward.{role}.oracle_gap_expected instead")
        if self.platoon.followers > 1 and f.initial_spacing != "optimal":
            raise ValueError(f"follower.initial_spacing = {f.initial_spacing!r} with platoon.followers = "
                             f"{self.platoon.followers}: a string starts at o(v) and speed nu (give 'optimal')")
        if not (3.0 <= 1.0 / self.dt <= 1000.0):
            raise ValueError(f"dt = {self.dt} s gives a policy frequency outside [3, 1000] Hz")
        if self.steps > 10**6:
            raise ValueError(f"duration / dt = {self.duration:g} / {self.dt:g} = {self.steps} steps; an episode may have at most 1,000,000")
        return self

    @field_validator("opponent")
    @classmethod
    def _opponent(cls, v, info: ValidationInfo):
        from hwattack.players import validate_spec

        validate_spec(v, "attacker" if info.data.get("player", "defender") == "defender" else "defender")
        return v

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))


# ---------------------------------------------------------------------------------------------
# Training run


ALGOS = ("recurrent_ppo", "ppo", "a2c", "sac", "td3", "tqc", "ddpg", "paper_dqn")
#: Algorithms that play a discretised action set (the simplex grid / the attack-box grid).
DISCRETE_ALGOS = ("paper_dqn",)


class AlgoConfig(_Strict):
    algo: str = "recurrent_ppo"
    n_envs: int = Field(8, ge=1, le=256)
    # Steps of (own action, deviation) history this player observes; None: scenario.observation.history.
    history: int | None = Field(None, ge=1, le=1000)
    # Discrete algorithms only: the defender's simplex resolution (weights in multiples of
    # 1/action_grid) or the attacker's levels per sensor in [-tau_k, tau_k]. None: 4 / 3.
    action_grid: int | None = Field(None, ge=1, le=12)
    hyperparams: dict[str, Any] = Field(default_factory=dict)

    @field_validator("algo")
    @classmethod
    def _algo(cls, v):
        if v not in ALGOS:
            raise ValueError(f"unknown algorithm {v!r}; valid choices: {list(ALGOS)}")
        return v

    @model_validator(mode="after")
    def _grid_for_discrete_algos(self):
        if self.action_grid is not None and self.algo not in DISCRETE_ALGOS:
            raise ValueError(
                f"action_grid applies to the discrete algorithms {list(DISCRETE_ALGOS)} only, not {self.algo!r}"
            )
        return self


#: Upper bounds of counts: far past any run these machines (or any) can play, low enough that
#: arithmetic on them stays exact and no loop over them runs for days doing nothing.
MAX_STEPS = 10**10  # env steps of one phase (about four months at 1000 steps/s)
MAX_ROUNDS = 10_000
MAX_EPISODES = 100_000
MAX_SEED = 2**31 - 1


class ScheduleConfig(_Strict):
    warmup_steps: int = Field(60_000, ge=0, le=MAX_STEPS)  # defender against scripted attackers
    rounds: int = Field(2, ge=0, le=MAX_ROUNDS)
    defender_steps: int = Field(40_000, ge=0, le=MAX_STEPS)  # per round, against the attacker pool
    attacker_steps: int = Field(20_000, ge=0, le=MAX_STEPS)  # per round, against the frozen defender
    # The scripted attackers of the rounds' pool, drawn uniformly (repeat an entry to weight it).
    pool_scripted: list[AttackerSpec] = Field(
        default_factory=lambda: ["constant:beacon", "switching", "ramp:beacon", "constant", "random", "none"]
    )
    # The warm-up's attackers; None: pool_scripted.
    warmup_attackers: list[AttackerSpec] | None = None
    pool_snapshots: int = Field(3, ge=0, le=MAX_ROUNDS)  # keep the last K attacker snapshots in the pool
    # At most this many sensors at once for the learning attacker; default scenario.attack.max_attacked.
    attacker_max_attacked: int | None = Field(None, ge=1, le=len(SENSORS))
    snapshot_probability: float = Field(0.5, ge=0, le=1)  # chance an episode meets a snapshot
    # Per round, a search of this many proposals (hwattack.search) against the round's defender, in
    # the learning attacker's threat model; the strongest attack it finds joins the rounds' pool for
    # good (0: no search). Off by default: on six seeds it fixed two failures, made one and worsened
    # mixed held biases (docs/benchmarks.md, "Searched attacks in the training pool").
    search_trials: int = Field(0, ge=0, le=4096)
    search_probability: float = Field(0.2, ge=0, le=1)  # chance an episode meets a searched attack
    # The sign of the scripted attacks the defender trains against: the scenario's attack.sign, or
    # random (drawn per episode), so that it meets each attack in both directions. Validation and
    # evaluation keep the scenario's.
    attack_sign: Literal["scenario", "random"] = "scenario"
    _retired: ClassVar[dict[str, Any]] = {"attacker_surface": None}

    @model_validator(mode="after")
    def _phases_take_steps(self):
        # a round whose defender phase takes no step only writes checkpoints (thousands of them)
        if self.rounds and not self.defender_steps:
            raise ValueError(f"defender_steps = 0 with rounds = {self.rounds}: every round would take no step; "
                             "give defender_steps >= 1 or rounds = 0")
        if self.warmup_steps and not self.warmup_pool:
            raise ValueError("warmup_attackers is empty; the warm-up needs at least one attacker spec "
                             "(or warmup_steps = 0)")
        if self.snapshot_probability + (self.search_probability if self.search_trials else 0.0) > 1.0:
            raise ValueError(f"snapshot_probability + search_probability = {self.snapshot_probability} + "
                             f"{self.search_probability} > 1: they are the shares of the pool's draws")
        if self.rounds and not self.pool_scripted and not (self.pool_snapshots and self.attacker_steps):
            raise ValueError("pool_scripted is empty and no attacker snapshot joins the pool (pool_snapshots = "
                             f"{self.pool_snapshots}, attacker_steps = {self.attacker_steps}): the rounds' defender "
                             "would meet no attacker; give pool_scripted at least one spec")
        return self

    @property
    def warmup_pool(self) -> list[str]:
        return self.pool_scripted if self.warmup_attackers is None else self.warmup_attackers

    @property
    def total_steps(self) -> int:
        return self.warmup_steps + self.rounds * (self.defender_steps + self.attacker_steps)


class EvaluationConfig(_Strict):
    episodes: int = Field(5, ge=1, le=MAX_EPISODES)
    seed: int = Field(seeds.EVALUATION, ge=0, le=MAX_SEED - MAX_EPISODES)  # evaluation seeds are seed, seed+1, ...; apart from training
    attacks: list[AttackerSpec] = Field(
        default_factory=lambda: ["none", "constant:beacon", "switching", "ramp:beacon", "random", "constant"]
    )
    defenders: list[DefenderSpec] = Field(
        default_factory=lambda: ["equal", "inverse_variance", "kalman", "median", "kalman_gated", "oracle"]
    )


class ValidationConfig(_Strict):
    """Keep the defender checkpoint that plays best on held-out validation episodes.

    Score (``aggregate``), on ``episodes`` episodes per cell (seeds seed, seed+1, ...: apart from
    training, evaluation and the benchmarks): ``mean``, the mean over ``attacks`` of the mean
    |deviation|; ``worst``, the largest over the cells of the defender's mean |deviation| over the
    best reference's on the same episodes (the oracle, or one sensor alone: whichever is lower). The
    cells of ``worst`` are ``attacks`` in both signs and a constant bias of each size in
    ``held_biases`` [tau_k] on each sensor of the surface, both signs: the threat model's scripted
    scan, whose strongest attack decides (as ATLA keeps the strongest attack of a scan).
    ``every = 0`` keeps the last defender instead.
    """

    every: int = Field(30_000, ge=0, le=MAX_STEPS)  # defender env steps between validations (and at each phase end)
    episodes: int = Field(2, ge=1, le=MAX_EPISODES)
    seed: int = Field(seeds.VALIDATION, ge=0, le=MAX_SEED - MAX_EPISODES)
    # whole-surface attacks by default, valid on any surface; follow.yaml targets the beacon
    attacks: list[AttackerSpec] = Field(default_factory=lambda: ["none", "switching", "bias"])
    aggregate: Literal["mean", "worst"] = "mean"
    held_biases: list[Annotated[float, Field(gt=0, le=1)]] = Field(default_factory=list)  # with worst
    # The checkpoints that may be kept: all (the warm-up's too), or rounds (only those that have met a
    # learned attacker; with no rounds nothing is validated and the last defender is kept)
    candidates: Literal["all", "rounds"] = "all"
    # also save every validated defender to candidates/step_<env steps>.pt in the run folder, so that
    # which one a score keeps can be checked afterwards (defender_quality.py --candidates)
    keep_candidates: bool = False
    # a later candidate whose score is within this fraction of the lowest so far is kept instead
    # (callbacks.BestDefenderCallback): ties go to the defender that has met more attackers
    prefer_later_within: float = Field(0.0, ge=0, le=1, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _legacy_include_warmup(cls, data):
        """Run folders written before ``candidates`` say ``include_warmup: true | false``."""
        if isinstance(data, dict) and "include_warmup" in data and "candidates" not in data:
            data = dict(data)
            data["candidates"] = "all" if data.pop("include_warmup") in (True, "true") else "rounds"
        return data

    @model_validator(mode="after")
    def _attacks_to_score(self):
        if self.held_biases and self.aggregate != "worst":
            raise ValueError("held_biases are cells of aggregate: worst, which mean does not play; with aggregate: mean set held_biases: []")
        if self.every and not self.attacks:
            raise ValueError("attacks is empty; validation scores the defender against at least one attacker "
                             "spec (or set every = 0 to keep the last defender)")
        return self


class RecordingConfig(_Strict):
    """Rerun recordings of evaluation episodes during training, one .rrd per recorded round."""

    enabled: bool = True  # `hwattack train --no-record` turns it off
    every: int = Field(1, ge=1, le=MAX_ROUNDS)  # after the warm-up (round 0) and every N-th round
    attack: AttackerSpec = "switching"  # the scripted attacker the recorded episodes play against
    episodes: int = Field(1, ge=1, le=1000)  # seeds evaluation.seed, evaluation.seed + 1, ...
    frame_every: int = Field(10, ge=0, le=10**6)  # highway-env picture every K steps (0: none)


class TrainConfig(_Strict):
    scenario: ScenarioConfig = Field(default_factory=ScenarioConfig)
    defender: AlgoConfig = Field(default_factory=AlgoConfig)
    attacker: AlgoConfig = Field(default_factory=AlgoConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    validation: ValidationConfig = Field(default_factory=ValidationConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    seed: int | None = Field(None, ge=0, lt=2**31)

    @property
    def learned_attacker_surface(self) -> list[str]:
        """The sensors the learned attacker was trained on (and plays on, wherever it is embedded)."""
        return self.scenario.attack.surface

    @property
    def learned_attacker_max_attacked(self) -> int:
        """How many sensors at once the learned attacker was trained to attack (and plays, wherever it is embedded)."""
        s = self.schedule.attacker_max_attacked
        return self.scenario.attack.max_attacked if s is None else min(s, self.scenario.attack.max_attacked)

    @model_validator(mode="after")
    def _targets_on_the_surface(self):
        if self.attacker.action_grid == 1:
            raise ValueError("attacker.action_grid: the attack grid needs >= 2 levels per sensor")
        for where, specs in (
            ("schedule.warmup_attackers", self.schedule.warmup_attackers or []),
            ("schedule.pool_scripted", self.schedule.pool_scripted),
            ("evaluation.attacks", self.evaluation.attacks),
            ("validation.attacks", self.validation.attacks),
            ("recording.attack", [self.recording.attack]),
        ):
            for spec in specs:
                check_threat_model(spec, self.scenario.attack, where)
        return self


#: Named threat models (what an attacker may do), as scenario.attack settings: the beacon alone; one
#: sensor at a time, any of the four (the switching attack's); every sensor at once.
THREAT_MODELS: dict[str, dict] = {
    "beacon": {"surface": ["beacon"], "max_attacked": 1},
    "switching": {"surface": list(SENSORS), "max_attacked": 1},
    "all": {"surface": list(SENSORS), "max_attacked": len(SENSORS)},
}


def check_threat_model(spec: str, attack: AttackConfig, where: str) -> None:
    """A scripted attacker must play within the scenario's threat model: its targets on the attack
    surface, and no more sensors at once than attack.max_attacked (the env would project it away)."""
    from hwattack.players import ATTACKERS, validate_spec

    kind, target = validate_spec(spec, "attacker")
    surface = set(attack.surface)
    outside = sorted(set(target or ()) - surface)
    if outside:
        raise ValueError(f"{where}: {spec!r} targets {outside}, outside scenario.attack.surface {sorted(surface)}")
    at_once = ATTACKERS[kind].sensors_at_once(len(target or surface), attack.max_attacked)
    if at_once > attack.max_attacked:
        raise ValueError(
            f"{where}: {spec!r} attacks {at_once} sensors at once; the threat model allows "
            f"{attack.max_attacked} (scenario.attack.max_attacked): target fewer sensors, e.g. {kind}:beacon, or use switching"
        )


# ---------------------------------------------------------------------------------------------
# Loading, merging and reporting


#: Bounds on what a config may hold. Real configs are a few hundred values a few levels deep; far
#: past that is garbage or a YAML alias bomb (a few lines that expand to millions of values), refused
#: before pydantic walks it or an error message repeats it.
MAX_CONFIG_BYTES = 1_000_000
MAX_DEPTH = 32
MAX_VALUES = 100_000
MAX_SET_CHARS = 10_000
MAX_QUOTE_CHARS = 120  # of a value quoted in an error message
MAX_PROBLEMS = 5  # problems listed in one error line


def quote(value) -> str:
    """``repr(value)``, bounded in time and length (reprlib stops at a depth and a width, so a
    shared alias expansion is never walked whole)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxdict, r.maxlist, r.maxtuple, r.maxset = 3, 6, 6, 6, 6
    r.maxstring = r.maxother = r.maxlong = MAX_QUOTE_CHARS
    try:
        text = r.repr(value)
    except ValueError:  # an int too long to print
        text = f"<{type(value).__name__}>"
    return text if len(text) <= MAX_QUOTE_CHARS else text[: MAX_QUOTE_CHARS - 3] + "..."


def one_line(text: str, limit: int = 400) -> str:
    """``text`` on one line, cut at ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def format_validation_error(err: ValidationError, prefix: str = "") -> str:
    """One line for all problems: the dotted key, the value and what is allowed (the first few
    problems, each bounded)."""
    lines = []
    errors = err.errors()
    for e in errors[:MAX_PROBLEMS]:
        loc = ".".join(str(p) for p in (prefix, *e["loc"]) if p != "")
        if e["type"] == "extra_forbidden":
            lines.append(_unknown_key_message(err.title, e["loc"], loc))
            continue
        msg = one_line(e["msg"].removeprefix("Value error, "))
        value = e.get("input")
        shown = "" if isinstance(value, dict) else f" (got {quote(value)})"
        lines.append(f"{loc or 'config'}: {msg}{shown}")
    if len(errors) > MAX_PROBLEMS:
        lines.append(f"and {len(errors) - MAX_PROBLEMS} more problem(s)")
    return "; ".join(lines)


_MODELS = {m.__name__: m for m in (ScenarioConfig, TrainConfig)}


def _unknown_key_message(title: str, loc: tuple, dotted: str) -> str:
    model: Any = _MODELS.get(title)
    for part in loc[:-1]:
        field = model.model_fields.get(part) if model is not None else None
        ann = field.annotation if field is not None else None
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    valid = sorted(model.model_fields) if model is not None else []
    hint = difflib.get_close_matches(str(loc[-1]), valid, n=1)
    did_you_mean = f" (did you mean {hint[0]!r}?)" if hint else ""
    return f"unknown key {dotted!r}{did_you_mean}; valid keys here: {valid}"


def deep_merge(base: dict, override: dict) -> dict:
    """Recursive dict merge; override wins. Lists and scalars are replaced whole."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def check_size(data, where: str) -> None:
    """Refuse a parsed config deeper than MAX_DEPTH or with more than MAX_VALUES values counted
    with aliases expanded; the walk stops at the bound, so a bomb costs no more than that."""
    stack, seen = [(data, 1)], 0
    while stack:
        node, depth = stack.pop()
        seen += 1
        if seen > MAX_VALUES:
            raise ConfigError(f"{where}: more than {MAX_VALUES} values (YAML aliases that expand too far?); "
                              "a config holds a few hundred")
        if depth > MAX_DEPTH:
            raise ConfigError(f"{where}: nested deeper than {MAX_DEPTH} levels")
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)


_RAISE = object()


def parse_yaml(text: str, where: str, not_yaml=_RAISE):
    """``yaml.safe_load`` whose every failure is a one-line ConfigError naming ``where``; text that
    is not YAML gives ``not_yaml`` instead when it is passed."""
    if _flow_depth(text) > MAX_DEPTH:  # PyYAML takes seconds (quadratic) to fail on thousands of [
        raise ConfigError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        if not_yaml is not _RAISE:
            return not_yaml
        _raise_yaml_error(e, where)
    except RecursionError:
        raise ConfigError(f"{where}: nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, TypeError) as e:  # e.g. an integer of more than 4300 digits
        raise ConfigError(f"{where}: a value cannot be read: {one_line(e, 200)}") from None
    check_size(data, where)
    return data


def _flow_depth(text: str) -> int:
    """The deepest nesting of [ and { outside quotes (an upper bound of the YAML's flow depth)."""
    depth = deepest = 0
    quote = None
    for ch in text:
        if quote is not None:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(0, depth - 1)
    return deepest


def _raise_yaml_error(e: yaml.YAMLError, where: str):
    if isinstance(e, yaml.MarkedYAMLError):
        mark = e.problem_mark
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at}: {one_line(e.problem or e, 200)}") from None
    raise ConfigError(f"{where}: not valid YAML: {one_line(e, 200)}") from None  # e.g. a control character


def decode_config(raw: bytes, where: str) -> str:
    """UTF-8 (a BOM allowed); any other encoding is named in the error."""
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{where}: {len(raw)} bytes; a config is at most {MAX_CONFIG_BYTES} bytes")
    import codecs

    for bom, name in ((codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"),
                      (codecs.BOM_UTF16_LE, "UTF-16"), (codecs.BOM_UTF16_BE, "UTF-16")):
        if raw.startswith(bom):
            raise ConfigError(f"{where}: {name} text; save it as UTF-8")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{where}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                          "save it as UTF-8") from None


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping with safe loading only."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {str(path)!r} is a folder")
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {e.strerror}") from None
    data = parse_yaml(decode_config(raw, str(path)), str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def parse_override(item: str) -> dict:
    """``a.b.c=value`` -> {"a": {"b": {"c": value}}}, the value parsed as YAML."""
    if len(item) > MAX_SET_CHARS:
        raise ConfigError(f"--set {quote(item)}: {len(item)} characters; at most {MAX_SET_CHARS}")
    if "=" not in item:
        raise ConfigError(f"--set {quote(item)}: expected key=value with a dotted key, e.g. schedule.rounds=3")
    key, raw = item.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"--set {quote(item)}: empty part in the dotted key {quote(key)}")
    if len(parts) > MAX_DEPTH:
        raise ConfigError(f"--set {quote(item)}: the dotted key has more than {MAX_DEPTH} parts")
    # text that is not YAML stands for itself (e.g. a spec such as constant:beacon)
    value = parse_yaml(raw, f"--set {quote(item)}", not_yaml=raw) if raw.strip() else ""
    out: dict = {}
    node = out
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def apply_overrides(data: dict, items: list[str]) -> dict:
    """Merge ``--set key=value`` items over ``data``, in order."""
    for item in items:
        data = deep_merge(data, parse_override(item))
    check_size(data, "--set")
    return data


def override_config(cfg: TrainConfig, items: list[str]) -> TrainConfig:
    """``cfg`` with ``--set key=value`` items merged over it and validated again."""
    if not items:
        return cfg
    try:
        return TrainConfig.model_validate(apply_overrides(cfg.model_dump(mode="json"), items))
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None


def config_files():
    return resources.files("hwattack.configs")


def scenario_names() -> list[str]:
    return sorted(
        p.name.removesuffix(".yaml") for p in config_files().iterdir() if p.name.endswith(".yaml")
    )


def scenario_description(name: str) -> str:
    """The first line of a scenario's YAML, when it is a comment (what `hwattack scenarios` lists)."""
    first = (config_files() / f"{name}.yaml").read_text().partition("\n")[0]
    return first.lstrip("#").strip() if first.startswith("#") else ""


def scenario_yaml(name: str, _chain: tuple[str, ...] = ()) -> dict:
    """A scenario's YAML with its ``base:`` chain resolved: the base scenario's keys, then this one's
    over them (deep merge; lists are replaced whole)."""
    names = scenario_names()
    if name not in names:
        hint = difflib.get_close_matches(name, names, n=1)
        did = f" (did you mean {hint[0]!r}?)" if hint else ""
        where = f"{_chain[-1]}.yaml: base: " if _chain else ""
        raise ConfigError(f"{where}unknown scenario {name!r}{did}; valid scenarios: {names}")
    if name in _chain:
        raise ConfigError(f"scenario bases form a cycle: {' -> '.join((*_chain, name))}")
    with resources.as_file(config_files() / f"{name}.yaml") as p:
        data = load_yaml(p)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{name}.yaml: base must be a scenario name, got {base!r}; valid scenarios: {names}")
    return deep_merge(scenario_yaml(base, (*_chain, name)), data)


def algo_yaml(algo: str) -> dict:
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; valid choices: {list(ALGOS)}")
    path = config_files() / "algos" / f"{algo}.yaml"
    if not path.is_file():
        return {}
    with resources.as_file(path) as p:
        return load_yaml(p)


def resolve_train_config(
    scenario: str = "follow",
    config_file: str | Path | None = None,
    overrides: list[str] = (),
    extra: dict | None = None,
) -> TrainConfig:
    """Scenario YAML < --config file < --set overrides < explicit CLI flags (``extra``).

    The algorithms' hyperparameter YAMLs (configs/algos/<algo>.yaml, one section per role) sit
    below all of them, so ``--set defender.hyperparams.learning_rate=...`` still wins.
    """
    user = scenario_yaml(scenario)
    if config_file is not None:
        user = deep_merge(user, load_yaml(config_file))
    user = apply_overrides(user, overrides)
    if extra:
        user = deep_merge(user, extra)
    base: dict = {}
    for role in ("defender", "attacker"):
        section = user.get(role, {})
        if isinstance(section, dict) and isinstance(section.get("algo"), str) and section["algo"].replace("-", "_") in ALGOS:
            section = {**section, "algo": section["algo"].replace("-", "_")}  # compare's spelling (recurrent-ppo) too
            user = {**user, role: section}
        algo = section.get("algo", AlgoConfig.model_fields["algo"].default) if isinstance(section, dict) else None
        if isinstance(algo, str) and algo in ALGOS:
            defaults = algo_yaml(algo).get(role, {})
            base[role] = {"algo": algo, **defaults}
    merged = deep_merge(base, user)
    try:
        return TrainConfig.model_validate(merged)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None


def validate_scenario(config: dict) -> ScenarioConfig:
    try:
        return ScenarioConfig.model_validate(config)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None
