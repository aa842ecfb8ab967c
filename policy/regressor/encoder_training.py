"""Pretrain the scene-agnostic encoder: one shared encoder, one head per training scene, trained together.

    .venv/bin/python -m policy.regressor.encoder_training --config policy/regressor/configs/encoder.yaml
    (or ``make regressor-encoder``; ``--max-scenes 0`` uses every train scene whose render stage has run)

Reads the basis streams of ``config.data``'s scenes (``PretrainData``), draws
``batch_size`` random crops per step (random scene, frame, scale, crop,
gamma and noise), predicts every crop's cells with its scene's head and
minimises the robust 3-D loss against the depth back-projected scene
coordinates (``policy.regressor.coordinates``). Heads start at their scene's
mean coordinate. Only the encoder is kept: the heads were scaffolding.

Run folder (``runs/regressor-<name>/`` by default): ``checkpoint.pt`` (every
``checkpoint_every`` steps, atomic; a rerun resumes from it, bit-for-bit the
same as an uninterrupted run up to thread scheduling), ``curve.csv`` (step,
loss, median error of the batch's cells, share within 10 cm, tau, learning
rate, wall seconds), ``config.yaml``. At the end the encoder, its config and the
curve are exported to ``policy/artifacts/regressor-encoder-<name>.{pt,yaml}``
and ``-curve.csv``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.provenance import git_revision, utc_now
from aclkit.recipe import REPO_ROOT
from aclkit.scene_format import Frame, partial_folder, read_stream
from policy.regressor.coordinates import cell_grid, cell_world_points, encoder_input, working_size
from policy.regressor.network import STRIDE, Encoder, Head, loss_at, save_encoder
from policy.regressor.settings import PretrainConfig, PretrainData, from_mapping, plain

log = logging.getLogger("aclkit.policy.regressor")

ARTIFACTS = REPO_ROOT / "policy" / "artifacts"
CONFIG_DIR = REPO_ROOT / "policy" / "regressor" / "configs"  # not policy/configs: those are PPO runs
CURVE_FIELDS = ("step", "loss", "median_error_m", "within_10cm", "tau_m", "lr", "wall_s")


def load_pretrain_config(path: Path | str) -> PretrainConfig:
    path = Path(path)
    return from_mapping(PretrainConfig, fileio.read_yaml(path), path)


def encoder_artifact(name: str, folder: Path = ARTIFACTS) -> Path:
    return folder / f"regressor-encoder-{name}.pt"


# ------------------------------------------------------------------ data


class TrainScene:
    """One scene's basis stream in memory: intrinsics, frames with finite poses, and its id."""

    def __init__(self, scene_id: str, intr: Intrinsics, frames: list[Frame]):
        self.scene_id = scene_id
        self.intr = intr
        self.frames = frames


def _render_finished(folder: Path) -> bool:
    """Whether a scene folder's basis stream is completely rendered (its final folder, or a partial one whose
    ``build.json`` records the render stage)."""
    if not folder.name.startswith("."):
        return (folder / "manifest.json").is_file()
    try:
        stages = fileio.read_json(folder / "build.json").get("stages", {})
    except FormatError:
        return False
    return "render" in stages


def pretrain_scene_folders(data: PretrainData, root: Path = REPO_ROOT) -> list[Path]:
    """The scene folders ``data`` selects, in split order; FormatError when none is usable."""
    dataset = Path(data.dataset) if Path(data.dataset).is_absolute() else root / data.dataset
    splits = fileio.read_yaml(dataset / "splits.yaml")
    if not isinstance(splits, dict) or data.split not in splits:
        raise FormatError(dataset / "splits.yaml", f"no split {data.split!r}")
    found = []
    for scene_id in splits[data.split] or []:
        final = dataset / "scenes" / scene_id
        for folder in (final, partial_folder(final)):
            if folder.is_dir() and _render_finished(folder):
                found.append(folder)
                break
        if data.max_scenes and len(found) >= data.max_scenes:
            break
    if not found:
        raise FormatError(dataset, f"no scene of split {data.split!r} has a finished render stage "
                                   f"(build them: `aclkit dataset --stages scene,scan,render`)")
    return found


