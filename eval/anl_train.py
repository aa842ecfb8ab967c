"""PPO training of the ANL policy (``eval.anl``) on the train split, and its shipped checkpoint format.

``make train-anl [ANL_CONFIG=<name>]`` (``python -m eval.anl_train --config <name>``) reads
``eval/configs/<name>.yaml`` (or a path): an ``AnlTrainConfig``, every default visible below. A run writes to
``<out_dir>/<name>/`` what ``policy.agent.train`` writes for the main policy (its helpers do it): ``config.yaml``
(a resumed run must match it), ``run.json`` (each segment), ``curves.csv`` (every logged scalar per rollout),
``tb/``, ``checkpoints/`` (full SB3 checkpoints, optimizer included), ``final.zip`` and the export
``anl-<name>.zip``: the policy's weights, its ``AnlConfig``, the step limit it trained with, ``curves.csv`` and
provenance; no optimizer state (small). ``policy/artifacts/anl.zip`` is the copy the method ``anl`` runs.

Rerunning the same command resumes from the newest checkpoint until ``total_timesteps``. ``wall_clock_limit_s``
(> 0) ends a segment after that many seconds with a checkpoint, so a session with a time budget stops cleanly
and the next run goes on from there.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import io
import json
import logging
import re
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.provenance import utc_now
from aclkit.recipe import REPO_ROOT, coerce_option
from eval.anl import ANL_FORMAT, ANL_VERSION, AnlConfig
from policy.agent.motion import MotionConfig
from policy.agent.train import (CURVES_FILE, PPOConfig, check_ppo, device_name, linear_schedule, log_segment,
                                record_run_config, resume_or_build, scene_folders, strict_config, torch_threads)

log = logging.getLogger("aclkit.eval.anl")

CONFIG_DIR = REPO_ROOT / "eval" / "configs"


class VecEnvKind(enum.StrEnum):
    DUMMY = "dummy"  # the environments in this process (2 cores: the filter and the update share them anyway)
    SUBPROC = "subproc"  # one process per environment


class Device(enum.StrEnum):
    AUTO = "auto"
    CPU = "cpu"
    CUDA = "cuda"


class LrSchedule(enum.StrEnum):
    LINEAR = "linear"  # decays to 0 at total_timesteps
    CONSTANT = "constant"


@dataclass
class AnlTrainConfig:
    """One ANL training run. Scene entries are folders or glob patterns, relative to the repository root."""

    name: str
    scenes: list[str]  # train-split scenes with their 'model' stage
    total_timesteps: int
    description: str = ""
    max_steps: int = 100  # episode length (the protocol's step limit: these methods always run to it)
    n_envs: int = 4
    vec_env: VecEnvKind = VecEnvKind.DUMMY
    seed: int = 0
    device: Device = Device.CPU
    torch_threads: int = 1  # 0: torch's default (on a shared 2-core machine, one)
    checkpoint_every: int = 10000  # environment steps between checkpoints
    wall_clock_limit_s: float = 0.0  # > 0: end this segment after that long (with a checkpoint; rerun resumes)
    out_dir: str = "runs"
    anl: AnlConfig = field(default_factory=AnlConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)  # the evaluation environment's (its default)
    ppo: PPOConfig = field(default_factory=PPOConfig)  # policy.agent.train's, SB3 names

    def __post_init__(self) -> None:
        coerce_option(self, "vec_env", VecEnvKind)
        coerce_option(self, "device", Device)


def validate_config(cfg: AnlTrainConfig, where: Path | str) -> AnlTrainConfig:
    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key '{key}': {msg}")

    need(bool(re.fullmatch(r"[A-Za-z0-9_.-]+", cfg.name)), "name", f"{cfg.name!r} must be a safe folder name")
    need(bool(cfg.scenes), "scenes", "at least one scene folder or pattern")
    need(cfg.total_timesteps >= 1, "total_timesteps", "must be >= 1")
    need(cfg.max_steps >= 1, "max_steps", "must be >= 1")
    need(cfg.n_envs >= 1, "n_envs", "must be >= 1")
    need(cfg.checkpoint_every >= 1, "checkpoint_every", "must be >= 1")
    need(cfg.torch_threads >= 0, "torch_threads", "must be >= 0")
    need(cfg.wall_clock_limit_s >= 0, "wall_clock_limit_s", "must be >= 0")
    check_ppo(cfg.ppo, cfg.n_envs, need)
    return cfg


def config_from_dict(data: Any, where: Path | str) -> AnlTrainConfig:
    """Strict: unknown keys, wrong types and out-of-range values are errors naming ``where`` and the key."""
    return validate_config(strict_config(AnlTrainConfig, data, where, "an ANL training configuration"), where)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain YAML/JSON values (enums as their values, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def available_configs() -> list[str]:
    return fileio.yaml_names(CONFIG_DIR)


def load_config(name_or_path: str | Path) -> AnlTrainConfig:
    path = fileio.named_yaml(name_or_path, CONFIG_DIR, "ANL training configuration")
    return config_from_dict(fileio.read_yaml(path), path)


def resolve_scenes(patterns: list[str], root: Path = REPO_ROOT) -> list[Path]:
    """Scene folders matching ``patterns`` (sorted, no repeats) with a scene model and a traversable map."""
    found = scene_folders(patterns, root)
    for s in found:
        for need in (s / "model" / "mesh.ply", s / "maps" / "traversable.yaml"):
            if not need.is_file():
                raise FormatError(need, "missing: ANL trains on scenes with their 'model' stage")
    return found


# ------------------------------------------------------------------------ training


def make_env_fn(scenes: list[Path], cfg: AnlTrainConfig):
    def _make():
        from stable_baselines3.common.monitor import Monitor

        from eval.anl_env import BeliefEnv

        return Monitor(BeliefEnv([str(s) for s in scenes], cfg.anl, cfg.max_steps, cfg.motion))

    return _make


def build_model(cfg: AnlTrainConfig, vec_env, tb_dir: Path | None):
    from stable_baselines3 import PPO

    from eval.anl import policy_kwargs

    p = cfg.ppo
    lr = linear_schedule(p.learning_rate) if p.lr_schedule == LrSchedule.LINEAR else p.learning_rate
    return PPO("MultiInputPolicy", vec_env, learning_rate=lr, n_steps=p.n_steps, batch_size=p.batch_size,
               n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
               ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm,
               policy_kwargs=policy_kwargs(cfg.anl.network), tensorboard_log=str(tb_dir) if tb_dir else None,
               seed=cfg.seed, device=device_name(cfg.device), verbose=0)


def _deadline_callback(seconds: float, run_dir: Path):
    """Ends ``learn`` once ``seconds`` have passed (0: never), saving a checkpoint a rerun resumes from."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Deadline(BaseCallback):
        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()
            self.hit = False

        def _on_step(self) -> bool:
            if seconds > 0 and time.perf_counter() - self.t0 > seconds:
                self.hit = True
                self.model.save(run_dir / "checkpoints" / f"ckpt_{self.model.num_timesteps}_steps.zip")
                log.info("wall-clock limit (%.0f s) reached at %d steps", seconds, self.model.num_timesteps)
                return False
            return True

    return Deadline()


