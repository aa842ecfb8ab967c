"""The policy network: the supplement's layer sizes, shapes, parameter count, ablations, eval = train mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import MultiInputActorCriticPolicy

from policy.agent.network import ACLFeatures, MapCNN, NetworkConfig, PointNet, decode_map_tensor, policy_kwargs
from policy.agent.observations import (CU_KEY, MAP_KEY, MOTION_KEY, POINTS_KEY, VALID_KEY, ObservationConfig, decode_map,
                                 encode_map, observation_space)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Small batches on a shared 2-core machine: a second OpenMP thread only spins."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def conv(cin, cout, k):
    return cin * cout * k + cout


def expected_cnn_params(size: int) -> int:
    chans = [3, 32, 64, 128, 128, 256, 256]
    n = sum(conv(a, b, 9) + 2 * b for a, b in zip(chans[:-1], chans[1:]))  # conv + GroupNorm affine
    side = size // 64
    return n + 256 * side * side * 64 + 64


def expected_pointnet_params() -> int:
    return conv(6, 64, 1) + conv(64, 128, 1) + conv(128, 64, 1)


def sample_batch(space: spaces.Dict, b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    space.seed(seed)
    return {k: torch.as_tensor(np.stack([space[k].sample() for _ in range(b)])) for k in space.spaces}


def build(obs_cfg: ObservationConfig, net_cfg: NetworkConfig = NetworkConfig()) -> MultiInputActorCriticPolicy:
    torch.manual_seed(0)
    return MultiInputActorCriticPolicy(observation_space(obs_cfg), spaces.Discrete(3), lambda _: 3e-4,
                                       **policy_kwargs(net_cfg))


@pytest.mark.parametrize("size", [64, 256])
def test_cnn_matches_the_supplement(size):
    cnn = MapCNN(size, NetworkConfig().cnn_channels, 64, 8)
    convs = [m for m in cnn.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 64, 128, 128, 256, 256]
    assert all(c.kernel_size == (3, 3) for c in convs)
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in cnn.modules()) == 6
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in cnn.modules())
    assert sum(p.numel() for p in cnn.parameters()) == expected_cnn_params(size)
    assert cnn(torch.zeros(2, 3, size, size)).shape == (2, 64)


def test_pointnet_shared_mlp_and_max_pool_is_order_invariant():
    pn = PointNet(6, (64, 128, 64))
    assert sum(p.numel() for p in pn.parameters()) == expected_pointnet_params()
    x = torch.randn(3, 500, 6)
    out = pn(x)
    assert out.shape == (3, 64)
    perm = torch.randperm(500)
    torch.testing.assert_close(pn(x[:, perm]), out)


def test_full_policy_parameter_count_and_output_shapes():
    obs_cfg = ObservationConfig(map_size=64, n_points=256)
    pol = build(obs_cfg)
    ext = pol.features_extractor
    assert isinstance(ext, ACLFeatures) and ext.features_dim == 64 + 64 + 16
    cu_branch = 3 * 16 + 16
    head = (144 * 64 + 64) + (64 * 16 + 16)  # 64-16 MLP on the 144 features, for actor and for critic
    total = expected_cnn_params(64) + expected_pointnet_params() + cu_branch + 2 * head + (16 * 3 + 3) + (16 + 1)
    assert sum(p.numel() for p in pol.parameters()) == total
    assert total == 1_182_052  # 64 x 64 map: 1.18 M parameters, 97% of them in the CNN
    batch = sample_batch(observation_space(obs_cfg), 5)
    actions, values, logp = pol(batch)
    assert actions.shape == (5,) and values.shape == (5, 1) and logp.shape == (5,)
    dist = pol.get_distribution(batch)
    assert dist.distribution.probs.shape == (5, 3)


def test_paper_scale_map_and_points_build():
    obs_cfg = ObservationConfig(map_size=256, n_points=16384)
    pol = build(obs_cfg)
    n = sum(p.numel() for p in pol.features_extractor.parameters())
    assert n == expected_cnn_params(256) + expected_pointnet_params() + 3 * 16 + 16
    out = pol.features_extractor(sample_batch(observation_space(obs_cfg), 1))
    assert out.shape == (1, 144)


@pytest.mark.parametrize("cd,wd,dim", [(False, True, 64 + 16), (True, False, 64 + 16)])
def test_ablations_drop_their_branch(cd, wd, dim):
    obs_cfg = ObservationConfig(map_size=64, n_points=128, use_camera_map=cd, use_world_map=wd)
    space = observation_space(obs_cfg)
    assert (MAP_KEY in space.spaces) == cd and (POINTS_KEY in space.spaces) == wd
    pol = build(obs_cfg)
    assert (pol.features_extractor.cnn is not None) == cd
    assert (pol.features_extractor.pointnet is not None) == wd
    assert pol.features_extractor(sample_batch(space, 2)).shape == (2, dim)


def test_log_probabilities_are_the_same_in_rollout_and_update_mode():
    """SB3 collects rollouts in eval mode and updates in train mode: the network must not care."""
    obs_cfg = ObservationConfig(map_size=64, n_points=128)
    pol = build(obs_cfg)
    batch = sample_batch(observation_space(obs_cfg), 6)
    actions = torch.tensor([0, 1, 2, 0, 1, 2])
    pol.set_training_mode(False)
    with torch.no_grad():
        _, lp_eval, _ = pol.evaluate_actions(batch, actions)
    pol.set_training_mode(True)
    with torch.no_grad():
        _, lp_train, _ = pol.evaluate_actions(batch, actions)
    torch.testing.assert_close(lp_eval, lp_train)


def test_map_encoding_round_trips_and_the_network_decodes_it_the_same_way():
    v = np.array([[-1.0, 0.0, 0.5, 1.0, 0.25]], np.float32)
    enc = encode_map(v)
    assert enc.dtype == np.uint8 and enc[0, 0] == 0
    np.testing.assert_allclose(decode_map(enc), v, atol=1 / 254)
    np.testing.assert_allclose(decode_map_tensor(torch.as_tensor(enc).float()).numpy(), decode_map(enc))


def test_features_see_the_camera_uncertainty_and_the_estimate_flag():
    obs_cfg = ObservationConfig(map_size=64, n_points=64)
    pol = build(obs_cfg)
    batch = sample_batch(observation_space(obs_cfg), 1)
    a = pol.features_extractor(batch)
    batch2 = {k: v.clone() for k, v in batch.items()}
    batch2[CU_KEY] = torch.tensor([[100.0, 100.0]])
    batch2[VALID_KEY] = 1.0 - batch2[VALID_KEY]
    b = pol.features_extractor(batch2)
    assert not torch.allclose(a[:, -16:], b[:, -16:])
    torch.testing.assert_close(a[:, :-16], b[:, :-16])


@pytest.mark.parametrize("cu_features,dim", [(16, 144), (0, 128 + 7)])
def test_features_see_the_last_motion_when_it_is_observed(cu_features, dim):
    obs_cfg = ObservationConfig(map_size=64, n_points=64, motion_feedback=True)
    space = observation_space(obs_cfg)
    assert space[MOTION_KEY].shape == (4,)
    pol = build(obs_cfg, NetworkConfig(cu_features=cu_features))
    batch = sample_batch(space, 2)
    batch[MOTION_KEY] = torch.tensor([[1.0, 0, 0, 1], [1.0, 0, 0, 0]])  # forward, blocked / not blocked
    out = pol.features_extractor(batch)
    assert out.shape == (2, dim)
    same = {k: v[:1].expand_as(v) if k != MOTION_KEY else v for k, v in batch.items()}  # only the flag differs
    feats = pol.features_extractor(same)
    assert not torch.allclose(feats[0, 128:], feats[1, 128:])  # the scalar branch tells them apart
    torch.testing.assert_close(feats[0, :128], feats[1, :128])


def test_network_config_rejects_bad_sizes():
    with pytest.raises(ValueError):
        NetworkConfig(cnn_channels=())
    with pytest.raises(ValueError):
        NetworkConfig(head=(64, 0))
    assert NetworkConfig(cnn_channels=[32, 64, 128, 128, 256, 256]).cnn_channels == (32, 64, 128, 128, 256, 256)


# ------------------------------------------------------------------- the fast paths (issue 25)


def plain_pointnet(pn: PointNet, points: torch.Tensor) -> torch.Tensor:
    """The supplement's PointNet as the 1x1 convolutions compute it (the reference of the fast path)."""
    return pn.mlp(points.transpose(1, 2)).amax(dim=2)