def load_train_scene(folder: Path) -> TrainScene:
    plan = fileio.read_json(folder / "basis" / "scan.json")
    if not isinstance(plan, dict) or "stream" not in plan:
        raise FormatError(folder / "basis" / "scan.json", "missing field 'stream'")
    intr, frames = read_stream(folder / "basis" / plan["stream"])
    frames = [f for f in frames if np.all(np.isfinite(f.world_from_cam))]
    if not frames:
        raise FormatError(folder / "basis" / plan["stream"], "no frame with a finite pose")
    name = folder.name
    if name.startswith(".") and name.endswith(".partial"):
        name = name[1:-len(".partial")]
    return TrainScene(name, intr, frames)


def scene_centre(scene: TrainScene, image_height: int) -> np.ndarray:
    """(3,) mean world point of the scene's valid cells at the working size (the head's starting output)."""
    pts = []
    for f in scene.frames:
        grid = cell_grid(scene.intr.width, scene.intr.height,
                         working_size(scene.intr.width, scene.intr.height, image_height))
        w, ok = cell_world_points(f.depth, f.world_from_cam, scene.intr, grid)
        pts.append(w[ok])
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    return allp.mean(0) if len(allp) else np.zeros(3)


# ------------------------------------------------------------------ training


class MultiSceneModel(torch.nn.Module):
    def __init__(self, config: PretrainConfig, n_scenes: int):
        super().__init__()
        self.encoder = Encoder(config.encoder)
        self.heads = torch.nn.ModuleList(Head(config.encoder.feature_dim, config.head) for _ in range(n_scenes))


def crop_size(config: PretrainConfig, scenes: list[TrainScene]) -> tuple[int, int]:
    """The crop (w, h): the configured one, shrunk to fit every scene's frames at the smallest scale."""
    cw, ch = config.crop_width, config.crop_height
    for s in scenes:
        w, h = working_size(s.intr.width, s.intr.height, config.encoder.image_height, config.augment.scale_min)
        cw, ch = min(cw, w), min(ch, h)
    return cw, ch


