"""Many pairs of the game stepped at once: the platoon's engine.

:class:`BatchedPairs` holds B follow pairs as arrays (speeds (B,), readings (B, 4), histories
(B, H, 5), ...) and steps them all with one call of each :mod:`hwattack.game` / :mod:`hwattack.theory`
function, which broadcast. A pair's leader is either the leader's own process (Ornstein-Uhlenbeck,
braking) or the follower of another pair (``predecessors``): a platoon is a chain of pairs, and
several platoons are one batch. Per pair it keeps what FollowEnv keeps per env: its random
generator (seeded as gymnasium seeds an env), its embedded opponent, its pool.

It is FollowEnv's step written for arrays: the same order of play, the same random draws per pair,
the same observation, rewards and info, so that a pair of the batch plays the FollowEnv episode of
the same seed step for step (tests/test_platoon.py checks it); FollowEnv stays the env of gym.make,
the picture and the pair's recordings. Scripted and learned players act on a :class:`PairView`,
which shows them a pair as they see a FollowEnv. Not batched: the ``idm`` law (it calls highway-env's
vehicle code per vehicle) and the opt-in spacing feedback through the weights.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from gymnasium.utils import seeding

from hwattack import game, theory
from hwattack.config import ConfigError, ScenarioConfig
from hwattack.envs.follow import (OBS_CLIP, averages_observed, finite_vector as _finite, game_constants, observation_layout,
                                  reading_reference)
from hwattack.observation import FEATURES_PER_STEP, ObservationLayout
from hwattack.players import Defence, ModelPlayer, NoAttack, Player, spec_factory

ROLES = ("defender", "attacker")
#: FollowEnv._info's keys, in its order.
INFO_KEYS = ("time", "spacing", "optimal_spacing", "deviation", "regret", "regret_paper", "leader_speed", "follower_speed",
             "estimated_speed", "readings", "attack", "weights", "policy_weights", "crashed", "opponent", "rewards")
#: What training reads of a step's infos (callbacks/game_metrics.py, the platoon attacker's view): a
#: training batch builds only these: the full infos took an eighth to a fifth of its step.
TRAINING_INFO_KEYS = ("deviation", "regret", "crashed")


def batchable(params: ScenarioConfig) -> bool:
    """Whether the batched engine plays ``params`` (see :func:`check_batchable`)."""
    return params.follower.law != "idm" and params.spacing_feedback.gain == 0


def check_batchable(params: ScenarioConfig) -> None:
    """What the batched engine does not play, as one line."""
    if params.follower.law == "idm":
        raise ConfigError("follower.law 'idm' is not batched (it calls highway-env's IDM per vehicle): a platoon "
                          "drives with gm or gm_feedback")
    if params.spacing_feedback.gain > 0:
        raise ConfigError("scenario.spacing_feedback (the opt-in feedback through the weights) is not batched: a "
                          "platoon plays it off (gain 0)")


class BatchedPairs:
    """B pairs of one scenario and one learner role (``config["player"]``), stepped together.

    ``predecessors[i]`` is the pair whose follower is pair i's leader, or -1 for the leader's own
    process; predecessors come before the pairs they lead (a platoon's pairs front to back)."""

    def __init__(self, params: ScenarioConfig, predecessors: list[int], role: str = "defender"):
        check_batchable(params)
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.params, self.role = params, role
        self.step_info_keys = INFO_KEYS  # what step's infos hold (make_role_env: TRAINING_INFO_KEYS)
        self.opponent_role = "attacker" if role == "defender" else "defender"
        self.predecessors = np.asarray(predecessors, dtype=int)
        if any(p >= i for i, p in enumerate(self.predecessors)):
            raise ValueError("a pair's predecessor must come before it")
        self.size = b = len(self.predecessors)
        self.roots = self.predecessors < 0
        self._every = np.arange(b)
        self._root_list = np.flatnonzero(self.roots).tolist()  # Python ints: the per-pair loops index lists
        self._chained, self._chained_leaders = ~self.roots, self.predecessors[~self.roots]
        p = params
        self.__dict__.update(game_constants(p))
        self.history_buffer = p.observation.history
        self.max_steps = p.steps
        self.layout = {r: self._layout(r) for r in ROLES}
        self.generators = [seeding.np_random(None)[0] for _ in range(b)]
        self.pools: list[list[Callable[[], Player]]] = [[spec_factory(p.opponent if role == "defender" else "inverse_variance",
                                                                      self.opponent_role)] for _ in range(b)]
        self.pool_probs: list = [None] * b
        self.opponents: list[Player | None] = [None] * b
        self._learned_opponent = [False] * b  # isinstance(opponent, ModelPlayer) at each draw, not per step (an ABC check)
        self._idle_opponent = np.zeros(b, dtype=bool)  # a NoAttack opponent: its move is zeros, not called per step
        self.attack_sign = np.full(b, 1.0 if p.attack.sign == "random" else float(p.attack.sign))
        self.views = [PairView(self, i) for i in range(b)]
        self._allocate()

    def _layout(self, role: str, steps: int | None = None) -> ObservationLayout:
        return observation_layout(self.params, role, steps)

    def _allocate(self) -> None:
        b, n = self.size, game.N_SENSORS
        zeros = lambda *shape: np.zeros((b, *shape))  # noqa: E731
        self.step_count = np.zeros(b, dtype=int)
        self.leader_speed, self.follower_speed, self.spacing, self.previous_spacing = zeros(), zeros(), zeros(), zeros()
        self.optimal_spacing, self.deviation, self.estimated_speed, self.measured_leader_speed = zeros(), zeros(), zeros(), zeros()
        self.weights, self.injection, self.clean_readings, self.readings = zeros(n), zeros(n), zeros(n), zeros(n)
        self.played_readings, self.played_injection = zeros(n), zeros(n)
        self.residual_average, self.residual_average_slow, self.residual_average_gated = zeros(n), zeros(n), zeros(n)
        self.braking_left = np.zeros(b, dtype=int)
        self.leader_position = zeros()  # [m] along the road, from the leader's start
        self.filtered_error, self.paper_deviation = zeros(), zeros()
        self.crashed = np.zeros(b, dtype=bool)
        self.retired = np.zeros(b, dtype=bool)  # pairs out of play until their next reset (retire)
        self._no_filter = np.zeros(b, dtype=bool)
        self._residual_cache = None
        self.costs: dict[str, np.ndarray] = {"regret": zeros(), "collision": zeros()}
        if self.track_expected_oracle_gap:
            self.costs["oracle_gap_expected"] = zeros()
        if self.track_steady_deviation:
            self.costs["steady_deviation_expected"] = zeros()
        self.history = {r: np.zeros((b, self.history_buffer, FEATURES_PER_STEP)) for r in ROLES}
        weights = getattr(self.params.reward, self.role)  # the learner's reward terms; a zero-weight one adds exactly nothing
        self._reward_terms = [(w, k) for k in self.costs if (w := getattr(weights, k)) != 0]

    # ------------------------------------------------------------------ opponents and resets

    def set_opponents(self, i: int, pool: list[Callable[[], Player]], probabilities=None) -> None:
        if not pool:
            raise ValueError("the opponent pool is empty")
        self.pools[i] = list(pool)
        self.pool_probs[i] = None if probabilities is None else np.asarray(probabilities, dtype=float)

    def history_steps(self, role: str, observation_size: int) -> int:
        steps = self.layout[role].steps_for(observation_size)
        if steps is None:
            raise ValueError(f"a {role} model with {observation_size} observation entries does not fit this scenario; "
                             f"its {role} observes {self.layout[role].size}")
        if steps > self.history_buffer:
            grow = steps - self.history_buffer
            self.history = {r: np.concatenate([np.zeros((self.size, grow, FEATURES_PER_STEP)), h], axis=1) for r, h in self.history.items()}
            self.history_buffer = steps
        return steps

    def reset(self, indices, seeds=None) -> None:
        """Reset the pairs ``indices`` (predecessors first), seeding each one's generator with its
        seed when given, as FollowEnv.reset(seed=...) does."""
        p = self.params
        indices = list(indices)
        seeds = [None] * len(indices) if seeds is None else list(seeds)
        idx = np.asarray(indices, dtype=int)
        speed = p.leader.mean_speed
        optimal = float(game.time_headway_spacing(speed, p.spacing.standstill, p.spacing.headway))
        if p.follower.initial_spacing != "optimal" and not self.roots[idx].all():
            raise ConfigError("a platoon starts at o(v) and speed nu: follower.initial_spacing must be 'optimal'")
        for i, seed in zip(indices, seeds):
            if seed is not None:
                self.generators[i] = seeding.np_random(int(seed))[0]
            if p.follower.initial_spacing == "optimal":
                spacing, follower = optimal, speed
            elif p.follower.initial_spacing == "proposition1":
                spacing, follower = theory.initial_spacing(optimal, speed, p.lam, p.dt, p.history_eps), 0.0
            else:
                spacing, follower = optimal - theory.spacing_gain_from_rest(speed, p.lam, p.dt, p.follower.accel_max), 0.0
            if spacing <= 0:
                raise ConfigError(f"follower.initial_spacing={p.follower.initial_spacing!r} gives a spacing of {spacing:.2f} m <= 0")
            self.spacing[i], self.follower_speed[i] = spacing, follower
        self.step_count[idx] = 0
        self.leader_position[idx] = 0.0
        self.leader_speed[idx] = speed
        self.optimal_spacing[idx] = optimal
        self.deviation[idx] = self.spacing[idx] - optimal
        self.previous_spacing[idx] = self.spacing[idx] - p.dt * (speed - self.follower_speed[idx])  # FollowEnv._reset's
        self.estimated_speed[idx] = self.measured_leader_speed[idx] = speed
        self._residual_cache = None
        self.weights[idx] = 1.0 / game.N_SENSORS
        self.injection[idx] = 0.0
        self.braking_left[idx] = 0
        self.filtered_error[idx] = self.paper_deviation[idx] = 0.0
        self.residual_average[idx] = self.residual_average_slow[idx] = self.residual_average_gated[idx] = 0.0
        self.crashed[idx] = False
        self.retired[idx] = False
        for cost in self.costs.values():
            cost[idx] = 0.0
        for h in self.history.values():
            h[idx] = 0.0
        self._push_history(idx)
        for i in indices:
            rng, pool = self.generators[i], self.pools[i]
            factory = pool[0] if len(pool) == 1 else pool[int(rng.choice(len(pool), p=self.pool_probs[i]))]
            self.opponents[i] = factory()
            self._learned_opponent[i] = isinstance(self.opponents[i], ModelPlayer)
            self._idle_opponent[i] = isinstance(self.opponents[i], NoAttack)
            if p.attack.sign == "random":  # before the opponent's reset, which reads it
                self.attack_sign[i] = float(rng.choice([-1.0, 1.0]))
            self.opponents[i].reset(self.views[i])
        self._draw_noise(idx)
        if self.role == "defender":
            self._apply_attack(idx, self._opponent_moves(idx))
        self.played_readings[idx], self.played_injection[idx] = self.readings[idx], self.injection[idx]

    def retire(self, idx) -> None:
        """Take the pairs ``idx`` out of play until their next reset: they draw no noise and their
        opponents make no move (an evaluation episode that has ended while its batch plays on).
        The batch still steps their state with the learner's moves; nothing of it is meant to count.
        From the next step on: this step's draws are made already."""
        self.retired[idx] = True

    # ------------------------------------------------------------------ the step

    def step(self, moves: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Every pair's learner move (a gym action, or a Defence for the defender), then the embedded
        opponents', then the outcome: (observations (B, d), rewards, terminated, truncated, infos)."""
        every = self._every
        if self.role == "defender":
            self._play(moves)
            live = self._live
            if len(live):
                self._apply_attack(self._rows(live), self._opponent_moves(live))
        else:
            injection = game.clip(_finite_rows(np.array(moves, dtype=float), self.size, "attacker action"), -1.0, 1.0) * self.tau
            self._apply_attack(slice(None), injection)
            self._play(self._opponent_moves(every))
        obs = self.observe(self.role)
        cost = sum((w * self.costs[k] for w, k in self._reward_terms), np.zeros(self.size))
        rewards = -cost if self.role == "defender" else cost
        truncated = self.step_count >= self.max_steps
        return obs, rewards, self.crashed.copy(), truncated, self.infos(self.step_info_keys)

    def _opponent_moves(self, idx: np.ndarray) -> np.ndarray | list | Defence:
        """The embedded opponents' moves for the pairs ``idx``: the attacker's injections, one row
        per pair, or the defender's Defences (a list, or one Defence of every pair's weights when one
        learned model plays them all). Learned ones of one model move in one batched forward; a
        NoAttack's move is zeros (NoAttack.act's), without a call."""
        busy = ~self._idle_opponent[idx] if self.opponent_role == "attacker" else None
        acting = idx if busy is None or busy.all() else idx[busy]
        moves: list = [None] * len(acting)
        groups: dict[tuple, list[int]] = {}
        learned, opponents, views = self._learned_opponent, self.opponents, self.views
        for j, i in enumerate(acting.tolist()):
            if learned[i]:
                groups.setdefault(opponents[i].batch_key, []).append(j)
            else:
                moves[j] = opponents[i].act(views[i])
        for js in groups.values():
            rows = acting[js]
            learned = self._learned_moves([self.opponents[i] for i in rows], rows)
            if len(js) == len(idx) and isinstance(learned, np.ndarray):  # one model at every pair: its moves as they come
                return learned if self.opponent_role == "attacker" else Defence(learned)
            if self.opponent_role == "defender" and isinstance(learned, np.ndarray):
                learned = [Defence(w) for w in learned]
            for j, move in zip(js, learned):
                moves[j] = move
        if self.opponent_role == "defender":
            return moves
        if len(acting) == len(idx):
            return _finite_rows(np.array(moves, dtype=float), len(idx), "attacker injection")
        injection = np.zeros((len(idx), game.N_SENSORS))
        if len(acting):
            injection[busy] = _finite_rows(np.array(moves, dtype=float), len(acting), "attacker injection")
        return injection

    def _learned_moves(self, players: list[ModelPlayer], rows: np.ndarray) -> np.ndarray | list:
        """The moves of learned players of one model (equal batch_key) at the pairs ``rows``, from one
        forward pass: an array, one row per pair (injections, or defender weights), when they all map
        actions alike (ModelPlayer.game_moves); a list of their own game_move otherwise."""
        lead = players[0]
        actions = ModelPlayer.forward_batched(players, self.observe(self.opponent_role, lead.steps, rows))
        if lead.move_key is not None and all(p.move_key == lead.move_key for p in players):
            return lead.game_moves(self, actions)
        return [p.game_move(self.views[i], a) for p, i, a in zip(players, rows, actions)]

    def _draw_noise(self, idx: np.ndarray) -> None:
        noise = np.empty((len(idx), game.N_SENSORS))
        gens = self.generators  # each pair's own stream; out= saves an array per pair
        for row, i in zip(noise, idx.tolist()):
            gens[i].standard_normal(out=row)
        noise *= self.noise_std
        idx = self._rows(idx)
        self.clean_readings[idx] = game.sensor_readings(self.leader_speed[idx], noise)
        self.readings[idx] = self.clean_readings[idx]
        self._residual_cache = None

    def _apply_attack(self, idx: np.ndarray, injection: np.ndarray) -> None:
        self.injection[idx] = game.bound_injection(injection, self.tau, self.surface, self.max_attacked)
        self.readings[idx] = game.attacked_readings(self.clean_readings[idx], self.injection[idx])
        self._residual_cache = None
        obs = self.params.observation
        if obs.readings_smoothing > 0:
            residuals = self._residuals(idx)
            self.residual_average[idx] = game.exponential_average(self.residual_average[idx], residuals, obs.readings_smoothing)
            if obs.readings_smoothing_slow > 0:
                self.residual_average_slow[idx] = game.exponential_average(self.residual_average_slow[idx], residuals, obs.readings_smoothing_slow)
                if obs.readings_gated_slow > 0:
                    self.residual_average_gated[idx] = game.gated_exponential_average(
                        self.residual_average_gated[idx], residuals, obs.readings_smoothing_slow, obs.readings_gated_slow)

    def _play(self, moves: list) -> None:
        p, f = self.params, self.params.follower
        if isinstance(moves, Defence):  # every pair's weights, a learned opponent's softmax (_opponent_moves)
            weights, own = moves.weights, []
        elif isinstance(moves, np.ndarray):  # a learner's actions, one row per pair: one softmax for all
            if moves.shape != (self.size, game.N_SENSORS) or not np.isfinite(moves).all():
                raise ValueError(f"defender actions must be finite, shape ({self.size}, {game.N_SENSORS}); got {moves.shape}")
            weights = game.softmax_weights(game.clip(np.asarray(moves, dtype=float), -1.0, 1.0), p.defender_temperature, self.defender_prior)
            own: list = []
        else:
            defences = [m if isinstance(m, Defence) else self.game_action("defender", m) for m in moves]
            weights = _finite_rows(np.array([d.weights for d in defences], dtype=float), self.size, "defender weights")
            own = [d.estimate for d in defences if d.estimate is not None]
            if (weights < 0).any() or (np.abs(weights.sum(-1) - 1.0) > 1e-6).any():
                raise ValueError(f"defender weights must lie on the simplex (>= 0, sum 1), got {weights.tolist()}")
        estimate = game.fuse(weights, self.readings)
        filtered = self._no_filter
        if own:  # a filter's own estimate replaces w^T z
            filtered = np.array([d.estimate is not None for d in defences])
            given = np.array(own, dtype=float)
            if not np.isfinite(given).all():
                raise ValueError(f"defender estimate must be finite, got {given.tolist()}")
            estimate[filtered] = given
        self.weights = weights
        self.estimated_speed = estimate
        self._residual_cache = None
        self.measured_leader_speed = self.leader_speed.copy()
        error = estimate - self.leader_speed
        self.follower_speed = game.gm_follower_speed(self.follower_speed, estimate, p.lam, p.dt, f.accel_min, f.accel_max,
                                                     f.feedback_gain, self.deviation)
        self.leader_speed = self._next_leader_speed()
        self.leader_position = self.leader_position + p.dt * self.leader_speed  # the picture's (FollowEnv._move_vehicles)
        self.previous_spacing = self.spacing
        self.spacing = game.next_spacing(self.spacing, self.leader_speed, self.follower_speed, p.dt)
        self.optimal_spacing = game.time_headway_spacing(self.leader_speed, p.spacing.standstill, p.spacing.headway)
        self.deviation = self.spacing - self.optimal_spacing
        self.filtered_error = theory.filtered_estimation_error(self.filtered_error, error, p.lam, p.dt)
        self.paper_deviation = theory.paper_deviation_step(self.paper_deviation, self.filtered_error)
        self.step_count += 1
        self.played_readings, self.played_injection = self.readings.copy(), self.injection.copy()
        self.crashed = self.spacing <= 0.0
        self.costs["regret"] = (self.deviation / p.reward.deviation_scale) ** 2
        self.costs["collision"] = self.crashed.astype(float)
        self._expected_costs(error, filtered)
        self._push_history(slice(None))
        # the pairs still playing: this step's noise, and (step) the opponents' moves
        self._live = live = (~(self.crashed | self.retired | (self.step_count >= self.max_steps))).nonzero()[0]
        if len(live):
            self._draw_noise(live)

    def _rows(self, idx: np.ndarray):
        """``idx`` as a slice when it is every pair: basic indexing, no copies."""
        return slice(None) if len(idx) == self.size else idx

    def _next_leader_speed(self) -> np.ndarray:
        leader, dt = self.params.leader, self.params.dt
        nxt = np.empty(self.size)
        nxt[self._chained] = self.follower_speed[self._chained_leaders]  # already this step's
        # The roots' draws, per pair in FollowEnv._next_leader_speed's order; then one OU step for
        # all the roots not braking (elementwise the same float operations as one root at a time).
        draw, braking = leader.process == "ou", leader.braking_rate > 0.0
        if not braking:  # no per-pair branch: one draw per root, one OU step
            roots, gens = self._root_list, self.generators
            speed = self.leader_speed[roots]
            nxt[roots] = speed if not draw else game.ou_leader_speed(
                speed, leader.mean_speed, leader.ou_theta, leader.ou_sigma, dt, np.array([gens[i].standard_normal() for i in roots]))
            return nxt
        rows, xi = [], []
        for i in self._root_list:
            rng = self.generators[i]
            x = rng.standard_normal() if draw else 0.0
            if braking:
                if self.braking_left[i] == 0 and rng.random() < leader.braking_rate * dt:
                    self.braking_left[i] = max(1, int(round(leader.braking_duration / dt)))
                if self.braking_left[i] > 0:
                    self.braking_left[i] -= 1
                    nxt[i] = max(self.leader_speed[i] - leader.braking_decel * dt, 0.0)
                    continue
            rows.append(i)
            xi.append(x)
        if rows:
            speed = self.leader_speed[rows]
            nxt[rows] = speed if leader.process == "constant" else game.ou_leader_speed(
                speed, leader.mean_speed, leader.ou_theta, leader.ou_sigma, dt, np.array(xi))
        return nxt

    def _expected_costs(self, error: np.ndarray, filtered: np.ndarray) -> None:
        if self.track_expected_oracle_gap:
            oracle = game.oracle_weights(self.precision, self.injection)
            gap = game.expected_oracle_gap(self.weights, oracle, self.injection, self.variance)
            sampled = (error + self.measured_leader_speed - game.fuse(oracle, self.readings)) ** 2
            self.costs["oracle_gap_expected"] = np.where(filtered, sampled, gap)
        if self.track_steady_deviation:
            steady = game.expected_steady_regret(self.weights, self.injection, self.variance, self.steady_bias_gain, self.steady_noise_gain)
            steady = np.where(filtered, (self.steady_bias_gain * error) ** 2, steady)
            self.costs["steady_deviation_expected"] = np.sqrt(steady)

    # ------------------------------------------------------------------ observations, info

    def _push_history(self, idx) -> None:
        """Shift the pairs ``idx`` (an index array, or a slice) one step and append this one."""
        deviation = self.deviation[idx] / self.params.observation.deviation_scale
        for role, own in (("defender", self.weights[idx]), ("attacker", self.injection[idx] / self.tau)):
            buf = self.history[role]
            buf[idx, :-1] = buf[idx, 1:]
            buf[idx, -1, :-1] = own
            buf[idx, -1, -1] = deviation

    def _residuals(self, idx) -> np.ndarray:
        """The readings relative to the reference (observation.readings), in noise stds; for every
        pair (``idx`` a full slice) kept until the readings or the estimates change, since the
        averages and the observation of one step both need them."""
        every = isinstance(idx, slice)
        if every and self._residual_cache is not None:
            return self._residual_cache
        value = self._compute_residuals(idx)
        if every:
            self._residual_cache = value
        return value

    def _compute_residuals(self, idx) -> np.ndarray:
        obs = self.params.observation
        readings = self.readings[idx]
        ref = reading_reference(obs.readings, readings, self.spacing_rate_speed[idx])
        return (readings - np.asarray(ref)[..., None]) / self.noise_std

    @property
    def spacing_rate_speed(self) -> np.ndarray:
        return game.spacing_rate_speed(self.follower_speed, self.spacing, self.previous_spacing, self.params.dt)

    def observe(self, role: str, steps: int | None = None, idx=None) -> np.ndarray:
        """FollowEnv.observe for the pairs ``idx`` (all by default), one row each."""
        idx = slice(None) if idx is None else np.asarray(idx)
        steps = steps or self.params.observation.history
        history = self.history[role][idx, -steps:]
        parts = [history.reshape(len(history), -1)]
        if role == "defender" and self.params.observation.readings != "none":
            parts.append(self._residuals(idx))
            parts += averages_observed(self.params.observation, self.residual_average[idx], self.residual_average_slow[idx],
                                       self.residual_average_gated[idx])
        return game.clip(np.concatenate(parts, axis=1), -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def game_action(self, role: str, action) -> np.ndarray | Defence:
        action = _finite(action, f"{role} action")
        if role == "defender":
            return Defence(game.softmax_weights(game.clip(action, -1.0, 1.0), self.params.defender_temperature, self.defender_prior))
        return game.clip(action, -1.0, 1.0) * self.tau

    def game_actions(self, role: str, actions: np.ndarray) -> np.ndarray:
        """:meth:`game_action` for rows of actions (k, 4): the defender's weights (not Defences), or
        the attacker's injections, one row each."""
        actions = _finite_rows(actions, len(actions), f"{role} action")
        if role == "defender":
            return game.softmax_weights(game.clip(actions, -1.0, 1.0), self.params.defender_temperature, self.defender_prior)
        return game.clip(actions, -1.0, 1.0) * self.tau

    #: each info key's column over the pairs, from the batch's state (fresh lists and copies)
    _INFO_COLUMNS = {
        "time": lambda b: (b.step_count * b.params.dt).tolist(), "spacing": lambda b: b.spacing.tolist(),
        "optimal_spacing": lambda b: b.optimal_spacing.tolist(), "deviation": lambda b: b.deviation.tolist(),
        "regret": lambda b: theory.regret(b.deviation).tolist(),
        "regret_paper": lambda b: theory.paper_regret(b.paper_deviation, b.params.lam, b.params.dt).tolist(),
        "leader_speed": lambda b: b.measured_leader_speed.tolist(), "follower_speed": lambda b: b.follower_speed.tolist(),
        "estimated_speed": lambda b: b.estimated_speed.tolist(), "readings": lambda b: list(b.played_readings.copy()),
        "attack": lambda b: list(b.played_injection.copy()), "weights": lambda b: list(b.weights.copy()),
        # policy_weights: the same weights, there being no feedback through them here
        "policy_weights": lambda b: list(b.weights.copy()), "crashed": lambda b: b.crashed.tolist(),
        "opponent": lambda b: [o.name if o is not None else None for o in b.opponents],
        "rewards": lambda b: [dict(zip(b.costs, values)) for values in zip(*(v.tolist() for v in b.costs.values()))],
    }

    def infos(self, keys: tuple[str, ...] = INFO_KEYS) -> list[dict]:
        """Every pair's :meth:`info` (only ``keys`` of it), built from columns."""
        return [dict(zip(keys, values)) for values in zip(*(self._INFO_COLUMNS[k](self) for k in keys))]

    def info(self, i: int) -> dict:
        """Pair ``i``'s FollowEnv info."""
        return self.infos()[i]


assert tuple(BatchedPairs._INFO_COLUMNS) == INFO_KEYS


class PairView:
    """Pair ``index`` of a batch, as the players see a FollowEnv (the attributes they read)."""

    def __init__(self, batch: BatchedPairs, index: int):
        self.batch, self.index = batch, index
        self.params, self.tau, self.noise_std = batch.params, batch.tau, batch.noise_std
        self.precision, self.surface, self.max_attacked = batch.precision, batch.surface, batch.max_attacked

    np_random = property(lambda self: self.batch.generators[self.index])
    step_count = property(lambda self: int(self.batch.step_count[self.index]))
    readings = property(lambda self: self.batch.readings[self.index])
    injection = property(lambda self: self.batch.injection[self.index])
    deviation = property(lambda self: float(self.batch.deviation[self.index]))
    spacing_rate_speed = property(lambda self: float(self.batch.spacing_rate_speed[self.index]))
    attack_sign = property(lambda self: float(self.batch.attack_sign[self.index]))
    unwrapped = property(lambda self: self)

    def observe(self, role: str, steps: int | None = None) -> np.ndarray:
        return self.batch.observe(role, steps, np.array([self.index]))[0]

    def history_steps(self, role: str, observation_size: int) -> int:
        return self.batch.history_steps(role, observation_size)

    def game_action(self, role: str, action):
        return self.batch.game_action(role, action)

    def spacing_feedback(self, weights) -> Defence:
        return Defence(weights)  # off: the batch refuses the opt-in feedback


class RowsView(PairView):
    """The pairs ``rows`` (an index array) of a batch as one view: what a :class:`PairView` shows of
    one pair, an array over the rows (readings (k, 4), step_count (k,), ...). For players whose act
    maps those arrays row by row (evaluation.ROW_WISE): one call moves every pair of the view."""

    step_count = property(lambda self: self.batch.step_count[self.index])
    deviation = property(lambda self: self.batch.deviation[self.index])
    spacing_rate_speed = property(lambda self: self.batch.spacing_rate_speed[self.index])
    attack_sign = property(lambda self: self.batch.attack_sign[self.index])
    np_random = property(lambda self: None)  # a row-wise player draws nothing

    def observe(self, role: str, steps: int | None = None) -> np.ndarray:
        return self.batch.observe(role, steps, self.index)


def _finite_rows(arr: np.ndarray, rows: int, what: str) -> np.ndarray:
    """``arr`` as (rows, 4) floats, all finite, or one line saying what is wrong."""
    arr = np.asarray(arr, dtype=float)
    if arr.shape != (rows, game.N_SENSORS):
        raise ValueError(f"{what} must have shape ({game.N_SENSORS},) per pair for {list(game.SENSORS)}, got {arr.shape[1:]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contains NaN or inf: {arr[~np.isfinite(arr).all(-1)].tolist()}")
    return arr
