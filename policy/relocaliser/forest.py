"""Regression-forest split functions: training on posed RGB-D data, routing, artifact.

The split parameters (one feature index and one threshold per internal node)
are trained once, on scenes other than the one being localised, and never
change afterwards; a new scene only refills the leaves (``policy.relocaliser.leaves``).

Training is the classic greedy scene-coordinate regression (Shotton et al.
2013, the scoreforests code the relocaliser was built on): each node draws
candidate features and thresholds at random and keeps the split that most
reduces the spatial variance of the training examples' world coordinates.
Trees grow level by level (breadth first) up to ``max_depth``.

Layout: all trees' nodes in one array. ``feature[n] >= 0`` marks an internal
node whose children are ``left[n]`` (feature value < threshold) and
``left[n] + 1``; ``feature[n] == -1`` marks a leaf whose global index (over all
trees) is ``leaf[n]``. ``roots[t]`` is the root node of tree t.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numba as nb
import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, transform_points
from aclkit.fileio import FormatError
from aclkit.scene_format import Frame
from policy.relocaliser.features import FeatureSet, Keypoints, compute_features, grid_keypoints, random_feature_set, route_kernel

log = logging.getLogger("aclkit.policy.forest")

FOREST_FORMAT = "aclkit-forest"
FOREST_FORMAT_VERSION = 1
ARTIFACT_DIR = Path(__file__).resolve().parents[1] / "artifacts"
DEFAULT_FOREST = ARTIFACT_DIR / "forest-acl-synthetic-train-t5-d15.npz"


@dataclass(frozen=True)
class ForestTrainingConfig:
    """How split functions are trained. Every field is stored in the artifact.

    n_trees / max_depth: forest shape (the original: 5 trees, depth ~15).
    n_depth_features / n_colour_features: the feature bank (128 + 128).
    max_depth_offset / max_colour_offset: offset range, pixel-metres.
    keypoint_step: grid stride of training keypoints, pixels.
    examples_per_frame: keypoints drawn from each training frame into the pool.
    examples_per_tree: examples each tree is trained on (drawn from the pool).
    candidate_features / candidate_thresholds: random split candidates per node.
    min_examples_leaf: a split must leave at least this many examples each side.
    """

    n_trees: int = 5
    max_depth: int = 15
    n_depth_features: int = 128
    n_colour_features: int = 128
    max_depth_offset: float = 65.0
    max_colour_offset: float = 130.0
    keypoint_step: int = 4
    examples_per_frame: int = 2000
    examples_per_tree: int = 200_000
    candidate_features: int = 64
    candidate_thresholds: int = 8
    min_examples_leaf: int = 8

    def __post_init__(self) -> None:
        for name in ("n_trees", "max_depth", "keypoint_step", "examples_per_frame", "examples_per_tree",
                     "candidate_features", "candidate_thresholds", "min_examples_leaf"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ForestTrainingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_depth > 24:
            raise ValueError(f"ForestTrainingConfig.max_depth must be <= 24, got {self.max_depth}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ForestTrainingConfig":
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"ForestTrainingConfig: unknown field(s) {unknown}")
        return cls(**data)


@dataclass
class Forest:
    """Trained split functions of a forest (see the module docstring for the layout)."""

    features: FeatureSet
    feature: np.ndarray  # (n_nodes,) int16, -1 = leaf
    threshold: np.ndarray  # (n_nodes,) float32
    left: np.ndarray  # (n_nodes,) int32, child index (right = left + 1); -1 for leaves
    leaf: np.ndarray  # (n_nodes,) int32, global leaf index; -1 for internal nodes
    roots: np.ndarray  # (n_trees,) int32
    config: ForestTrainingConfig
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_trees(self) -> int:
        return len(self.roots)

    @property
    def n_leaves(self) -> int:
        return int(self.leaf.max()) + 1

    def leaves_per_tree(self) -> list[int]:
        ends = list(self.roots[1:]) + [len(self.feature)]
        return [int((self.feature[s:e] < 0).sum()) for s, e in zip(self.roots, ends)]

    def route(self, color: np.ndarray, depth: np.ndarray, kp: Keypoints) -> np.ndarray:
        """(N, n_trees) int32 global leaf index of every keypoint in every tree."""
        out = np.empty((len(kp), self.n_trees), dtype=np.int32)
        if len(kp):
            route_kernel(np.ascontiguousarray(depth, dtype=np.float32), np.ascontiguousarray(color), kp.xs, kp.ys,
                   kp.depth, self.features.offsets, self.features.channels, self.feature, self.threshold,
                   self.left, self.leaf, self.roots, out)
        return out

    def route_features(self, feats: np.ndarray) -> np.ndarray:
        """Route precomputed (N, F) feature vectors; (N, n_trees) int32 leaf indices."""
        out = np.empty((len(feats), self.n_trees), dtype=np.int32)
        _route_features(np.ascontiguousarray(feats, dtype=np.float32), self.feature, self.threshold, self.left,
                        self.leaf, self.roots, out)
        return out

    # ------------------------------------------------------------------ artifact

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The artifact content: a JSON ``meta`` string (format, version, settings) and the arrays."""
        meta = {"format": FOREST_FORMAT, "version": FOREST_FORMAT_VERSION, "config": asdict(self.config),
                "provenance": self.provenance}
        return {"meta": np.array(json.dumps(meta)), "offsets": self.features.offsets,
                "channels": self.features.channels, "feature": self.feature, "threshold": self.threshold,
                "left": self.left, "leaf": self.leaf, "roots": self.roots}

    @classmethod
    def from_arrays(cls, arrays: Any, where: Path | str) -> "Forest":
        """Inverse of ``to_arrays`` (``arrays`` may be an open npz); FormatError naming ``where``."""
        try:
            meta = fileio.npz_meta(arrays, where, FOREST_FORMAT, (FOREST_FORMAT_VERSION,), "a forest artifact")
            a = {k: np.asarray(arrays[k]) for k in ("offsets", "channels", "feature", "threshold", "left", "leaf",
                                                    "roots")}
        except FormatError:
            raise
        except (KeyError, ValueError) as e:
            raise FormatError(where, f"unreadable forest: {e}") from e
        try:
            forest = cls(FeatureSet(a["offsets"], a["channels"]), a["feature"].astype(np.int16),
                         a["threshold"].astype(np.float32), a["left"].astype(np.int32), a["leaf"].astype(np.int32),
                         a["roots"].astype(np.int32), ForestTrainingConfig.from_dict(meta["config"]),
                         meta.get("provenance", {}))
        except (ValueError, TypeError, KeyError) as e:
            raise FormatError(where, str(e)) from e
        forest.validate(where)
        return forest

    def save(self, path: Path | str) -> None:
        """Write the versioned ``.npz`` artifact atomically."""
        fileio.write_npz(path, self.to_arrays(), compressed=True)

    @classmethod
    def load(cls, path: Path | str) -> "Forest":
        """Read an artifact written by ``save``; FormatError on anything unexpected."""
        with fileio.read_npz(path, "forest artifact", "rebuild it: python -m policy.relocaliser.forest") as z:
            return cls.from_arrays(z, path)

    def validate(self, where: Path | str = "forest") -> None:
        """Check structural invariants (children in range, leaves numbered 0..L-1)."""
        n = len(self.feature)
        if not (len(self.threshold) == len(self.left) == len(self.leaf) == n) or n == 0:
            raise FormatError(where, "node arrays differ in length or are empty")
        internal = self.feature >= 0
        if np.any(self.feature[internal] >= self.features.count):
            raise FormatError(where, "a node uses a feature index outside the feature bank")
        kids = self.left[internal]
        if np.any(kids <= np.nonzero(internal)[0]) or np.any(kids + 1 > n - 1):
            raise FormatError(where, "a child index is out of range")
        leaves = np.sort(self.leaf[~internal])
        if not np.array_equal(leaves, np.arange(len(leaves))):
            raise FormatError(where, "leaf indices are not 0..L-1")
        if np.any(self.roots < 0) or np.any(self.roots >= n):
            raise FormatError(where, "a root index is out of range")


