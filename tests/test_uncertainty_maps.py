"""The uncertainty stage: U_cd on the pose lattice, U_wd on the scene model's points, test starts, file format.

The synthetic room (policy.fixtures.synthetic_scene) is textured for x < 3 m and plain
paint beyond, so both maps must find the plain half harder. The stage runs
once per module with a small lattice and few frames, through the process pool.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from aclkit import fileio
from aclkit import uncertainty_format as uf
from orchestrate.build import stage_function
from aclkit.stages import SCENE_STAGES
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.recipe import UncertaintyParams, load_recipe, to_dict
from aclkit.scene_format import SceneLayout, TraversableMap, read_intrinsics, write_traversable_map
from policy.scene_uncertainty import stage as um
from policy.scene_uncertainty.camera_driven import fill_camera_driven, lattice_nodes
from policy.fixtures.synthetic_scene import SyntheticRoom
from policy.scene_uncertainty.reuse import PART_STARTS
from policy.scene_uncertainty.test_starts import select_test_starts
from policy.scene_uncertainty.workers import SceneWorker, WorkerPool
from policy.scene_uncertainty.world_driven import LeafExamples, routing_misses

SPLIT_X = SyntheticRoom().split_x
SMALL = UncertaintyParams(lattice_spacing_m=0.75, n_cd=4, n_wd_r=60, n_wd_p=2048, test_starts=20,
                          cd_chunk_nodes=4, wd_chunk_frames=15)
SEED = 3


@pytest.fixture(scope="module")
def scene(tmp_path_factory, copy_synthetic_room) -> Path:
    return copy_synthetic_room(tmp_path_factory.mktemp("uncertainty"))


@pytest.fixture(scope="module")
def built(scene) -> dict:
    return um.build_uncertainty(scene, SMALL, seed=SEED, workers=2)


# ------------------------------------------------------------------ the stage on a known scene


def test_plain_half_is_more_uncertain_in_both_maps(built, scene):
    u, tmap = uf.read_camera_driven(scene)
    xy = tmap.cell_to_world(np.argwhere(tmap.free))
    cells = u[tmap.free]
    textured_cd, plain_cd = cells[xy[:, 0] < SPLIT_X].mean(), cells[xy[:, 0] >= SPLIT_X].mean()
    assert plain_cd > textured_cd + 0.2, (textured_cd, plain_cd)

    points = uf.read_world_driven(scene)
    assert points.shape == (SMALL.n_wd_p, 4)
    textured_wd = points[points[:, 0] < SPLIT_X, 3].mean()
    plain_wd = points[points[:, 0] >= SPLIT_X, 3].mean()
    assert plain_wd > textured_wd + 0.04, (textured_wd, plain_wd)
    # The agreement the paper's Figure 3 shows: nodes with a high U_cd see points with a high U_wd.
    assert built["agreement"]["pearson_r"] > 0.2


def test_camera_driven_map_follows_the_lattice(built, scene):
    u, tmap = uf.read_camera_driven(scene)
    assert u.dtype == np.float32 and u.shape == tmap.shape
    assert np.all(u[~tmap.free] == -1.0)
    lat = uf.read_lattice(scene)
    k = SMALL.n_cd
    assert lat.hypotheses.shape == (lat.n_nodes, k, 4, 4, 4) and np.allclose(lat.headings, 2 * np.pi * np.arange(k) / k)
    assert np.all(tmap.is_free(lat.positions))
    # Every traversable cell holds the U_cd of its nearest node (what the cached environment snaps to).
    node_u = lat.camera_driven(SMALL.lambda_cd_cm, SMALL.lambda_cd_deg)
    # ... the paper's U_cd: from the frames rendered from the scene model (lattice version 3)
    assert lat.has_model_frames
    assert np.array_equal(node_u, 1.0 - ((lat.model_error_cm < SMALL.lambda_cd_cm)
                                         & (lat.model_error_deg < SMALL.lambda_cd_deg)).mean(axis=1))
    assert built["camera_driven"]["rendered_from"] == "model/mesh.ply"
    cmp = built["camera_driven"]["world_vs_model"]
    assert cmp["u_cd_model_mean"] == pytest.approx(node_u.mean())
    assert 0.0 <= cmp["frame_agreement"] <= 1.0 and cmp["nodes"] == lat.n_nodes
    rc = np.argwhere(tmap.free)
    for r, c in rc[:: max(1, len(rc) // 200)]:
        x, y = tmap.cell_to_world(np.array([[r, c]]))[0]
        node, _ = lat.nearest(x, y, 0.0)
        assert u[r, c] == pytest.approx(node_u[node])
    # Stored errors are those of hypothesis 0 against the true lattice pose.
    i, j = np.argwhere(lat.n_hypotheses > 0)[0]
    true = world_from_cam_planar(PlanarPose(*lat.positions[i], lat.headings[j]))
    deg, cm = pose_error(lat.hypotheses[i, j, 0].astype(np.float64), true)
    assert deg == pytest.approx(lat.error_deg[i, j], abs=0.05) and cm == pytest.approx(lat.error_cm[i, j], abs=0.05)
    assert lat.nearest(*lat.positions[i], lat.headings[j] + math.radians(10)) == (i, j)
    assert np.all(np.isinf(lat.error_cm[lat.n_hypotheses == 0])) and np.all(lat.cu_cm[lat.n_hypotheses == 0] == 100)
    assert built["lattice"]["frames"] == lat.n_nodes * k
    # The stop-rule evidence (lattice version 2): refined U_cu and rivals exactly for the candidates (the
    # reader's check), overlaps of a correct estimate high, the refined U_cu of one close to its U_cu.
    st = lat.stop
    assert st is not None and uf.read_lattice_meta(scene)["version"] == 3
    good = (lat.cu_cm < 5) & (lat.cu_deg < 5) & (lat.error_cm < 5) & (lat.error_deg < 5)
    assert good.any() and np.median(st.reference_overlap[good]) > 0.8
    assert np.median(np.abs(st.refined_cm[good] - lat.cu_cm[good])) < 2.0
    rules = built["lattice"]["stop_rules"]  # replayed from the evidence: ours stops on a subset of the paper's
    assert rules["ambiguity"]["fraction"] <= rules["checked"]["fraction"] <= rules["paper"]["fraction"]
    assert rules["paper"]["fraction"] == pytest.approx(built["lattice"]["icp_confident_fraction"])
    for name in ("camera_driven.png", "world_driven.png", "agreement.png", "info.json"):
        assert (scene / "uncertainty" / name).stat().st_size > 0
    assert not list((scene / "uncertainty").glob(".*")), "work-item caches must be gone after a finished stage"


def test_camera_driven_comes_from_the_scene_model_and_observations_from_the_world(built, scene, tmp_path):
    """A scene model without colour (a scan whose colours were lost) localises nowhere, so U_cd rises to 1,
    while the lattice's observations (rendered from the world) and their estimates stay exactly the same."""
    import open3d as o3d

    grey = tmp_path / scene.name
    shutil.copytree(scene, grey, ignore=shutil.ignore_patterns("uncertainty", "test_starts.txt"))
    shutil.copytree(scene / "uncertainty", grey / "uncertainty", ignore=shutil.ignore_patterns("lattice.npz"))
    path = SceneLayout(grey).scene_model / "mesh.ply"
    mesh = o3d.io.read_triangle_mesh(str(path))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.full((len(mesh.vertices), 3), 0.5))
    o3d.io.write_triangle_mesh(str(path), mesh)
    info = um.build_uncertainty(grey, SMALL, seed=SEED, workers=1)
    assert info["reused"] == {"world_driven": True, "lattice": False}  # the lattice's inputs changed
    before, after = uf.read_lattice(scene), uf.read_lattice(grey)
    # (U_cu changes: its reference is the scene model, by design; the relocaliser's results do not)
    for name in ("hypotheses", "n_hypotheses", "error_deg", "error_cm"):
        assert np.array_equal(getattr(before, name), getattr(after, name), equal_nan=True), name
    assert before.camera_driven().mean() < 0.9
    assert after.camera_driven().mean() > 0.95
    assert info["camera_driven"]["world_vs_model"]["u_cd_world_mean"] == pytest.approx(
        before.camera_driven(frames="world").mean())


