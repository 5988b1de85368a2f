# tuned: defender by `hwattack tune --scenario beacon_only`: study 'paper_dqn', 10 completed and 6 pruned of 16 trials of 50000 env steps, best validation score 1.103 (trial 0)
# The paper's learner (Section IV, Algorithm 1): deep Q-learning on an LSTM summary of the last
# n_hat = 66 steps (Theorem 1 for lam = 1, T = 0.1 s) of the player's own actions and deviations,
# over a discretised action set: the simplex in steps of 1/4 (35 weight vectors) for the defender,
# {-tau_k, 0, +tau_k} per sensor (81 injections) for the attacker. hwattack/paper_dqn.py.
defender:
  n_envs: 4
  history: 66
  action_grid: 4
  hyperparams:
    policy: LstmHistoryPolicy
    learning_rate: 0.0005
    buffer_size: 100000
    learning_starts: 1000
    batch_size: 64
    gamma: 0.5             # the defender's reward is dense and immediate (as for recurrent_ppo)
    train_freq: 4
    gradient_steps: 1
    target_update_interval: 2000
    exploration_fraction: 0.3
    exploration_final_eps: 0.02
    policy_kwargs: {features_extractor_kwargs: {lstm_hidden_size: 32}, net_arch: [64]}
attacker:
  n_envs: 4
  history: 66
  action_grid: 3
  hyperparams:
    policy: LstmHistoryPolicy
    learning_rate: 5.0e-4
    buffer_size: 100000
    learning_starts: 1000
    batch_size: 64
    gamma: 0.99
    train_freq: 4
    gradient_steps: 1
    target_update_interval: 2000
    exploration_fraction: 0.3
    exploration_final_eps: 0.02
    policy_kwargs: {features_extractor_kwargs: {lstm_hidden_size: 32}, net_arch: [64]}
