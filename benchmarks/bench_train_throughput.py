"""PPO training throughput: environment steps per second of rollout + update, today's code against the baseline.

What is timed: ``model.learn`` of the shipped CPU configuration
(``policy/configs/cpu-small.yaml``, the default of ``python -m
policy.agent.train``: cached mode, 4 in-process environments, 256 steps per
environment and update, 4 epochs of 256-sample minibatches, one torch thread,
the quarter-width network) on one scene, after one warm-up update (the
renderer compiles its kernel, the first allocations happen). Rollout and update
are timed apart by a callback. The baseline is the code of commit
``BASELINE_COMMIT`` checked out into a temporary ``git worktree`` (read-only for
this tree); both run the same worker script in their own subprocess, with their
own code first on ``sys.path`` and the same virtual environment, alternating
baseline and current ``ROUNDS`` times so that a change in the machine's load
hits both. The ratio of the medians is the result; absolute steps/s on a
shared 2-core machine move with its load (recorded at the start and end).

Scene: ``ACL_BENCH_SCENE`` if set (a scene folder with its uncertainty stage
outputs: lattice and test starts), else the validation scene
``data/acl-synthetic/scenes/acl-synthetic-val-00`` (never a test scene); the settings record which (its id
from scene.yaml and its folder). Which scene it is matters little here (no learning is judged), but a
scene's mesh size sets the cost of the hit frames' render.

Where the time goes (cProfile of 2048 steps after the warm-up, one torch thread, val-00). Before (6d3d44b,
load 0.3, 11.4 ms per step): the update 5.9 ms per step (backward 3.1, of which most in the map CNN's
GroupNorm / max-pool / convolution backward; forward max_pool2d 1.3, conv2d 1.2, group_norm 0.26 over
rollout and update together), the rollout 5.5 ms (environment step 3.5: the hit frame's depth render 1.46,
the observation 1.17 with the point hits 0.56; the policy's forward on the 4 observations 1.6). The first
CNN block's (256, 8, 64, 64) minibatch tensor dominated: torch's GroupNorm, max-pool (with its index
tensor and zero-filled gradient) and ReLU passed over it ~8 times, costing more than the convolutions.
After (load 5.7, 7.7 ms per step under the profiler): the update 3.2 ms per step (backward 2.0, forward
1.15: now mostly oneDNN's channels-last convolutions), the rollout 4.4 ms (environment step 2.9 of which
the render 1.3 -- the same ray cast, unchanged -- the observation 0.9; the policy's forward 1.15, mostly
per-op overhead on a 4-sample batch). Rendering the 4 environments' frames in one Dr.Jit launch was
measured no faster per frame (2.39 against 2.42 ms: the ray cast, not the launch, costs), so it is not done.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from aclkit.recipe import REPO_ROOT
from orchestrate.benchrun import bench_scene, bench_scene_id

BASELINE_COMMIT = "2ca1db5"
CONFIG = "cpu-small"
STEPS = 4096  # timed environment steps per measurement (4 updates of 1024)
ROUNDS = 2  # baseline / current alternations
CANDIDATES = ["data/acl-synthetic/scenes/acl-synthetic-val-00"]  # the default scene (ACL_BENCH_SCENE overrides)

# Run in a subprocess with the tree under test first on sys.path. It uses only what both trees have
# (load_config, make_env_fn, build_model); a tree with `make_vec_env` builds its environments with it, as its
# own `train` does.
WORKER = r"""
import json, os, sys, time
tree, scene, config, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
sys.path.insert(0, tree)
import dataclasses
from pathlib import Path
import torch
from policy.agent import train as T
assert Path(T.__file__).resolve().is_relative_to(Path(tree).resolve()), T.__file__
cfg = dataclasses.replace(T.load_config(config), scenes=[scene])
if cfg.torch_threads:
    torch.set_num_threads(cfg.torch_threads)
scenes = [Path(scene)]
if hasattr(T, "make_vec_env"):
    vec = T.make_vec_env(cfg, scenes)
else:
    from stable_baselines3.common.vec_env import DummyVecEnv
    vec = DummyVecEnv([T.make_env_fn(scenes, cfg.env, i) for i in range(cfg.n_envs)])
model = T.build_model(cfg, vec, None)
from stable_baselines3.common.callbacks import BaseCallback