def sample_batch(config: PretrainConfig, scenes: list[TrainScene], crop: tuple[int, int],
                 rng: np.random.Generator) -> tuple[torch.Tensor, list[int], torch.Tensor, torch.Tensor]:
    """Images (B, C, ch, cw), each crop's scene index, targets (B, ch/8, cw/8, 3) and validity (B, ch/8, cw/8)."""
    cw, ch = crop
    images, which, targets, valid = [], [], [], []
    a = config.augment
    for _ in range(config.batch_size):
        k = int(rng.integers(len(scenes)))
        s = scenes[k]
        f = s.frames[int(rng.integers(len(s.frames)))]
        scale = float(np.exp(rng.uniform(math.log(a.scale_min), math.log(a.scale_max))))
        work = working_size(s.intr.width, s.intr.height, config.encoder.image_height, scale)
        work = (max(work[0], cw), max(work[1], ch))
        ox = int(rng.integers(work[0] - cw + 1))
        oy = int(rng.integers(work[1] - ch + 1))
        images.append(encoder_input(f.color, config.encoder.input_mode, work, (ox, oy, cw, ch), a, rng))
        grid = cell_grid(s.intr.width, s.intr.height, work, (ox, oy), (cw // STRIDE, ch // STRIDE))
        w, ok = cell_world_points(f.depth, f.world_from_cam, s.intr, grid)
        which.append(k)
        targets.append(torch.from_numpy(w.astype(np.float32)))
        valid.append(torch.from_numpy(ok))
    return torch.stack(images), which, torch.stack(targets), torch.stack(valid)


def _write_curve(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    fileio.write_text(path, buf.getvalue())


def _save_checkpoint(path: Path, step: int, model: MultiSceneModel, opt: torch.optim.Optimizer,
                     rng: np.random.Generator, rows: list[dict[str, Any]], wall: float, scene_ids: list[str]) -> None:
    record = {"step": step, "model": model.state_dict(), "optimizer": opt.state_dict(),
              "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "curve": rows, "wall_s": wall,
              "scenes": scene_ids}
    with fileio.atomic_path(path) as tmp:
        torch.save(record, tmp)


def pretrain(config: PretrainConfig, run_dir: Path, artifacts: Path = ARTIFACTS, progress: bool = True,
             root: Path = REPO_ROOT, max_new_steps: int | None = None) -> Path | None:
    """Train (resuming from ``run_dir/checkpoint.pt`` when there is one) and export; returns the encoder's path.

    ``max_new_steps``: stop after that many steps of this call, at a checkpoint (it must be a multiple of
    ``checkpoint_every``), without exporting (returns None unless the run is then complete); a later call
    resumes. The whole run is the same as one uninterrupted call."""
    if max_new_steps is not None and (max_new_steps < 1 or max_new_steps % config.checkpoint_every):
        raise ValueError(f"max_new_steps must be a positive multiple of checkpoint_every "
                         f"({config.checkpoint_every}), got {max_new_steps}")
    from tqdm import tqdm

    torch.set_num_threads(config.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    folders = pretrain_scene_folders(config.data, root)
    scenes = [load_train_scene(f) for f in folders]
    scene_ids = [s.scene_id for s in scenes]
    log.info("pretraining on %d scene(s): %s (%d frames)", len(scenes), ", ".join(scene_ids),
             sum(len(s.frames) for s in scenes))
    cfg_path = run_dir / "config.yaml"
    if cfg_path.is_file():  # a resumed run may change its thread count (how it runs), nothing else (what it learns)
        before = {k: v for k, v in fileio.read_yaml(cfg_path).items() if k != "threads"}
        if before != {k: v for k, v in plain(config).items() if k != "threads"}:
            raise FormatError(cfg_path, "the run folder holds another configuration; use a new --out or remove it")
    fileio.write_yaml(cfg_path, plain(config))

    torch.manual_seed(config.seed)
    model = MultiSceneModel(config, len(scenes))
    for head, s in zip(model.heads, scenes):
        head.centre.copy_(torch.from_numpy(scene_centre(s, config.encoder.image_height).astype(np.float32)))
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    rows: list[dict[str, Any]] = []
    start, wall0 = 0, 0.0
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.is_file():
        record = torch.load(ckpt, map_location="cpu", weights_only=True)
        if record["scenes"] != scene_ids:
            raise FormatError(ckpt, f"checkpoint was trained on {record['scenes']}, this run reads {scene_ids}")
        model.load_state_dict(record["model"])
        opt.load_state_dict(record["optimizer"])
        rng.bit_generator.state = record["rng"]
        torch.set_rng_state(record["torch_rng"])
        rows, start, wall0 = list(record["curve"]), int(record["step"]), float(record["wall_s"])
        log.info("resuming at step %d", start)
    crop = crop_size(config, scenes)
    end = config.steps if max_new_steps is None else min(config.steps, start + max_new_steps)
    t0 = time.perf_counter()
    acc = {"loss": 0.0, "median": 0.0, "within": 0.0, "n": 0}
    bar = tqdm(range(start, end), initial=start, total=config.steps, desc=f"encoder {config.name}",
               unit="step", disable=not progress)
    for step in bar:
        progress_frac = step / max(1, config.steps - 1)
        lr = config.lr + (config.lr_end - config.lr) * progress_frac
        for g in opt.param_groups:
            g["lr"] = lr
        images, which, targets, valid = sample_batch(config, scenes, crop, rng)
        feats = model.encoder(images)
        preds, trues = [], []
        for b, k in enumerate(which):
            p = model.heads[k](feats[b:b + 1])[0].permute(1, 2, 0)  # (h, w, 3)
            preds.append(p[valid[b]])
            trues.append(targets[b][valid[b]])
        pred, true = torch.cat(preds), torch.cat(trues)
        if len(pred):  # (a batch of crops without valid depth teaches nothing)
            loss = loss_at(config.loss, pred, true, progress_frac)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                err = torch.linalg.vector_norm(pred - true, dim=-1)
                acc["loss"] += float(loss.detach())
                acc["median"] += float(err.median())
                acc["within"] += float((err < 0.1).float().mean())
                acc["n"] += 1
        done = step + 1
        if done % config.checkpoint_every == 0 or done == config.steps:
            n = max(1, acc["n"])
            row = {"step": done, "loss": round(acc["loss"] / n, 5), "median_error_m": round(acc["median"] / n, 4),
                   "within_10cm": round(acc["within"] / n, 4), "tau_m": round(config.loss.tau(progress_frac), 4),
                   "lr": f"{lr:.3g}", "wall_s": round(wall0 + time.perf_counter() - t0, 1)}
            rows.append(row)
            acc = {"loss": 0.0, "median": 0.0, "within": 0.0, "n": 0}
            bar.set_postfix(loss=row["loss"], median_m=row["median_error_m"])
            _write_curve(run_dir / "curve.csv", rows)
            _save_checkpoint(ckpt, done, model, opt, rng, rows, wall0 + time.perf_counter() - t0, scene_ids)
    if end < config.steps:
        return None
    return _export(config, model.encoder, scene_ids, sum(len(s.frames) for s in scenes), config.steps, rows,
                   wall0 + time.perf_counter() - t0, artifacts, root)


def _export(config: PretrainConfig, encoder: Encoder, scene_ids: list[str], frames: int, steps_done: int,
            rows: list[dict[str, Any]], wall: float, artifacts: Path, root: Path) -> Path:
    provenance = {"trained_utc": utc_now(), "git": git_revision(root), "config": plain(config),
                  "scenes": scene_ids, "frames": frames, "steps": steps_done, "steps_planned": config.steps,
                  "wall_s": round(wall, 1), "threads": config.threads, "final": rows[-1] if rows else None}
    out = encoder_artifact(config.name, artifacts)
    save_encoder(out, encoder, provenance)
    fileio.write_yaml(out.with_suffix(".yaml"), {"provenance": {k: v for k, v in provenance.items() if k != "config"},
                                                 **plain(config)})
    _write_curve(out.with_name(out.stem + "-curve.csv"), rows)
    log.info("encoder written to %s (%d of %d steps)", out, steps_done, config.steps)
    return out


def export_checkpoint(config: PretrainConfig, run_dir: Path, artifacts: Path = ARTIFACTS,
                      root: Path = REPO_ROOT) -> Path:
    """Export the encoder of the run's last checkpoint (a run stopped early: its provenance says ``steps`` done
    of ``steps_planned``, and the learning rate had not finished its decay)."""
    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.is_file():
        raise FormatError(ckpt, "no checkpoint to export")
    record = torch.load(ckpt, map_location="cpu", weights_only=True)
    model = MultiSceneModel(config, len(record["scenes"]))
    model.load_state_dict(record["model"])
    frames = sum(len(load_train_scene(f).frames) for f in pretrain_scene_folders(config.data, root))
    return _export(config, model.encoder, list(record["scenes"]), frames, int(record["step"]), list(record["curve"]),
                   float(record["wall_s"]), artifacts, root)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(CONFIG_DIR / "encoder.yaml"), help="a PretrainConfig YAML")
    ap.add_argument("--max-scenes", type=int, default=None, help="override data.max_scenes (0: every scene)")
    ap.add_argument("--steps", type=int, default=None, help="override steps")
    ap.add_argument("--name", default=None, help="override name (the artefact's)")
    ap.add_argument("--threads", type=int, default=None, help="override threads (a resumed run may change it)")
    ap.add_argument("--out", default=None, help="run folder (default runs/regressor-<name>)")
    ap.add_argument("--artifacts", default=str(ARTIFACTS), help="where the encoder is exported")
    ap.add_argument("--export-checkpoint", action="store_true",
                    help="only export the run folder's last checkpoint (a run stopped early), no training")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = load_pretrain_config(args.config)
    if args.max_scenes is not None:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, max_scenes=args.max_scenes))
    if args.steps is not None:
        config = dataclasses.replace(config, steps=args.steps)
    if args.name is not None:
        config = dataclasses.replace(config, name=args.name)
    if args.threads is not None:
        config = dataclasses.replace(config, threads=args.threads)
    run_dir = Path(args.out) if args.out else REPO_ROOT / "runs" / f"regressor-{config.name}"
    if args.export_checkpoint:
        export_checkpoint(config, run_dir, Path(args.artifacts))
    else:
        pretrain(config, run_dir, Path(args.artifacts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
