"""The learned PPO policy (``policy.train.load_policy``) as an evaluated method.

The policy acts on the environment's observation alone (deterministic: the
most likely action) and never stops by itself: the episode ends on the
camera-uncertainty stop rule or the step limit, as in the paper.
"""

from __future__ import annotations

import functools

from eval.baselines import Policy


@functools.lru_cache(maxsize=None)
def load_cached(path: str):
    """One loaded policy per process and file (loading builds the network)."""
    import torch

    from policy.train import load_policy

    torch.set_num_threads(1)  # evaluation workers are processes; one thread each keeps them from fighting
    return load_policy(path)


class LearnedPolicy(Policy):
    def __init__(self, path: str, name: str):
        super().__init__()
        self.path = path
        self.name = name

    def act(self, obs, info):
        return load_cached(self.path).act(obs, deterministic=True)
