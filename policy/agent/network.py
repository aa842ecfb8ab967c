"""The policy network of the paper's supplement, as a Stable-Baselines3 features extractor.

* Camera-driven map (3, S, S): 6 conv layers 32-64-128-128-256-256, 3x3,
  each followed by normalisation, ReLU and a 2x2 max-pool; a linear layer to 64.
* World-driven points (P, 6): PointNet, a shared MLP 64-128-64 and a max-pool
  over the points to 64.
* The camera uncertainty (deg / 100, cm / 100) and the has-estimate flag: a
  small linear branch (the original code's 2 -> 64 -> 64 branch, narrower).
* Concatenated, then SB3's actor and critic MLPs 64-16 and the 3 action
  logits (``net_arch``): the supplement's MLP 64-16-3.

Normalisation is GroupNorm, not BatchNorm: SB3 collects rollouts with the
network in eval mode and updates it in train mode, and BatchNorm would change
the log-probabilities between the two (``shared/reference/toolchain.md``).
The map arrives as uint8 (``policy.agent.observations.encode_map``) and is decoded
here, so the policy must be built with ``normalize_images=False``
(``policy_kwargs`` does that).

Cost (the PPO update runs 4 epochs of 256-sample minibatches through this
network for every 1024 environment steps): a batch holds many equal inputs,
and both branches compute each distinct input once (``unique_rows``), then
copy the result to every place it came from. The point cloud of a scene is a
fixed set of points whose two dynamic channels (hit now, hit fraction of the
last N_f frames) take a few values, and most points are not hit, so a
256-sample minibatch of 256 points on one scene holds ~65 k point rows of which
typically a few thousand differ; maps repeat whenever the estimate stays in a
map cell (turns in place). The shared MLP runs as matrix products on the
(rows, channels) layout (the same weights as the 1x1 convolutions, which stay
the modules, so checkpoints load as before). The outputs are those of the
plain network up to float rounding, and so are the gradients (a copied row's
gradient is the sum of its copies', which autograd adds up).

On the CPU the map CNN runs channels-last (oneDNN's convolutions with these
few channels are 2-3x faster so on one thread) and each block's GroupNorm,
2x2 max-pool and ReLU is one numba kernel each way (``GroupNormPoolReLU``):
torch's three modules passed over the first block's (256, 8, 64, 64)
minibatch tensor about eight times and cost more than the convolutions.
Same modules, parameters and checkpoints; the outputs and gradients are
torch's up to float32 rounding (``MapCNN.forward_reference`` is the plain
module chain; tests/test_network.py compares them). Profile and numbers:
``benchmarks/results/train_throughput.json`` and its benchmark's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from policy.agent.observations import CU_KEY, CU_MAX, MAP_KEY, MOTION_KEY, POINTS_KEY, VALID_KEY


@dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes; defaults are the paper's supplement."""

    cnn_channels: tuple[int, ...] = (32, 64, 128, 128, 256, 256)
    map_features: int = 64
    point_mlp: tuple[int, ...] = (64, 128, 64)
    cu_features: int = 16  # camera-uncertainty branch width (0: feed the 3 numbers as they are)
    head: tuple[int, ...] = (64, 16)  # actor and critic MLPs before the 3 logits / the value
    norm_groups: int = 8  # GroupNorm groups (at most the channel count)
    share_features_extractor: bool = True  # False: separate extractors for actor and critic (the original)

    def __post_init__(self) -> None:
        for name in ("cnn_channels", "point_mlp", "head"):
            v = tuple(int(x) for x in getattr(self, name))  # YAML gives lists
            if not v or min(v) < 1:
                raise ValueError(f"NetworkConfig.{name} must be a non-empty list of positive sizes, got {v}")
            object.__setattr__(self, name, v)
        if self.map_features < 1 or self.cu_features < 0 or self.norm_groups < 1:
            raise ValueError("NetworkConfig: map_features and norm_groups must be >= 1, cu_features >= 0")


# Deduplicate only when it saves at least this fraction of the rows (the hash and the gather cost a little).
DEDUP_MIN_SAVING = 0.25


