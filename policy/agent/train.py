"""PPO training of the active-localisation policy (Stable-Baselines3), and the shipped-policy format.

``make train CONFIG=<name>`` (``python -m policy.agent.train --config <name>``) reads
``policy/configs/<name>.yaml`` (or a path): a ``TrainConfig`` with the
environment, network and PPO settings, every default visible below. A run
writes to ``<out_dir>/<name>/``::

    config.yaml          the resolved configuration (a resumed run must match it)
    run.json             each training segment (a first run and every resume): start, end, steps, git revision
    curves.csv           every logged scalar per rollout (timesteps, rollout/success_rate, losses, ...)
    tb/                  the same scalars as TensorBoard logs
    checkpoints/         full SB3 checkpoints every ``checkpoint_every`` steps (optimizer included)
    final.zip            the full SB3 model at the end
    policy-<name>.zip    the exported policy: network weights, configuration, curves.csv and provenance
                         (git revision, the run's start and end, steps, training scenes and their stage
                         versions); no optimizer state (small)
    teacher/, teacher.csv  with a ``teacher:`` block only: the imitation phases before PPO (behaviour
                         cloning and DAgger on the oracle teacher's labels, ``policy.agent.imitation``),
                         their datasets, weights and one row of scalars per iteration

Rerunning the same command resumes from the newest checkpoint until
``total_timesteps``. Parallel environments (``n_envs``) each sample their
scene per episode from all training scenes; ``vec_env: subproc`` runs them in
worker processes (a GPU machine), ``dummy`` in this process (2 cores: the
network update dominates and inter-process copies would only add work).

``load_policy(path)`` reads an exported policy (or a run's checkpoint beside
its ``config.yaml``) and gives ``act(obs) -> action``: the interface the
evaluation harness uses.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import glob
import io
import json
import logging
import re
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.provenance import git_revision, utc_now
from aclkit.recipe import REPO_ROOT, from_dict
from policy.agent.env import FRAME_RULES, EnvConfig
from policy.agent.imitation import TEACHER_CSV, TeacherConfig
from policy.agent.network import NetworkConfig

log = logging.getLogger("aclkit.policy.train")

CONFIG_DIR = REPO_ROOT / "policy" / "configs"
EXPORT_FORMAT = "aclkit-policy"
EXPORT_VERSION = 1


# ------------------------------------------------------------------ configuration


@dataclass
class PPOConfig:
    """PPO hyper-parameters (SB3 names). The original: Adam 3e-4 with linear decay, gamma 0.99,
    GAE lambda 1, clip 0.1, 4 epochs."""

    learning_rate: float = 3e-4
    lr_schedule: str = "linear"  # "linear" (decays to 0 at total_timesteps) or "constant"
    n_steps: int = 512  # per environment and update
    batch_size: int = 256
    n_epochs: int = 4
    gamma: float = 0.99
    gae_lambda: float = 1.0
    clip_range: float = 0.1
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5


@dataclass
class TrainConfig:
    """One training run. Scene entries are folders or glob patterns, relative to the repository root."""

    name: str
    scenes: list[str]
    total_timesteps: int
    description: str = ""
    eval_scenes: list[str] = field(default_factory=list)  # held out; used by policy.agent.compare
    skip_incomplete_scenes: bool = False  # True: train on the scenes that have their uncertainty stage, warn
    n_envs: int = 4
    vec_env: str = "dummy"  # "dummy" (in-process) or "subproc" (one process per environment)
    seed: int = 0
    device: str = "auto"  # "auto", "cpu" or "cuda"
    torch_threads: int = 0  # 0: torch's default
    checkpoint_every: int = 20000  # environment steps between checkpoints
    out_dir: str = "runs"
    env: EnvConfig = field(default_factory=EnvConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # Imitation of the privileged oracle teacher before PPO (policy.agent.imitation). None, the default: PPO from
    # scratch, the paper's recipe; such a configuration reads and writes exactly as before the field existed.
    teacher: TeacherConfig | None = None


def validate_config(cfg: TrainConfig, where: Path | str) -> TrainConfig:
    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key '{key}': {msg}")

    need(bool(re.fullmatch(r"[A-Za-z0-9_.-]+", cfg.name)), "name", f"{cfg.name!r} must be a safe folder name")
    need(bool(cfg.scenes), "scenes", "at least one scene folder or pattern")
    need(cfg.total_timesteps >= 1, "total_timesteps", "must be >= 1")
    need(cfg.n_envs >= 1, "n_envs", "must be >= 1")
    need(cfg.vec_env in ("dummy", "subproc"), "vec_env", "must be 'dummy' or 'subproc'")
    need(cfg.device in ("auto", "cpu", "cuda"), "device", "must be 'auto', 'cpu' or 'cuda'")
    need(cfg.checkpoint_every >= 1, "checkpoint_every", "must be >= 1")
    need(cfg.torch_threads >= 0, "torch_threads", "must be >= 0")
    check_ppo(cfg.ppo, cfg.n_envs, need)
    if cfg.teacher is not None:  # the teacher plans on the pose lattice with a per-frame stop rule
        need(cfg.env.mode == "cached", "teacher", "imitation needs env.mode 'cached' (the teacher reads the lattice)")
        need(FRAME_RULES[cfg.env.stop_rule] == cfg.env.stop_rule, "teacher",
             f"the teacher plans per-frame stop rules only, not {cfg.env.stop_rule!r}")
    return cfg


def check_ppo(p: PPOConfig, n_envs: int, need) -> None:
    """The range checks of a ``ppo:`` block; ``need(ok, key, msg)`` raises naming the key (also ANL's trainer)."""
    need(p.lr_schedule in ("linear", "constant"), "ppo.lr_schedule", "must be 'linear' or 'constant'")
    need(p.learning_rate > 0, "ppo.learning_rate", "must be positive")
    need(p.n_steps >= 2 and p.batch_size >= 2, "ppo.n_steps", "n_steps and batch_size must be >= 2")
    need((p.n_steps * n_envs) % p.batch_size == 0, "ppo.batch_size",
         f"must divide n_steps x n_envs = {p.n_steps * n_envs}")
    need(p.n_epochs >= 1, "ppo.n_epochs", "must be >= 1")
    need(0 < p.gamma <= 1 and 0 <= p.gae_lambda <= 1, "ppo.gamma", "gamma in (0, 1], gae_lambda in [0, 1]")
    need(p.clip_range > 0, "ppo.clip_range", "must be positive")


def strict_config(cls, data: Any, where: Path | str, what: str):
    """``cls`` read from ``data``: unknown keys, wrong types and a range check in a dataclass' ``__post_init__``
    are FormatErrors naming ``where`` and the key; ``what`` names the file's kind when it is not a mapping."""
    if not isinstance(data, dict):
        raise FormatError(where, f"{what} must be a mapping")
    try:
        return from_dict(cls, data, where)
    except ValueError as e:
        if isinstance(e, FormatError):
            raise
        raise FormatError(where, str(e)) from e


def config_from_dict(data: dict[str, Any], where: Path | str) -> TrainConfig:
    """Strict: unknown keys and wrong types are errors naming ``where`` and the key."""
    return validate_config(strict_config(TrainConfig, data, where, "a training configuration"), where)


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if isinstance(v, list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    out = plain(dataclasses.asdict(cfg))
    if out["teacher"] is None:  # no teacher: the dict (config.yaml, the export) is what it was before the field
        del out["teacher"]
    return out


def available_configs() -> list[str]:
    return fileio.yaml_names(CONFIG_DIR)


def config_path(name_or_path: str | Path) -> Path:
    return fileio.named_yaml(name_or_path, CONFIG_DIR, "training configuration")


def load_config(name_or_path: str | Path) -> TrainConfig:
    path = config_path(name_or_path)
    return config_from_dict(fileio.read_yaml(path), path)


def scene_folders(patterns: list[str], root: Path = REPO_ROOT) -> list[Path]:
    """The folders ``patterns`` (paths or glob patterns, relative to ``root``) name, sorted, without repeats
    or hidden (``.partial``) folders; a pattern that matches nothing is a FormatError."""
    found: list[Path] = []
    for pat in patterns:
        full = pat if Path(pat).is_absolute() else str(root / pat)
        matches = sorted(Path(m) for m in glob.glob(full)) if glob.has_magic(full) else [Path(full)]
        if not matches:
            raise FormatError(full, "no scene folder matches")
        found += [m for m in matches if m.is_dir() and not m.name.startswith(".") and m not in found]
    return found


def resolve_scenes(patterns: list[str], need_lattice: bool, skip_incomplete: bool = False,
                   root: Path = REPO_ROOT) -> list[Path]:
    """Scene folders matching ``patterns`` (sorted, no repeats) that have what the environment reads."""
    found = scene_folders(patterns, root)
    usable, missing = [], []
    for s in found:
        need = [s / "uncertainty" / "camera_driven.npy", s / "uncertainty" / "world_driven.npy"]
        need += [s / "uncertainty" / "lattice.npz"] if need_lattice else [s / "relocaliser" / "model.npz"]
        (usable if all(p.is_file() for p in need) else missing).append(s)
    if missing and not skip_incomplete:
        raise FormatError(missing[0], f"{len(missing)} scene(s) lack their uncertainty stage outputs "
                                      f"(run `make dataset`): {[m.name for m in missing]}")
    if missing:
        log.warning("skipping %d scene(s) without uncertainty outputs: %s", len(missing), [m.name for m in missing])
    if not usable:
        raise FormatError(patterns[0], "no usable scene")
    from aclkit.stages import lacking_default_stages

    for s in usable:
        if lacking := lacking_default_stages(s):
            log.warning("%s was built without the %s stage(s) of a default `make dataset`: it differs from a "
                        "default build (rerun `make dataset`)", s.name, ", ".join(lacking))
    return usable


# ------------------------------------------------------------------------ training


def make_env_fn(scenes: list[Path], env_config: EnvConfig, rank: int):
    def _make():
        import gymnasium as gym
        from stable_baselines3.common.monitor import Monitor

        import policy  # noqa: F401  (registers ActiveLocalization-v0)

        env = gym.make(policy.ENV_ID, scenes=[str(s) for s in scenes], config=env_config)
        return Monitor(env)

    return _make


def _callbacks(cfg: TrainConfig, run_dir: Path, total: int):
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import KVWriter
    from tqdm import tqdm

    class Progress(BaseCallback):
        """A tqdm bar over environment steps (SB3's own needs the `rich` package)."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=self.model.num_timesteps, unit="step", desc=f"train {cfg.name}",
                            dynamic_ncols=True, mininterval=2.0)

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    class EpisodeStats(BaseCallback):
        """Success, stop-rule and step statistics of finished episodes, logged per rollout."""

        def __init__(self):
            super().__init__()
            self.window: list[tuple[bool, bool, int]] = []

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done and "episode" in info:
                    self.window.append((bool(info.get("success")), bool(info.get("confident")), int(info["step"])))
            self.window = self.window[-200:]
            return True

        def _on_rollout_end(self) -> None:
            if self.window:
                w = np.array(self.window, dtype=np.float64)
                self.logger.record("rollout/success_rate", float(w[:, 0].mean()))
                self.logger.record("rollout/stop_rate", float(w[:, 1].mean()))
                self.logger.record("rollout/steps_mean", float(w[:, 2].mean()))

    class CurvesCSV(KVWriter):
        """An SB3 logger output that keeps every dump's scalars as one row of a CSV file, rewritten atomically.

        Columns are the union of the keys logged so far (SB3 adds the train/ losses after the first update),
        in first-seen order, with ``timesteps`` first. A resumed run starts from a checkpoint, so rows logged
        after it by the interrupted run are dropped: the file then reads as one run.
        """

        def __init__(self, path: Path, resumed_at: int):
            self.path = Path(path)
            self.rows: list[dict[str, str]] = []
            if self.path.is_file():
                with self.path.open(newline="") as f:
                    self.rows = [r for r in csv.DictReader(f) if int(float(r["timesteps"])) <= resumed_at]

        def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
            row = {"timesteps": str(int(step))}
            for key, value in key_values.items():
                excluded = key_excluded.get(key) or ()
                if "csv" in excluded or isinstance(value, (str, bytes)) or not np.isscalar(value):
                    continue
                row[key] = repr(float(value))
            self.rows.append(row)
            self._save()

        def _save(self) -> None:
            columns = list(dict.fromkeys(k for r in self.rows for k in r))
            with fileio.atomic_open(self.path, "w") as f:
                w = csv.DictWriter(f, fieldnames=columns, lineterminator="\n")
                w.writeheader()
                w.writerows(self.rows)

        def close(self) -> None:
            pass

    class Curves(BaseCallback):
        """Adds ``curves.csv`` to the run's logger outputs (beside TensorBoard, which SB3 sets up itself)."""

        def _on_training_start(self) -> None:
            self.model.logger.output_formats.append(CurvesCSV(run_dir / CURVES_FILE, self.model.num_timesteps))

        def _on_step(self) -> bool:
            return True

    every = max(1, cfg.checkpoint_every // cfg.n_envs)  # CheckpointCallback counts vector steps
    ckpt = CheckpointCallback(every, str(run_dir / "checkpoints"), name_prefix="ckpt")
    return CallbackList([Progress(), EpisodeStats(), Curves(), ckpt])


CURVES_FILE = "curves.csv"
RUN_LOG = "run.json"


def log_segment(run_dir: Path, started: str, start_steps: int, end_steps: int) -> dict[str, Any]:
    """Append one training segment (a first run or a resume) to ``run.json``; returns the whole log."""
    path = run_dir / RUN_LOG
    record = fileio.read_json(path) if path.is_file() else {"segments": []}
    record["segments"].append({"started": started, "finished": utc_now(), "start_steps": start_steps,
                               "end_steps": end_steps, "git": git_revision()})
    fileio.write_json(path, record)
    return record


def latest_checkpoint(run_dir: Path) -> Path | None:
    ckpts = []
    for p in (run_dir / "checkpoints").glob("ckpt_*_steps.zip"):
        m = re.fullmatch(r"ckpt_(\d+)_steps\.zip", p.name)
        if m:
            ckpts.append((int(m.group(1)), p))
    return max(ckpts)[1] if ckpts else None


def linear_schedule(lr: float):
    return lambda progress_remaining: lr * progress_remaining


def build_model(cfg: TrainConfig, vec_env, tb_dir: Path | None):
    from stable_baselines3 import PPO

    from policy.agent.network import policy_kwargs

    p = cfg.ppo
    lr = linear_schedule(p.learning_rate) if p.lr_schedule == "linear" else p.learning_rate
    return PPO("MultiInputPolicy", vec_env, learning_rate=lr, n_steps=p.n_steps, batch_size=p.batch_size,
               n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
               ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm,
               policy_kwargs=policy_kwargs(cfg.network), tensorboard_log=str(tb_dir) if tb_dir else None,
               seed=cfg.seed, device=device_name(cfg.device), verbose=0)


def device_name(name: str) -> str:
    """A run's ``device`` setting as torch names it ("auto": CUDA when there is one)."""
    if name != "auto":
        return str(name)
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's CPU threads set to ``n`` while the block runs (0: left as they are), restored after."""
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def record_run_config(run_dir: Path, current: dict[str, Any], resume: bool,
                      free: tuple[str, ...] = ("total_timesteps",)) -> None:
    """Write the run's ``config.yaml``; a resumed run must match the one saved, except the keys in ``free``."""
    saved = run_dir / "config.yaml"
    if saved.is_file() and resume:
        before = fileio.read_yaml(saved)
        diff = sorted(k for k in set(before) | set(current) if k not in free and before.get(k) != current.get(k))
        if diff:
            raise FormatError(saved, f"the run's configuration differs in {diff}: use another name or out_dir")
    fileio.write_yaml(saved, current)


def resume_or_build(run_dir: Path, resume: bool, vec_env, device: str, tb_dir: Path | None, build):
    """(model, checkpoint): the run's newest SB3 checkpoint loaded onto ``vec_env`` when resuming and there is
    one (checkpoint None otherwise: ``build()`` makes a fresh model)."""
    from stable_baselines3 import PPO

    ckpt = latest_checkpoint(run_dir) if resume else None
    if ckpt is None:
        return build(), None
    log.info("resuming from %s", ckpt)
    return PPO.load(ckpt, env=vec_env, device=device_name(device),
                    custom_objects={"tensorboard_log": str(tb_dir) if tb_dir else None}), ckpt


def train(cfg: TrainConfig, out_dir: Path | None = None, resume: bool = True, progress: bool = True,
          tensorboard: bool = True) -> dict[str, Any]:
    """Train (or resume) the run ``cfg``; returns a summary (paths, steps, seconds)."""
    with torch_threads(cfg.torch_threads):
        return _train(cfg, out_dir, resume, progress, tensorboard)


def _train(cfg: TrainConfig, out_dir: Path | None, resume: bool, progress: bool, tensorboard: bool) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    run_dir = Path(out_dir) if out_dir else (REPO_ROOT / cfg.out_dir / cfg.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    record_run_config(run_dir, config_to_dict(cfg), resume)
    scenes = resolve_scenes(cfg.scenes, cfg.env.mode == "cached", cfg.skip_incomplete_scenes)
    log.info("training on %d scene(s): %s", len(scenes), [s.name for s in scenes])
    fns = [make_env_fn(scenes, cfg.env, i) for i in range(cfg.n_envs)]
    vec = SubprocVecEnv(fns, start_method="spawn") if cfg.vec_env == "subproc" else DummyVecEnv(fns)
    tb_dir = run_dir / "tb" if tensorboard else None
    try:
        model, ckpt = resume_or_build(run_dir, resume, vec, cfg.device, tb_dir, lambda: build_model(cfg, vec, tb_dir))
        imitation = None
        if cfg.teacher is not None:  # behaviour cloning and DAgger first; skipped phase by phase once done
            from policy.agent import imitation as im

            imitation = (im.summary(im.finished_rows(run_dir, cfg.teacher)) if ckpt is not None
                         else im.pretrain(cfg, model.policy, scenes, run_dir, progress, tensorboard, resume))
        start_steps = model.num_timesteps
        remaining = cfg.total_timesteps - start_steps
        started = utc_now()
        t0 = time.perf_counter()
        if remaining > 0:
            callbacks = _callbacks(cfg, run_dir, cfg.total_timesteps)
            if not progress:
                callbacks.callbacks = callbacks.callbacks[1:]
            if cfg.teacher is not None and cfg.teacher.value_warmup_steps:
                from policy.agent.imitation import value_warmup_callback

                callbacks.callbacks.append(value_warmup_callback(cfg.teacher.value_warmup_steps))
            model.learn(remaining, callback=callbacks, reset_num_timesteps=ckpt is None, tb_log_name="ppo",
                        progress_bar=False)
        seconds = time.perf_counter() - t0
        model.save(run_dir / "final.zip")
        run_log = log_segment(run_dir, started, int(start_steps), int(model.num_timesteps))
        export = run_dir / f"policy-{cfg.name}.zip"
        meta = run_provenance(run_log, int(model.num_timesteps), scenes)
        if imitation is not None:
            meta["imitation"] = imitation
        export_policy(model.policy, cfg, export, meta, curves=run_dir / CURVES_FILE,
                      teacher_curves=run_dir / TEACHER_CSV if imitation is not None else None)
    finally:
        vec.close()
    return {"run_dir": str(run_dir), "export": str(export), "timesteps": int(model.num_timesteps),
            "resumed_from": str(ckpt) if ckpt else None, "steps_this_run": int(model.num_timesteps - start_steps),
            "seconds": seconds}


# ------------------------------------------------------------- the shipped policy


def scene_stages(scenes: list[Path]) -> dict[str, list[str] | None]:
    """The stages each training scene was built with (its manifest's record; None: no manifest), so an
    exported policy says what kind of data it learned from."""
    from aclkit.stages import built_stages

    return {s.name: built_stages(s) for s in scenes}


def scene_stage_versions(scenes: list[Path]) -> dict[str, dict[str, int] | None]:
    """The version of each stage each training scene was built with (None: no manifest)."""
    from aclkit.stages import built_stages

    out: dict[str, dict[str, int] | None] = {}
    for s in scenes:
        stages = built_stages(s)
        recorded = fileio.read_json(s / "manifest.json").get("stage_versions", {}) if stages is not None else {}
        out[s.name] = None if stages is None else {st: int(recorded.get(st, 1)) for st in stages}
    return out


def run_provenance(run_log: dict[str, Any], timesteps: int, scenes: list[Path]) -> dict[str, Any]:
    """What an exported policy records of the run that made it."""
    segments = run_log["segments"]
    return {"timesteps": timesteps, "git": segments[-1]["git"],
            "run": {"started": segments[0]["started"], "finished": segments[-1]["finished"], "segments": segments},
            "scenes": [s.name for s in scenes], "scene_stages": scene_stages(scenes),
            "scene_stage_versions": scene_stage_versions(scenes)}


def export_policy(sb3_policy, cfg: TrainConfig, path: Path | str, meta: dict[str, Any] | None = None,
                  curves: Path | None = None, teacher_curves: Path | None = None) -> Path:
    """Write the policy's weights (no optimizer state), its configuration, its provenance (``meta``) and its
    training curves (``curves``, a ``curves.csv``, and ``teacher_curves``, the imitation's ``teacher.csv``, when
    given and present) as one small zip."""
    import torch

    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in sb3_policy.state_dict().items()}, buf)
    record = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "created": utc_now(), **(meta or {})}
    with fileio.atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("meta.json", json.dumps(record, indent=1))
            z.writestr("config.yaml", _yaml_text(config_to_dict(cfg)))
            z.writestr("weights.pt", buf.getvalue())
            if curves is not None and Path(curves).is_file():
                z.write(curves, CURVES_FILE)
            if teacher_curves is not None and Path(teacher_curves).is_file():
                z.write(teacher_curves, TEACHER_CSV)
    return Path(path)


def _yaml_text(data: dict[str, Any]) -> str:
    return fileio.yaml_text(data, flow=False)


class TrainedPolicy:
    """A loaded policy: ``act(obs)`` for one observation of ``ActiveLocalization-v0``."""

    def __init__(self, sb3_policy, config: TrainConfig, meta: dict[str, Any]):
        self.policy = sb3_policy
        self.config = config
        self.meta = meta

    @property
    def env_config(self) -> EnvConfig:
        """The environment settings the policy was trained with (its observation must match)."""
        return self.config.env

    def act(self, obs: dict[str, np.ndarray], deterministic: bool = True) -> int:
        action, _ = self.policy.predict(obs, deterministic=deterministic)
        return int(np.asarray(action).reshape(-1)[0])

    def action_probabilities(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The policy's distribution over the actions (A,) for one observation (float64, sums to 1)."""
        import torch

        obs_t, _ = self.policy.obs_to_tensor(obs)
        with torch.no_grad():
            probs = self.policy.get_distribution(obs_t).distribution.probs
        p = probs.cpu().numpy().reshape(-1).astype(np.float64)
        return p / p.sum()

    def sample(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> int:
        """An action drawn from the policy's distribution with ``rng`` (not torch's global generator),
        so a caller that seeds ``rng`` per episode repeats every episode."""
        p = self.action_probabilities(obs)
        return int(rng.choice(len(p), p=p))

    def act_batch(self, obs: dict[str, np.ndarray], deterministic: bool = True) -> np.ndarray:
        """Actions (B,) for a batch of observations (each array with a leading batch axis)."""
        action, _ = self.policy.predict(obs, deterministic=deterministic)
        return np.asarray(action).reshape(-1)


def _build_policy(cfg: TrainConfig, device: str = "cpu"):
    from gymnasium import spaces
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    from policy.agent.motion import ACTION_NAMES
    from policy.agent.network import policy_kwargs
    from policy.agent.observations import observation_space

    pol = MultiInputActorCriticPolicy(observation_space(cfg.env.observation), spaces.Discrete(len(ACTION_NAMES)),
                                      lambda _: 0.0, **policy_kwargs(cfg.network))
    return pol.to(device)


def load_policy(path: Path | str, device: str = "cpu") -> TrainedPolicy:
    """An exported policy zip (``export_policy``) or an SB3 checkpoint of a run (its ``config.yaml`` in the run
    folder, one or two levels up)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "policy file not found")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            if "meta.json" in names and "weights.pt" in names:
                meta = json.loads(z.read("meta.json"))
                if meta.get("format") != EXPORT_FORMAT:
                    raise FormatError(path, f"not an exported policy (format {meta.get('format')!r})")
                if meta.get("version") != EXPORT_VERSION:
                    raise FormatError(path, f"policy format version {meta.get('version')}, this reader knows "
                                            f"{EXPORT_VERSION}")
                import yaml

                cfg = config_from_dict(yaml.safe_load(z.read("config.yaml")), f"{path}:config.yaml")
                state = torch.load(io.BytesIO(z.read("weights.pt")), map_location=device, weights_only=True)
                pol = _build_policy(cfg, device)
                pol.load_state_dict(state)
                pol.set_training_mode(False)
                return TrainedPolicy(pol, cfg, meta)
            if "policy.pth" in names:  # a full SB3 model
                for parent in (path.parent, path.parent.parent):
                    if (parent / "config.yaml").is_file():
                        cfg = config_from_dict(fileio.read_yaml(parent / "config.yaml"), parent / "config.yaml")
                        break
                else:
                    raise FormatError(path, "an SB3 checkpoint needs its run's config.yaml beside it or one level up")
                from stable_baselines3 import PPO

                model = PPO.load(path, device=device)
                model.policy.set_training_mode(False)
                return TrainedPolicy(model.policy, cfg, {"format": "sb3", "timesteps": int(model.num_timesteps)})
    except zipfile.BadZipFile as e:
        raise FormatError(path, f"not a zip file: {e}") from e
    raise FormatError(path, "neither an exported policy nor an SB3 checkpoint")


# --------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m policy.agent.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="cpu-small",
                    help=f"configuration name in policy/configs/ or a YAML path (available: {available_configs()})")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: <out_dir>/<name>)")
    ap.add_argument("--timesteps", type=int, default=None, help="override total_timesteps")
    ap.add_argument("--fresh", action="store_true", help="ignore existing checkpoints (start over)")
    ap.add_argument("--no-tensorboard", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        if args.timesteps is not None:
            cfg = dataclasses.replace(cfg, total_timesteps=args.timesteps)
        summary = train(cfg, args.out, resume=not args.fresh, tensorboard=not args.no_tensorboard)
    except FormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
