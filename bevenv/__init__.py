"""bevenv: a closed-loop testbed for BEV perception and trajectory forecasting.

Importing bevenv registers one Gymnasium id per scenario, ``bevenv/<Name>-v0``.
"""

from gymnasium.envs.registration import register, registry

from .scenarios import SCENARIOS

__version__ = "0.1.0"

for _scenario in SCENARIOS.values():
    if _scenario.env_id not in registry:
        register(id=_scenario.env_id, entry_point="bevenv.env:BevEnv", kwargs={"scenario": _scenario.name})

ENV_IDS = tuple(s.env_id for s in SCENARIOS.values())
