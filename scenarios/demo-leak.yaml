# The demonstration `make demo` plays: a nominal flight (episode 0), then an abrupt leak in the outermost
# left tank from the first step of episode 1, diagnosed 5 s later; the controller buffers, ranks its
# library, adapts (online fine-tuning) and consolidates the result; the run ends three whole episodes after
# the controller is back to nominal with the fine-tuned policy. Whole episodes before the fault, under it
# and after the adaptation are what the printed story compares.
name: demo-leak
seed: 7
after_adaptation:
  episodes: 3        # whole episodes flown after the adaptation ends
  max_steps: 60000   # give up after this many steps in any case (the default budget is 40,000)
events:
  - episode: 1
    fault: leak in tank 0   # catalogue fault 9 (leaks-1)
    diagnosis:
      delay: 5              # steps (simulated seconds) between the fault and its diagnosis
