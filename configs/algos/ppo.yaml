# tuned: defender by `hwattack tune --scenario beacon_only`: study 'ppo', 7 completed and 9 pruned of 16 trials of 50000 env steps, best validation score 1.097 (trial 9)
# PPO (stable-baselines3). Without memory, give it a history window:
#   --set scenario.observation.history=66   (Theorem 1's n_hat for lam = 1, T = 0.1 s)
defender:
  n_envs: 16
  hyperparams:
    n_steps: 256
    batch_size: 256
    n_epochs: 3
    learning_rate: 0.0020613956284622915
    gamma: 0.5
    policy_kwargs: {net_arch: [64, 64]}
    gae_lambda: 0.98
    ent_coef: 0.0001
    clip_range: 0.3
attacker:
  n_envs: 8
  hyperparams:
    n_steps: 128
    batch_size: 512
    learning_rate: 1.0e-3
    gamma: 0.99
    policy_kwargs: {net_arch: [64, 64]}
