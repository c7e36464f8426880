"""cmaskill_sim: a PyBullet re-creation of FurnitureBench's one_leg assembly (cameras, touch, expert).

Importing the package registers the Gymnasium id ``cmaskill_sim/OneLeg-v0`` (names.ENV_ID).
"""

import gymnasium as _gym

from cmaskill_sim.names import ENV_ID as _ENV_ID

if _ENV_ID not in _gym.registry:
    # The env truncates at its own max_steps; no TimeLimit wrapper on top.
    _gym.register(id=_ENV_ID, entry_point="cmaskill_sim.env:OneLegEnv")
