"""The regressor's two networks, its loss, and the encoder's file format.

* ``Encoder`` (scene-agnostic, trained once, shipped): a normalised frame
  (B, C, H, W) float32 -> features (B, feature_dim, H/8, W/8). Four 3x3
  convolutions (the 2nd to 4th of stride 2), ``res_blocks`` residual 3x3
  convolutions at stride 8, then 1x1 convolutions to ``neck`` and
  ``feature_dim`` channels; ReLU between, none after the last. Receptive
  field 17 + 16 x res_blocks pixels (65 x 65 by default, at the working
  height of 240 rows).
* ``Head`` (one per scene, fitted in minutes): 1x1 convolutions
  feature_dim -> hidden... -> 3 with ReLU between, plus the scene's centre
  (the mean scene coordinate of its training data), so it predicts offsets:
  world scene coordinates (B, 3, H/8, W/8), metres.
* ``robust_3d_loss``: per-cell Euclidean error, soft-clamped above tau.

The encoder file (``save_encoder`` / ``load_encoder``) is a ``torch.save``
dict: ``format`` ("aclkit-scr-encoder"), ``version``, ``config`` (the
``EncoderConfig`` as a mapping), ``state_dict``, ``provenance`` (what it was
trained on); read with ``weights_only=True``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from aclkit import fileio
from aclkit.fileio import FormatError
from policy.regressor.settings import EncoderConfig, HeadConfig, LossConfig, RobustLoss, from_mapping, plain

ENCODER_FORMAT = "aclkit-scr-encoder"
ENCODER_VERSION = 1
HEAD_FORMAT = "aclkit-scr-head"
HEAD_VERSION = 1
STRIDE = 8


class Encoder(nn.Module):
    def __init__(self, config: EncoderConfig):
        super().__init__()
        self.config = config
        w = config.widths
        self.conv1 = nn.Conv2d(config.in_channels, w[0], 3, 1, 1)
        self.conv2 = nn.Conv2d(w[0], w[1], 3, 2, 1)
        self.conv3 = nn.Conv2d(w[1], w[2], 3, 2, 1)
        self.conv4 = nn.Conv2d(w[2], w[3], 3, 2, 1)
        self.blocks = nn.ModuleList(nn.Conv2d(w[3], w[3], 3, 1, 1) for _ in range(config.res_blocks))
        self.neck = nn.Conv2d(w[3], config.neck, 1)
        self.out = nn.Conv2d(config.neck, config.feature_dim, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) with H, W multiples of 8 -> (B, feature_dim, H/8, W/8)."""
        if x.ndim != 4 or x.shape[1] != self.config.in_channels or x.shape[2] % STRIDE or x.shape[3] % STRIDE:
            raise ValueError(f"Encoder: expected (B, {self.config.in_channels}, H, W) with H and W multiples of "
                             f"{STRIDE}, got {tuple(x.shape)}")
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        x = torch.relu(self.conv3(x))
        x = torch.relu(self.conv4(x))
        for block in self.blocks:
            x = torch.relu(block(x) + x)
        return self.out(torch.relu(self.neck(x)))


