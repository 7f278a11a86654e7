"""pyplot for the commands that draw figures, always on the file-only Agg backend.

``ftc simulate --plot``, the demo, experiment reports and distance heat maps write PNG files and never
open a window (servers and CI have no display), so every figure takes pyplot from :func:`pyplot`, which
selects Agg first. matplotlib is a dependency of Stable-Baselines3 (its logger imports it), so it is
always installed: a ``plots`` extra would save the controller's image nothing.
"""

from __future__ import annotations

from types import ModuleType


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` with the Agg backend selected."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
