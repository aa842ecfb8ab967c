"""ANL (Chaplot et al., "Active Neural Localization", ICLR 2018): a learned policy acting on the Markov belief.

The paper's ANL row. The Bayes filter is Markov localisation's (``eval.markov``: the same discrete (x, y, yaw)
belief over the scene model, the same depth-scan likelihood and motion model, imported, not copied); what
changes is who picks the actions: a policy network, trained by PPO on the train split (``eval.anl_train``), maps
the belief and the current observation to an action. Like the other Markov rows it knows nothing of the
relocaliser or its camera uncertainty: it runs to the step limit and answers with the belief's most likely
state (``MarkovLocalisation.estimate``). docs/anl.md has the design, the training run and its val numbers.

What the policy sees (``BeliefObserver``), the same in training (``eval.anl_env``) and evaluation:

* ``map`` (2 * yaw_channels + 1, G, G) float32: the belief summed over groups of heading bins
  (``yaw_channels``), scaled so its largest cell is 1; the last scan's likelihood per state (exp of the
  log-likelihood minus its maximum), its maximum over each group; and the states' cells (1) against the rest
  (0). Allocentric, one pixel per ``cell_m`` state cell, from the map's first state cell; a scene wider than
  G cells is pooled by the smallest integer factor that fits (belief summed, likelihood and mask maxed).
* ``vector``: the scan itself over the sensor's range (R values in [0, 1]), the last action one-hot (zeros at
  the start), whether it bumped, and the step over the step limit (Chaplot's "time").
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aclkit.conventions import PlanarPose
from aclkit.recipe import REPO_ROOT, coerce_option
from aclkit.scene_format import TraversableMap
from eval.baselines import ACTIONS, current_scene
from eval.markov import MarkovConfig, MarkovLocalisation, StateSpace

ARTIFACT = REPO_ROOT / "policy" / "artifacts" / "anl.zip"  # the shipped checkpoint the method ``anl`` runs
ANL_FORMAT = "aclkit-anl-policy"
ANL_VERSION = 1


# ------------------------------------------------------------------ configuration


class Reward(enum.StrEnum):
    """The training reward per step (ground truth, training only), after the step's belief update."""

    TRUTH_STATE = "truth-state"  # the belief of the one state holding the truth (its cell and 15 deg bin)
    # the belief of the truth's cell within +-45 deg of the true heading: Chaplot's reward (the belief of the true
    # state) at the paper's ANL state size, 20 cm x 90 deg (the default; docs/anl.md)
    TRUTH_CELL = "truth-cell"
    COARSE = "coarse"  # the mass within 20 cm / 90 deg of the truth (what the coarse accuracy counts)


@dataclass(frozen=True)
class BeliefObservationConfig:
    """What the policy sees (module docstring)."""

    grid_cells: int = 48  # side of the belief map in (pooled) state cells
    yaw_channels: int = 12  # heading groups (must divide MarkovConfig.yaw_bins): 12 of 24 bins = 30 deg, one turn
    likelihood: bool = True  # the last scan's likelihood map beside the belief
    scan: bool = True  # the scan itself in the vector

    def __post_init__(self) -> None:
        if self.grid_cells < 8:
            raise ValueError(f"BeliefObservationConfig.grid_cells must be >= 8, got {self.grid_cells}")
        if self.yaw_channels < 1:
            raise ValueError(f"BeliefObservationConfig.yaw_channels must be >= 1, got {self.yaw_channels}")


@dataclass(frozen=True)
class AnlNetworkConfig:
    """The policy: a small CNN over the map, an MLP over the vector, then SB3's policy and value heads."""

    cnn_channels: tuple[int, ...] = (16, 32, 32)  # 3x3 convolutions, each followed by ReLU and a 2x2 max-pool
    cnn_features: int = 128  # the flattened CNN output's linear layer
    vector_features: int = 32
    net_arch: tuple[int, ...] = (64,)  # hidden layers of the separate policy and value heads

    def __post_init__(self) -> None:
        if not self.cnn_channels or min(self.cnn_channels) < 1 or self.cnn_features < 1 or self.vector_features < 1:
            raise ValueError("AnlNetworkConfig: cnn_channels non-empty and positive, cnn_features and "
                             "vector_features >= 1")


