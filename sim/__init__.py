"""sim: the SUMO highway environment of AQL-MAP (libsumo, gymnasium), planner in the loop.

Importing the package registers ``"sim/Highway-v0"`` with gymnasium; libsumo is imported only
when an environment is created::

    import gymnasium
    import sim
    from sim.config import HighwayConfig

    env = gymnasium.make("sim/Highway-v0", config=HighwayConfig(mode="options"))
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "sim/Highway-v0"
"""Gymnasium id of :class:`sim.env.HighwayEnv`."""

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="sim.env:HighwayEnv", disable_env_checker=True)

__all__ = ["ENV_ID"]
