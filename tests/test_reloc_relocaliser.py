"""The relocaliser end to end on real 7-Scenes frames, and its edge cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aclkit.conventions import pose_error
from aclkit.exchange import read_7scenes_frame, read_7scenes_intrinsics
from aclkit.fileio import FormatError
from policy.relocaliser.forest import load_default_forest
from policy.relocaliser.relocaliser import Relocaliser, RelocaliserConfig

MAP = [f"frame-{i:06d}" for i in range(0, 50, 5)]
QUERY = ["frame-000012", "frame-000027", "frame-000043"]


@pytest.fixture(scope="module")
def data(seven_scenes):
    intr = read_7scenes_intrinsics(seven_scenes, 640, 480)
    return (intr, [read_7scenes_frame(seven_scenes, n)[0] for n in MAP],
            [read_7scenes_frame(seven_scenes, n)[0] for n in QUERY])


@pytest.fixture(scope="module")
def forest():
    return load_default_forest()


@pytest.fixture(scope="module")
def adapted(data, forest):
    intr, mapf, _ = data
    reloc = Relocaliser(forest)
    assert reloc.adapt(mapf, intr, np.random.default_rng(0)) == len(mapf)
    return reloc


def test_localises_real_frames_between_the_map_frames(adapted, data):
    intr, _, query = data
    rng = np.random.default_rng(1)
    for f in query:
        hyps = adapted.localise(f.color, f.depth, intr, rng)
        assert 1 <= len(hyps) <= 4
        rot, trans = pose_error(hyps[0].world_from_cam, f.world_from_cam)
        assert rot < 5.0 and trans < 5.0, f"{f.name}: {rot:.2f} deg, {trans:.2f} cm"
        assert hyps[0].inliers > 0
        for h in hyps:
            assert h.world_from_cam.shape == (4, 4) and np.isfinite(h.energy)


def test_deterministic_under_a_seed(adapted, data):
    intr, _, query = data
    f = query[0]
    a = adapted.localise(f.color, f.depth, intr, np.random.default_rng(5))
    b = adapted.localise(f.color, f.depth, intr, np.random.default_rng(5))
    assert [h.energy for h in a] == [h.energy for h in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.world_from_cam, y.world_from_cam)


def test_no_estimate_without_enough_depth(adapted, data):
    intr, _, query = data
    f = query[0]
    rng = np.random.default_rng(0)
    assert adapted.localise(f.color, np.zeros_like(f.depth), intr, rng) == []
    assert adapted.localise(f.color, np.full_like(f.depth, np.nan), intr, rng) == []
    patch = np.zeros_like(f.depth)
    patch[:40, :40] = f.depth[:40, :40]  # 100 keypoints < one RANSAC batch of 512
    assert adapted.localise(f.color, patch, intr, rng) == []


def test_bad_query_input_raises(adapted, data):
    intr, _, query = data
    f = query[0]
    with pytest.raises(ValueError):
        adapted.localise(f.color[:100], f.depth, intr, np.random.default_rng(0))
    with pytest.raises(ValueError):
        adapted.localise(f.color.astype(np.float32), f.depth, intr, np.random.default_rng(0))


def test_nan_pose_frames_are_skipped_and_bad_poses_rejected(forest, data):
    intr, mapf, _ = data
    reloc = Relocaliser(forest)
    nan_pose = dataclasses.replace(mapf[0], world_from_cam=np.full((4, 4), np.nan))
    no_depth = dataclasses.replace(mapf[1], depth=np.zeros_like(mapf[1].depth))
    assert reloc.adapt([nan_pose, no_depth, mapf[2]], intr, np.random.default_rng(0)) == 1
    assert reloc.frames_skipped == 2 and reloc.frames_adapted == 1
    sheared = mapf[3].world_from_cam.copy()
    sheared[0, 1] += 0.3
    with pytest.raises(ValueError):
        reloc.adapt([dataclasses.replace(mapf[3], world_from_cam=sheared)], intr, np.random.default_rng(0))


def test_adaptation_is_incremental(forest, data):
    intr, mapf, _ = data
    a = Relocaliser(forest)
    rng = np.random.default_rng(3)
    a.adapt(mapf[:3], intr, rng)
    modes_before = a.modes.per_leaf().sum()
    a.adapt(mapf[3:6], intr, rng)
    b = Relocaliser(forest)
    b.adapt(mapf[:6], intr, np.random.default_rng(3))
    assert a.modes.per_leaf().sum() > modes_before
    np.testing.assert_array_equal(a.reservoirs.seen, b.reservoirs.seen)
    for name in ("start", "mean", "count"):
        np.testing.assert_array_equal(getattr(a.modes, name), getattr(b.modes, name))


def test_save_load_round_trip(adapted, data, tmp_path):
    intr, _, query = data
    path = tmp_path / "model.npz"
    adapted.save(path)
    loaded = Relocaliser.load(path)
    assert loaded.stats() == adapted.stats()
    np.testing.assert_array_equal(loaded.reservoirs.positions, adapted.reservoirs.positions)
    f = query[1]
    a = adapted.localise(f.color, f.depth, intr, np.random.default_rng(9))
    b = loaded.localise(f.color, f.depth, intr, np.random.default_rng(9))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.world_from_cam, y.world_from_cam)
    (tmp_path / "junk.npz").write_bytes(b"not a model")
    with pytest.raises(FormatError):
        Relocaliser.load(tmp_path / "junk.npz")
    # A copy cut short (an interrupted transfer) is a zip without its directory: named, not a raw BadZipFile.
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(FormatError, match="cut.npz.*unreadable adapted relocaliser model"):
        Relocaliser.load(cut)


def test_config_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown"):
        RelocaliserConfig.from_dict({"keypoint_stride": 4})
    with pytest.raises(ValueError, match="unknown"):
        RelocaliserConfig.from_dict({"ransac": {"batch": 3}})
    cfg = RelocaliserConfig.from_dict(RelocaliserConfig().to_dict())
    assert cfg == RelocaliserConfig()


def test_fast_query_view_shares_the_adapted_leaves(adapted, data):
    from policy.relocaliser.relocaliser import FAST_QUERY

    intr, _, query = data
    fast = adapted.with_query_settings(FAST_QUERY)
    assert fast.reservoirs is adapted.reservoirs and adapted.config == RelocaliserConfig()
    f = query[1]
    hyps = fast.localise(f.color, f.depth, intr, np.random.default_rng(2))
    rot, trans = pose_error(hyps[0].world_from_cam, f.world_from_cam)
    assert rot < 5.0 and trans < 5.0
    with pytest.raises(ValueError):
        adapted.with_query_settings(RelocaliserConfig(reservoir_capacity=16))


def test_single_thread_gives_the_same_answer(adapted, data):
    import numba

    intr, _, query = data
    f = query[2]
    one = adapted.with_query_settings(dataclasses.replace(adapted.config, num_threads=1))
    before = numba.get_num_threads()
    a = one.localise(f.color, f.depth, intr, np.random.default_rng(4))
    assert numba.get_num_threads() == before  # restored afterwards
    b = adapted.localise(f.color, f.depth, intr, np.random.default_rng(4))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.world_from_cam, y.world_from_cam, atol=1e-9)
