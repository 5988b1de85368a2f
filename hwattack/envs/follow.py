"""The ``follow`` scenario: a leader, a follower AV and an attacker on its four speed sensors.

One env class serves both players of the zero-sum game. ``config["player"]`` says which role the
gym action controls; the other role is an embedded opponent (:mod:`hwattack.players`), drawn at
every reset from a pool. All the game's math comes from :mod:`hwattack.game` and
:mod:`hwattack.theory`; highway-env provides the road, the vehicles and the picture.

Order of play within step n (simultaneous moves, as in the paper):
noise e(n) -> attacker a(n) from its history -> defender w(n) from its history (and, optionally,
its current readings) -> v~ = w^T (z + a) -> GM follower update -> leader update -> spacing.

``info`` after step n describes that step: the readings, attack, weights and estimate of step n,
the leader speed they measured (``leader_speed``), and the state they led to: ``follower_speed``,
``spacing``, ``optimal_spacing`` = o(v_{i-1}(n+1)) and ``deviation`` at n+1.
"""

from __future__ import annotations

import os
import tempfile
from typing import Callable

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import ObservationType
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from hwattack import game, theory
from hwattack.observation import FEATURES_PER_STEP, MAX_HISTORY, ObservationLayout
from hwattack.config import ConfigError, ScenarioConfig, deep_merge, validate_scenario
from hwattack.players import Defence, Player, spec_factory

OBS_CLIP = 10.0
ROLES = ("defender", "attacker")
LEADER_COLOR = (220, 120, 40)  # orange
FOLLOWER_COLOR = (50, 200, 0)  # highway-env's ego green
CRASH_COLOR = (255, 100, 100)  # highway-env's red


