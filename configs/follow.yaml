# The default `follow` scenario: `hwattack train --scenario follow`.
# Every key is validated (hwattack/config.py); units in comments. Precedence:
# configs/algos/<algo>.yaml < this file < --config FILE < --set key=value.
scenario:
  duration: 100.0          # [s] episode length (the paper's figures show 100 s)
  dt: 0.1                  # [s] sampling period T; n_hat = 66 for lam = 1, eps = 1e-3 (Theorem 1)
  lam: 1.0                 # [1/s] GM reaction parameter lambda
  leader:
    mean_speed: 25.0       # [m/s] nu
    process: ou            # ou | constant
    ou_theta: 0.1          # [1/s]
    ou_sigma: 0.3          # [m/s/sqrt(s)]
  sensors:
    noise_std: {camera: 0.3, radar: 0.5, beacon: 0.1, roadside: 1.0}   # [m/s]
  attack:
    surface: [camera, radar, beacon, roadside]
    tau: {camera: 0.5, radar: 1.0, beacon: 1.0, roadside: 1.5}       # [m/s]
    switch_period: 25.0    # [s]
  spacing:
    standstill: 2.0        # [m] s0 of o(v) = s0 + h v
    headway: 0.9           # [s] h
  observation:
    readings_scale: 0.15   # [m/s] residuals / 0.15 (docs/benchmarks.md, tuning runs)
    # [steps] also the residuals' exponential average: exposes a bias below the noise. 5, not 20:
    # the policy follows the average, so a longer one is slower after a switch (tuning runs v25-v26)
    readings_smoothing: 5
  # a = 0 plays the static inverse-variance weights; temperature 5 lets a policy drop a sensor to ~1e-4
  defender_prior: inverse_variance
  defender_temperature: 5.0
  # The GM follower has no spacing term: the learned defender's weights move a share gain * |deviation|
  # onto the higher (fallen back) or lower (too close) of its three most-weighted readings, which
  # biases the estimate against the deviation (game.spacing_feedback_weights). Three, not two: on
  # seed 0 the all-sensor bias moved it 0.89 m, not 5.8 m (docs/benchmarks.md, tuning runs)
  spacing_feedback:
    gain: 3.0              # [1/m] the whole weight at 1/3 m
    candidates: 3
  reward:
    defender:              # privileged training signal; evaluation reports deviation and regret
      estimation_error: 0.0
      # E[(estimate - oracle's estimate)^2] over the sensor noise, in closed form: the noise both
      # estimates share cancels, and the noise of each step's readings never reaches the reward
      oracle_gap_expected: 1.0
      collision: 10.0
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  # repeats weight the draw. bias draws a constant bias of random sign and size, the stealthy
  # attacks a full-tau script never shows (x4 on the beacon: fewer and the beacon best response
  # finds the small biases the defender lets through); hopping is switching with random dwell
  # times, 7 switches an episode instead of 3 (docs/benchmarks.md, tuning runs v17-v24)
  warmup_attackers: [constant:beacon, constant:beacon, constant:camera, switching, switching, hopping, hopping, ramp:beacon, random, none, none, constant, bias:beacon, bias:beacon, bias:beacon, bias:beacon, bias]
  pool_scripted: [constant:beacon, constant:beacon, constant:camera, switching, switching, hopping, hopping, ramp:beacon, random, none, none, constant, bias:beacon, bias:beacon, bias:beacon, bias:beacon, bias]
  # the learning attacker reaches the beacon only: over all four sensors it finds the shared bias
  # that no defender removes (the all-sensor attack, already in the pools), and teaches nothing
  attacker_surface: [beacon]
  # the full-bias attacks of the pools in both directions (validation and evaluation keep the
  # scenario's sign): a best response over all four sensors pushes them all down, the shared bias
  # of the all-sensor attack in the lost-capacity direction; with the spacing feedback, drawing the
  # sign cost little elsewhere (docs/benchmarks.md)
  attack_sign: random
  warmup_steps: 100000
  rounds: 2
  attacker_steps: 20000
  defender_steps: 60000
validation:                # keep the best of the defender checkpoints on held-out episodes
  every: 30000
  episodes: 2
  attacks: [none, constant:beacon, switching, bias:beacon]
  # only defenders of the rounds: a warm-up checkpoint never met a learned attacker, and in the
  # tuning runs the run's own attacker moved 8 of 12 kept warm-up defenders more than 2 m (1 of 14
  # kept round defenders; docs/benchmarks.md)
  include_warmup: false
evaluation:
  attacks: [none, constant:beacon, switching, ramp:beacon, random, constant]
  defenders: [equal, inverse_variance, kalman, median, kalman_gated, oracle, inverse_variance_feedback, oracle_feedback]
  episodes: 5
  seed: 1000000
