# The default game: scripted attacks and a learning attacker on one sensor at a time; the base of all.
# `hwattack train --scenario follow`.
# The game itself (the paper's Section V with T = 0.1 s, the follower law gm_feedback, the defender's
# observation and reward) is the set of defaults in hwattack/config.py; `--dry-run` prints all of it.
# Precedence: configs/algos/<algo>.yaml < this file < a scenario that names it as `base` < --config
# FILE < --set key=value < the explicit flags (--algo, --no-record, --eval-episodes; --timesteps rescales).
scenario:
  follower:
    law: gm_feedback       # gm (the paper's printed model) | gm_feedback | idm
    spacing_gain: 0.25     # [1/s^2] kappa; lam^2 / 4: the critically damped gain (docs/theory.md)
  attack:                  # the threat model: every sensor, any number at once
    surface: [camera, radar, beacon, roadside]
    max_attacked: 4
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  # Each episode draws one entry uniformly: a repeated entry is met as often as it is listed.
  # piecewise spans the threat model (constant pieces on random sensor subsets, of random sign, size
  # and length, and clean stretches); hopping practises the moment a bias moves to another sensor;
  # multiplex switches every step between 2-4 sensors with held biases (how a one-at-a-time attacker
  # reaches several: switching best responses found it); constant is the all-sensor bias, listed
  # twice: listed once, two seeds in four paid 1.13-1.21x camera-only under it; random is white
  # injection noise; seesaw is two sensors in turn at full bias of opposite signs, which multiplex
  # plays too rarely: without it, best responses playing it cost two seeds of eleven 0.24-0.58 m
  # (docs/benchmarks.md, "Opposite signs in turn"). The warm-up plays the same pool. Without
  # multiplex (and the mixed-sign pieces of PiecewiseAttack.P_COORDINATED), PPO best responses that
  # alternate two sensors every step cost the defender 0.7-0.9 m; biases held all episode on the
  # beacon (bias:beacon) fix the tau/10 beacon bias but open it to them again: docs/benchmarks.md,
  # "The training pool".
  pool_scripted: [piecewise, piecewise, piecewise, piecewise, piecewise, piecewise, hopping, hopping,
                  random, none, none, multiplex, multiplex, constant, constant, seesaw, seesaw]
  # the learning attacker may hit any one sensor at a time: over all four at once it finds the shared
  # bias that no fusion removes (piecewise already plays it), and teaches nothing about which to drop
  attacker_max_attacked: 1
  attack_sign: random      # the scripted full-bias attacks in both directions
  warmup_steps: 100000
  rounds: 2
  attacker_steps: 20000
  defender_steps: 60000
validation:                # keep the best of the round defenders on held-out episodes
  every: 30000
  episodes: 2
  # the worst cell decides (its mean |deviation| over the oracle's or one sensor's, whichever is
  # lower). The mean over a few attacks kept checkpoints that had stopped dropping a beacon biased
  # by one noise std; held biases alone kept one that two sensors on alternate steps cost 3.4x the
  # oracle (docs/benchmarks.md, "Which checkpoint is kept"); the seesaw cells score every
  # checkpoint of a run trained without seesaw in the pool at 5.0-5.8x ("Opposite signs in turn");
  # without the flip cells two seeds of eighteen kept checkpoints that searched square waves (a
  # bias flipping its sign) cost 0.22-0.25 m ("A bias that flips its sign in validation")
  aggregate: worst
  attacks: [none, switching, multiplex, piecewise, constant,
            alternate:camera+radar, alternate:camera+beacon, alternate:camera+roadside,
            alternate:radar+beacon, alternate:radar+roadside, alternate:beacon+roadside,
            seesaw:camera+radar, seesaw:camera+beacon, seesaw:camera+roadside,
            seesaw:radar+beacon, seesaw:radar+roadside, seesaw:beacon+roadside,
            flip:camera, flip:radar, flip:beacon, flip:roadside]
  held_biases: [1.0, 0.5, 0.2, 0.1, 0.05]   # [tau_k] on each sensor, both signs
  candidates: rounds   # the rounds' checkpoints, which have met a learned attacker
  # within 5 % of the lowest score, the later checkpoint is kept: on two episodes per cell the worst
  # cell is noisy by a few percent. On seed 875418239 the score kept step 161,792 (1.140) over the
  # last (1.164); a PPO switching best response trained against each cost the first 0.30 m, the
  # last 0.17 m (docs/benchmarks.md, "Which checkpoint is kept")
  prefer_later_within: 0.05
evaluation:
  attacks: [none, constant:beacon, switching, constant:camera+radar, constant, flip:beacon]
  defenders: [inverse_variance, spacing_rate_gated, median, kalman_gated, static:camera, oracle]
  episodes: 5
  seed: 1000000