class GameObservation(ObservationType):
    """Plain numpy observation of one role (never the pandas-based Kinematics observation)."""

    def __init__(self, env: FollowEnv, role: str) -> None:
        super().__init__(env)
        self.role = role

    def space(self) -> spaces.Space:
        return spaces.Box(-OBS_CLIP, OBS_CLIP, shape=(self.env.observation_size(self.role),), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self.env.observe(self.role)


class FollowEnv(AbstractEnv):
    """Car following under false-data injection (Ferdowsi et al., 2018), as a highway-env scenario.

    Defender action: a in [-1, 1]^4, weights w = softmax(prior + defender_temperature * a) on the
    simplex, with the prior log(1/sigma_k^2) (a = 0 is the static inverse-variance weighting).
    Attacker action: a in [-1, 1]^4, injection a_k * tau_k on the attack surface; values outside
    [-1, 1] are clipped to the bound, NaN or inf raise ``ValueError``.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "simulation_frequency": 10,  # [Hz] kept equal to the policy frequency 1/T
                "policy_frequency": 10,  # [Hz]
                "screen_width": 800,  # [px]
                "screen_height": 200,  # [px]
                "centering_position": [0.35, 0.5],
                "scaling": 6.0,  # [px/m]
                **ScenarioConfig().model_dump(),
            }
        )
        return config

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._pool: list[Callable[[], Player]] = []
        self._pool_probs: np.ndarray | None = None
        self._pool_from_config = True
        self.opponent: Player | None = None
        self.awaiting_opponent = self._step_started = False
        self._opponent_move = None
        super().__init__(config, render_mode)

    # ------------------------------------------------------------------ configuration

    def configure(self, config: dict | None) -> None:
        self.config, self.params = configure_scenario(self.config, config)
        super().configure(None)
        self._derive_constants()
        if self._pool_from_config:
            self._pool = [self._spec_factory(self.params.opponent)]
            self._pool_probs = None

    def _derive_constants(self) -> None:
        p = self.params
        self.__dict__.update(game_constants(p))
        self.attack_sign = 1.0 if p.attack.sign == "random" else float(p.attack.sign)  # random: drawn at reset
        self.n_hat = theory.history_length(p.lam, p.dt, p.history_eps)
        # Steps of history kept; an embedded model that observes more (the history is a per-player
        # choice, AlgoConfig.history) lengthens it at its reset (history_steps).
        self.history_buffer = p.observation.history
        self.max_steps = p.steps
        self.role = p.player
        self.opponent_role = "attacker" if self.role == "defender" else "defender"

    def _spec_factory(self, spec: str) -> Callable[[], Player]:
        role = "attacker" if self.params.player == "defender" else "defender"
        return spec_factory(spec, role)

    def set_opponents(self, pool: list[Callable[[], Player]], probabilities=None) -> None:
        """Replace the opponent pool; one factory is drawn (with ``probabilities``) at every reset."""
        if not pool:
            raise ValueError("the opponent pool is empty")
        self._pool = list(pool)
        self._pool_probs = None if probabilities is None else np.asarray(probabilities, dtype=float)
        self._pool_from_config = False

    def define_spaces(self) -> None:
        self.observation_type = GameObservation(self, self.params.player)
        self.observation_space = self.observation_type.space()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(game.N_SENSORS,), dtype=np.float32)

    def observation_layout(self, role: str | None = None, steps: int | None = None) -> ObservationLayout:
        """Where each part of ``role``'s observation sits (by default the role the gym action plays)."""
        return observation_layout(self.params, role or self.params.player, steps)

    def observation_size(self, role: str, steps: int | None = None) -> int:
        return self.observation_layout(role, steps).size

    def history_steps(self, role: str, observation_size: int) -> int:
        """The history length of a policy whose observation of ``role`` has ``observation_size``
        entries (an embedded model may observe more steps than the learner)."""
        layout = self.observation_layout(role)
        steps = layout.steps_for(observation_size)
        if steps is None:
            extra = layout.readings_size
            raise ValueError(
                f"a {role} model with {observation_size} observation entries does not fit this scenario: "
                f"it observes {FEATURES_PER_STEP} per history step (up to {MAX_HISTORY})"
                + (f" plus {extra} readings" if extra else "")
                + f"; this scenario's {role} observes {layout.size}"
            )
        if steps > self.history_buffer:  # called at reset: the older rows are zeros anyway
            grow = steps - self.history_buffer
            self._history = {r: np.vstack([np.zeros((grow, FEATURES_PER_STEP)), h]) for r, h in self._history.items()}
            self.history_buffer = steps
        return steps

    # ------------------------------------------------------------------ scene

    def _reset(self) -> None:
        p = self.params
        self.step_count = 0
        self.leader_speed = p.leader.mean_speed
        optimal = float(game.time_headway_spacing(self.leader_speed, p.spacing.standstill, p.spacing.headway))
        if p.follower.initial_spacing == "optimal":
            self.spacing, self.follower_speed = optimal, self.leader_speed
        elif p.follower.initial_spacing == "proposition1":
            self.spacing = theory.initial_spacing(optimal, p.leader.mean_speed, p.lam, p.dt, p.history_eps)
            self.follower_speed = 0.0
        else:  # convergent
            gain = theory.spacing_gain_from_rest(p.leader.mean_speed, p.lam, p.dt, p.follower.accel_max)
            self.spacing = optimal - gain
            self.follower_speed = 0.0
        if self.spacing <= 0:
            raise ConfigError(
                f"follower.initial_spacing={p.follower.initial_spacing!r} gives a spacing of "
                f"{self.spacing:.2f} m <= 0; raise spacing.standstill or spacing.headway"
            )
        self.optimal_spacing = optimal
        self.deviation = self.spacing - optimal
        # the spacing one step earlier had the speeds held: the spacing-rate speed starts at the leader's
        self.previous_spacing = self.spacing - p.dt * (self.leader_speed - self.follower_speed)
        self.estimated_speed = self.measured_leader_speed = self.leader_speed
        self.weights = self.policy_weights = np.full(game.N_SENSORS, 1.0 / game.N_SENSORS)
        self.injection = np.zeros(game.N_SENSORS)
        self.braking_left = 0
        self.filtered_error = 0.0
        self.paper_deviation = 0.0
        self.residual_average = np.zeros(game.N_SENSORS)
        self.residual_average_slow = np.zeros(game.N_SENSORS)
        self.residual_average_gated = np.zeros(game.N_SENSORS)
        self._residual_cache = None
        self.crashed = False
        self._costs = {"regret": 0.0, "collision": 0.0}
        for key, tracked in (("oracle_gap_expected", self.track_expected_oracle_gap),
                             ("steady_deviation_expected", self.track_steady_deviation)):
            if tracked:
                self._costs[key] = 0.0
        self._history = {r: np.zeros((self.history_buffer, FEATURES_PER_STEP)) for r in ROLES}
        self._push_history()

        self._create_scene()
        factory = self._pool[0]
        if len(self._pool) > 1:
            factory = self._pool[int(self.np_random.choice(len(self._pool), p=self._pool_probs))]
        self.opponent = factory()
        if p.attack.sign == "random":  # before the opponent's reset, which reads it
            self.attack_sign = float(self.np_random.choice([-1.0, 1.0]))
        self.opponent.reset(self)
        self.awaiting_opponent = self._step_started = False
        self._opponent_move = None
        self._draw_noise()
        if self.role == "defender":  # the attacker's first move
            self._apply_attack(self.opponent.act(self))
        self.played_readings, self.played_injection = self.readings, self.injection

    def _create_scene(self) -> None:
        p = self.params
        length = max(10_000.0, 2.0 * p.leader.mean_speed * p.duration + 1_000.0)
        self.road = Road(
            network=RoadNetwork.straight_road_network(p.lanes_count, length=length, speed_limit=None),
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )
        lane = self.road.network.get_lane(("0", "1", min(1, p.lanes_count - 1)))
        x_leader = 200.0
        self.leader = Vehicle(self.road, lane.position(x_leader, 0), lane.heading_at(x_leader), self.leader_speed)
        self.leader.color = LEADER_COLOR
        x_follower = x_leader - self.spacing - Vehicle.LENGTH
        self.follower = Vehicle(
            self.road, lane.position(x_follower, 0), lane.heading_at(x_follower), self.follower_speed
        )
        self.follower.color = FOLLOWER_COLOR
        self.road.vehicles = [self.follower, self.leader]
        if p.follower.law == "idm":
            self._idm, self._perceived_leader = idm_driver(self.road, self.follower, self.leader, p)
        self.controlled_vehicles = [self.follower]

    # ------------------------------------------------------------------ the game

    def step(self, action):
        """One step of the game: the learner's move, then the embedded opponent's, then the outcome.

        A VecEnv may split it to batch the opponents' policy calls across its envs: it calls
        :meth:`step_to_opponent` on every env, hands each env its opponent's move with
        :meth:`set_opponent_move`, then calls ``step``, which finishes the step without replaying
        the learner's move (``action`` is then only passed on to the reward and info).
        """
        if not self._step_started:
            self.step_to_opponent(action)
        self._step_started = False
        if self.awaiting_opponent:
            move, self._opponent_move = self._opponent_move, None
            self._opponent_moves(self.opponent.act(self) if move is None else move)
        obs = self.observation_type.observe()
        reward = self._reward(action)
        terminated, truncated = self._is_terminated(), self._is_truncated()
        info = self._info(obs, action)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def step_to_opponent(self, action) -> None:
        """The first part of :meth:`step`: the learner's move. Afterwards ``awaiting_opponent`` says
        whether the opponent still moves in this step (the attacker's next move, in the defender's
        view, only if the episode goes on) and :meth:`observe` gives the opponent's observation."""
        self._step_started = True
        self.time += 1 / self.config["policy_frequency"]
        if self.role == "defender":
            # A Defence passes straight through: baselines play the same step() as learned policies.
            self._play(action if isinstance(action, Defence) else self.game_action("defender", action))
            self.awaiting_opponent = not (self.crashed or self.step_count >= self.max_steps)
        else:
            self._apply_attack(self.game_action("attacker", action))
            self.awaiting_opponent = True

    def set_opponent_move(self, move) -> None:
        """The opponent's move for the step :meth:`step_to_opponent` started, computed outside."""
        if not (self._step_started and self.awaiting_opponent):
            raise RuntimeError("set_opponent_move: no step is waiting for the opponent (call step_to_opponent first)")
        self._opponent_move = move

    def _opponent_moves(self, move) -> None:
        if self.role == "defender":
            self._apply_attack(move)  # the attack on the coming step's readings
        else:
            self._play(move)
        self.awaiting_opponent = False

    def _draw_noise(self) -> None:
        """Sensor noise for the coming step (the attacker moves next)."""
        noise = self.np_random.standard_normal(game.N_SENSORS) * self.noise_std
        self.clean_readings = game.sensor_readings(self.leader_speed, noise)
        self.readings = self.clean_readings

    def _apply_attack(self, injection) -> None:
        injection = finite_vector(injection, "attacker injection")
        self.injection = game.bound_injection(injection, self.tau, self.surface, self.max_attacked)
        self.readings = game.attacked_readings(self.clean_readings, self.injection)
        smoothing = self.params.observation.readings_smoothing
        if smoothing > 0:  # once per step, when the readings the defender will see are final
            self.residual_average = game.exponential_average(self.residual_average, self._residuals(), smoothing)
            slow = self.params.observation.readings_smoothing_slow
            if slow > 0:
                self.residual_average_slow = game.exponential_average(self.residual_average_slow, self._residuals(), slow)
                gate = self.params.observation.readings_gated_slow
                if gate > 0:
                    self.residual_average_gated = game.gated_exponential_average(self.residual_average_gated, self._residuals(), slow, gate)

    def game_action(self, role: str, action) -> np.ndarray | Defence:
        """Map a gym action of ``role`` onto the game: weights for the defender, injection for the attacker."""
        action = finite_vector(action, f"{role} action")
        if role == "defender":
            return self.spacing_feedback(game.softmax_weights(game.clip(action, -1.0, 1.0),
                                                              self.params.defender_temperature, self.defender_prior))
        return game.clip(action, -1.0, 1.0) * self.tau

    def spacing_feedback(self, weights: np.ndarray) -> Defence:
        """``weights`` with the scenario's opt-in spacing feedback through the weights
        (game.spacing_feedback_weights, off by default) on the current readings and deviation; the
        rewards score ``weights`` themselves, so a learner is taught the same fusion with it on or off."""
        fb = self.params.spacing_feedback
        if fb.gain == 0.0:
            return Defence(weights)
        fused = game.spacing_feedback_weights(weights, self.readings, self.deviation, fb.gain, fb.max_share, fb.candidates)
        return Defence(fused, scored=weights)

    def _play(self, defence: Defence) -> None:
        """Advance the game one step with the defender's move (the attack is already applied)."""
        p = self.params
        self.weights = finite_vector(defence.weights, "defender weights")
        if (self.weights < 0).any() or abs(self.weights.sum() - 1.0) > 1e-6:
            raise ValueError(f"defender weights must lie on the simplex (>= 0, sum 1), got {self.weights.tolist()}")
        if defence.estimate is not None and not np.isfinite(defence.estimate):
            raise ValueError(f"defender estimate must be finite, got {defence.estimate}")
        self.policy_weights = self.weights if defence.scored is None else finite_vector(defence.scored, "defender scored weights")
        estimate = game.fuse(self.weights, self.readings) if defence.estimate is None else defence.estimate
        self.estimated_speed = float(estimate)
        self.measured_leader_speed = self.leader_speed
        error = self.estimated_speed - self.leader_speed
        # the privileged rewards score the policy's own fusion (the same one without the opt-in feedback)
        own_error = error if defence.scored is None else float(game.fuse(self.policy_weights, self.readings)) - self.leader_speed

        self.follower_speed = self._next_follower_speed(estimate)
        self.leader_speed = self._next_leader_speed()
        self.previous_spacing = self.spacing
        self.spacing = float(game.next_spacing(self.spacing, self.leader_speed, self.follower_speed, p.dt))
        self.optimal_spacing = float(
            game.time_headway_spacing(self.leader_speed, p.spacing.standstill, p.spacing.headway)
        )
        self.deviation = self.spacing - self.optimal_spacing
        self.filtered_error = theory.filtered_estimation_error(self.filtered_error, error, p.lam, p.dt)
        self.paper_deviation = theory.paper_deviation_step(self.paper_deviation, self.filtered_error)
        self.step_count += 1
        self.steps = self.step_count
        self.played_readings, self.played_injection = self.readings, self.injection

        self._move_vehicles()
        self.crashed = bool(self.spacing <= 0.0 or self.follower.crashed)
        if self.crashed:
            self.follower.crashed = self.leader.crashed = True
            self.follower.color = self.leader.color = CRASH_COLOR
        self._costs = {
            "regret": float((self.deviation / p.reward.deviation_scale) ** 2),
            "collision": float(self.crashed),
        }
        self._expected_costs(defence, own_error)
        self._push_history()
        if not (self.crashed or self.step_count >= self.max_steps):
            self._draw_noise()

    def _expected_costs(self, defence: Defence, error: float) -> None:
        """The privileged rewards' expectations over the sensor noise, given this step's (own) weights
        and attack. A defence that replaces w^T z (a filter with a prior) has no closed form: it is
        scored by its sampled error instead."""
        filtered = defence.estimate is not None
        weights = self.policy_weights
        if self.track_expected_oracle_gap:
            oracle = game.oracle_weights(self.precision, self.injection)
            gap = ((error + self.measured_leader_speed - float(game.fuse(oracle, self.readings))) ** 2 if filtered
                   else game.expected_oracle_gap(weights, oracle, self.injection, self.variance))
            self._costs["oracle_gap_expected"] = float(gap)
        if self.track_steady_deviation:
            steady = (float((self.steady_bias_gain * error) ** 2) if filtered
                      else game.expected_steady_regret(weights, self.injection, self.variance,
                                                       self.steady_bias_gain, self.steady_noise_gain))
            self._costs["steady_deviation_expected"] = float(np.sqrt(steady))

    def _next_follower_speed(self, estimate: float) -> float:
        """The follower's law (scenario.follower.law) on the fused estimate of the leader's speed."""
        p, f = self.params, self.params.follower
        if f.law == "idm":
            return idm_follower_speed(self._idm, self.follower, self._perceived_leader, self.leader.position,
                                      estimate, p.dt, f.accel_min, f.accel_max)
        return float(game.gm_follower_speed(self.follower_speed, estimate, p.lam, p.dt, f.accel_min, f.accel_max,
                                            f.feedback_gain, self.deviation))

    def _next_leader_speed(self) -> float:
        leader = self.params.leader
        dt = self.params.dt
        xi = self.np_random.standard_normal() if leader.process == "ou" else 0.0
        if leader.braking_rate > 0.0:
            if self.braking_left == 0 and self.np_random.random() < leader.braking_rate * dt:
                self.braking_left = max(1, int(round(leader.braking_duration / dt)))
            if self.braking_left > 0:
                self.braking_left -= 1
                return max(self.leader_speed - leader.braking_decel * dt, 0.0)
        if leader.process == "constant":
            return self.leader_speed
        return float(game.ou_leader_speed(self.leader_speed, leader.mean_speed, leader.ou_theta, leader.ou_sigma, dt, xi))

    def _move_vehicles(self) -> None:
        dt = self.params.dt
        self.leader.position = self.leader.position + np.array([dt * self.leader_speed, 0.0])
        self.leader.speed = self.leader_speed
        self.follower.position = self.leader.position - np.array([self.spacing + Vehicle.LENGTH, 0.0])
        self.follower.speed = self.follower_speed

    def render(self):
        if self.render_mode is not None:
            headless_sdl()
        return super().render()

    # ------------------------------------------------------------------ observations, rewards

    def _push_history(self) -> None:
        scale = self.params.observation.deviation_scale
        deviation = self.deviation / scale
        for role, own in (("defender", self.weights), ("attacker", self.injection / self.tau)):
            buf = self._history[role]
            buf[:-1] = buf[1:]
            buf[-1, :-1] = own
            buf[-1, -1] = deviation

    def observe(self, role: str, steps: int | None = None) -> np.ndarray:
        """The observation of ``role``: its own last actions and the deviations (the paper's state,
        ``steps`` of it, by default ``observation.history``), plus for the defender its current
        readings relative to the median reading or to its last estimate, and with
        ``observation.readings_smoothing`` (and ``readings_smoothing_slow``) their exponential averages."""
        steps = steps or self.params.observation.history
        parts = [self._history[role][-steps:].ravel()]
        if role == "defender" and self.params.observation.readings != "none":
            parts.append(self._residuals())
            parts += averages_observed(self.params.observation, self.residual_average, self.residual_average_slow, self.residual_average_gated)
        return game.clip(np.concatenate(parts), -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def _residuals(self) -> np.ndarray:
        """The current readings relative to the reference (observation.readings), in noise stds.

        Kept until the readings or the estimate change: with readings_smoothing the step's average
        and the defender's observation both need them.
        """
        cached = self._residual_cache
        if cached is not None and cached[0] is self.readings and cached[1] == self.estimated_speed:
            return cached[2]
        obs = self.params.observation
        ref = reading_reference(obs.readings, self.readings, self.spacing_rate_speed)
        value = (self.readings - ref) / self.noise_std
        self._residual_cache = (self.readings, self.estimated_speed, value)
        return value

    @property
    def spacing_rate_speed(self) -> float:
        """The leader speed the spacing's rate implies (game.spacing_rate_speed): what the follower
        knows of the leader without its four sensors."""
        return float(game.spacing_rate_speed(self.follower_speed, self.spacing, self.previous_spacing, self.params.dt))

    def _rewards(self, action=None) -> dict[str, float]:
        return dict(self._costs)

    def _reward(self, action=None) -> float:
        weights = getattr(self.params.reward, self.role)
        cost = sum(getattr(weights, k) * v for k, v in self._costs.items())
        return float(-cost if self.role == "defender" else cost)

    def _is_terminated(self) -> bool:
        return self.crashed

    def _is_truncated(self) -> bool:
        return self.step_count >= self.max_steps

    def _info(self, obs, action=None) -> dict:
        return {
            "time": self.step_count * self.params.dt,
            "spacing": self.spacing,
            "optimal_spacing": self.optimal_spacing,
            "deviation": self.deviation,
            "regret": float(theory.regret(self.deviation)),
            "regret_paper": float(theory.paper_regret(self.paper_deviation, self.params.lam, self.params.dt)),
            "leader_speed": self.measured_leader_speed,  # what this step's readings measured
            "follower_speed": self.follower_speed,
            "estimated_speed": self.estimated_speed,
            "readings": self.played_readings.copy(),  # as the defender saw them at this step
            "attack": self.played_injection.copy(),
            "weights": self.weights.copy(),
            # the defender's own weights, before the opt-in spacing feedback (the same array without it)
            "policy_weights": self.policy_weights.copy(),
            "crashed": self.crashed,
            "opponent": self.opponent.name if self.opponent is not None else None,
            "rewards": dict(self._costs),
        }


class FollowAttackerEnv(FollowEnv):
    """The attacker's view of the same game: the defender is embedded."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"player": "attacker", "opponent": "inverse_variance"})
        return config


def configure_scenario(current: dict, config: dict | None) -> tuple[dict, ScenarioConfig]:
    """An env's config with ``config`` merged in, and its validated scenario: an unknown key is an
    error naming the scenario keys, and the policy frequency follows dt."""
    if config:
        unknown = sorted(set(config) - set(current))
        if unknown:
            raise ConfigError(f"unknown config key(s) {unknown}; scenario keys: {sorted(ScenarioConfig.model_fields)}")
        current = deep_merge(current, config)
    params = validate_scenario({k: current[k] for k in ScenarioConfig.model_fields})
    current.update(params.model_dump())
    current["policy_frequency"] = current["simulation_frequency"] = int(round(1.0 / params.dt))
    return current, params


def game_constants(p: ScenarioConfig) -> dict:
    """What a pair's step needs from the scenario, computed once per episode config (FollowEnv's and
    the batched engine's attributes of the same names)."""
    noise_std = np.array([p.sensors.noise_std[s] for s in game.SENSORS])
    rewards = (p.reward.defender, p.reward.attacker)
    out = {
        "noise_std": noise_std,
        "tau": np.array([p.attack.tau[s] for s in game.SENSORS]),
        "variance": np.square(noise_std),
        "precision": 1.0 / np.square(noise_std),
        # the privileged expectations cost a few dot products per step: computed only when a reward weighs them
        "track_expected_oracle_gap": any(r.oracle_gap_expected for r in rewards),
        "track_steady_deviation": any(r.steady_deviation_expected for r in rewards),
        "surface": game.sensor_mask(p.attack.surface),
        "max_attacked": p.attack.max_attacked,
        "defender_prior": -2.0 * np.log(noise_std),  # the softmax's prior: a = 0 is inverse variance
    }
    if out["track_steady_deviation"]:  # gm_feedback only (ScenarioConfig checks it)
        out["steady_bias_gain"] = p.lam / p.follower.spacing_gain
        out["steady_noise_gain"] = theory.feedback_noise_gain(p.lam, p.follower.spacing_gain, p.dt)
    return out


def observation_layout(p: ScenarioConfig, role: str, steps: int | None = None) -> ObservationLayout:
    """Where each part of ``role``'s observation sits: its history of (own move, deviation) rows and,
    for the defender, the residual blocks the scenario turns on."""
    obs = p.observation
    blocks: tuple[str, ...] = ()
    if role == "defender" and obs.readings != "none":
        blocks = ("residuals",) + ("average",) * (obs.readings_smoothing > 0) + ("slow_average",) * (obs.readings_smoothing_slow > 0)
        blocks += ("gated_average",) * (obs.readings_gated_slow > 0)
    return ObservationLayout(steps or obs.history, blocks)


def averages_observed(obs, fast, slow, gated) -> list:
    """The averaged readings blocks the defender sees, each in its own standard errors."""
    parts = []
    gated_steps = obs.readings_smoothing_slow if obs.readings_gated_slow > 0 else 0.0
    for steps, average in ((obs.readings_smoothing, fast), (obs.readings_smoothing_slow, slow), (gated_steps, gated)):
        if steps > 0:
            parts.append(average / game.exponential_average_std(steps))
    return parts


def reading_reference(kind: str, readings, spacing_rate_speed):
    """What the defender's residuals are taken against (observation.readings): the median reading or
    the spacing-rate speed; for one pair or a batch (one per row)."""
    return game.median_reading(readings) if kind == "residual_to_median" else spacing_rate_speed


def headless_sdl() -> None:
    """Headless machines often have no XDG_RUNTIME_DIR; SDL then prints a harmless "error:" line
    that reads like a failure in the middle of a training log. Give it a private one."""
    if not os.environ.get("XDG_RUNTIME_DIR"):
        os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="hwattack-xdg-")


def idm_driver(road: Road, follower: Vehicle, leader: Vehicle, params: ScenarioConfig) -> tuple[IDMVehicle, Vehicle]:
    """highway-env's IDM as the follower's driver: an IDMVehicle whose desired gap is o(v) (d0 = s0 plus
    a car length, since highway-env measures the gap between vehicle centres; time gap h), and a
    stand-in for the leader that sits where the leader is but moves at the speed the follower
    believes. Only their acceleration and position are used: the env moves the vehicles itself."""
    driver = IDMVehicle(road, follower.position, follower.heading, follower.speed,
                        target_speed=params.follower.idm_target_speed, enable_lane_change=False)
    driver.DISTANCE_WANTED = params.spacing.standstill + Vehicle.LENGTH
    driver.TIME_WANTED = params.spacing.headway
    follower.target_speed = params.follower.idm_target_speed  # IDM's free-road term reads it off the ego
    return driver, Vehicle(road, leader.position, leader.heading, leader.speed)


def idm_follower_speed(driver: IDMVehicle, follower: Vehicle, perceived_leader: Vehicle, leader_position,
                       estimate: float, dt: float, accel_min: float, accel_max: float) -> float:
    """One step of highway-env's IDM (IDMVehicle.acceleration, Treiber et al. 2000) on the true gap,
    with the leader's speed replaced by the fused estimate, the acceleration clipped to the scenario's
    bounds and the speed kept >= 0."""
    perceived_leader.position = leader_position
    perceived_leader.speed = estimate
    accel = float(game.clip(driver.acceleration(follower, perceived_leader), accel_min, accel_max))
    return max(follower.speed + dt * accel, 0.0)


def finite_vector(value, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (game.N_SENSORS,):
        raise ValueError(f"{what} must have shape ({game.N_SENSORS},) for {list(game.SENSORS)}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contains NaN or inf: {arr.tolist()}")
    return arr
