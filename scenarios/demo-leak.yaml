# The demonstration `make demo` plays: a nominal flight (episode 0), then an abrupt leak in the outermost
# left tank from the first step of episode 1, diagnosed 5 s later. The demo's controller runs the twin
# pipeline: it buffers, identifies the fault, ranks its library and the rules (all valves closed, MPC) on
# the identified twin, rehearses the best policy on the twin while the ranking's best controller flies,
# gates what flies for the rest of the budget and consolidates the best PPO policy found; the run ends
# three whole episodes after the adaptation. Whole episodes before the fault, after it until the swap,
# after the swap and after the adaptation are what the printed story compares.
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
