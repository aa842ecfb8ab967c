"""A toy scene folder for the environment's cached mode, written in well under a second.

Tests of the environment and of PPO need scenes whose right behaviour is
known. This one is a box room with a hand-written pose lattice instead of a
computed one: the relocaliser "localises" a lattice frame exactly (and the
camera uncertainty says so) only when it looks along one of
``confident_headings``; at ``no_estimate_headings`` it returns nothing; at
every other heading its estimate is ``wrong_offset_m`` off along x with a large
camera uncertainty. So the obvious policy is: turn towards a confident heading.

Written: the mesh (for the small depth frames of the world-driven hits), the
traversable map, a scan plan naming a basis stream with its intrinsics (no
frames), ``uncertainty/`` (lattice, U_cd, U_wd points) and ``test_starts.txt``
through ``aclkit.uncertainty_format``. There is no relocaliser or scene
model: the live mode cannot run on it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.scene_format import SceneLayout, TraversableMap, stream_name, write_intrinsics, write_traversable_map
from aclkit.synthetic import box_room, noise_color


@dataclass(frozen=True)
class ToyScene:
    """Room size (m), lattice (m, headings) and the heading rule of the hand-written relocaliser."""

    size: tuple[float, float, float] = (4.0, 3.0, 2.5)
    wall_margin_m: float = 0.4
    map_resolution_m: float = 0.05
    mesh_spacing_m: float = 0.25
    lattice_spacing_m: float = 0.25
    headings: int = 12
    confident_headings: tuple[int, ...] = (0,)
    no_estimate_headings: tuple[int, ...] = ()
    wrong_offset_m: float = 0.3
    confident_cu: tuple[float, float] = (1.0, 1.0)  # deg, cm
    wrong_cu: tuple[float, float] = (20.0, 30.0)
    # Optional: only nodes with x below this localise (None: everywhere), so position matters too.
    confident_max_x: float | None = None
    n_points: int = 2048
    width: int = 160
    height: int = 120
    focal_px: float = 120.0


def toy_traversable_map(toy: ToyScene) -> TraversableMap:
    sx, sy, _ = toy.size
    res = toy.map_resolution_m
    h, w = int(round(sy / res)), int(round(sx / res))
    tmap = TraversableMap(np.zeros((h, w), bool), res, (0.0, 0.0))
    xy = tmap.cell_to_world(np.argwhere(np.ones((h, w), bool)))
    m = toy.wall_margin_m
    free = (xy[:, 0] > m) & (xy[:, 0] < sx - m) & (xy[:, 1] > m) & (xy[:, 1] < sy - m)
    tmap.free[:] = free.reshape(h, w)
    return tmap


def toy_lattice(toy: ToyScene, tmap: TraversableMap) -> uf.PoseLattice:
    sx, sy, _ = toy.size
    s = toy.lattice_spacing_m
    gx, gy = np.meshgrid(np.arange(s / 2, sx, s), np.arange(s / 2, sy, s))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    pos = grid[tmap.is_free(grid)]
    n, k = len(pos), toy.headings
    headings = 2 * np.pi * np.arange(k) / k
    hyps = np.full((n, k, uf.MAX_HYPOTHESES, 4, 4), np.nan, np.float32)
    n_h = np.zeros((n, k), np.int8)
    err_deg = np.full((n, k), np.inf, np.float32)
    err_cm = np.full((n, k), np.inf, np.float32)
    cu_deg = np.full((n, k), uf.CU_NONE, np.float32)
    cu_cm = np.full((n, k), uf.CU_NONE, np.float32)
    for i, (x, y) in enumerate(pos):
        for j in range(k):
            if j in toy.no_estimate_headings:
                continue
            truth = world_from_cam_planar(PlanarPose(float(x), float(y), float(headings[j])))
            good = j in toy.confident_headings and (toy.confident_max_x is None or x < toy.confident_max_x)
            est = truth.copy()
            if not good:
                est[0, 3] += toy.wrong_offset_m
            hyps[i, j, 0] = est
            n_h[i, j] = 1
            err_deg[i, j], err_cm[i, j] = 0.0, (0.0 if good else 100.0 * toy.wrong_offset_m)
            cu_deg[i, j], cu_cm[i, j] = toy.confident_cu if good else toy.wrong_cu
    return uf.PoseLattice(pos, headings, s, hyps, n_h, err_deg, err_cm, cu_deg, cu_cm,
                          stop=uf.single_hypothesis_stop_evidence(n_h, cu_deg, cu_cm))


def write_toy_scene(root: Path | str, toy: ToyScene = ToyScene(), seed: int = 0) -> SceneLayout:
    """Write the toy scene folder (see the module docstring); returns its layout."""
    layout = SceneLayout(root)
    verts, tris, cols = box_room(toy.size, spacing=toy.mesh_spacing_m, color_fn=noise_color(seed))
    fileio.write_mesh_ply(layout.mesh, verts, tris, cols)
    tmap = toy_traversable_map(toy)
    write_traversable_map(layout.traversable_map, tmap)
    intr = Intrinsics(toy.width, toy.height, toy.focal_px, toy.focal_px, toy.width / 2, toy.height / 2)
    name = stream_name(0.5, 60.0)
    write_intrinsics(layout.stream(name) / "intrinsics.yaml", intr)
    fileio.write_json(layout.scan_plan, {"stream": name, "sparse_stream": None, "intrinsics": dataclasses.asdict(intr),
                                         "keyframes": [], "sparse_keyframes": [], "seed": seed})
    lat = toy_lattice(toy, tmap)
    uf.write_lattice(layout.root, lat, {"generator": "policy.toy_scene", "toy": dataclasses.asdict(toy)})
    # U_cd: each free cell takes its nearest node's share of frames that localise.
    from scipy.spatial import cKDTree

    u_node = lat.camera_driven()
    u = np.full(tmap.shape, uf.OFF_MAP, np.float32)
    rc = np.argwhere(tmap.free)
    _, idx = cKDTree(lat.positions).query(tmap.cell_to_world(rc))
    u[rc[:, 0], rc[:, 1]] = u_node[idx]
    uf.write_camera_driven(layout.root, u)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(verts), min(toy.n_points, len(verts)), replace=False)
    pts = np.column_stack([verts[pick], rng.uniform(0.2, 0.8, len(pick))]).astype(np.float32)
    uf.write_world_driven(layout.root, pts)
    starts = [PlanarPose(float(x), float(y), float(rng.uniform(0, 2 * math.pi)))
              for x, y in lat.positions[rng.choice(len(lat.positions), 10)]]
    uf.write_test_starts(layout.root, starts, ["toy scene starts"])
    return layout
