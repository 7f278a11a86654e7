"""Policy reuse: the buffer, the scorers, distances, rules and MPC, fault identification and the twin.

Importing the package registers every scorer, so :func:`service.reuse.scorers.get_scorer` knows the
``twin`` scorer whatever module was imported first. It is registered here rather than from
:mod:`service.reuse.scorers` because the twin scorer depends on the scorers' interface (and on the rules,
which use the distances, which use the scorers): an import back from ``scorers`` would be a cycle.
"""

import service.reuse.importance  # noqa: F401  (registers the "importance" scorer)
import service.reuse.twin_scorer  # noqa: F401  (registers the "twin" scorer)
