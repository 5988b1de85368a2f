# tuned: defender by `hwattack tune --scenario beacon_only`: study 'tqc', 11 completed and 5 pruned of 16 trials of 50000 env steps, trial 15: validation score 1.046 in 53 s, within 1% of the best (1.036, trial 10, 117 s) and the fastest of those
# TQC: off-policy, continuous actions. Slower per env step than the on-policy algorithms.
defender:
  n_envs: 4
  hyperparams:
    learning_starts: 1000
    buffer_size: 100000
    batch_size: 128
    gamma: 0.5
    policy_kwargs: {net_arch: [64, 64]}
    learning_rate: 0.0018835556610160512
    tau: 0.005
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
