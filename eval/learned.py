"""The learned PPO policy (``policy.agent.train.load_policy``) as an evaluated method.

The policy acts on the environment's observation alone and never stops by
itself: the episode ends on the camera-uncertainty stop rule or the step limit,
as in the paper. Two ways to act: the most likely action (``learned:<name>``)
or an action drawn from the policy's distribution (``learned-sampled:<name>``),
the policy PPO actually trained. Draws come from the environment's seeded
generator, as the random baseline's do, so a rerun repeats every episode.
"""

from __future__ import annotations

import functools

from eval.baselines import Policy


@functools.lru_cache(maxsize=None)
def load_cached(path: str):
    """One loaded policy per process and file (loading builds the network)."""
    import torch

    from policy.agent.train import load_policy

    torch.set_num_threads(1)  # evaluation workers are processes; one thread each keeps them from fighting
    return load_policy(path)


class LearnedPolicy(Policy):
    def __init__(self, path: str, name: str, sampled: bool = False):
        super().__init__()
        self.path = path
        self.name = name
        self.sampled = sampled

    def act(self, obs, info):
        policy = load_cached(self.path)
        if not self.sampled:
            return policy.act(obs, deterministic=True)
        return policy.sample(obs, self.rng)
