"""The paper's own learner (Section IV, Algorithm 1): an LSTM that summarises the last n_hat steps
of the player's actions and deviations, feeding deep Q-learning over a discretised action set.

It is SB3's DQN with three pieces added here:

* :class:`HistoryLSTM`, a features extractor that reads the flat observation as a (steps, 5)
  sequence of (own action, deviation) (Section IV: s^j(n) = {alpha^j(n - n_hat..n - 1);
  delta(n - n_hat..n - 1)}), runs an LSTM over it and keeps the last hidden state (plus the
  defender's current reading residuals, our addition, when the scenario observes them);
* :class:`DiscreteGameActions`, a wrapper that turns a Discrete action into a point of the
  simplex grid (defender) or the attack-box grid (attacker) from :mod:`hwattack.game`
  (:class:`DiscreteVecActions`: the same for the batched engine's training VecEnvs);
* :class:`PaperDQN`, DQN with the ``LstmHistoryPolicy`` alias, so YAML can name the policy.

The action table is a function of (role, number of actions) only, so a saved model needs nothing
else to be played (:func:`action_table`).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.dqn.policies import DQNPolicy

from hwattack import game
from hwattack.game import Defence
from hwattack.observation import FEATURES_PER_STEP, ObservationLayout

DEFAULT_GRID = {"defender": 4, "attacker": 3}  # 35 weight vectors; 81 injection vectors


def action_table(role: str, grid: int | None = None, n_actions: int | None = None) -> np.ndarray:
    """The discretised action set of ``role``: given its ``grid`` parameter, or recovered from the
    number of actions of a saved model (simplex: C(r + 3, 3) points; box: levels^4)."""
    if grid is None and n_actions is None:
        grid = DEFAULT_GRID[role]
    if grid is None:
        for candidate in range(1, 64):
            size = math.comb(candidate + game.N_SENSORS - 1, game.N_SENSORS - 1) if role == "defender" else candidate**game.N_SENSORS
            if size == n_actions:
                grid = candidate
                break
            if size > n_actions:
                raise ValueError(f"{n_actions} discrete actions match no {role} action grid")
    table = game.simplex_grid(grid) if role == "defender" else game.box_grid(grid)
    if n_actions is not None and len(table) != n_actions:
        raise ValueError(f"a {role} grid of {grid} has {len(table)} actions, not {n_actions}")
    return table


def discrete_env_action(role: str, table: np.ndarray, index, env=None) -> np.ndarray | Defence:
    """The env action for grid point ``index``: the weights themselves for the defender (a Defence
    passes straight through FollowEnv.step), with ``env``'s opt-in spacing feedback when given, as every
    learned defender plays it; the point of [-1, 1]^4 for the attacker (the env multiplies it by tau
    and projects it onto the threat model)."""
    point = table[int(np.asarray(index).reshape(-1)[0])].copy()
    if role != "defender":
        return point
    return Defence(point) if env is None else env.spacing_feedback(point)


class DiscreteGameActions(gym.ActionWrapper):
    """A Discrete action space over the role's action grid, for Q-learning.

    :param env: a FollowEnv (or a wrapper of one)
    :param role: the role the env's action controls, ``defender`` or ``attacker``
    :param grid: the simplex resolution (defender) or levels per sensor (attacker); None: the default
    """

    def __init__(self, env: gym.Env, role: str, grid: int | None = None):
        super().__init__(env)
        if role not in DEFAULT_GRID:
            raise ValueError(f"role must be one of {sorted(DEFAULT_GRID)}, got {role!r}")
        self.role = role
        self.table = action_table(role, grid)
        self.action_space = spaces.Discrete(len(self.table))

    def action(self, action):
        return discrete_env_action(self.role, self.table, action, self.env.unwrapped)


class DiscreteVecActions(VecEnvWrapper):
    """:class:`DiscreteGameActions` for a training VecEnv of the batched engine (a PlatoonVecEnv or
    PlatoonAttackerVecEnv): one grid index per pair in, every pair's move out, the defender's weights
    as one Defence (played as given, as FollowEnv.step plays a Defence), the attacker's points of
    [-1, 1]^4."""

    def __init__(self, venv: VecEnv, role: str, grid: int | None = None):
        if role not in DEFAULT_GRID:
            raise ValueError(f"role must be one of {sorted(DEFAULT_GRID)}, got {role!r}")
        self.role = role
        self.table = action_table(role, grid)
        super().__init__(venv, action_space=spaces.Discrete(len(self.table)))

    def step_async(self, actions) -> None:
        points = self.table[np.asarray(actions, dtype=np.int64).reshape(-1)]
        self.venv.step_async(Defence(points) if self.role == "defender" else points)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        return self.venv.step_wait()


class HistoryLSTM(BaseFeaturesExtractor):
    """LSTM over the observed history window; the last hidden state is the summary (Fig. "DRL").

    The observation is decoded by its :class:`~hwattack.observation.ObservationLayout` (the env's,
    which :func:`hwattack.training.build_model` passes in); the readings blocks after the history
    pass through beside the summary.

    :param observation_space: the flat Box observation
    :param lstm_hidden_size: LSTM units
    :param layout: the observation's layout; None: a history and nothing else
    """

    def __init__(self, observation_space: spaces.Box, lstm_hidden_size: int = 32, layout: ObservationLayout | None = None):
        size = int(np.prod(observation_space.shape))
        if layout is None:
            if size % FEATURES_PER_STEP or size < FEATURES_PER_STEP:
                raise ValueError(f"an observation of {size} entries is not a history of ({FEATURES_PER_STEP},) steps; "
                                 "pass the env's observation layout (FollowEnv.observation_layout)")
            layout = ObservationLayout(size // FEATURES_PER_STEP)
        elif layout.size != size:
            raise ValueError(f"an observation of {size} entries does not match its layout {layout} of {layout.size}")
        super().__init__(observation_space, features_dim=lstm_hidden_size + layout.readings_size)
        self.layout = layout
        self.steps, self.extra = layout.steps, layout.readings_size
        self.lstm = torch.nn.LSTM(FEATURES_PER_STEP, lstm_hidden_size, batch_first=True)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        _, (hidden, _) = self.lstm(self.layout.history(observations))
        summary = hidden[-1]
        if self.extra:
            summary = torch.cat([summary, self.layout.rest(observations)], dim=1)
        return summary


class LstmHistoryPolicy(DQNPolicy):
    """DQN's Q-network on top of :class:`HistoryLSTM` (the features extractor is shared by the
    online and the target networks' copies, as SB3 does for every DQNPolicy)."""

    def __init__(self, *args, features_extractor_class=HistoryLSTM, **kwargs):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class PaperDQN(DQN):
    """SB3 DQN that also knows the ``LstmHistoryPolicy`` alias."""

    policy_aliases = {**DQN.policy_aliases, "LstmHistoryPolicy": LstmHistoryPolicy}
