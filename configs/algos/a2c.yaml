defender:
  n_envs: 16
  hyperparams:
    n_steps: 8
    learning_rate: 7.0e-4
    gamma: 0.9
    policy_kwargs: {net_arch: [64, 64]}
attacker:
  n_envs: 8
  hyperparams:
    n_steps: 8
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
