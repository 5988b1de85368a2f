# The paper's second experiment (Fig. "att2all"): the attacker reaches every sensor.
# No defender can remove a bias that all sensors share; the best static choice is all weight on
# the sensor with the smallest tau (the camera, 0.5 m/s).
scenario:
  attack:
    surface: [camera, radar, beacon, roadside]
defender:
  algo: recurrent_ppo
attacker:
  algo: recurrent_ppo
schedule:
  warmup_attackers: [constant, switching, ramp, random, none]
  pool_scripted: [constant, switching, ramp, random, none]
evaluation:
  attacks: [none, constant, switching, ramp, random]