def plain_cnn(cnn: MapCNN, x: torch.Tensor) -> torch.Tensor:
    """Conv, GroupNorm, ReLU, then pool (the supplement's order; the module pools before the ReLU)."""
    layers = list(cnn.conv)
    for i in range(0, len(layers), 4):
        x = torch.nn.functional.max_pool2d(torch.relu(layers[i + 1](layers[i](x))), 2)
    return cnn.fc(x)


def grads(module: torch.nn.Module, loss) -> list[torch.Tensor]:
    module.zero_grad()
    loss().backward()
    return [p.grad.clone() for p in module.parameters()]


def scene_like_points(b: int, p: int, seed: int = 0) -> torch.Tensor:
    """Points as a scene's observations hold them: fixed x, y, z, U_wd, and a few hit / history values."""
    g = torch.Generator().manual_seed(seed)
    static = torch.rand(p, 4, generator=g) * 2 - 1
    hit = (torch.rand(b, p, generator=g) < 0.1).float()
    hist = torch.randint(0, 6, (b, p), generator=g).float() / 5 * (torch.rand(b, p, generator=g) < 0.2)
    return torch.cat([static.expand(b, p, 4), hit[..., None], hist[..., None]], dim=-1).contiguous()


def test_pointnet_computes_each_distinct_point_once_with_the_plain_outputs_and_gradients():
    torch.manual_seed(0)
    pn = PointNet(6, (64, 128, 64))
    pts = scene_like_points(32, 128)
    from policy.agent.network import unique_rows

    distinct, inverse = unique_rows(pts.reshape(-1, 6))
    assert len(distinct) < 0.5 * 32 * 128  # the fast path is taken
    torch.testing.assert_close(distinct[inverse], pts.reshape(-1, 6), rtol=0, atol=0)
    torch.testing.assert_close(pn(pts), plain_pointnet(pn, pts), rtol=1e-5, atol=1e-6)
    for a, b in zip(grads(pn, lambda: (pn(pts) ** 2).sum()), grads(pn, lambda: (plain_pointnet(pn, pts) ** 2).sum())):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    rand = torch.randn(4, 100, 6)  # nothing repeats: the plain path
    assert unique_rows(rand.reshape(-1, 6)) is None
    torch.testing.assert_close(pn(rand), plain_pointnet(pn, rand), rtol=1e-5, atol=1e-6)


