"""The controller: per-plant state machines, the hub that serves them, the write-behind outbox, and
the adaptation pipeline the experiments run too.
"""