def test_test_starts_obey_the_distance_rule_and_are_deterministic(built, scene):
    starts = uf.read_test_starts(scene)
    assert len(starts) == SMALL.test_starts
    u, tmap = uf.read_camera_driven(scene)
    xy = np.array([[p.x, p.y] for p in starts])
    assert np.all(tmap.is_free(xy))
    used = built["test_starts"]["min_distance_used_m"]
    easy = tmap.cell_to_world(np.argwhere(tmap.free & (u <= SMALL.test_start_max_uncertainty)))
    nearest_easy = np.sqrt(((xy[:, None, :] - easy[None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert np.all(nearest_easy >= used - 1e-6)
    assert 0.0 < built["test_starts"]["qualifying_fraction"] <= 1.0
    # The distance actually used is on record for the evaluation report, relaxed or not.
    recorded = uf.read_start_distance(scene)
    assert (recorded.requested_m, recorded.used_m) == (SMALL.test_start_min_distance_m, used)
    assert built["test_starts"]["relaxed"] == recorded.relaxed == (used < SMALL.test_start_min_distance_m)
    again = select_test_starts(u, tmap, SMALL.test_starts, SMALL.test_start_min_distance_m,
                               SMALL.test_start_max_uncertainty,
                               np.random.default_rng([SEED, SMALL.seed_stream, PART_STARTS]))
    assert [(round(p.x, 6), round(p.y, 6), round(p.yaw, 6)) for p in again.poses] == \
           [(round(p.x, 6), round(p.y, 6), round(p.yaw, 6)) for p in starts]


def test_rerun_reuses_finished_results_without_localising(built, scene, monkeypatch, tmp_path):
    before = {n: (scene / "uncertainty" / n).read_bytes() for n in ("lattice.npz", "world_driven.npy")}

    def no_worker(*args, **kwargs):
        raise AssertionError("a rerun must not load the renderer or relocaliser")

    def no_work(self, fn, tasks, *args, **kwargs):
        assert not tasks, "a rerun must not render or localise anything"
        return []

    monkeypatch.setattr(SceneWorker, "__init__", no_worker)
    monkeypatch.setattr(WorkerPool, "run", no_work)
    recipe = dataclasses.replace(load_recipe("mini"), uncertainty=SMALL)
    recipe_file = tmp_path / "recipe.yaml"
    fileio.write_yaml(recipe_file, to_dict(recipe))
    assert stage_function("uncertainty")(SimpleNamespace(seed=SEED), recipe_file, scene) is None
    info = fileio.read_json(scene / "uncertainty" / "info.json")
    assert info["reused"] == {"world_driven": True, "lattice": True}
    assert {n: (scene / "uncertainty" / n).read_bytes() for n in before} == before
    # A stricter accuracy threshold only changes the map: the lattice keeps every error (on a copy, so the
    # module's scene keeps its maps).
    # The copy sits in a build's partial folder: what the stage writes still names the scene.
    copy = shutil.copytree(scene, tmp_path / ".copy.partial")
    strict = um.build_uncertainty(copy, dataclasses.replace(SMALL, lambda_cd_cm=1.0), seed=SEED, workers=2)
    assert strict["reused"] == {"world_driven": True, "lattice": True}
    assert strict["scene"] == "copy" and "test starts of copy:" in (copy / "test_starts.txt").read_text()
    assert strict["camera_driven"]["u_cd_cell_mean"] >= built["camera_driven"]["u_cd_cell_mean"]


def test_interrupted_world_driven_part_resumes_and_matches(scene, monkeypatch, tmp_path):
    params = dataclasses.replace(SMALL, n_wd_r=12, wd_chunk_frames=4, n_wd_p=512)
    copies = []
    for name in ("interrupted", "clean"):
        copies.append(tmp_path / name)
        shutil.copytree(scene, copies[-1], ignore=shutil.ignore_patterns("uncertainty", "test_starts.txt"))
    layout = SceneLayout(copies[0])
    intr = read_intrinsics(layout.stream(fileio.read_json(layout.scan_plan)["stream"]) / "intrinsics.yaml")
    real_task = um._wd_task
    calls = []

    def dying(task):
        calls.append(task)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real_task(task)

    monkeypatch.setattr(um, "_wd_task", dying)
    pool = WorkerPool(layout.root, intr, 1)
    with pytest.raises(KeyboardInterrupt):
        um.compute_world_driven(layout, params, SEED, intr, pool)
    pool.close()
    assert len(list(layout.uncertainty.glob(".wd-*-0000.npz"))) == 1  # the first work item was kept
    calls.clear()
    monkeypatch.setattr(um, "_wd_task", lambda t: (calls.append(t), real_task(t))[1])
    pool = WorkerPool(layout.root, intr, 1)
    resumed, info, reused = um.compute_world_driven(layout, params, SEED, intr, pool)
    pool.close()
    assert not reused and len(calls) == 2  # only the two unfinished work items were redone
    clean_layout = SceneLayout(copies[1])
    pool = WorkerPool(clean_layout.root, intr, 1)
    clean, _, _ = um.compute_world_driven(clean_layout, params, SEED, intr, pool)
    pool.close()
    np.testing.assert_array_equal(resumed, clean)
    assert info["frames"] == 12 and info["pixels"] > 0


# ------------------------------------------------------------------ pieces


def test_select_test_starts_rule_fallback_and_seed():
    free = np.ones((60, 100), bool)  # 5 m x 3 m at 5 cm
    tmap = TraversableMap(free, 0.05, (0.0, 0.0))
    x = tmap.cell_to_world(np.argwhere(free))[:, 0].reshape(free.shape)
    u = np.where(x < 1.0, 0.0, 0.9).astype(np.float32)  # easy for x < 1 m
    sel = select_test_starts(u, tmap, 50, 1.0, 0.5, np.random.default_rng(0))
    xs = np.array([p.x for p in sel.poses])
    assert np.all(xs >= 1.0 + 0.975 - 1e-9)  # the last easy cell centre is at 0.975 m
    assert sel.qualifying_fraction == pytest.approx(np.mean(x >= 0.975 + 1.0 - 1e-9))
    assert len({(p.x, p.y) for p in sel.poses}) == 50  # distinct cells while there are enough
    again = select_test_starts(u, tmap, 50, 1.0, 0.5, np.random.default_rng(0))
    assert again.poses == sel.poses
    # Nowhere 6 m from an easy cell: relaxed until some cell qualifies; everything easy: all cells.
    far = select_test_starts(u, tmap, 10, 6.0, 0.5, np.random.default_rng(0))
    assert far.qualifying_fraction == 0.0 and 0 < far.min_distance_used_m < 6.0
    assert all(p.x >= 0.975 + far.min_distance_used_m - 1e-9 for p in far.poses)
    easy = select_test_starts(np.zeros_like(u), tmap, 10, 1.0, 0.5, np.random.default_rng(0))
    assert easy.min_distance_used_m == 0.0 and easy.qualifying.all()


def test_lattice_nodes_cover_every_traversable_cell():
    free = np.zeros((40, 80), bool)  # two rooms joined by a corridor narrower than the lattice
    free[5:35, 5:30] = True
    free[5:35, 50:75] = True
    free[19:22, 30:50] = True
    tmap = TraversableMap(free, 0.05, (0.0, 0.0))
    nodes = lattice_nodes(tmap, 0.5)
    assert np.all(tmap.is_free(nodes))
    cells = tmap.cell_to_world(np.argwhere(free))
    d = np.sqrt(((cells[:, None, :] - nodes[None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert d.max() <= 0.5
    u = fill_camera_driven(tmap, nodes, np.linspace(0, 1, len(nodes)))
    assert np.all(u[~free] == -1) and np.all((u[free] >= 0) & (u[free] <= 1))


def test_routing_misses_match_a_brute_force_search():
    from policy.relocaliser.leaves import Reservoirs

    rng = np.random.default_rng(1)
    res = Reservoirs(50, 64)
    leaf_ids = rng.integers(0, 40, 3000)  # leaves 40..49 stay empty
    res.add(leaf_ids, rng.uniform(0, 2, (3000, 3)).astype(np.float32), np.zeros((3000, 3), np.uint8), rng)
    ex = LeafExamples.from_relocaliser(SimpleNamespace(reservoirs=res))
    world = rng.uniform(0, 2, (500, 3)).astype(np.float32)
    leaves = rng.integers(0, 50, (500, 3))
    got = routing_misses(world, leaves, ex, 0.15)
    fill = res.fill
    want = np.ones(500, np.uint8)
    for i in range(500):
        for leaf in leaves[i]:
            pts = res.positions[leaf, :fill[leaf]]
            if len(pts) and (np.linalg.norm(pts - world[i], axis=1) < 0.15).any():
                want[i] = 0
    np.testing.assert_array_equal(got, want)
    assert 0 < want.mean() < 1


def test_stage_is_registered_last():
    assert list(SCENE_STAGES)[-1] == "uncertainty"
    assert stage_function("uncertainty") is um.stage_uncertainty


def test_recipe_checks_the_uncertainty_settings(tmp_path):
    base = to_dict(load_recipe("mini"))
    for bad, field in (({"lattice_spacing_m": 0.0}, "uncertainty.lattice_spacing_m"),
                       ({"test_start_max_uncertainty": 1.5}, "uncertainty.test_start_max_uncertainty"),
                       ({"n_cd": 0}, "uncertainty.n_cd"), ({"grid": 3}, "uncertainty.grid")):
        path = tmp_path / "r.yaml"
        fileio.write_yaml(path, base | {"uncertainty": base["uncertainty"] | bad})
        with pytest.raises(FormatError, match=field.replace(".", r"\.")):
            load_recipe(path)


# ------------------------------------------------------------------ the file format


def _tiny_scene(root: Path) -> TraversableMap:
    free = np.zeros((10, 12), bool)
    free[2:8, 2:10] = True
    tmap = TraversableMap(free, 0.1, (0.0, 0.0))
    write_traversable_map(root / "maps" / "traversable.yaml", tmap)
    return tmap


def _tiny_lattice() -> uf.PoseLattice:
    n, k = 3, 4
    hyps = np.full((n, k, 4, 4, 4), np.nan, np.float32)
    hyps[:, :, 0] = np.eye(4, dtype=np.float32)
    n_hyp = np.ones((n, k), np.int8)
    n_hyp[0, 0] = 0
    hyps[0, 0, 0] = np.nan
    err = np.ones((n, k), np.float32)
    err[0, 0] = np.inf
    cu = np.full((n, k), 2.0, np.float32)
    cu[0, 0] = 100.0
    return uf.PoseLattice(np.array([[0.5, 0.5], [0.75, 0.5], [0.5, 0.75]]), 2 * np.pi * np.arange(k) / k, 0.25,
                          hyps, n_hyp, err, err.copy(), cu, cu.copy(), np.full((n, k), 0.5, np.float32))


def test_format_round_trip_and_damaged_files(tmp_path):
    tmap = _tiny_scene(tmp_path)
    lat = _tiny_lattice()
    uf.write_lattice(tmp_path, lat, {"key": "x"})
    back = uf.read_lattice(tmp_path)
    np.testing.assert_array_equal(back.hypotheses, lat.hypotheses)
    assert uf.read_lattice_meta(tmp_path)["key"] == "x" and back.nearest(0.74, 0.52, 1.6) == (1, 1)
    u = np.where(tmap.free, 0.25, -1.0).astype(np.float32)
    uf.write_camera_driven(tmp_path, u)
    np.testing.assert_array_equal(uf.read_camera_driven(tmp_path)[0], u)
    pts = np.array([[0, 0, 1, 0.5], [1, 1, 1, 1.0]], np.float32)
    uf.write_world_driven(tmp_path, pts)
    np.testing.assert_array_equal(uf.read_world_driven(tmp_path), pts)
    starts = [PlanarPose(0.5, 0.5, 1.0), PlanarPose(0.6, 0.4, 6.0)]
    uf.write_test_starts(tmp_path, starts, ["a comment", "two\nlines"])
    assert uf.read_test_starts(tmp_path) == [PlanarPose(float(f"{p.x:.6f}"), float(f"{p.y:.6f}"),
                                                        float(f"{p.yaw:.6f}")) for p in starts]

    def rejects(path: Path, read, match: str = "") -> None:
        with pytest.raises(FormatError, match=match) as e:
            read(tmp_path)
        assert e.value.path == path

    lattice = uf.lattice_path(tmp_path)
    lattice.write_bytes(lattice.read_bytes()[:200])
    rejects(lattice, uf.read_lattice, "unreadable")
    bad = dataclasses.replace(lat, cu_cm=np.full((3, 4), 150.0, np.float32))
    with pytest.raises(FormatError, match="cu_cm"):
        uf.write_lattice(tmp_path, bad, {})
    cd = uf.camera_driven_path(tmp_path)
    np.save(cd, np.zeros((3, 3), np.float32))
    rejects(cd, uf.read_camera_driven, "traversable map's grid")
    np.save(cd, np.where(tmap.free, 0.25, 0.0).astype(np.float32))
    rejects(cd, uf.read_camera_driven, "-1")
    wd = uf.world_driven_path(tmp_path)
    np.save(wd, np.array([[0, 0, np.nan, 0.5]], np.float32))
    rejects(wd, uf.read_world_driven, "not finite")
    wd.write_bytes(b"garbage")
    rejects(wd, uf.read_world_driven, "unreadable")
    ts = tmp_path / "test_starts.txt"
    ts.write_text("# header\n0.5 0.5 1.0\n0.5 nope 1.0\n")
    rejects(ts, uf.read_test_starts, "line 3")
    ts.unlink()
    rejects(ts, uf.read_test_starts, "not found")


def _tiny_stop_evidence(lat: uf.PoseLattice) -> uf.LatticeStopEvidence:
    """Evidence for ``_tiny_lattice``: frame (1, 1) has a second hypothesis checked as a rival."""
    n, k = lat.n_hypotheses.shape
    lat.hypotheses[1, 1, 1] = np.eye(4, dtype=np.float32)
    lat.n_hypotheses[1, 1] = 2
    measured = (lat.cu_deg < 20) & (lat.cu_cm < 20)
    rival = np.full((n, k, uf.MAX_HYPOTHESES - 1), np.nan, np.float32)
    rival[1, 1, 0] = 3.0
    sep = rival.copy()
    sep[1, 1, 0] = np.inf  # its ICP failed: no corrected pose
    ov = np.full((n, k), 0.9, np.float32)
    ov[0, 0] = 0.0
    return uf.LatticeStopEvidence(20.0, ov, ov.copy(), np.where(measured, 2.5, np.nan).astype(np.float32),
                                  np.where(measured, 2.5, np.nan).astype(np.float32), rival, rival.copy(),
                                  np.where(np.isnan(rival), np.nan, 0.5).astype(np.float32), sep, sep.copy())


def test_lattice_stop_evidence_round_trip_and_old_versions(tmp_path, monkeypatch):
    lat = _tiny_lattice()
    lat.stop = _tiny_stop_evidence(lat)
    uf.write_lattice(tmp_path, lat, {"key": "x"})
    back = uf.read_lattice(tmp_path)
    assert uf.read_lattice_meta(tmp_path)["version"] == uf.LATTICE_VERSION == 3
    assert back.stop is not None and back.stop.measured_below == 20.0 and back.stop.measured_min_overlap == 0.0
    for name in uf.LatticeStopEvidence.ARRAYS:
        np.testing.assert_array_equal(getattr(back.stop, name), getattr(lat.stop, name))
    # Evidence where hypothesis 0 was no candidate (or missing where it was) is refused.
    bad = dataclasses.replace(lat.stop, refined_deg=np.full((3, 4), 2.5, np.float32))
    with pytest.raises(FormatError, match="stop_refined_deg"):
        uf.write_lattice(tmp_path, dataclasses.replace(lat, stop=bad), {})
    rival = lat.stop.rival_cm.copy()
    rival[2, 2, 0] = 1.0  # frame (2, 2) has one hypothesis: no rival to have been checked
    with pytest.raises(FormatError, match="stop_rival_cm"):
        uf.write_lattice(tmp_path, dataclasses.replace(lat, stop=dataclasses.replace(lat.stop, rival_cm=rival)), {})
    # Gated on the reference overlap (version 3): frame (2, 3), a candidate by its U_cu but with a reference
    # overlap of 0.5, must then carry no evidence.
    ov = lat.stop.reference_overlap.copy()
    ov[2, 3] = 0.5
    gated = dataclasses.replace(lat.stop, reference_overlap=ov, measured_min_overlap=0.8)
    with pytest.raises(FormatError, match="stop_refined_deg.*overlap at least 0.8"):
        uf.write_lattice(tmp_path, dataclasses.replace(lat, stop=gated), {})
    gated.refined_deg = gated.refined_deg.copy()
    gated.refined_cm = gated.refined_cm.copy()
    gated.refined_deg[2, 3] = gated.refined_cm[2, 3] = np.nan
    uf.write_lattice(tmp_path, dataclasses.replace(lat, stop=gated), {"key": "gated"})
    assert uf.read_lattice(tmp_path).stop.measured_min_overlap == pytest.approx(0.8)
    # The scene-model frames' errors (version 3) round-trip; both or neither, inf in both or neither.
    model = dataclasses.replace(lat, model_error_deg=lat.error_deg * 2, model_error_cm=lat.error_cm + 1)
    uf.write_lattice(tmp_path, model, {"key": "model"})
    back = uf.read_lattice(tmp_path)
    np.testing.assert_array_equal(back.model_error_cm, model.model_error_cm)
    assert np.array_equal(back.camera_driven(frames="model"), 1.0 - model.success(frames="model").mean(axis=1))
    with pytest.raises(FormatError, match="both or neither"):
        uf.write_lattice(tmp_path, dataclasses.replace(lat, model_error_deg=lat.error_deg), {})
    one_inf = model.model_error_cm.copy()
    one_inf[np.isinf(one_inf)] = 3.0
    with pytest.raises(FormatError, match="inf in one but not the other"):
        uf.write_lattice(tmp_path, dataclasses.replace(model, model_error_cm=one_inf), {})
    with pytest.raises(ValueError, match="no scene-model frames"):
        lat.camera_driven()
    # A version-1 lattice (no evidence) still reads, without evidence; an unknown version is named.
    monkeypatch.setattr(uf, "LATTICE_VERSION", 1)
    uf.write_lattice(tmp_path, _tiny_lattice(), {"key": "old"})
    assert uf.read_lattice(tmp_path).stop is None
    monkeypatch.setattr(uf, "LATTICE_VERSION", 4)
    uf.write_lattice(tmp_path, _tiny_lattice(), {"key": "future"})
    with pytest.raises(FormatError, match="version 4") as e:
        uf.read_lattice(tmp_path)
    assert e.value.path == uf.lattice_path(tmp_path)


def test_worker_reads_world_driven_points_through_the_guarded_reader(tmp_path):
    """A lattice worker's U_wd points come from the format's reader: a damaged file is a FormatError
    that names it, not a raw numpy error inside a spawned worker."""
    worker = SceneWorker.__new__(SceneWorker)  # only the U_wd part: no renderer or relocaliser needed
    worker.scene_dir, worker._wd = tmp_path, None
    wd = uf.world_driven_path(tmp_path)
    wd.parent.mkdir(parents=True, exist_ok=True)
    wd.write_bytes(b"garbage")
    with pytest.raises(FormatError, match="unreadable") as e:
        worker.wd_points()
    assert e.value.path == wd
    pts = np.array([[0, 0, 1, 0.25], [2, 0, 1, 0.75]], np.float32)
    uf.write_world_driven(tmp_path, pts)
    tree, u = worker.wd_points()
    assert tree.query([1.9, 0.1, 1.0])[1] == 1 and u.tolist() == [0.25, 0.75]
