# Identification: a leak together with a stuck valve, read through 2 mm sensor noise, diagnosed as both.
name: noisy-composite
seed: 5
sensor_noise: 0.002           # standard deviation of the level sensors (m); the plant stays exact
after_adaptation: {episodes: 1, max_steps: 20000}
events:
  - episode: 1
    fault:                    # two components at once
      - {kind: leak, tanks: [2], magnitude: 0.004}
      - {kind: valve_stuck, tanks: [4], magnitude: 0.5}
    diagnosis: {delay: 5}     # the true fault, sent as {"components": [...]}
