# The demonstration `make demo` plays: a nominal flight, an abrupt leak in the outermost left tank half
# way through the first episode, a diagnosis 5 s later, then buffering, ranking, adaptation (online
# fine-tuning) and consolidation by the controller; the run ends one whole episode after the controller
# is back to nominal with the fine-tuned policy.
name: demo-leak
seed: 7
after_adaptation:
  episodes: 1        # whole episodes flown after the adaptation ends
  max_steps: 30000   # give up after this many steps in any case
events:
  - step: 150
    fault: leak in tank 0   # catalogue fault 9
    diagnosis:
      delay: 5              # steps (simulated seconds) between the fault and its diagnosis
