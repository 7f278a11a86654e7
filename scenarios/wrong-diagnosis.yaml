# Robustness: a leak in tank 4 that the diagnosis system mistakes for a pump fault.
name: wrong-diagnosis
seed: 11
episodes: 6
events:
  - step: 100
    fault: 11                 # leak in tank 4
    diagnosis:
      delay: 20
      fault: pump 1 at 10 %   # wrong on purpose (catalogue fault 13)
