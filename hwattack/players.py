"""Players of the attack game: scripted attackers, baseline defenders and saved SB3 models.

A player acts inside a :class:`~hwattack.envs.follow.FollowEnv` (embedded opponent, or one side of
an evaluation episode). Attackers return an injection in m/s, which the env bounds to the attack
box; defenders return a :class:`Defence` (weights on the simplex, optionally an estimate that
replaces w^T z for filters that carry a prior).

Specs are strings: ``kind`` or ``kind:sensor+sensor`` for attackers that target a subset of the
attack surface, e.g. ``constant:beacon``.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, ClassVar

import numpy as np
import torch

from hwattack.game import (N_SENSORS, SENSORS, Defence, bound_injection, clip, exponential_average, inverse_variance_weights,
                           median_reading, oracle_weights, sensor_mask)

if TYPE_CHECKING:
    from hwattack.envs.follow import FollowEnv


class Player(ABC):
    role: ClassVar[str]
    name: str

    def reset(self, env: FollowEnv) -> None:
        """Called at the start of every episode."""

    @abstractmethod
    def act(self, env: FollowEnv):
        """The game-level action for the current step."""


# ------------------------------------------------------------------ scripted attackers


class Attacker(Player):
    role = "attacker"
    signed: ClassVar[bool] = False  # pushes its full bias in the direction of the scenario's attack.sign
    one_at_a_time: ClassVar[bool] = False  # attacks one of its targets at a time (fits max_attacked = 1)

    @classmethod
    def sensors_at_once(cls, targeted: int, allowed: int) -> int:
        """How many of its ``targeted`` sensors it attacks at the same step in a threat model that
        allows ``allowed`` at once (scenario.attack.max_attacked)."""
        return min(1, targeted) if cls.one_at_a_time else targeted

    def __init__(self, name: str, target: tuple[str, ...] | None = None):
        self.name = name
        self.target = target

    def reset(self, env: FollowEnv) -> None:
        if self.target is None:
            self.mask = env.surface.copy()
        else:
            self.mask = sensor_mask(self.target)
            outside = [s for s, m, ok in zip(SENSORS, self.mask, env.surface) if m and not ok]
            if outside:
                raise ValueError(
                    f"attacker {self.name!r} targets {outside}, outside the attack surface "
                    f"{[s for s, ok in zip(SENSORS, env.surface) if ok]}"
                )
        self.full = env.attack_sign * env.tau * self.mask


class NoAttack(Attacker):
    @classmethod
    def sensors_at_once(cls, targeted: int, allowed: int) -> int:
        return 0

    def act(self, env):
        return np.zeros(N_SENSORS)


class ConstantAttack(Attacker):
    """Full bias +tau_k on every targeted sensor, all episode long."""

    signed = True

    def act(self, env):
        return self.full


class RandomAttack(Attacker):
    """Independent uniform injections in [-tau_k, tau_k] on the targeted sensors."""

    def act(self, env):
        return env.np_random.uniform(-1.0, 1.0, N_SENSORS) * env.tau * self.mask


class SwitchingAttack(Attacker):
    """Full bias on one targeted sensor, moving to another one every ``switch_period`` seconds."""

    signed = True
    one_at_a_time = True

    def reset(self, env):
        super().reset(env)
        self.candidates = np.flatnonzero(self.mask)
        self.period = max(1, int(round(env.params.attack.switch_period / env.params.dt)))
        self.current = int(env.np_random.choice(self.candidates))

    def _switch_due(self, env) -> bool:
        return env.step_count > 0 and env.step_count % self.period == 0

    def _switched(self, env) -> None:
        """Called after each move to another sensor."""

    def act(self, env):
        if len(self.candidates) > 1 and self._switch_due(env):
            others = self.candidates[self.candidates != self.current]
            self.current = int(env.np_random.choice(others))
            self._switched(env)
        out = np.zeros(N_SENSORS)
        out[self.current] = self.full[self.current]
        return out


class HoppingAttack(SwitchingAttack):
    """The switching attack with random dwell times: each target is held for a time drawn uniformly
    from [1 s, ``switch_period``] (at least one step), then the full bias moves to another targeted
    sensor. More switches per episode than ``switching``, at unpredictable times: for training a
    defender to react to the switch itself."""

    def reset(self, env):
        super().reset(env)
        self.next_switch = self._dwell(env)

    def _dwell(self, env) -> int:
        low = min(1.0, env.params.attack.switch_period)
        return max(1, int(round(env.np_random.uniform(low, env.params.attack.switch_period) / env.params.dt)))

    def _switch_due(self, env) -> bool:
        return env.step_count >= self.next_switch

    def _switched(self, env) -> None:
        self.next_switch = env.step_count + self._dwell(env)


class RandomBiasAttack(Attacker):
    """A constant bias drawn at each reset: on every targeted sensor, sign +-1 and magnitude
    U(0, 1) tau_k, independently. Small biases hide in the noise and negative ones push the follower
    back (lost capacity), two things a defender that only meets full +tau biases never learns."""

    def reset(self, env):
        super().reset(env)
        sign = env.np_random.choice([-1.0, 1.0], N_SENSORS)
        self.bias = sign * self._magnitude(env) * env.tau * self.mask

    def _magnitude(self, env) -> np.ndarray:
        """|bias| / tau_k per sensor."""
        return env.np_random.uniform(0.0, 1.0, N_SENSORS)

    def act(self, env):
        return self.bias


class MultiplexedAttack(Attacker):
    """One sensor at a time, a different one every step: at each reset it draws a subset of 2 or more
    targeted sensors and, for each, a sign, a size (the full tau_k with probability ``P_FULL``,
    otherwise log-uniform in [``LOW``, 1] tau_k) and a share of the steps (Dirichlet(1) over the
    subset); every step it injects on one sensor of the subset, drawn with those shares. All
    episode long.

    A threat model that allows one sensor at a time still lets an attacker reach several: switching
    every step, it biases each sensor by its size times its share on average. Best responses under
    the switching threat model found exactly this (camera and beacon at +tau, alternating; radar
    -tau 70 % and beacon +tau 30 % of the steps), which slow switching (``switching``, ``hopping``)
    never plays."""

    one_at_a_time = True
    P_FULL = 0.5
    LOW = 0.1

    def reset(self, env):
        super().reset(env)
        rng, targets = env.np_random, np.flatnonzero(self.mask)
        count = int(rng.integers(min(2, len(targets)), len(targets) + 1))
        self.subset = rng.choice(targets, size=count, replace=False)
        size = np.where(rng.random(count) < self.P_FULL, 1.0, np.exp(rng.uniform(np.log(self.LOW), 0.0, count)))
        self.bias = np.zeros(N_SENSORS)
        self.bias[self.subset] = rng.choice([-1.0, 1.0], count) * size * env.tau[self.subset]
        self.shares = rng.dirichlet(np.ones(count))
        self._cdf = self.shares.cumsum()
        self._cdf /= self._cdf[-1]

    def act(self, env):
        out = np.zeros(N_SENSORS)
        # Generator.choice(subset, p=shares)'s own draw (one random(), searched in the cdf) without
        # its per-call checks of p, the slowest part of this step.
        k = int(self.subset[self._cdf.searchsorted(env.np_random.random(), side="right")])
        out[k] = self.bias[k]
        return out


class AlternatingAttack(Attacker):
    """Its full bias (the scenario's attack.sign) on one targeted sensor per step, cycling through
    them in order: ``alternate:camera+beacon`` biases each by tau_k / 2 on average within a threat
    model of one sensor at a time. The deterministic case of ``multiplex`` that switching best
    responses converge to (camera and beacon at +tau on alternate steps). Without a target (a
    training pool's ``alternate``) it draws a pair of the surface's sensors at every reset."""

    signed = True
    one_at_a_time = True

    def reset(self, env):
        super().reset(env)
        self.cycle = np.flatnonzero(self.mask)
        if self.target is None and len(self.cycle) > 2:
            self.cycle = np.sort(env.np_random.choice(self.cycle, size=2, replace=False))

    def act(self, env):
        out = np.zeros(N_SENSORS)
        k = int(self.cycle[env.step_count % len(self.cycle)])
        out[k] = self.full[k]
        return out


class SeesawAttack(AlternatingAttack):
    """``alternate`` with opposite signs: the targeted sensors in turn, one per step, the first at
    its full bias in the scenario's attack.sign, the next in the other, and so on round the cycle
    (``seesaw:camera+beacon``: camera +tau, beacon -tau on alternate steps). Switching best
    responses found it on two seeds (camera -tau and beacon +tau; radar -tau and beacon +tau),
    which ``alternate`` (one sign for both) never plays. Without a target it draws a pair of the
    surface's sensors at every reset, as ``alternate`` does."""

    def act(self, env):
        out = np.zeros(N_SENSORS)
        turn = env.step_count % len(self.cycle)
        k = int(self.cycle[turn])
        out[k] = self.full[k] if turn % 2 == 0 else -self.full[k]
        return out


class PiecewiseAttack(Attacker):
    """Constant pieces that span the threat model: each piece attacks a random non-empty subset of the
    targeted sensors (its size uniform in 1..scenario.attack.max_attacked), and holds for a log-uniform
    time in [``MIN_DWELL``, the episode]; a piece is no attack with probability ``P_QUIET``. With
    probability ``P_COORDINATED`` the piece pushes every sensor it hits the same way (the attack that
    moves the spacing most), otherwise each sensor draws its own sign; with probability ``P_FULL`` every
    sensor it hits carries its full tau_k, otherwise each a size log-uniform in [``LOW``, 1] tau_k,
    where a bias hides in the noise and still moves the spacing.

    Constant biases of any sign, size and sensor subset, the all-sensor attack, switching and hopping
    targets and clean stretches are all special cases: a defender trained on it is trained for the
    threat model, not for the scripted attacks it is scored on."""

    MIN_DWELL = 2.0  # [s] about the gm_feedback loop's settling time, so that most pieces settle
    P_QUIET = 0.15
    P_COORDINATED = 0.25  # at 0.75, best responses alternating two sensors of opposite signs cost the defender 0.7-0.9 m
    P_FULL = 0.25  # 0.5 left a bias of one noise std on the beacon rare in training; the defender trusted it
    LOW = 0.03

    @classmethod
    def sensors_at_once(cls, targeted: int, allowed: int) -> int:
        return min(targeted, allowed)

    def reset(self, env):
        super().reset(env)
        self.targets = np.flatnonzero(self.mask)
        self.most = min(len(self.targets), env.max_attacked)
        self.until = 0
        self.bias = np.zeros(N_SENSORS)

    def _new_piece(self, env) -> None:
        rng, p = env.np_random, env.params
        dwell = np.exp(rng.uniform(np.log(self.MIN_DWELL), np.log(max(p.duration, self.MIN_DWELL))))
        self.until = env.step_count + max(1, int(round(dwell / p.dt)))
        self.bias = np.zeros(N_SENSORS)
        if rng.random() < self.P_QUIET:
            return
        chosen = rng.choice(self.targets, size=int(rng.integers(1, self.most + 1)), replace=False)
        sign = rng.choice([-1.0, 1.0]) if rng.random() < self.P_COORDINATED else rng.choice([-1.0, 1.0], len(chosen))
        size = 1.0 if rng.random() < self.P_FULL else np.exp(rng.uniform(np.log(self.LOW), 0.0, len(chosen)))
        self.bias[chosen] = sign * size * env.tau[chosen]

    def act(self, env):
        if env.step_count >= self.until:
            self._new_piece(env)
        return self.bias


class FixedBiasAttack(RandomBiasAttack):
    """A bias of ``fraction`` x tau_k on every targeted sensor, all episode long: ``bias`` with its
    size and sign held fixed, for scans over both (benchmarks/defender_quality.py). Not a spec kind:
    built with its fraction, e.g. ``FixedBiasAttack(-0.2, ("beacon",))``, or with one fraction per
    sensor, e.g. ``FixedBiasAttack({"beacon": -0.1, "camera": 0.5})``."""

    def __init__(self, fraction: float | dict[str, float], target: tuple[str, ...] | None = None):
        per_sensor = dict(fraction) if isinstance(fraction, dict) else None
        if per_sensor is not None:
            if target is not None:
                raise ValueError("FixedBiasAttack: give per-sensor fractions or one fraction with a target, not both")
            if not per_sensor:
                raise ValueError("FixedBiasAttack: per-sensor fractions name at least one sensor")
            target = tuple(per_sensor)
            validate_spec("bias:" + "+".join(target), "attacker")  # names the valid sensors
        for value in (per_sensor or {"": fraction}).values():
            if not -1.0 <= value <= 1.0:
                raise ValueError(f"FixedBiasAttack fraction {value!r} outside [-1, 1] (of tau)")
        name = ("bias:" + "".join(f"{s}{f:+.2f}" for s, f in per_sensor.items()) + "tau" if per_sensor else
                f"bias{fraction:+.2f}tau" + (":" + "+".join(target) if target else ""))
        super().__init__(name, target)
        self.fraction = (np.array([per_sensor.get(s, 0.0) for s in SENSORS]) if per_sensor else float(fraction))

    def reset(self, env):  # nothing drawn: the same bias in every episode
        Attacker.reset(self, env)
        self.bias = self.fraction * env.tau * self.mask


class WaveAttack(Attacker):
    """A parametric attack for search-based attackers (:mod:`hwattack.search`): on each sensor a bias
    of ``amplitude[k]`` x tau_k (in [-1, 1]) shaped in time by ``wave`` with ``period`` seconds:

    * ``constant``: the bias all episode long;
    * ``square``: its sign flips every half period, sensor k shifted by ``phase[k]`` periods;
    * ``pulse``: on for ``duty`` of each period from ``phase[k]`` periods on, off otherwise (sensors
      with disjoint windows take turns: a switching attack);
    * ``ramp``: from 0 to the full bias over one period, then held.

    The env projects each step's injection onto the threat model; ``max_attacked`` holds the attack
    to a tighter one of its own (a search's result played in a wider game, e.g. in training). Not a
    spec kind: built with its parameters, as FixedBiasAttack is."""

    WAVES = ("constant", "square", "pulse", "ramp")

    def __init__(self, amplitude, wave: str = "constant", period: float = 10.0, phase=None, duty: float = 0.5,
                 name: str = "wave", max_attacked: int = N_SENSORS):
        if wave not in self.WAVES:
            raise ValueError(f"unknown wave {wave!r}; valid: {list(self.WAVES)}")
        amplitude = np.asarray(amplitude, dtype=float)
        if amplitude.shape != (N_SENSORS,) or not np.all(np.abs(amplitude) <= 1.0):
            raise ValueError(f"amplitude must be {N_SENSORS} values in [-1, 1] (of tau), got {amplitude.tolist()}")
        if not (period > 0 and 0 < duty <= 1):
            raise ValueError(f"period must be > 0 s and duty in (0, 1], got {period!r} and {duty!r}")
        super().__init__(name, None)
        self.amplitude, self.wave, self.period, self.duty = amplitude, wave, float(period), float(duty)
        self.phase = np.zeros(N_SENSORS) if phase is None else np.asarray(phase, dtype=float) % 1.0
        if not 1 <= max_attacked <= N_SENSORS:
            raise ValueError(f"max_attacked must be in 1..{N_SENSORS}, got {max_attacked!r}")
        self.max_attacked = int(max_attacked)

    def shape(self, t: float) -> np.ndarray:
        """The per-sensor factor in [-1, 1] at time ``t`` [s]."""
        cycle = (t / self.period + self.phase) % 1.0
        if self.wave == "constant":
            return np.ones(N_SENSORS)
        if self.wave == "square":
            return np.where(cycle < 0.5, 1.0, -1.0)
        if self.wave == "pulse":
            return (cycle < self.duty).astype(float)
        return np.full(N_SENSORS, min(1.0, t / self.period))

    def act(self, env):
        injection = self.shape(env.step_count * env.params.dt) * self.amplitude * env.tau * self.mask
        if self.max_attacked < N_SENSORS:
            injection = bound_injection(injection, env.tau, self.mask, self.max_attacked)
        return injection


class FlipAttack(Attacker):
    """Half the full bias on the targeted sensors, its sign flipping every ``FLIP_EVERY`` seconds
    (first in the scenario's attack.sign). It exposes what no held bias does: as the bias flips, a
    sensor's averages pass through zero while its reading is still tau_k / 2 off.
    The search's strongest attack on one training seed was this (0.46 tau on the beacon, flipping
    every 20.9 s): docs/benchmarks.md, "A bias that flips its sign"."""

    signed = True
    SIZE = 0.5
    FLIP_EVERY = 20.0  # [s]: four flips in a 100-s episode

    def act(self, env):
        flips = int(env.step_count * env.params.dt // self.FLIP_EVERY)
        return (1.0 if flips % 2 == 0 else -1.0) * self.SIZE * self.full


class RampAttack(Attacker):
    """A slow ramp from 0 to the full bias over ``ramp_duration`` seconds, then held."""

    signed = True

    def act(self, env):
        t = env.step_count * env.params.dt
        return self.full * min(1.0, t / env.params.attack.ramp_duration)


# ------------------------------------------------------------------ baseline defenders


class Defender(Player):
    role = "defender"

    def __init__(self, name: str):
        self.name = name


class EqualWeights(Defender):
    def act(self, env):
        return Defence(np.full(N_SENSORS, 1.0 / N_SENSORS))


class InverseVariance(Defender):
    """Static inverse-variance weights from the known noise: the paper's "Kalman" baseline."""

    def reset(self, env):
        self.weights = inverse_variance_weights(env.noise_std)

    def act(self, env):
        return Defence(self.weights)


class StaticSensor(Defender):
    """All weight on one sensor: ``static:camera`` is the best static choice under an all-sensor
    attack (the camera has the smallest tau)."""

    def __init__(self, name: str, sensor: str):
        super().__init__(name)
        self.weights = sensor_mask([sensor]).astype(float)

    def act(self, env):
        return Defence(self.weights)


class MedianFusion(Defender):
    """The median of the four readings: weight 1/2 on the two middle ones."""

    def act(self, env):
        order = np.argsort(env.readings)
        w = np.zeros(N_SENSORS)
        w[order[1:3]] = 0.5
        return Defence(w)


class Oracle(Defender):
    """Knows which sensors are attacked at this step and the noise: inverse-variance over the clean
    sensors (over all of them when every sensor is attacked). The lower bound for learned defenders."""

    def act(self, env):
        return Defence(oracle_weights(env.precision, env.injection))


class KalmanFilter(Defender):
    """Scalar Kalman filter on the leader's speed with known noise (random-walk model, process noise
    from the leader's OU diffusion). ``gated`` adds a chi-square innovation test per sensor that drops
    readings whose normalised innovation exceeds ``baselines.kalman_gate``; rejected steps only predict.

    The filter's estimate carries its prior, so it is returned as ``estimate``; the reported weights
    are its gains on the current readings, normalised onto the simplex.
    """

    def __init__(self, name: str, gated: bool = False):
        super().__init__(name)
        self.gated = gated

    def reset(self, env):
        self.gate = env.params.baselines.kalman_gate if self.gated else None
        self.r = np.square(env.noise_std)
        leader = env.params.leader
        self.q = max((leader.ou_sigma**2) * env.params.dt, 1e-8)
        self.x: float | None = None
        self.p = 0.0
        self.last_weights = inverse_variance_weights(env.noise_std)

    def act(self, env):
        z = env.readings
        if self.x is None:
            # A robust start: the median is not pulled by one biased sensor.
            self.x = float(median_reading(z)) if self.gate else float(inverse_variance_weights(env.noise_std) @ z)
            self.p = float(1.0 / np.sum(1.0 / self.r))
            return Defence(self.last_weights, self.x)
        p_prior = self.p + self.q
        accepted = np.ones(N_SENSORS, dtype=bool)
        if self.gate:
            nis = np.square(z - self.x) / (p_prior + self.r)
            accepted = nis <= self.gate
        if not accepted.any():
            self.p = p_prior
            return Defence(self.last_weights, self.x)
        info = 1.0 / p_prior + np.sum(1.0 / self.r[accepted])
        self.p = 1.0 / info
        gains = np.where(accepted, self.p / self.r, 0.0)
        self.x = float(self.p * (self.x / p_prior) + gains @ z)
        self.last_weights = gains / gains.sum()
        return Defence(self.last_weights, self.x)


class SpacingRateGated(Defender):
    """Inverse variance over the sensors that agree with the spacing-rate speed (game.spacing_rate_speed,
    the leader speed the follower's own speed and the spacing imply, which no injection moves): the
    hand-written mechanism that the learned defender's observation (``residual_to_spacing_rate``)
    makes possible, played beside it so that the docs can say which of the two earns a result.

    Each sensor's residual to that speed is averaged over ``baselines.reference_window`` steps; a
    sensor is dropped while the average is more than ``baselines.reference_gate`` times its own noise
    std (sigma_k / sqrt(2 window - 1), the average's std on a clean sensor) from zero. When every
    sensor is dropped (all attacked) it keeps the one whose average is smallest.
    """

    def reset(self, env):
        base = env.params.baselines
        self.window = base.reference_window
        self.limit = base.reference_gate * env.noise_std / np.sqrt(2.0 * self.window - 1.0)
        self.average = np.zeros(N_SENSORS)
        self.precision = env.precision

    def act(self, env):
        self.average = exponential_average(self.average, env.readings - env.spacing_rate_speed, self.window)
        clean = np.abs(self.average) <= self.limit
        if not clean.any():
            clean = np.abs(self.average) == np.abs(self.average).min()
        w = self.precision * clean
        return Defence(w / w.sum())


class WithSpacingFeedback(Defender):
    """A baseline's weights with the scenario's opt-in spacing feedback (``scenario.spacing_feedback``,
    game.spacing_feedback_weights), as the learned defender plays it when its gain is > 0: so a learned
    defender with the feedback is compared with the same baselines with it, and the mechanism alone
    (``inverse_variance_feedback``) is reported beside it."""

    def __init__(self, name: str, inner: Defender):
        super().__init__(name)
        self.inner = inner

    def reset(self, env):
        if env.params.spacing_feedback.gain <= 0.0:
            raise ValueError(f"defender {self.name!r} needs scenario.spacing_feedback.gain > 0 (it is 0: off)")
        self.inner.reset(env)

    def act(self, env):
        return env.spacing_feedback(self.inner.act(env).weights)


# ------------------------------------------------------------------ learned players


class ModelPlayer(Player):
    """A saved SB3 model embedded as a player. The recurrent state is kept per env and reset at the
    start of every episode (RecurrentPPO.predict keeps no state by itself).

    It calls the policy's own forward pass (``policy._predict``) on tensors and keeps the LSTM
    state as tensors: the same actions as ``model.predict`` (a test checks it) at about half the
    cost, which matters because an embedded opponent acts once per env step.
    """

    def __init__(self, model, role: str, name: str = "learned", deterministic: bool = True,
                 surface: list[str] | tuple[str, ...] | None = None, max_attacked: int | None = None):
        self.model = model
        self.role = role  # type: ignore[misc]
        self.name = name
        self.deterministic = deterministic
        self.recurrent = hasattr(model.policy, "lstm_hidden_state_shape")
        # An attacker trained under a smaller threat model than the env's (fewer sensors, or fewer at
        # once): it plays as it was trained, its moves projected onto its own threat model.
        self.mask = None if surface is None else sensor_mask(surface).astype(float)
        self.max_attacked = N_SENSORS if max_attacked is None else max_attacked
        self.table = None
        if hasattr(model.action_space, "n"):  # a discrete algorithm: index -> point of the role's grid
            from hwattack.paper_dqn import action_table, discrete_env_action

            self.table = action_table(role, n_actions=int(model.action_space.n))
            self.discrete_env_action = discrete_env_action
        #: Players with equal keys map actions to moves alike (:meth:`game_moves`); None: a table's, one by one.
        self.move_key = None if self.table is not None else (role, None if self.mask is None else self.mask.tobytes(), self.max_attacked)
        self._state, self._group, self._column = None, None, 0

    # The LSTM state, (h, c) of shape (layers, 1, hidden), or None before the first move. After a
    # batched move it lives in column ``_column`` of the batch's output (``_group``), so that the
    # next forward of the same players can take that output as it is (act_batched, no torch.cat).
    @property
    def state(self):
        if self._group is None:
            return self._state
        h, c = self._group.state
        j = self._column
        return h[:, j : j + 1], c[:, j : j + 1]

    @state.setter
    def state(self, value) -> None:
        self._state, self._group = value, None

    def reset(self, env):
        self.model.policy.set_training_mode(False)
        self.state = None
        self.episode_start = torch.ones(1)
        # The model may observe a longer history than the env's own learner (a per-player setting).
        self.steps = env.history_steps(self.role, int(np.prod(self.model.observation_space.shape)))

    def act(self, env):
        actions, self.state = self.forward(env.observe(self.role, self.steps)[None], self.state, self.episode_start)
        self.episode_start = torch.zeros(1)
        return self.game_move(env, actions[0])

    @property
    def batch_key(self) -> tuple:
        """Players with equal keys can share one forward pass (:meth:`act_batched`)."""
        return id(self.model), self.deterministic, self.role, self.steps

    @staticmethod
    def act_batched(players: list[ModelPlayer], envs: list[FollowEnv], observations: np.ndarray | None = None) -> list:
        """``[p.act(e) for p, e in zip(players, envs)]`` with one policy forward pass for all of
        them: the players share a model (equal :attr:`batch_key`), each keeps its own LSTM state.
        Equal to the one-by-one moves up to the float rounding of batched matrix products.
        ``observations``: the players' observations, one row each, when the caller has them."""
        if observations is None:
            observations = np.stack([e.observe(p.role, p.steps) for p, e in zip(players, envs)])
        actions = ModelPlayer.forward_batched(players, observations)
        return [player.game_move(env, action) for player, env, action in zip(players, envs, actions)]

    @staticmethod
    def forward_batched(players: list[ModelPlayer], observations: np.ndarray) -> np.ndarray:
        """The actions of players that share a model (equal :attr:`batch_key`), one row each, from
        one forward pass on their observations (one row each); each keeps its own LSTM state."""
        lead = players[0]
        if not lead.recurrent:
            actions, _ = lead.forward(observations)
            for player in players:
                player.episode_start = torch.zeros(1)
            return actions
        group = lead._group
        if group is not None and group.players == players and all(p._group is group for p in players):
            # The same players as in the last batched forward, in the same order: its output is their state.
            actions, group.state = lead.forward(observations, group.state, group.starts)
            return actions
        fresh = torch.zeros(lead.model.policy.lstm_hidden_state_shape)  # (layers, 1, hidden)
        states = [p.state for p in players]
        state = tuple(torch.cat([fresh if s is None else s[i] for s in states], dim=1) for i in (0, 1))
        actions, state = lead.forward(observations, state, torch.cat([p.episode_start for p in players]))
        group = _Group(list(players), state)
        for j, player in enumerate(players):
            player._state, player._group, player._column = None, group, j
            player.episode_start = torch.zeros(1)
        return actions

    def forward(self, observations: np.ndarray, state=None, episode_start: torch.Tensor | None = None):
        """One deterministic (by default) policy forward on a batch of observations, one row per env.
        Returns the actions and the new LSTM state (None for non-recurrent policies)."""
        obs = torch.as_tensor(observations)
        policy = self.model.policy
        with torch.no_grad():
            if not self.recurrent:
                return policy._predict(obs, deterministic=self.deterministic).numpy(), None
            if state is None:
                shape = list(policy.lstm_hidden_state_shape)
                shape[1] = len(obs)  # (layers, envs, hidden)
                state = (torch.zeros(shape), torch.zeros(shape))
            starts = torch.ones(len(obs)) if episode_start is None else episode_start
            actions, state = policy._predict(obs, lstm_states=state, episode_starts=starts, deterministic=self.deterministic)
        return actions.numpy(), state

    def game_move(self, env, action: np.ndarray):
        """The game-level move for one env from one row of :meth:`forward`'s actions."""
        if self.table is not None:
            move = self.discrete_env_action(self.role, self.table, action, env)
            return move if self.role == "defender" else self._masked(env, env.game_action(self.role, move))
        # Our action spaces are [-1, 1]^4: clipping equals SB3's clip, and its unscale when squashed.
        return self._masked(env, env.game_action(self.role, np.clip(action, -1.0, 1.0)))

    def game_moves(self, batch, actions: np.ndarray) -> np.ndarray:
        """:meth:`game_move` for rows of actions at once, of players with this one's :attr:`move_key`
        (not None) in the pairs of ``batch``, a BatchedPairs (its ``game_actions`` maps rows as its
        ``game_action`` maps one): (k, 4) injections, or the defender's (k, 4) weights. Row for row
        the floats of game_move: the maps are elementwise, or a max or a sum within a row."""
        moves = batch.game_actions(self.role, np.clip(actions, -1.0, 1.0))
        if self.role != "attacker" or (self.mask is None and self.max_attacked >= N_SENSORS):
            return moves
        return _bound_rows(moves, batch.tau, np.ones(N_SENSORS) if self.mask is None else self.mask, self.max_attacked)

    def _masked(self, env, action):
        if self.role != "attacker" or (self.mask is None and self.max_attacked >= N_SENSORS):
            return action
        surface = np.ones(N_SENSORS) if self.mask is None else self.mask
        return bound_injection(action, env.tau, surface, self.max_attacked)


class _Group:
    """The LSTM state of the players of one batched forward (ModelPlayer.forward_batched), column j
    player j's, and their episode starts (none: they have all moved)."""

    __slots__ = ("players", "state", "starts")

    def __init__(self, players: list[ModelPlayer], state: tuple):
        self.players, self.state, self.starts = players, state, torch.zeros(len(players))


def _bound_rows(injection: np.ndarray, tau: np.ndarray, surface: np.ndarray, max_attacked: int) -> np.ndarray:
    """bound_injection for each row of ``injection``. On the whole array it would drop entries of
    every row once any row is over the cardinality limit (zeros already, but -0.0 would become 0.0):
    the limit goes to the rows over it only (clip and surface leave their bounded values as they are)."""
    out = clip(injection, -tau, tau) * surface
    if max_attacked < out.shape[-1]:
        over = np.count_nonzero(out, axis=-1) > max_attacked
        if over.any():
            out[over] = bound_injection(out[over], tau, surface, max_attacked)
    return out


# ------------------------------------------------------------------ specs

ATTACKERS: dict[str, type[Attacker]] = {
    "none": NoAttack,
    "constant": ConstantAttack,
    "random": RandomAttack,
    "switching": SwitchingAttack,
    "hopping": HoppingAttack,
    "ramp": RampAttack,
    "bias": RandomBiasAttack,
    "piecewise": PiecewiseAttack,
    "multiplex": MultiplexedAttack,
    "alternate": AlternatingAttack,
    "seesaw": SeesawAttack,
    "flip": FlipAttack,
}

DEFENDERS: dict[str, Callable[[str], Defender]] = {
    "equal": EqualWeights,
    "inverse_variance": InverseVariance,
    "kalman": KalmanFilter,
    "median": MedianFusion,
    "kalman_gated": lambda name: KalmanFilter(name, gated=True),
    "oracle": Oracle,
    "spacing_rate_gated": SpacingRateGated,
    "static": StaticSensor,  # needs a sensor: static:camera
    "inverse_variance_feedback": lambda name: WithSpacingFeedback(name, InverseVariance(name)),
    "oracle_feedback": lambda name: WithSpacingFeedback(name, Oracle(name)),
}


def validate_spec(spec: str, role: str) -> tuple[str, tuple[str, ...] | None]:
    """Parse ``kind[:sensor+sensor]`` for ``role``; raise ValueError naming the valid choices."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"a {role} spec must be a non-empty string, got {spec!r}")
    kind, _, target = spec.partition(":")
    table = ATTACKERS if role == "attacker" else DEFENDERS
    if kind not in table:
        raise ValueError(f"unknown {role} {kind!r}; valid {role}s: {sorted(table)}")
    if kind == "static" and not target:
        raise ValueError(f"defender 'static' needs one sensor, e.g. static:camera; valid sensors: {list(SENSORS)}")
    if not target:
        return kind, None
    if role != "attacker" and kind != "static":
        raise ValueError(f"defender {spec!r} takes no sensor target")
    sensors = tuple(target.split("+"))
    unknown = [s for s in sensors if s not in SENSORS]
    if unknown:
        raise ValueError(f"{spec!r}: unknown sensor(s) {unknown}; valid sensors: {list(SENSORS)}")
    if kind == "static" and len(sensors) != 1:
        raise ValueError(f"{spec!r}: a static defender puts all weight on one sensor")
    return kind, sensors


def make_player(spec: str, role: str) -> Player:
    kind, target = validate_spec(spec, role)
    if role == "attacker":
        return ATTACKERS[kind](spec, target)
    if kind == "static":
        return StaticSensor(spec, target[0])
    return DEFENDERS[kind](spec)


# ------------------------------------------------------------------ player factories
# Envs, pools and evaluation cells hold factories, not players: each episode gets a fresh player.
# functools.partial, unlike a lambda, pickles (compare's worker processes and Ray get them).


def spec_factory(spec: str, role: str) -> Callable[[], Player]:
    """A factory of the scripted player ``spec`` of ``role``."""
    return functools.partial(make_player, spec, role)


def spec_factories(specs, role: str) -> dict[str, Callable[[], Player]]:
    """``{spec: factory}`` for every spec, in order."""
    return {spec: spec_factory(spec, role) for spec in specs}


def model_factory(model, role: str, name: str = "learned", surface=None, max_attacked: int | None = None) -> Callable[[], Player]:
    """A factory of ``model`` playing ``role`` as ``name`` (an attacker held to its threat model)."""
    return functools.partial(ModelPlayer, model, role, name=name, surface=surface, max_attacked=max_attacked)