def test_a_key_collision_never_gives_a_wrong_row(monkeypatch):
    import policy.agent.network as N

    monkeypatch.setattr(N, "_projection", lambda c, device: torch.zeros(c, dtype=torch.float64))  # every key equal
    x = torch.randn(50, 6)
    x[25:] = x[:25]
    assert N.unique_rows(x) is None
    pn = PointNet(6, (8, 8))
    torch.testing.assert_close(pn(x[None]), plain_pointnet(pn, x[None]))


def test_the_map_cnn_pools_before_the_relu_with_the_same_values_and_gradients():
    torch.manual_seed(0)
    cnn = MapCNN(64, (8, 16, 32, 32, 64, 64), 64, 8)
    x = (torch.randint(0, 256, (6, 3, 64, 64)).float() - 1) / 254
    x[:, :, :20] = -1.0  # off the traversable area: flat regions, where the pooling sees ties
    ref = cnn.forward_reference
    torch.testing.assert_close(ref(x), plain_cnn(cnn, x), rtol=0, atol=0)
    for a, b in zip(grads(cnn, lambda: (ref(x) ** 2).sum()), grads(cnn, lambda: (plain_cnn(cnn, x) ** 2).sum())):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # The parameter names are the conv-norm-ReLU-pool order's, so earlier checkpoints load.
    assert [k for k in cnn.state_dict() if k.startswith("conv.")][:4] == ["conv.0.weight", "conv.0.bias",
                                                                          "conv.1.weight", "conv.1.bias"]
    assert "conv.4.weight" in cnn.state_dict()