class Head(nn.Module):
    """Scene coordinates from features; ``centre`` (3,) metres is added to the MLP's output."""

    def __init__(self, feature_dim: int, config: HeadConfig):
        super().__init__()
        self.config = config
        self.feature_dim = feature_dim
        dims = (feature_dim, *config.hidden)
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Conv2d(a, b, 1), nn.ReLU()]
        layers.append(nn.Conv2d(dims[-1], 3, 1))
        self.mlp = nn.Sequential(*layers)
        nn.init.zeros_(self.mlp[-1].weight)  # starts at the centre: a sane first guess everywhere
        nn.init.zeros_(self.mlp[-1].bias)
        self.register_buffer("centre", torch.zeros(3))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, feature_dim, h, w) -> (B, 3, h, w) world coordinates, metres."""
        return self.mlp(features) + self.centre.view(1, 3, 1, 1)

    def forward_flat(self, features: torch.Tensor) -> torch.Tensor:
        """(N, feature_dim) -> (N, 3): the same network on a batch of single cells."""
        return self(features[:, :, None, None])[:, :, 0, 0]


def robust_3d_loss(pred: torch.Tensor, target: torch.Tensor, tau: float, kind: RobustLoss) -> torch.Tensor:
    """Mean over cells of the robust loss of the distance between (N, 3) predictions and targets (metres)."""
    d = torch.linalg.vector_norm(pred - target, dim=-1)
    if kind == RobustLoss.EUCLIDEAN:
        return d.mean()
    return torch.where(d < tau, d, torch.sqrt(tau * d.clamp_min(1e-12))).mean()


def loss_at(config: LossConfig, pred: torch.Tensor, target: torch.Tensor, progress: float) -> torch.Tensor:
    return robust_3d_loss(pred, target, config.tau(progress), config.kind)


# ------------------------------------------------------------------ files


def save_encoder(path: Path | str, encoder: Encoder, provenance: dict[str, Any]) -> None:
    """Write the encoder (config, weights, provenance) atomically."""
    state = {k: v.detach().clone() for k, v in encoder.state_dict().items()}
    record = {"format": ENCODER_FORMAT, "version": ENCODER_VERSION, "config": plain(encoder.config),
              "state_dict": state, "provenance": provenance}
    with fileio.atomic_path(path) as tmp:
        torch.save(record, tmp)


def _read_record(path: Path, fmt: str, versions: tuple[int, ...], what: str) -> dict[str, Any]:
    if not path.is_file():
        raise FormatError(path, f"{what} not found")
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds on a damaged or foreign file
        raise FormatError(path, f"unreadable {what}: {e}") from e
    if not isinstance(record, dict) or record.get("format") != fmt:
        raise FormatError(path, f"not {what} (field 'format' is not {fmt!r})")
    if record.get("version") not in versions:
        raise FormatError(path, f"{what}: field 'version' is {record.get('version')!r}, expected one of {versions}")
    for key in ("config", "state_dict"):
        if key not in record:
            raise FormatError(path, f"{what}: missing field {key!r}")
    return record


def load_encoder(path: Path | str) -> tuple[Encoder, dict[str, Any]]:
    """The encoder in eval mode and its provenance; FormatError naming the file and field on a bad file."""
    path = Path(path)
    record = _read_record(path, ENCODER_FORMAT, (ENCODER_VERSION,), "a regressor encoder")
    config = from_mapping(EncoderConfig, record["config"], path, prefix="config.")
    encoder = Encoder(config)
    try:
        encoder.load_state_dict(record["state_dict"])
    except (RuntimeError, TypeError) as e:
        raise FormatError(path, f"field 'state_dict' does not match field 'config': {e}") from e
    encoder.eval()
    for p in encoder.parameters():
        p.requires_grad_(False)
    return encoder, dict(record.get("provenance") or {})


def save_head(path: Path | str, head: Head, meta: dict[str, Any]) -> None:
    """Write a fitted head (config, feature_dim, weights, ``meta``: settings key, encoder checksum, timings)."""
    state = {k: v.detach().clone() for k, v in head.state_dict().items()}
    record = {"format": HEAD_FORMAT, "version": HEAD_VERSION, "config": plain(head.config),
              "feature_dim": head.feature_dim, "state_dict": state, "meta": meta}
    with fileio.atomic_path(path) as tmp:
        torch.save(record, tmp)


def load_head(path: Path | str) -> tuple[Head, dict[str, Any]]:
    path = Path(path)
    record = _read_record(path, HEAD_FORMAT, (HEAD_VERSION,), "a fitted regressor head")
    config = from_mapping(HeadConfig, record["config"], path, prefix="config.")
    if not isinstance(record.get("feature_dim"), int):
        raise FormatError(path, "a fitted regressor head: field 'feature_dim' missing or not an integer")
    head = Head(record["feature_dim"], config)
    try:
        head.load_state_dict(record["state_dict"])
    except (RuntimeError, TypeError) as e:
        raise FormatError(path, f"field 'state_dict' does not match field 'config': {e}") from e
    head.eval()
    return head, dict(record.get("meta") or {})