def unique_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(distinct rows, inverse) of the (N, C) float tensor ``x`` with ``distinct[inverse] == x``; None when that
    would save less than ``DEDUP_MIN_SAVING`` of the rows.

    Rows are keyed by a random projection in float64 (fixed generator: the same rows get the same keys in
    every call), which sorts much faster than ``torch.unique(dim=0)``; the keys are only a proposal: the
    result is checked row for row against ``x``, and a collision (two different rows with one key) means no
    deduplication, never a wrong row.
    """
    n, c = x.shape
    if n < 2:
        return None
    weights = _projection(c, x.device)
    keys = x.detach().to(torch.float64) @ weights
    distinct_keys, inverse = torch.unique(keys, return_inverse=True)
    m = len(distinct_keys)
    if m > (1.0 - DEDUP_MIN_SAVING) * n:
        return None
    first = torch.empty(m, dtype=torch.long, device=x.device).scatter_(0, inverse, torch.arange(n, device=x.device))
    distinct = x[first]
    if not torch.equal(distinct.detach()[inverse], x.detach()):
        return None
    return distinct, inverse


_PROJECTIONS: dict[tuple[int, str], torch.Tensor] = {}


def _projection(c: int, device) -> torch.Tensor:
    key = (c, str(device))
    if key not in _PROJECTIONS:
        g = torch.Generator().manual_seed(0x5EED)
        _PROJECTIONS[key] = (torch.rand(c, generator=g, dtype=torch.float64) + 0.5).to(device)
    return _PROJECTIONS[key]


def per_distinct_row(fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` for a row-wise ``fn`` on an (N, ...) tensor, computed once per distinct row of ``x``."""
    u = unique_rows(x.reshape(len(x), -1))
    if u is None:
        return fn(x)
    distinct, inverse = u
    return fn(distinct.reshape(-1, *x.shape[1:]))[inverse]


def decode_map_tensor(x: torch.Tensor) -> torch.Tensor:
    """Raw uint8 map values as floats -> -1 off the traversable area, else [0, 1]."""
    return torch.where(x < 0.5, torch.full_like(x, -1.0), (x - 1.0) / 254.0)


# ------------------------------------------------ the CNN block's GroupNorm, max-pool and ReLU, fused
# GroupNorm, the 2x2 max-pool and the ReLU after each convolution cost more than the convolutions on one CPU
# thread (the first block's (256, 8, 64, 64) minibatch tensor: ~60 % of an update's time in torch's kernels,
# which pass over it ~8 times in forward and backward). These two numba kernels do the same arithmetic in
# one pass each way, on the channels-last layout the convolutions also run fastest in: the forward computes
# the group statistics, normalises each 2x2 window, keeps its maximum (the first one on a tie, as max_pool2d)
# and clamps it at 0; the backward is GroupNorm's gradient with the pooling's sparse output gradient (nonzero
# at one element per window) folded in. Statistics are accumulated in float64, so the results equal torch's
# up to float32 rounding (tests/test_network.py).


