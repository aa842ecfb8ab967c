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
