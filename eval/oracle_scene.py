"""A scene folder with a rule-made ("oracle") pose lattice, for fast tests and benchmarks of the harness.

The real uncertainty stage renders and localises thousands of frames
(minutes). The harness only reads its outputs, so this scene writes them from
a rule instead: a 6 x 3 m box room with a pillar (so depth alone is not
symmetric), and a lattice frame is localised (exact hypothesis, camera
uncertainty 0.5 deg / 0.5 cm) when its node lies in the left part
(x < SPLIT_X) and its central ray meets a wall there too; elsewhere the
"relocaliser" answers 30 cm and 10 deg off with a failed ICP (100 / 100).
U_cd, the world-driven points and the test starts are then made by the
stage's own functions, so every file passes the format's checks.
Scene-descent therefore has a real path to walk, and the No-movement and
Turn-around outcomes are known: every test start is at least 1 m from the
localisable region, so both score 0. It has no relocaliser: cached mode only.
It is a fixture, not data: no number measured on it says anything about the
methods on real scenes.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.scene_format import SceneLayout, TraversableMap, stream_name, write_intrinsics, write_traversable_map
from aclkit.synthetic import box_room, noise_color

SIZE = (6.0, 3.0, 2.5)
SPLIT_X = 2.5
PILLAR = (4.3, 0.9, 0.5)  # x, y of the lower-left corner, side (metres)
MARGIN = 0.3
INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)


def _mesh():
    v1, t1, c1 = box_room(SIZE, spacing=0.1, color_fn=noise_color(0))
    x, y, s = PILLAR
    v2, t2, c2 = box_room((s, s, SIZE[2]), spacing=0.1, color_fn=noise_color(1))
    v2 = v2 + [x, y, 0.0]
    return np.vstack([v1, v2]), np.vstack([t1, t2 + len(v1)]).astype(np.int32), np.vstack([c1, c2])


def _tmap() -> TraversableMap:
    res = 0.05
    h, w = int(round(SIZE[1] / res)), int(round(SIZE[0] / res))
    tmap = TraversableMap(np.zeros((h, w), bool), res, (0.0, 0.0))
    rc = np.argwhere(np.ones((h, w), bool))
    xy = tmap.cell_to_world(rc)
    x, y, s = PILLAR
    free = ((xy[:, 0] > MARGIN) & (xy[:, 0] < SIZE[0] - MARGIN) & (xy[:, 1] > MARGIN) & (xy[:, 1] < SIZE[1] - MARGIN)
            & ~((xy[:, 0] > x - MARGIN) & (xy[:, 0] < x + s + MARGIN) & (xy[:, 1] > y - MARGIN)
                & (xy[:, 1] < y + s + MARGIN)))
    tmap.free[rc[:, 0], rc[:, 1]] = free
    return tmap


def _central_hit_x(x: float, y: float, yaw: float) -> float:
    """x of the point where the forward ray from (x, y) leaves the room's box (walls only)."""
    d = np.array([-math.sin(yaw), math.cos(yaw)])
    ts = []
    for axis, lo, hi in ((0, 0.0, SIZE[0]), (1, 0.0, SIZE[1])):
        if abs(d[axis]) > 1e-12:
            p = (x, y)[axis]
            ts += [(lo - p) / d[axis], (hi - p) / d[axis]]
    t = min(t for t in ts if t > 1e-9)
    return x + t * d[0]


def oracle_lattice(tmap: TraversableMap, spacing: float = 0.25, k: int = 12) -> uf.PoseLattice:
    from policy.uncertainty_maps import lattice_nodes

    nodes = lattice_nodes(tmap, spacing)
    n = len(nodes)
    headings = 2 * np.pi * np.arange(k) / k
    hyps = np.full((n, k, uf.MAX_HYPOTHESES, 4, 4), np.nan, np.float32)
    n_hyp = np.ones((n, k), np.int8)
    err_deg = np.zeros((n, k), np.float32)
    err_cm = np.zeros((n, k), np.float32)
    cu_deg = np.full((n, k), 0.5, np.float32)
    cu_cm = np.full((n, k), 0.5, np.float32)
    for i, (x, y) in enumerate(nodes):
        for j, yaw in enumerate(headings):
            truth = world_from_cam_planar(PlanarPose(float(x), float(y), float(yaw)))
            if x < SPLIT_X and _central_hit_x(x, y, yaw) < SPLIT_X:
                hyps[i, j, 0] = truth
            else:  # roughly right, not accurate, and the ICP says so
                off = world_from_cam_planar(PlanarPose(float(x) + 0.3, float(y), float(yaw) + math.radians(10)))
                hyps[i, j, 0] = off
                err_deg[i, j], err_cm[i, j] = 10.0, 30.0
                cu_deg[i, j] = cu_cm[i, j] = uf.CU_NONE
    return uf.PoseLattice(nodes, headings, spacing, hyps, n_hyp, err_deg, err_cm, cu_deg, cu_cm,
                          stop=uf.single_hypothesis_stop_evidence(n_hyp, cu_deg, cu_cm))


def build_oracle_scene(root: Path, test_starts: int = 8, seed: int = 0) -> Path:
    """Write the scene folder (see the module docstring); returns its path."""
    from policy.test_starts import select_test_starts
    from policy.uncertainty_maps import fill_camera_driven

    layout = SceneLayout(root)
    verts, tris, cols = _mesh()
    fileio.write_mesh_ply(layout.mesh, verts, tris, cols)
    fileio.write_mesh_ply(layout.scene_model / "mesh.ply", verts, tris, cols)  # the "fused" model = the mesh
    tmap = _tmap()
    write_traversable_map(layout.traversable_map, tmap)
    name = stream_name(0.5, 60.0)
    write_intrinsics(layout.stream(name) / "intrinsics.yaml", INTR)
    fileio.write_json(layout.scan_plan, {"stream": name, "sparse_stream": None, "intrinsics": dataclasses.asdict(INTR),
                                         "keyframes": [], "sparse_keyframes": [], "seed": seed})
    lat = oracle_lattice(tmap)
    uf.write_lattice(root, lat, {"oracle": True})
    u_map = fill_camera_driven(tmap, lat.positions, lat.camera_driven())
    uf.write_camera_driven(root, u_map)
    rng = np.random.default_rng(seed)
    pts = verts[rng.choice(len(verts), 2048, replace=False)]
    u_wd = (pts[:, 0] >= SPLIT_X).astype(np.float32)
    uf.write_world_driven(root, np.c_[pts, u_wd].astype(np.float32))
    sel = select_test_starts(u_map, tmap, test_starts, 1.0, 0.5, rng)
    uf.write_test_starts(root, sel.poses, ["oracle scene"])
    return Path(root)


def build_oracle_dataset(root: Path, scenes: int = 1, test_starts: int = 8) -> Path:
    """A dataset folder (splits.yaml + scenes/) of oracle test scenes."""
    ids = [f"oracle-test-{i:02d}" for i in range(scenes)]
    for i, sid in enumerate(ids):
        build_oracle_scene(root / "scenes" / sid, test_starts, seed=i)
    fileio.write_yaml(root / "splits.yaml", {"train": [], "test": ids})
    return root
