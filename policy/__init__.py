"""Training side (no bpy): renderer, relocaliser, uncertainty maps, environment, PPO.

Importing the package registers the gymnasium environment ``ActiveLocalization-v0``
(``policy.agent.env.ActiveLocalizationEnv``); registering only names the entry point, so
the environment's heavy imports wait until ``gymnasium.make``.
"""

import gymnasium as _gym

ENV_ID = "ActiveLocalization-v0"

if ENV_ID not in _gym.registry:
    # No TimeLimit wrapper: the environment truncates at its own configurable step limit.
    _gym.register(id=ENV_ID, entry_point="policy.agent.env:ActiveLocalizationEnv", disable_env_checker=False)
