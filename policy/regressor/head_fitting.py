"""Fit one scene's head on its posed RGB-D frames, the encoder frozen (ACE's recipe, on a CPU).

1. Buffer: every frame is encoded ``passes`` times (the first at the working
   size, the others rescaled by a random factor with gamma and noise,
   ``AugmentConfig``); of each encoding, a uniform draw of its valid cells
   (depth > 0) is kept, at most ``buffer_size`` in all: the cell's feature
   (float16) and its scene coordinate (depth back-projected, posed).
2. Fit: the head starts at the buffer's mean coordinate and takes ``steps``
   Adam steps on random batches of the buffer, minimising the robust 3-D
   loss with tau falling from ``tau_start_m`` to ``tau_end_m``; the learning
   rate falls linearly from ``lr`` to ``lr_end``.

``fit_head`` returns the head and a ``FitReport`` (timings, buffer size, the
loss curve, the median training error at the start and the end).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from aclkit.conventions import Intrinsics
from aclkit.scene_format import Frame
from policy.regressor.coordinates import cell_grid, cell_world_points, encoder_input, working_size
from policy.regressor.network import Encoder, Head, loss_at
from policy.regressor.settings import HeadFitConfig


@dataclass
class FitReport:
    frames: int
    frames_skipped: int  # no finite pose or no valid depth
    buffer: int  # (feature, coordinate) pairs
    buffer_s: float  # wall seconds to encode the frames
    fit_s: float  # wall seconds of the Adam steps
    threads: int
    curve: list[tuple[int, float, float]] = field(default_factory=list)  # (step, loss, median error m) of a batch
    median_error_start_m: float = float("nan")  # of the whole buffer (first 20000 pairs) before fitting ...
    median_error_end_m: float = float("nan")  # ... and after

    @property
    def total_s(self) -> float:
        return self.buffer_s + self.fit_s

    def to_dict(self) -> dict:
        return {"frames": self.frames, "frames_skipped": self.frames_skipped, "buffer": self.buffer,
                "buffer_s": round(self.buffer_s, 2), "fit_s": round(self.fit_s, 2), "total_s": round(self.total_s, 2),
                "threads": self.threads, "median_error_start_m": round(self.median_error_start_m, 4),
                "median_error_end_m": round(self.median_error_end_m, 4),
                "curve": [[s, round(l, 5), round(m, 4)] for s, l, m in self.curve]}


def build_buffer(encoder: Encoder, frames: Sequence[Frame], intr: Intrinsics, config: HeadFitConfig,
                 rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Features (N, feature_dim) float16, coordinates (N, 3) float32, and the number of frames skipped."""
    ec = encoder.config
    usable = [f for f in frames if np.all(np.isfinite(f.world_from_cam)) and np.any(f.depth > 0)]
    skipped = len(frames) - len(usable)
    if not usable:
        raise ValueError("head fitting: no frame has a finite pose and valid depth")
    base = working_size(intr.width, intr.height, ec.image_height)
    cells = (base[0] // 8) * (base[1] // 8)
    quota = max(1, min(cells, config.buffer_size // (len(usable) * config.passes)))
    feats, coords = [], []
    with torch.no_grad():
        for f in usable:
            if f.color.shape[:2] != (intr.height, intr.width):
                raise ValueError(f"{f.name}: colour is {f.color.shape[:2]}, the intrinsics say "
                                 f"{intr.height}x{intr.width}")
            for p in range(config.passes):
                if p == 0:
                    work, aug = base, None
                else:
                    a = config.augment
                    scale = float(np.exp(rng.uniform(np.log(a.scale_min), np.log(a.scale_max))))
                    work, aug = working_size(intr.width, intr.height, ec.image_height, scale), a
                x = encoder_input(f.color, ec.input_mode, work, None, aug, rng)
                fm = encoder(x[None])[0]  # (F, h, w)
                grid = cell_grid(intr.width, intr.height, work)
                world, ok = cell_world_points(f.depth, f.world_from_cam, intr, grid)
                idx = np.flatnonzero(ok.ravel())
                if len(idx) == 0:
                    continue
                if len(idx) > quota:
                    idx = np.sort(rng.choice(idx, quota, replace=False))
                t = torch.from_numpy(idx)
                feats.append(fm.flatten(1)[:, t].T.to(torch.float16))
                coords.append(torch.from_numpy(world.reshape(-1, 3)[idx].astype(np.float32)))
    if not feats:
        raise ValueError("head fitting: no valid cell in any frame")
    return torch.cat(feats), torch.cat(coords), skipped


def _median_error(head: Head, feats: torch.Tensor, coords: torch.Tensor) -> float:
    with torch.no_grad():
        n = min(len(feats), 20000)
        return float(torch.linalg.vector_norm(head.forward_flat(feats[:n].float()) - coords[:n], dim=-1).median())


def fit_head(encoder: Encoder, frames: Sequence[Frame], intr: Intrinsics, config: HeadFitConfig,
             progress: bool = False) -> tuple[Head, FitReport]:
    """A head fitted to ``frames`` (posed RGB-D, ``intr`` their intrinsics); deterministic under ``config.seed``
    for a given thread count."""
    from tqdm import tqdm

    old_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        rng = np.random.default_rng(config.seed)
        torch.manual_seed(config.seed)
        t0 = time.perf_counter()
        feats, coords, skipped = build_buffer(encoder, frames, intr, config, rng)
        buffer_s = time.perf_counter() - t0
        head = Head(encoder.config.feature_dim, config.head)
        head.centre.copy_(coords.mean(0))
        start_err = _median_error(head, feats, coords)
        opt = torch.optim.Adam(head.parameters(), lr=config.lr)
        gen = torch.Generator().manual_seed(config.seed)
        curve = []
        t1 = time.perf_counter()
        every = max(1, config.steps // 20)
        for step in tqdm(range(config.steps), desc="head", unit="step", disable=not progress):
            frac = step / max(1, config.steps - 1)
            for g in opt.param_groups:
                g["lr"] = config.lr + (config.lr_end - config.lr) * frac
            idx = torch.randint(len(feats), (min(config.batch_size, len(feats)),), generator=gen)
            pred = head.forward_flat(feats[idx].float())
            loss = loss_at(config.loss, pred, coords[idx], frac)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % every == 0 or step == config.steps - 1:
                with torch.no_grad():
                    med = float(torch.linalg.vector_norm(pred - coords[idx], dim=-1).median())
                curve.append((step, float(loss.detach()), med))
        fit_s = time.perf_counter() - t1
        head.eval()
        report = FitReport(len(frames), skipped, len(feats), buffer_s, fit_s, config.threads, curve, start_err,
                           _median_error(head, feats, coords))
        return head, report
    finally:
        torch.set_num_threads(old_threads)
