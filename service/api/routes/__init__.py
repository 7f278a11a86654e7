"""One router per resource; :mod:`service.api.main` aggregates them."""