# ------------------------------------------------------------------- routing


@nb.njit(cache=True, parallel=True)
def _route_features(feats, feature, threshold, left, leaf, roots, out):
    for i in nb.prange(feats.shape[0]):
        for t in range(roots.shape[0]):
            node = roots[t]
            while feature[node] >= 0:
                node = left[node] + (0 if feats[i, feature[node]] < threshold[node] else 1)
            out[i, t] = leaf[node]


# ------------------------------------------------------------------ training


@nb.njit(cache=True, parallel=True)
def _best_splits(X, Y, order, starts, counts, cand_feat, cand_u, min_leaf, out_feat, out_thr, out_gain):
    """Best (feature, threshold) per frontier node by reduction of world-coordinate SSE.

    Node j holds the examples ``order[starts[j]:starts[j] + counts[j]]``.
    Thresholds are feature values of examples picked by ``cand_u`` (uniform [0, 1)).
    """
    n_nodes = starts.shape[0]
    n_thr = cand_u.shape[2]
    for j in nb.prange(n_nodes):
        out_feat[j] = -1
        out_gain[j] = 0.0
        n = counts[j]
        if n < 2 * min_leaf:
            continue
        s0 = starts[j]
        tot = np.zeros(3)
        tot2 = 0.0
        for a in range(n):
            e = order[s0 + a]
            for c in range(3):
                tot[c] += Y[e, c]
                tot2 += Y[e, c] * Y[e, c]
        sse_parent = tot2 - (tot[0] ** 2 + tot[1] ** 2 + tot[2] ** 2) / n
        thr = np.empty(n_thr, dtype=np.float32)
        lsum = np.empty((n_thr, 3))
        lsq = np.empty(n_thr)
        lcnt = np.empty(n_thr, dtype=np.int64)
        best = 0.0
        for k in range(cand_feat.shape[1]):
            f = cand_feat[j, k]
            for t in range(n_thr):
                thr[t] = X[order[s0 + int(cand_u[j, k, t] * n)], f]
                lsum[t, 0] = 0.0
                lsum[t, 1] = 0.0
                lsum[t, 2] = 0.0
                lsq[t] = 0.0
                lcnt[t] = 0
            for a in range(n):
                e = order[s0 + a]
                v = X[e, f]
                y0 = Y[e, 0]
                y1 = Y[e, 1]
                y2 = Y[e, 2]
                q = y0 * y0 + y1 * y1 + y2 * y2
                for t in range(n_thr):
                    if v < thr[t]:
                        lsum[t, 0] += y0
                        lsum[t, 1] += y1
                        lsum[t, 2] += y2
                        lsq[t] += q
                        lcnt[t] += 1
            for t in range(n_thr):
                nl = lcnt[t]
                nr = n - nl
                if nl < min_leaf or nr < min_leaf:
                    continue
                r0 = tot[0] - lsum[t, 0]
                r1 = tot[1] - lsum[t, 1]
                r2 = tot[2] - lsum[t, 2]
                sse_l = lsq[t] - (lsum[t, 0] ** 2 + lsum[t, 1] ** 2 + lsum[t, 2] ** 2) / nl
                sse_r = (tot2 - lsq[t]) - (r0 * r0 + r1 * r1 + r2 * r2) / nr
                gain = sse_parent - sse_l - sse_r
                if gain > best:
                    best = gain
                    out_feat[j] = f
                    out_thr[j] = thr[t]
                    out_gain[j] = gain


