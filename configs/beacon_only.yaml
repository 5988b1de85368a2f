# The paper's first experiment (Fig. "att2beacon"): the attacker reaches the beacon only.
# The same game and defender as `follow`; only the threat model and the attacks differ.
base: follow
scenario:
  attack:
    surface: [beacon]
    max_attacked: 1
schedule:
  pool_scripted: [piecewise, ramp, random, none]
  attacker_max_attacked: null
validation:
  attacks: [none, constant, piecewise]
evaluation:
  attacks: [none, constant, ramp, random]
