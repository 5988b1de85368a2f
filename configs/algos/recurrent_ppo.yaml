# tuned: defender by `hwattack tune --scenario beacon_only`: study 'recurrent_ppo', 7 completed and 9 pruned of 16 trials of 50000 env steps, best validation score 1.030 (trial 0)
# RecurrentPPO (sb3-contrib), one section per role. n_envs is a meta-key taken out before the
# rest goes to the constructor (as rl-baselines3-zoo does).
defender:
  n_envs: 16
  hyperparams:
    policy: MlpLstmPolicy
    n_steps: 128
    batch_size: 1024
    n_epochs: 10
    learning_rate: 0.001
    gamma: 0.5             # the defender's reward is dense and immediate
    gae_lambda: 0.95
    ent_coef: 0.0
    # SignInvariantExtractor (hwattack/symmetry.py): the same weights for an attack and its mirror
    policy_kwargs: {features_extractor_class: SignInvariantExtractor, lstm_hidden_size: 64, net_arch: [64], enable_critic_lstm: false}
    clip_range: 0.2
attacker:
  n_envs: 8
  hyperparams:
    policy: MlpLstmPolicy
    n_steps: 128
    batch_size: 512
    n_epochs: 10
    learning_rate: 1.0e-3
    gamma: 0.99
    gae_lambda: 0.95
    ent_coef: 0.0
    policy_kwargs: {lstm_hidden_size: 64, net_arch: [64], enable_critic_lstm: false}
