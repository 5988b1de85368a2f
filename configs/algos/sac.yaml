# tuned: defender by `hwattack tune --scenario beacon_only`: study 'sac', 7 completed and 9 pruned of 16 trials of 50000 env steps, best validation score 1.041 (trial 5)
# SAC: off-policy, continuous actions. Slower per env step than the on-policy algorithms.
defender:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 100000
    batch_size: 64
    gamma: 0.9
    policy_kwargs: {net_arch: [64, 64]}
    learning_rate: 0.0011903951277436099
    tau: 0.02
    train_freq: 4
    gradient_steps: 1
attacker:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 200000
    batch_size: 256
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
