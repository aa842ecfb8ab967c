"""The reinforcement-learning formulation (paper Sec. 3.4): environment, observation, network, PPO.

``motion`` (actions, their noisy execution, collisions), ``observations``
(the state: camera-driven map, world-driven points, camera uncertainty),
``env`` (``ActiveLocalization-v0``, live or cached perception), ``network``
(the supplement's policy network), ``train`` (PPO and the shipped-policy
format) and ``compare`` (a quick comparison against simple agents).
"""
