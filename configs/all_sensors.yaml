# The paper's second experiment (Fig. "att2all"): the attacker reaches every sensor at once.
# No fusion removes a bias that all sensors share; the best static choice is all weight on the sensor
# with the smallest tau (the camera, 0.5 m/s). The same game and defender as `follow`.
base: follow
schedule:
  attacker_max_attacked: null   # the learning attacker, too, may attack all four at once
evaluation:
  attacks: [none, constant, switching, ramp, random]
