# tuned: defender by `hwattack tune --scenario beacon_only`: study 'tqc', 11 completed and 5 pruned of 16 trials of 50000 env steps, best validation score 1.036 (trial 10)
# TQC: off-policy, continuous actions. Slower per env step than the on-policy algorithms.
defender:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 100000
    batch_size: 128
    gamma: 0.9
    policy_kwargs: {net_arch: [64, 64]}
    learning_rate: 0.002187135788899489
    tau: 0.02
    train_freq: 2
    gradient_steps: 1
attacker:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 200000
    batch_size: 256
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