def test_repeated_maps_are_computed_once_with_the_plain_features_and_gradients():
    torch.manual_seed(0)
    cnn = MapCNN(64, (8, 16, 32, 32, 64, 64), 64, 8)
    maps = (torch.randint(0, 256, (3, 3, 64, 64)).float() - 1) / 254
    x = maps[torch.tensor([0, 1, 0, 2, 1, 0])]
    torch.testing.assert_close(cnn.forward_distinct(x), cnn(x), rtol=1e-5, atol=1e-6)
    # Up to float rounding: a repeated map's gradient is summed before the convolutions, not after them. (The
    # biases of the convolutions before a GroupNorm have a zero gradient, numerically a rounding noise: the
    # tolerance is relative to the largest gradient.)
    fast, plain = grads(cnn, lambda: (cnn.forward_distinct(x) ** 2).sum()), grads(cnn, lambda: (cnn(x) ** 2).sum())
    scale = max(float(b.abs().max()) for b in plain)
    for a, b in zip(fast, plain):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4 * scale)


def test_the_fused_norm_pool_relu_kernels_give_torchs_values_and_gradients():
    """MapCNN.forward (channels-last convolutions, the numba GroupNorm + max-pool + ReLU kernels) against
    forward_reference (torch's modules): equal up to float32 rounding (the kernels sum the statistics in
    float64, torch in float32), ties of flat regions routed alike, also with negative GroupNorm scales."""
    from policy.agent.network import GroupNormPoolReLU

    torch.manual_seed(0)
    cnn = MapCNN(64, (8, 16, 32, 32, 64, 64), 64, 8)
    with torch.no_grad():
        for m in cnn.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(-0.5, 1.5)  # some negative: the max of a negatively scaled window
                m.bias.uniform_(-0.5, 0.5)
    x = (torch.randint(0, 256, (6, 3, 64, 64)).float() - 1) / 254
    x[:, :, :20] = -1.0
    torch.testing.assert_close(cnn(x), cnn.forward_reference(x), rtol=1e-4, atol=1e-5)
    fast, plain = grads(cnn, lambda: (cnn(x) ** 2).sum()), grads(cnn, lambda: (cnn.forward_reference(x) ** 2).sum())
    scale = max(float(b.abs().max()) for b in plain)
    for a, b in zip(fast, plain):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4 * scale)
    # One block alone, with the input's gradient, both layouts.
    norm = torch.nn.GroupNorm(4, 8)
    with torch.no_grad():
        norm.weight.uniform_(-1, 1)
    for fmt in (torch.contiguous_format, torch.channels_last):
        y = (torch.randn(5, 8, 16, 16) * 3 + 1).contiguous(memory_format=fmt).requires_grad_()
        out = torch.randn(5, 8, 8, 8)
        want = torch.relu(torch.nn.functional.max_pool2d(norm(y), 2))
        got = GroupNormPoolReLU.apply(y, norm.weight, norm.bias, 4, norm.eps)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        for a, b in zip(torch.autograd.grad(got, (y, norm.weight, norm.bias), out),
                        torch.autograd.grad(want, (y, norm.weight, norm.bias), out)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