def train(cfg: AnlTrainConfig, out_dir: Path | None = None, resume: bool = True, progress: bool = True,
          tensorboard: bool = True) -> dict[str, Any]:
    """Train (or resume) the run ``cfg``; returns a summary (paths, steps, seconds)."""
    with torch_threads(cfg.torch_threads):
        return _train(cfg, out_dir, resume, progress, tensorboard)


def _train(cfg: AnlTrainConfig, out_dir: Path | None, resume: bool, progress: bool,
           tensorboard: bool) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from policy.agent.train import _callbacks

    run_dir = Path(out_dir) if out_dir else (REPO_ROOT / cfg.out_dir / cfg.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    record_run_config(run_dir, config_to_dict(cfg), resume,
                      free=("total_timesteps", "wall_clock_limit_s", "description"))
    scenes = resolve_scenes(cfg.scenes)
    log.info("training on %d scene(s): %s", len(scenes), [s.name for s in scenes])
    fns = [make_env_fn(scenes, cfg) for _ in range(cfg.n_envs)]
    vec = SubprocVecEnv(fns, start_method="spawn") if cfg.vec_env == VecEnvKind.SUBPROC else DummyVecEnv(fns)
    tb_dir = run_dir / "tb" if tensorboard else None
    try:
        model, ckpt = resume_or_build(run_dir, resume, vec, cfg.device, tb_dir, lambda: build_model(cfg, vec, tb_dir))
        start_steps = model.num_timesteps
        remaining = cfg.total_timesteps - start_steps
        started = utc_now()
        t0 = time.perf_counter()
        deadline = _deadline_callback(cfg.wall_clock_limit_s, run_dir)
        if remaining > 0:
            # policy.agent.train's callbacks: progress bar, episode statistics (info "success": the belief's mode
            # within 20 cm / 90 deg), curves.csv beside TensorBoard, checkpoints.
            callbacks = _callbacks(cfg, run_dir, cfg.total_timesteps)
            if not progress:
                callbacks.callbacks = callbacks.callbacks[1:]
            callbacks.callbacks.append(deadline)
            model.learn(remaining, callback=callbacks, reset_num_timesteps=ckpt is None, tb_log_name="ppo",
                        progress_bar=False)
        seconds = time.perf_counter() - t0
        model.save(run_dir / "final.zip")
        run_log = log_segment(run_dir, started, int(start_steps), int(model.num_timesteps))
        export = run_dir / f"anl-{cfg.name}.zip"
        meta = {"timesteps": int(model.num_timesteps), "scenes": [s.name for s in scenes],
                "run": {"started": run_log["segments"][0]["started"], "finished": run_log["segments"][-1]["finished"],
                        "segments": run_log["segments"]},
                "stopped_by_wall_clock_limit": bool(getattr(deadline, "hit", False))}
        export_anl(model.policy, cfg, export, meta, curves=run_dir / CURVES_FILE)
    finally:
        vec.close()
    return {"run_dir": str(run_dir), "export": str(export), "timesteps": int(model.num_timesteps),
            "resumed_from": str(ckpt) if ckpt else None, "steps_this_run": int(model.num_timesteps - start_steps),
            "seconds": seconds}


# ------------------------------------------------------------- the shipped checkpoint


def export_anl(sb3_policy, cfg: AnlTrainConfig, path: Path | str, meta: dict[str, Any] | None = None,
               curves: Path | None = None) -> Path:
    """The policy's weights (no optimizer state), the run's configuration, its provenance and curves as one zip."""
    import torch

    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in sb3_policy.state_dict().items()}, buf)
    record = {"format": ANL_FORMAT, "version": ANL_VERSION, "created": utc_now(), **(meta or {})}
    with fileio.atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("meta.json", json.dumps(record, indent=1))
            z.writestr("config.yaml", fileio.yaml_text(config_to_dict(cfg), flow=False))
            z.writestr("weights.pt", buf.getvalue())
            if curves is not None and Path(curves).is_file():
                z.write(curves, CURVES_FILE)
    return Path(path)