@dataclass(frozen=True)
class AnlConfig:
    """What a trained ANL policy is tied to: its filter, its observation and its network (in its checkpoint)."""

    markov: MarkovConfig = field(default_factory=MarkovConfig)
    observation: BeliefObservationConfig = field(default_factory=BeliefObservationConfig)
    network: AnlNetworkConfig = field(default_factory=AnlNetworkConfig)
    reward: Reward = Reward.TRUTH_CELL

    def __post_init__(self) -> None:
        coerce_option(self, "reward", Reward)
        if self.markov.active:
            raise ValueError("AnlConfig.markov.active must be false: the policy picks the actions")
        if self.markov.yaw_bins % self.observation.yaw_channels:
            raise ValueError(f"AnlConfig.observation.yaw_channels ({self.observation.yaw_channels}) must divide "
                             f"markov.yaw_bins ({self.markov.yaw_bins})")


# ------------------------------------------------------------------ the belief as the policy sees it


@dataclass
class BeliefGrid:
    """Where each state cell of a scene lies on the policy's fixed G x G map, and the truth's state."""

    rows: np.ndarray  # (C,) int: the cell's pixel on the map
    cols: np.ndarray
    mask: np.ndarray  # (G, G) float32: 1 where a state cell lies
    pool: int  # state cells per map pixel along each axis
    origin: tuple[float, float]  # of the traversable map: state cells are floor((xy - origin) / cell_m)
    cell_m: float
    lookup: dict[tuple[int, int], int]  # state cell (i, j) -> cell index

    def truth_cell(self, space: StateSpace, x: float, y: float) -> int:
        """The state cell holding (x, y) (the nearest one if none does: off the free map's cells)."""
        key = (int(math.floor((x - self.origin[0]) / self.cell_m)), int(math.floor((y - self.origin[1]) / self.cell_m)))
        c = self.lookup.get(key)
        if c is None:
            c = int(np.argmin(np.hypot(space.positions[:, 0] - x, space.positions[:, 1] - y)))
        return c


def belief_grid(space: StateSpace, tmap: TraversableMap, cell_m: float, grid_cells: int) -> BeliefGrid:
    ox, oy = tmap.origin
    ij = np.floor((space.positions - [ox, oy]) / cell_m).astype(np.int64)
    lookup = {(int(i), int(j)): n for n, (i, j) in enumerate(ij)}
    ij = ij - ij.min(axis=0)
    pool = max(1, int(math.ceil((int(ij.max()) + 1) / grid_cells)))
    cols, rows = ij[:, 0] // pool, ij[:, 1] // pool
    mask = np.zeros((grid_cells, grid_cells), np.float32)
    mask[rows, cols] = 1.0
    return BeliefGrid(rows, cols, mask, pool, (float(ox), float(oy)), cell_m, lookup)


def yaw_offsets(space: StateSpace, yaw: float) -> np.ndarray:
    """(K,) absolute heading difference (radians, in [0, pi]) of each bin from ``yaw``."""
    return np.abs(np.remainder(space.yaws - yaw + math.pi, 2 * math.pi) - math.pi)


def reward_of(kind: Reward, space: StateSpace, grid: BeliefGrid, belief: np.ndarray, pose: PlanarPose) -> float:
    """The training reward (``Reward``) of ``belief`` against the true ``pose``."""
    k_n = len(space.yaws)
    b = belief.reshape(-1, k_n)
    dyaw = yaw_offsets(space, pose.yaw)
    if kind is Reward.COARSE:
        near = np.hypot(space.positions[:, 0] - pose.x, space.positions[:, 1] - pose.y) < 0.2
        return float(b[near][:, dyaw < math.pi / 2].sum())
    c = grid.truth_cell(space, pose.x, pose.y)
    if kind is Reward.TRUTH_STATE:
        return float(b[c, int(np.argmin(dyaw))])
    return float(b[c, dyaw <= math.pi / 4 + 1e-9].sum())


def mode_is_coarse_correct(space: StateSpace, belief: np.ndarray, pose: PlanarPose) -> bool:
    """The belief's most likely state within 20 cm / 90 deg of the truth (the coarse table's success)."""
    m = space.pose(int(np.argmax(belief)))
    dyaw = abs((m.yaw - pose.yaw + math.pi) % (2 * math.pi) - math.pi)
    return bool(math.hypot(m.x - pose.x, m.y - pose.y) < 0.2 and dyaw < math.pi / 2)


