# A leader and four followers on one road, one defender policy for them all; attacks as in follow.
# The attacker reaches the first follower (its readings of the leader, the leader's beacon
# transmitter among them). The followers share the policy's parameters and have an observation and
# an LSTM state each.
# `hwattack train --scenario platoon`; `--set scenario.platoon.followers=8` for a longer string.
base: follow
scenario:
  platoon:
    followers: 4
    attacked: [1]        # follower numbers; vehicle k's beacon transmitter is follower k+1's beacon
evaluation:
  attacks: [none, constant:beacon, switching, constant:camera+radar, constant]
  defenders: [inverse_variance, spacing_rate_gated, median, kalman_gated, oracle]
