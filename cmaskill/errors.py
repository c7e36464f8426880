"""User-facing errors (one line at the CLI, exit status 2).

One type serves the library and the simulator: it is defined in ``cmaskill_sim.errors`` because the
simulator, the lowest layer, cannot import cmaskill; every cmaskill and cli module imports it from here.
"""

from cmaskill_sim.errors import UserError

__all__ = ["UserError"]
