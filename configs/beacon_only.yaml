# The paper's first experiment (Fig. "att2beacon"): the attacker reaches the beacon only.
scenario:
  attack:
    surface: [beacon]
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  warmup_attackers: [constant, ramp, random, none]
  pool_scripted: [constant, ramp, random, none]
evaluation:
  attacks: [none, constant, ramp, random]
