"""cerlla: compositional instruction following with language models and RL.

Importing the package registers the Gymnasium id ``cerlla/PickUpObject-v0``.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_ID = "cerlla/PickUpObject-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="cerlla.env.pickup:PickUpObjectEnv",
             vector_entry_point="cerlla.env.vector:PickUpVectorEnv")
