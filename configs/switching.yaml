# The switching-target threat model: a full bias on one sensor at a time, moving between all four.
# scenario.attack.max_attacked = 1 holds every attacker to one sensor at a time (the learned and
# best-response ones included). The scripted switching attack moves a full bias to another sensor
# every attack.switch_period seconds. The same game and defender as `follow`.
base: follow
scenario:
  attack:
    max_attacked: 1
    switch_period: 25.0    # [s]
schedule:
  pool_scripted: [piecewise, hopping, none]
validation:
  attacks: [none, switching, piecewise]
evaluation:
  attacks: [none, switching, hopping, constant:beacon, constant:camera]
