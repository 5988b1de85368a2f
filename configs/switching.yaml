# The switching-target attack: a full bias on one sensor at a time, moving to another sensor every
# attack.switch_period seconds. The defender has to find the attacked sensor anew at every switch.
scenario:
  attack:
    surface: [camera, radar, beacon, roadside]
    switch_period: 25.0    # [s]
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  warmup_attackers: [switching, switching, switching, none]
  pool_scripted: [switching, switching, switching, none]
evaluation:
  attacks: [none, switching]
