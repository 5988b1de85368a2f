"""The defender's sign symmetry, built into its policy (docs/theory.md, "The mirror").

Negate every injection and the game mirrors itself, to first order: each reading's residual,
their averages and the spacing deviation change sign, while the weights that answer the attack,
and the regret, do not. So a defender's weights should be an even function of (deviations,
residuals) with its own past weights held fixed. Trained on both signs, policies still came out
lopsided (one kept 0.8 of the weight on a beacon reading one noise std low, and dropped it at two
stds high); this extractor makes the symmetry exact, so that no sign is a blind spot.

The mirror is exact only to first order: collisions happen on the close side alone, and the
acceleration bounds and o(v) are not symmetric. The policy gives that up.
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor

from hwattack.observation import FEATURES_PER_STEP, ObservationLayout


def sign_flip(layout: ObservationLayout) -> torch.Tensor:
    """+1 / -1 per observation entry: what the mirrored game negates (each history row's deviation
    and every readings block), and what it keeps (the role's own last action)."""
    flip = -torch.ones(layout.size)
    for step in range(layout.steps):
        flip[step * FEATURES_PER_STEP: step * FEATURES_PER_STEP + FEATURES_PER_STEP - 1] = 1.0
    return flip


class SignInvariantExtractor(BaseFeaturesExtractor):
    """phi(x) = g(x) + g(M x): one tanh layer g, summed over the observation and its mirror M x
    (:func:`sign_flip`). phi is even in the mirrored entries, so everything built on it (the LSTM,
    the action and value heads) is too, and an even function of the observation keeps the products
    that matter (a residual times the deviation, a residual times another)."""

    def __init__(self, observation_space: spaces.Box, layout: ObservationLayout | None = None, features_dim: int = 64):
        size = int(observation_space.shape[0])
        if layout is None or layout.size != size:
            raise ValueError(f"SignInvariantExtractor needs the env's observation layout for {size} entries, "
                             f"got {layout}: it is passed by hwattack.training.build_model")
        super().__init__(observation_space, features_dim)
        self.register_buffer("flip", sign_flip(layout))
        self.layer = torch.nn.Sequential(torch.nn.Linear(size, features_dim), torch.nn.Tanh())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.layer(observations) + self.layer(observations * self.flip)


# the features extractors YAML may name in policy_kwargs.features_extractor_class (FlattenExtractor:
# SB3's default, the observation as it is)
FEATURES_EXTRACTORS = {"FlattenExtractor": FlattenExtractor, "SignInvariantExtractor": SignInvariantExtractor}
