# PPO (stable-baselines3). Without memory, give it a history window:
#   --set scenario.observation.history=66   (Theorem 1's n_hat for lam = 1, T = 0.1 s)
defender:
  n_envs: 16
  hyperparams:
    n_steps: 128
    batch_size: 1024
    n_epochs: 10
    learning_rate: 1.0e-3
    gamma: 0.9
    policy_kwargs: {net_arch: [64, 64]}
attacker:
  n_envs: 8
  hyperparams:
    n_steps: 128
    batch_size: 512
    learning_rate: 1.0e-3
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