@nb.njit(cache=True, nogil=True)
def _gn_pool_relu_fwd(x, gamma, beta, groups, eps, out, idx, mean, rstd):
    n_, h_, w_, c_ = x.shape
    cg = c_ // groups
    count = h_ * w_ * cg
    a = np.empty(c_, np.float32)
    b = np.empty(c_, np.float32)
    s1 = np.empty(c_, np.float64)
    s2 = np.empty(c_, np.float64)
    for n in range(n_):
        s1[:] = 0.0
        s2[:] = 0.0
        for i in range(h_):
            for j in range(w_):
                for c in range(c_):
                    v = np.float64(x[n, i, j, c])
                    s1[c] += v
                    s2[c] += v * v
        for g in range(groups):
            t1 = 0.0
            t2 = 0.0
            for c in range(g * cg, (g + 1) * cg):
                t1 += s1[c]
                t2 += s2[c]
            mu = t1 / count
            var = max(t2 / count - mu * mu, 0.0)
            r = 1.0 / math.sqrt(var + eps)
            mean[n, g] = mu
            rstd[n, g] = r
            for c in range(g * cg, (g + 1) * cg):
                a[c] = np.float32(gamma[c] * r)
                b[c] = np.float32(beta[c] - mu * gamma[c] * r)
        for i in range(h_ // 2):
            for j in range(w_ // 2):
                for c in range(c_):
                    best = x[n, 2 * i, 2 * j, c] * a[c] + b[c]
                    k = 0
                    v = x[n, 2 * i, 2 * j + 1, c] * a[c] + b[c]
                    if v > best:
                        best = v
                        k = 1
                    v = x[n, 2 * i + 1, 2 * j, c] * a[c] + b[c]
                    if v > best:
                        best = v
                        k = 2
                    v = x[n, 2 * i + 1, 2 * j + 1, c] * a[c] + b[c]
                    if v > best:
                        best = v
                        k = 3
                    idx[n, i, j, c] = k
                    out[n, i, j, c] = best if best > 0 else 0.0


@nb.njit(cache=True, nogil=True)
def _gn_pool_relu_bwd(dout, x, idx, out, gamma, groups, mean, rstd, dx, dgamma, dbeta):
    n_, h_, w_, c_ = x.shape
    cg = c_ // groups
    count = h_ * w_ * cg
    t1 = np.empty(c_, np.float64)
    t2 = np.empty(c_, np.float64)
    k1 = np.empty(groups, np.float64)
    k2 = np.empty(groups, np.float64)
    A = np.empty(c_, np.float32)
    Bc = np.empty(c_, np.float32)
    Cc = np.empty(c_, np.float32)
    for n in range(n_):
        t1[:] = 0.0
        t2[:] = 0.0
        for i in range(h_ // 2):
            for j in range(w_ // 2):
                for c in range(c_):
                    if out[n, i, j, c] > 0:
                        d = np.float64(dout[n, i, j, c])
                        k = idx[n, i, j, c]
                        xv = x[n, 2 * i + k // 2, 2 * j + k % 2, c]
                        g = c // cg
                        t1[c] += d
                        t2[c] += d * (xv - mean[n, g]) * rstd[n, g]
        for g in range(groups):
            u1 = 0.0
            u2 = 0.0
            for c in range(g * cg, (g + 1) * cg):
                u1 += gamma[c] * t1[c]
                u2 += gamma[c] * t2[c]
            k1[g] = u1 / count
            k2[g] = u2 / count
        for c in range(c_):
            g = c // cg
            r = rstd[n, g]
            dgamma[c] += t2[c]
            dbeta[c] += t1[c]
            A[c] = np.float32(r * gamma[c])
            # dx = r * (gamma dy - k1 - xhat k2) = A dy + x Cc + Bc
            Cc[c] = np.float32(-r * r * k2[g])
            Bc[c] = np.float32(-r * k1[g] + r * r * k2[g] * mean[n, g])
        for i in range(h_ // 2):  # window by window: the dense part, then the pooled element's own term
            for j in range(w_ // 2):
                for c in range(c_):
                    for di in range(2):
                        for dj in range(2):
                            dx[n, 2 * i + di, 2 * j + dj, c] = x[n, 2 * i + di, 2 * j + dj, c] * Cc[c] + Bc[c]
                    if out[n, i, j, c] > 0:
                        k = idx[n, i, j, c]
                        dx[n, 2 * i + k // 2, 2 * j + k % 2, c] += A[c] * dout[n, i, j, c]


def _nhwc(t: torch.Tensor) -> np.ndarray:
    """(N, C, H, W) tensor -> (N, H, W, C) contiguous float32 array (no copy for a channels-last tensor)."""
    return t.detach().permute(0, 2, 3, 1).contiguous().numpy()


class GroupNormPoolReLU(torch.autograd.Function):
    """``relu(max_pool2d(group_norm(x, groups, gamma, beta, eps), 2))`` for an (N, C, H, W) float32 CPU tensor
    with even H and W; the result is channels-last."""

    @staticmethod
    def forward(ctx, x, gamma, beta, groups: int, eps: float):
        xn = _nhwc(x)
        n, h, w, c = xn.shape
        out = np.empty((n, h // 2, w // 2, c), np.float32)
        idx = np.empty((n, h // 2, w // 2, c), np.uint8)  # which of the window's 4 elements is its maximum
        mean = np.empty((n, groups), np.float64)
        rstd = np.empty((n, groups), np.float64)
        _gn_pool_relu_fwd(xn, gamma.detach().numpy(), beta.detach().numpy(), groups, eps, out, idx, mean, rstd)
        ctx.groups = groups
        ctx.arrays = (xn, idx, out, mean, rstd)  # what the backward reads (freed with the graph)
        ctx.save_for_backward(gamma)
        return torch.from_numpy(out).permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, dout):
        (gamma,) = ctx.saved_tensors
        xn, idx, out, mean, rstd = ctx.arrays
        dx = np.empty_like(xn)
        dgamma = np.zeros(gamma.shape, np.float64)
        dbeta = np.zeros(gamma.shape, np.float64)
        _gn_pool_relu_bwd(_nhwc(dout.float()), xn, idx, out, gamma.detach().numpy(), ctx.groups, mean, rstd, dx,
                          dgamma, dbeta)
        return (torch.from_numpy(dx).permute(0, 3, 1, 2), torch.from_numpy(dgamma.astype(np.float32)),
                torch.from_numpy(dbeta.astype(np.float32)), None, None)


class MapCNN(nn.Module):
    def __init__(self, map_size: int, channels: tuple[int, ...], out_features: int, groups: int):
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for c in channels:
            # ReLU after the pooling: the same values and gradients (ReLU is monotone, so max and ReLU commute,
            # and the pooling routes each gradient to the same element), on a quarter of the elements.
            # The parameter names (conv.0, conv.1, conv.4, ...) are those of the conv-norm-ReLU-pool order.
            layers += [nn.Conv2d(cin, c, 3, padding=1), nn.GroupNorm(min(groups, c), c), nn.MaxPool2d(2),
                       nn.ReLU(inplace=True)]
            cin = c
        side = map_size // 2 ** len(channels)
        if side < 1:
            raise ValueError(f"a {map_size} map is too small for {len(channels)} 2x2 poolings")
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(cin * side * side, out_features), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or x.dtype != torch.float32:
            return self.forward_reference(x)
        # Channels-last: oneDNN's convolutions are 2-3x faster so on one thread for these few channels, and
        # the fused kernels read and write that layout without a copy.
        x = x.contiguous(memory_format=torch.channels_last)
        layers = self.conv
        for i in range(0, len(layers), 4):
            conv, norm = layers[i], layers[i + 1]
            x = GroupNormPoolReLU.apply(conv(x), norm.weight, norm.bias, norm.num_groups, norm.eps)
        return self.fc(x)

    def forward_reference(self, x: torch.Tensor) -> torch.Tensor:
        """``forward`` with torch's own modules, one after the other (any device)."""
        return self.fc(self.conv(x))

    def forward_distinct(self, x: torch.Tensor) -> torch.Tensor:
        """``forward``, computed once per distinct map of the batch (GroupNorm is per sample, so the batch's
        other maps do not change a map's features)."""
        return per_distinct_row(self.forward, x)


class PointNet(nn.Module):
    def __init__(self, in_channels: int, mlp: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        cin = in_channels
        for c in mlp:
            layers += [nn.Conv1d(cin, c, 1), nn.ReLU()]
            cin = c
        self.mlp = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, P, C) -> (B, mlp[-1]), max over the points."""
        b, p, c = points.shape
        rows = per_distinct_row(self.shared_mlp, points.reshape(b * p, c))
        return rows.reshape(b, p, -1).amax(dim=1)

    def shared_mlp(self, rows: torch.Tensor) -> torch.Tensor:
        """(N, C) -> (N, mlp[-1]): the shared MLP on point rows (the 1x1 convolutions as matrix products)."""
        for layer in self.mlp:
            if isinstance(layer, nn.Conv1d):
                rows = F.linear(rows, layer.weight[:, :, 0], layer.bias)
            else:
                rows = layer(rows)
        return rows


class ACLFeatures(BaseFeaturesExtractor):
    """Features of an ``ActiveLocalization-v0`` observation (any subset of its maps)."""

    def __init__(self, observation_space: spaces.Dict, cnn_channels=(32, 64, 128, 128, 256, 256),
                 map_features: int = 64, point_mlp=(64, 128, 64), cu_features: int = 16, norm_groups: int = 8):
        has_map, has_points = MAP_KEY in observation_space.spaces, POINTS_KEY in observation_space.spaces
        has_motion = MOTION_KEY in observation_space.spaces
        scalars = 3 + (observation_space[MOTION_KEY].shape[0] if has_motion else 0)  # U_cu (2), estimate flag
        dim = (map_features if has_map else 0) + (point_mlp[-1] if has_points else 0) + (cu_features or scalars)
        super().__init__(observation_space, features_dim=dim)
        self.has_motion = has_motion
        self.cnn = None
        if has_map:
            shape = observation_space[MAP_KEY].shape
            if shape[0] != 3 or shape[1] != shape[2]:
                raise ValueError(f"camera map must be (3, S, S), got {shape}")
            self.cnn = MapCNN(shape[1], tuple(cnn_channels), map_features, norm_groups)
        self.pointnet = PointNet(observation_space[POINTS_KEY].shape[1], tuple(point_mlp)) if has_points else None
        self.cu = nn.Sequential(nn.Linear(scalars, cu_features), nn.ReLU()) if cu_features else nn.Identity()

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.cnn is not None:
            parts.append(self.cnn.forward_distinct(decode_map_tensor(obs[MAP_KEY].float())))
        if self.pointnet is not None:
            parts.append(self.pointnet(obs[POINTS_KEY].float()))
        scalars = [obs[CU_KEY].float() / CU_MAX, obs[VALID_KEY].float()]
        if self.has_motion:
            scalars.append(obs[MOTION_KEY].float())
        cu = torch.cat(scalars, dim=1)
        parts.append(self.cu(cu))
        return torch.cat(parts, dim=1)


def policy_kwargs(config: NetworkConfig) -> dict:
    """``policy_kwargs`` for SB3's ``MultiInputPolicy`` building this network."""
    return {
        "features_extractor_class": ACLFeatures,
        "features_extractor_kwargs": {"cnn_channels": config.cnn_channels, "map_features": config.map_features,
                                      "point_mlp": config.point_mlp, "cu_features": config.cu_features,
                                      "norm_groups": config.norm_groups},
        "net_arch": {"pi": list(config.head), "vf": list(config.head)},
        "activation_fn": nn.ReLU,
        "normalize_images": False,  # the extractor decodes the uint8 map itself
        "share_features_extractor": config.share_features_extractor,
    }