class BeliefObserver:
    """The policy's observation (module docstring) of one scene's belief, likelihood and scan."""

    def __init__(self, config: AnlConfig, space: StateSpace, grid: BeliefGrid, max_steps: int):
        self.config, self.space, self.grid, self.max_steps = config, space, grid, max_steps

    @staticmethod
    def shapes(config: AnlConfig) -> tuple[tuple[int, int, int], int]:
        o = config.observation
        channels = o.yaw_channels * (2 if o.likelihood else 1) + 1
        vector = (config.markov.scan_width if o.scan else 0) + len(ACTIONS) + 2
        return (channels, o.grid_cells, o.grid_cells), vector

    def observe(self, belief: np.ndarray, loglik: np.ndarray, scan: np.ndarray, last_action: int | None,
                bumped: bool, step: int) -> dict[str, np.ndarray]:
        o, g = self.config.observation, self.grid
        n_c, n_k = len(self.space.positions), len(self.space.yaws)
        per = n_k // o.yaw_channels
        flat = g.rows * o.grid_cells + g.cols
        size = o.grid_cells * o.grid_cells
        grouped = belief.reshape(n_c, o.yaw_channels, per).sum(axis=2)  # (C, Y)
        bmap = np.zeros((o.yaw_channels, size), np.float64)
        for y in range(o.yaw_channels):
            bmap[y] = np.bincount(flat, weights=grouped[:, y], minlength=size)
        bmap /= max(float(bmap.max()), 1e-300)
        planes = [bmap.reshape(o.yaw_channels, o.grid_cells, o.grid_cells)]
        if o.likelihood:
            lik = np.exp(loglik - loglik.max()).reshape(n_c, o.yaw_channels, per).max(axis=2)
            lmap = np.zeros((o.yaw_channels, size), np.float64)
            if g.pool == 1:
                lmap[:, flat] = lik.T
            else:
                for y in range(o.yaw_channels):
                    np.maximum.at(lmap[y], flat, lik[:, y])
            planes.append(lmap.reshape(o.yaw_channels, o.grid_cells, o.grid_cells))
        planes.append(g.mask[None])
        vec = []
        if o.scan:
            vec.append(np.asarray(scan, np.float64) / self.config.markov.max_range_m)
        onehot = np.zeros(len(ACTIONS))
        if last_action is not None:
            onehot[ACTIONS.index(int(last_action))] = 1.0
        vec += [onehot, [float(bumped), min(1.0, step / self.max_steps)]]
        return {"map": np.concatenate(planes).astype(np.float32),
                "vector": np.concatenate([np.ravel(v) for v in vec]).astype(np.float32)}


def observation_space(config: AnlConfig):
    from gymnasium import spaces

    map_shape, vector = BeliefObserver.shapes(config)
    return spaces.Dict({"map": spaces.Box(0.0, 1.0, map_shape, np.float32),
                        "vector": spaces.Box(0.0, 1.0, (vector,), np.float32)})


# ------------------------------------------------------------------ the network