def train_tree(X: np.ndarray, Y: np.ndarray, config: ForestTrainingConfig,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grow one tree breadth first on examples X (N, F) float32 -> world points Y (N, 3).

    Returns per-node (feature int16 with -1 for leaves, threshold float32,
    left child int32 with -1 for leaves), node 0 being the root.
    """
    n, n_feat = X.shape
    feature = [-1]
    threshold = [0.0]
    left = [-1]
    node_of = np.zeros(n, dtype=np.int64)  # frontier-local node of each example; -1 = settled
    frontier = [0]  # global node ids of the current level
    Y64 = np.ascontiguousarray(Y, dtype=np.float64)
    for depth in range(config.max_depth):
        m = len(frontier)
        active = node_of >= 0
        idx = np.nonzero(active)[0]
        order_local = np.argsort(node_of[idx], kind="stable")
        order = idx[order_local].astype(np.int64)
        counts = np.bincount(node_of[idx], minlength=m).astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        cand_feat = rng.integers(0, n_feat, size=(m, config.candidate_features)).astype(np.int64)
        cand_u = rng.random((m, config.candidate_features, config.candidate_thresholds))
        out_feat = np.empty(m, dtype=np.int64)
        out_thr = np.empty(m, dtype=np.float32)
        out_gain = np.empty(m, dtype=np.float64)
        _best_splits(X, Y64, order, starts, counts, cand_feat, cand_u, config.min_examples_leaf,
                     out_feat, out_thr, out_gain)
        split = out_feat >= 0
        if not split.any():
            break
        new_local = np.full(m, -1, dtype=np.int64)  # first child's frontier-local index
        next_frontier = []
        for j in np.nonzero(split)[0]:
            g = frontier[j]
            feature[g] = int(out_feat[j])
            threshold[g] = float(out_thr[j])
            left[g] = len(feature)
            new_local[j] = len(next_frontier)
            for _ in range(2):
                next_frontier.append(len(feature))
                feature.append(-1)
                threshold.append(0.0)
                left.append(-1)
        # Move every example of a split node to its child; the others settle.
        j_of = node_of[idx]
        goes = split[j_of]
        f_of = out_feat[j_of[goes]]
        vals = X[idx[goes], f_of]
        child = new_local[j_of[goes]] + (vals >= out_thr[j_of[goes]]).astype(np.int64)
        node_of[idx[~goes]] = -1
        node_of[idx[goes]] = child
        frontier = next_frontier
        log.debug("depth %d: %d nodes split, frontier %d", depth, int(split.sum()), len(frontier))
    return (np.asarray(feature, dtype=np.int16), np.asarray(threshold, dtype=np.float32),
            np.asarray(left, dtype=np.int32))


def sample_training_examples(frames: Iterable[Frame], intr: Intrinsics, features: FeatureSet,
                             config: ForestTrainingConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Feature vectors (N, F) float32 and world points (N, 3) float32 of random grid keypoints.

    Frames whose pose is not finite are skipped.
    """
    xs, ys = [], []
    for frame in frames:
        if not np.all(np.isfinite(frame.world_from_cam)):
            continue
        kp = grid_keypoints(frame.color, frame.depth, intr, config.keypoint_step)
        if len(kp) == 0:
            continue
        pick = rng.choice(len(kp), size=min(len(kp), config.examples_per_frame), replace=False)
        sub = Keypoints(kp.xs[pick], kp.ys[pick], kp.depth[pick], kp.cam[pick], kp.colour[pick])
        xs.append(compute_features(frame.color, frame.depth, sub, features))
        ys.append(transform_points(frame.world_from_cam, sub.cam.astype(np.float64)).astype(np.float32))
    if not xs:
        raise ValueError("no training examples: every frame lacks valid depth or a finite pose")
    return np.concatenate(xs), np.concatenate(ys)


def train_forest(sequences: Sequence[tuple[Intrinsics, Sequence[Frame]]], config: ForestTrainingConfig,
                 rng: np.random.Generator, provenance: dict[str, Any] | None = None) -> Forest:
    """Train split functions on any list of posed RGB-D sequences (intrinsics, frames).

    Each tree sees ``examples_per_tree`` examples drawn without replacement
    from the pooled examples of all sequences (fewer if the pool is smaller).
    """
    features = random_feature_set(rng, config.n_depth_features, config.n_colour_features,
                                  config.max_depth_offset, config.max_colour_offset)
    Xs, Ys = [], []
    for intr, frames in sequences:
        X, Y = sample_training_examples(frames, intr, features, config, rng)
        Xs.append(X)
        Ys.append(Y)
    X = np.ascontiguousarray(np.concatenate(Xs))
    Y = np.ascontiguousarray(np.concatenate(Ys))
    log.info("training %d trees on a pool of %d examples", config.n_trees, len(X))
    feature, threshold, left, roots = [], [], [], []
    base = 0
    for t in range(config.n_trees):
        pick = rng.choice(len(X), size=min(len(X), config.examples_per_tree), replace=False)
        f, th, le = train_tree(np.ascontiguousarray(X[pick]), Y[pick], config, rng)
        roots.append(base)
        feature.append(f)
        threshold.append(th)
        left.append(np.where(le >= 0, le + base, -1).astype(np.int32))
        base += len(f)
    feature_a = np.concatenate(feature)
    leaf = np.full(len(feature_a), -1, dtype=np.int32)
    is_leaf = feature_a < 0
    leaf[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    prov = {"pool_examples": int(len(X)), **(provenance or {})}
    forest = Forest(features, feature_a, np.concatenate(threshold), np.concatenate(left), leaf,
                    np.asarray(roots, dtype=np.int32), config, prov)
    forest.validate()
    log.info("forest: %d leaves (%s per tree)", forest.n_leaves, forest.leaves_per_tree())
    return forest


# ------------------------------------------------------- the shipped artifact

# The shared real frames lie beside the clone (as tests/conftest.py expects); the
# benchmarks evaluate on them, and they are a novel scene for the shipped forest.
REDKITCHEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen"
DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "data" / "acl-synthetic"
DEFAULT_STREAM = "seq-50cm-60deg"
DEFAULT_SEED = 20170721


def build_default_forest(out: Path | str = DEFAULT_FOREST, dataset: Path | str = DEFAULT_DATASET,
                         config: ForestTrainingConfig | None = None, seed: int = DEFAULT_SEED) -> Path:
    """Rebuild the shipped forest from the basis streams of an acl-synthetic dataset's train split.

    Every train scene that is complete is used (``make dataset
    RECIPE=acl-synthetic`` builds them); FormatError when there is none.
    """
    from aclkit.scene_format import SceneLayout, is_complete, read_stream

    dataset = Path(dataset)
    splits = fileio.read_yaml(dataset / "splits.yaml")
    scenes = [sid for sid in splits.get("train", []) if is_complete(dataset / "scenes" / sid)]
    if not scenes:
        raise FormatError(dataset, "no complete train scene: build them with `make dataset RECIPE=acl-synthetic`")
    sequences = [read_stream(SceneLayout(dataset / "scenes" / sid).stream(DEFAULT_STREAM)) for sid in scenes]
    config = config or ForestTrainingConfig()
    forest = train_forest(sequences, config, np.random.default_rng(seed), provenance={
        "data": f"acl-synthetic train split, basis streams {DEFAULT_STREAM}", "scenes": scenes,
        "frames": int(sum(len(frames) for _, frames in sequences)), "seed": seed})
    forest.save(out)
    return Path(out)


def load_default_forest() -> Forest:
    """The forest shipped under ``policy/artifacts/``."""
    return Forest.load(DEFAULT_FOREST)


if __name__ == "__main__":  # python -m policy.relocaliser.forest: rebuild the shipped artifact
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    print(build_default_forest())
