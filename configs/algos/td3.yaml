# tuned: defender by `hwattack tune --scenario beacon_only`: study 'td3', 5 completed and 11 pruned of 16 trials of 50000 env steps, best validation score 1.017 (trial 1)
# TD3: off-policy, continuous actions. Slower per env step than the on-policy algorithms.
defender:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 100000
    batch_size: 128
    gamma: 0.5
    policy_kwargs: {net_arch: [64, 64]}
    learning_rate: 0.0002288113668475521
    tau: 0.005
    train_freq: 1
    gradient_steps: 1
attacker:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 200000
    batch_size: 256
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
