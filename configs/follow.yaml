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
    readings_scale: 0.15   # [m/s] residuals / 0.15: the one knob that moved robustness (docs/benchmarks.md)
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  # repeats weight the draw: beacon attacks and clean episodes twice as often
  warmup_attackers: [constant:beacon, constant:beacon, constant:camera, switching, switching, ramp:beacon, random, none, none, constant]
  pool_scripted: [constant:beacon, constant:beacon, constant:camera, switching, switching, ramp:beacon, random, none, none, constant]
  warmup_steps: 60000
  rounds: 2
  attacker_steps: 20000
  defender_steps: 40000
evaluation:
  attacks: [none, constant:beacon, switching, ramp:beacon, random, constant]
  defenders: [equal, inverse_variance, kalman, median, kalman_gated, oracle]
  episodes: 5
  seed: 1000000
