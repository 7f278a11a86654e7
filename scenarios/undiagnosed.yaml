# Robustness, on two plants at once: a pump fault reported to the controller without naming it, then a
# leak that is never diagnosed at all (the controller is never told).
name: undiagnosed
seed: 5
episodes: 3
plants: [plant-a, plant-b]
events:
  - step: 50
    fault: pumps 2 and 3 at 10 %
    diagnosis: {delay: 10, anonymous: true}
  - step: 400
    fault: leak in tank 1
    diagnosis: never
