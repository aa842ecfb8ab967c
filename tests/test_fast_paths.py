"""The training throughput's fast paths (issue 25 item 1) change nothing the agent sees or is paid.

The cached environment's fast paths (``PointHitter``'s tree over the scene points and its flat voxel look-up,
the stop rule built once per setting) against the reference path they replace (``point_hits``: a tree over
each frame's points; the rule built at every step): the same seeded episodes give bit-identical
observations, rewards, episode ends and infos over some hundreds of steps of the toy scene. The network's
fused kernels are compared with torch's modules in tests/test_network.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from policy.agent import env as E
from policy.agent.env import ActiveLocalizationEnv
from policy.agent.observations import POINTS_KEY, SceneMaps, point_hits
from policy.fixtures.toy_scene import ToyScene, write_toy_scene

STEPS = 400


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "toy-room", ToyScene(no_estimate_headings=(6,)))


def rollout(root, steps: int = STEPS) -> list:
    """(obs, reward, terminated, truncated, info) of every step of seeded episodes with seeded random actions."""
    env = ActiveLocalizationEnv([root], max_steps=40, n_points=512, motion_feedback=True)
    actions = np.random.default_rng(7)
    out = [env.reset(seed=3)]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(actions.integers(3)))
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            out.append(env.reset())
    return out


def same(a, b) -> bool:
    """Bit-identical, recursively (arrays by dtype, shape and bytes; floats by value, NaN equal to NaN)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    if isinstance(a, float):
        return isinstance(b, float) and (a == b or (np.isnan(a) and np.isnan(b)))
    return type(a) is type(b) and a == b


def test_the_cached_fast_paths_give_the_reference_episodes_bit_for_bit(toy, monkeypatch):
    fast = rollout(toy.root)
    hit_steps = sum(bool(np.any(r[0][POINTS_KEY][:, 4])) for r in fast)
    ends = sum(bool(r[2] or r[3]) for r in fast if len(r) == 5)
    assert hit_steps > 100 and ends >= 5  # the hits are exercised and so are both kinds of episode end

    def reference_hitter(self, radius):
        return lambda world: point_hits(self.xyz, world, radius)

    def reference_stop_rule(config):
        from policy.camera_uncertainty.stop_rules import STOP_RULES

        return STOP_RULES[E.FRAME_RULES[config.stop_rule]].with_thresholds(config.stop_cm, config.stop_deg)

    monkeypatch.setattr(SceneMaps, "hitter", reference_hitter)
    monkeypatch.setattr(E, "stop_rule", reference_stop_rule)
    reference = rollout(toy.root)
    assert len(fast) == len(reference)
    for i, (a, b) in enumerate(zip(fast, reference)):
        assert same(a, b), f"step record {i} differs"