class Split(BaseCallback):
    def __init__(self):
        super().__init__()
        self.rollout = 0.0
        self.t = None
    def _on_rollout_start(self):
        self.t = time.perf_counter()
    def _on_rollout_end(self):
        self.rollout += time.perf_counter() - self.t
    def _on_step(self):
        return True

per_update = cfg.n_envs * cfg.ppo.n_steps
model.learn(per_update)  # warm-up: one rollout and one update
split = Split()
t0 = time.perf_counter()
model.learn(steps, reset_num_timesteps=False, callback=split)
wall = time.perf_counter() - t0
done = model.num_timesteps - per_update
print(json.dumps({"steps": int(done), "seconds": wall, "rollout_s": split.rollout, "update_s": wall - split.rollout,
                  "torch_threads": torch.get_num_threads()}))
"""


def pick_scene() -> Path:
    return bench_scene(CANDIDATES, ("uncertainty/lattice.npz", "test_starts.txt"),
                       "acl-synthetic validation scene")


def baseline_tree(where: Path) -> Path:
    """A detached worktree of ``BASELINE_COMMIT`` (writes only under .git/worktrees, never this tree's index)."""
    subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "add", "--detach", "--quiet", str(where),
                    BASELINE_COMMIT], check=True, capture_output=True, text=True)
    return where


def remove_tree(where: Path) -> None:
    subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "remove", "--force", str(where)],
                   capture_output=True, text=True)
    shutil.rmtree(where, ignore_errors=True)
    subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "prune"], capture_output=True, text=True)


def measure(tree: Path, scene: Path, steps: int = STEPS, config: str = CONFIG) -> dict:
    """One worker run on ``tree``: steps, seconds, rollout and update seconds."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", WORKER, str(tree), str(scene), config, str(steps)], cwd=str(tree),
                         env=env, capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(f"throughput worker on {tree} failed:\n{out.stderr[-4000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["steps_per_s"] = result["steps"] / result["seconds"]
    return result


def run() -> dict:
    scene = pick_scene()
    load_start = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="aclkit-bench-base-"))
    base_dir = tmp / "tree"
    runs: dict[str, list[dict]] = {"baseline": [], "current": []}
    try:
        baseline_tree(base_dir)
        for _ in range(ROUNDS):
            runs["baseline"].append(measure(base_dir, scene))
            runs["current"].append(measure(REPO_ROOT, scene))
    finally:
        remove_tree(base_dir)
        shutil.rmtree(tmp, ignore_errors=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("steps_per_s", "rollout_s", "update_s", "seconds")}
           for k, v in runs.items()}
    b, c = med["baseline"], med["current"]
    per_k = lambda m, r: round(1e3 * r[m] / (STEPS / 1024), 0)  # noqa: E731  (seconds per 1024 steps, in ms)
    metrics = {
        "current_steps_per_s": {"value": round(c["steps_per_s"], 1), "unit": "steps/s"},
        "baseline_steps_per_s": {"value": round(b["steps_per_s"], 1), "unit": "steps/s"},
        "speedup": {"value": round(c["steps_per_s"] / b["steps_per_s"], 2), "unit": "x"},
        "current_rollout_ms_per_1024_steps": {"value": per_k("rollout_s", c), "unit": "ms"},
        "current_update_ms_per_1024_steps": {"value": per_k("update_s", c), "unit": "ms"},
        "baseline_rollout_ms_per_1024_steps": {"value": per_k("rollout_s", b), "unit": "ms"},
        "baseline_update_ms_per_1024_steps": {"value": per_k("update_s", b), "unit": "ms"},
        "rollout_speedup": {"value": round(b["rollout_s"] / c["rollout_s"], 2), "unit": "x"},
        "update_speedup": {"value": round(b["update_s"] / c["update_s"], 2), "unit": "x"},
    }
    return {"name": "train_throughput", "metrics": metrics,
            "settings": {"scene": bench_scene_id(scene), "scene_folder": str(scene), "config": CONFIG,
                         "baseline_commit": BASELINE_COMMIT,
                         "timed_steps_per_run": STEPS, "rounds": ROUNDS, "runs": runs,
                         "load_average_start": [round(v, 2) for v in load_start],
                         "load_average_end": [round(v, 2) for v in os.getloadavg()],
                         "target": ">= 8x the baseline (>= 300 steps/s on 2 cores)"}}