def features_extractor_class():
    """The SB3 features extractor over ``map`` and ``vector`` (built lazily: torch is imported only here)."""
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    class BeliefFeatures(BaseFeaturesExtractor):
        def __init__(self, observation_space, cnn_channels=(16, 32, 32), cnn_features=128, vector_features=32):
            c, h, w = observation_space["map"].shape
            layers, prev = [], c
            for ch in cnn_channels:
                layers += [nn.Conv2d(prev, ch, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
                prev = ch
                h, w = h // 2, w // 2
            if h < 1 or w < 1:
                raise ValueError(f"AnlNetworkConfig.cnn_channels: {len(cnn_channels)} poolings leave nothing of "
                                 f"a {observation_space['map'].shape[1]}-cell map")
            n_vec = observation_space["vector"].shape[0]
            super().__init__(observation_space, cnn_features + vector_features)
            self.cnn = nn.Sequential(*layers, nn.Flatten(), nn.Linear(prev * h * w, cnn_features), nn.ReLU())
            self.mlp = nn.Sequential(nn.Linear(n_vec, vector_features), nn.ReLU())

        def forward(self, obs):
            return torch.cat([self.cnn(obs["map"]), self.mlp(obs["vector"])], dim=1)

    return BeliefFeatures


def policy_kwargs(config: AnlNetworkConfig) -> dict:
    return {"features_extractor_class": features_extractor_class(),
            "features_extractor_kwargs": {"cnn_channels": tuple(config.cnn_channels),
                                          "cnn_features": config.cnn_features,
                                          "vector_features": config.vector_features},
            "net_arch": {"pi": list(config.net_arch), "vf": list(config.net_arch)}}


def build_policy(config: AnlConfig, device: str = "cpu"):
    """An untrained SB3 actor-critic policy for ``config`` (the shape a checkpoint's weights load into)."""
    from gymnasium import spaces
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    pol = MultiInputActorCriticPolicy(observation_space(config), spaces.Discrete(len(ACTIONS)), lambda _: 0.0,
                                      **policy_kwargs(config.network))
    return pol.to(device)


@dataclass
class LoadedAnl:
    """A shipped ANL policy: its configuration, its step limit in training, its SB3 policy and provenance."""

    config: AnlConfig
    max_steps: int
    policy: object
    meta: dict

    def act(self, obs: dict[str, np.ndarray]) -> int:
        """The most likely action."""
        action, _ = self.policy.predict(obs, deterministic=True)
        return int(np.asarray(action).reshape(-1)[0])

    def sample(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> int:
        """An action drawn from the policy's distribution with ``rng`` (a seeded episode repeats)."""
        import torch

        with torch.no_grad():
            p = self.policy.get_distribution(self.policy.obs_to_tensor(obs)[0]).distribution.probs
        p = p.cpu().numpy().reshape(-1).astype(np.float64)
        return int(rng.choice(len(p), p=p / p.sum()))


@functools.lru_cache(maxsize=None)
def load_anl(path: str) -> LoadedAnl:
    """One loaded checkpoint per process and file (``eval.anl_train.export_anl`` writes them)."""
    import torch

    from eval.anl_train import read_export

    torch.set_num_threads(1)  # evaluation workers are processes: one thread each
    cfg, max_steps, state, meta = read_export(Path(path))
    pol = build_policy(cfg)
    pol.load_state_dict(state)
    pol.set_training_mode(False)
    return LoadedAnl(cfg, max_steps, pol, meta)


# ------------------------------------------------------------------ the evaluated method


class AnlPolicy(MarkovLocalisation):
    """The ``anl`` method: Markov localisation's filter, the trained policy's most likely action (``sampled``: an
    action drawn from its distribution with the environment's seeded generator, as the Random baseline draws)."""

    def __init__(self, path: str | Path | None = None, name: str = "anl", sampled: bool = False):
        from aclkit.fileio import FormatError

        path = Path(path) if path is not None else ARTIFACT
        if not path.is_file():
            raise FormatError(path, "the ANL checkpoint is missing (train it: `make train-anl`)")
        self.path = str(path.resolve())
        self.loaded = load_anl(self.path)
        super().__init__(self.loaded.config.markov, name)
        self.sampled = sampled
        self._observer: BeliefObserver | None = None
        self._bumped = False
        self._step = 0

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        tmap = current_scene(env, info).tmap
        self._observer = BeliefObserver(self.loaded.config, self.space,
                                        scene_grid(self.space, tmap, self.loaded.config), self.loaded.max_steps)
        self._bumped, self._step = False, 0

    def observe(self, obs, info):
        super().observe(obs, info)
        self._bumped, self._step = bool(info["collided"]), int(info["step"])

    def policy_observation(self) -> dict[str, np.ndarray]:
        assert self._observer is not None and self.belief is not None
        return self._observer.observe(self.belief, self.loglik, self.scan, self._last_action, self._bumped,
                                      self._step)

    def act(self, obs, info):
        obs = self.policy_observation()
        action = ACTIONS[self.loaded.sample(obs, self.rng) if self.sampled else self.loaded.act(obs)]
        self._last_action = action
        return action


def scene_grid(space: StateSpace, tmap: TraversableMap, config: AnlConfig) -> BeliefGrid:
    """``belief_grid`` once per state space and map settings (kept on the space: state spaces are cached per
    process)."""
    grids = space.__dict__.setdefault("_anl_grids", {})
    key = (tuple(tmap.origin), config.markov.cell_m, config.observation.grid_cells)
    if key not in grids:
        grids[key] = belief_grid(space, tmap, config.markov.cell_m, config.observation.grid_cells)
    return grids[key]


def describe(path: str | Path | None = None) -> dict:
    """The method's settings record (part of the results' settings key): the checkpoint's checksum and filter."""
    from aclkit import fileio
    from eval.anl_train import read_export

    path = Path(path) if path is not None else ARTIFACT
    cfg = read_export(Path(path))[0]
    return {"policy_sha256": fileio.sha256_file(path), "config": dataclasses.asdict(cfg.markov)}
