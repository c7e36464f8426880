"""User-facing errors (one line at the CLI, exit status 2). Shared with the simulator."""

from cmaskill_sim.errors import UserError

__all__ = ["UserError"]