def read_export(path: Path) -> tuple[AnlConfig, int, dict, dict]:
    """(AnlConfig, training step limit, weights, meta) of an ``export_anl`` zip; FormatError naming the file."""
    import torch
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "ANL checkpoint not found")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            if not {"meta.json", "config.yaml", "weights.pt"} <= names:
                raise FormatError(path, "not an ANL checkpoint (needs meta.json, config.yaml, weights.pt)")
            meta = json.loads(z.read("meta.json"))
            if meta.get("format") != ANL_FORMAT or meta.get("version") != ANL_VERSION:
                raise FormatError(path, f"not an ANL checkpoint of version {ANL_VERSION} (format "
                                        f"{meta.get('format')!r}, version {meta.get('version')!r})")
            cfg = config_from_dict(yaml.safe_load(z.read("config.yaml")), f"{path}:config.yaml")
            state = torch.load(io.BytesIO(z.read("weights.pt")), map_location="cpu", weights_only=True)
    except zipfile.BadZipFile as e:
        raise FormatError(path, f"not a zip file: {e}") from e
    return cfg.anl, cfg.max_steps, state, meta


# --------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.anl_train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="anl",
                    help=f"configuration name in eval/configs/ or a YAML path (available: {available_configs()})")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: <out_dir>/<name>)")
    ap.add_argument("--timesteps", type=int, default=None, help="override total_timesteps")
    ap.add_argument("--wall-clock-limit", type=float, default=None, help="override wall_clock_limit_s")
    ap.add_argument("--fresh", action="store_true", help="ignore existing checkpoints (start over)")
    ap.add_argument("--no-tensorboard", action="store_true")
    ap.add_argument("--ship", action="store_true", help="copy the export to policy/artifacts/anl.zip")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        if args.timesteps is not None:
            cfg = dataclasses.replace(cfg, total_timesteps=args.timesteps)
        if args.wall_clock_limit is not None:
            cfg = dataclasses.replace(cfg, wall_clock_limit_s=args.wall_clock_limit)
        summary = train(cfg, args.out, resume=not args.fresh, tensorboard=not args.no_tensorboard)
    except FormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.ship:
        from eval.anl import ARTIFACT

        import shutil

        with fileio.atomic_path(ARTIFACT) as tmp:
            shutil.copyfile(summary["export"], tmp)
        summary["shipped"] = str(ARTIFACT)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
