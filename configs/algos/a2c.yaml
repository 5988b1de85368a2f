# tuned: defender by `hwattack tune --scenario beacon_only`: study 'a2c', 9 completed and 7 pruned of 16 trials of 50000 env steps, best validation score 1.111 (trial 13)
defender:
  n_envs: 16
  hyperparams:
    n_steps: 5
    learning_rate: 0.0025830682891590287
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
    ent_coef: 0.0
attacker:
  n_envs: 8
  hyperparams:
    n_steps: 8
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
