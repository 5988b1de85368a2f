# TD3: off-policy, continuous actions. Slower per env step than the on-policy algorithms.
defender:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 200000
    batch_size: 256
    gamma: 0.9
    policy_kwargs: {net_arch: [64, 64]}
attacker:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 200000
    batch_size: 256
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
