"""Imitation of the privileged teacher before PPO: behaviour cloning, then DAgger, then a value-head warm-up.

With a ``teacher:`` block in a training configuration (``TeacherConfig``),
``policy.agent.train`` runs these phases before PPO, on the run's own SB3
policy (the very network PPO then fine-tunes):

0. **Behaviour cloning** (DAgger's iteration 0): ``bc_episodes`` episodes in
   the training environments (cached mode) in which the teacher
   (``policy.agent.teacher.OracleTeacher``: the oracle's next action from the
   true pose) acts; every (observation, teacher action) pair is recorded, and
   the actor (features extractor, actor MLP, action logits) is fitted to the
   teacher's actions by cross-entropy.
1. **DAgger**, iterations 1..``dagger_iterations``: ``episodes_per_iteration``
   episodes in which the *current student* acts (its own actions, sampled as
   PPO's rollouts are, or its most likely ones), each step executing the
   teacher's action instead with probability beta_i = ``beta_start`` x
   ``beta_decay`` ^ (i - 1) (0 by default: pure student rollouts); every
   visited state is labelled with the teacher's action, added to the
   aggregated dataset of all earlier iterations, and the actor is refitted on
   the whole aggregate (warm-started from the previous fit). The student thus
   learns what to do in the states its own mistakes lead to, which cloning
   alone never shows it.
2. **PPO** from those weights (``train._train``). The critic was never trained
   and the shared features moved under it, so its first advantages would be
   noise, and PPO's first updates would then undo the imitation. For the first
   ``value_warmup_steps`` environment steps PPO updates the value head only
   (``ValueWarmup``: every parameter but the critic's own is frozen, the
   shared features extractor included), then everything. The warm-up's
   rollouts are the imitation policy acting alone: their
   ``rollout/success_rate`` in ``curves.csv`` is its success.

The student sees only its observation; the teacher's label is the only
privileged thing, and it is read only here, during training.

Written to ``<run>/teacher/`` (each file atomically, temp file then rename):
``data-<i>.npz`` (iteration i's observations, teacher labels, the student's
most likely actions and the rollout's statistics) and ``policy-<i>.pt`` (the
policy's weights after fit i, with the fit's scalars); ``<run>/teacher.csv``
holds one row per finished iteration (rebuilt from those files, so a resumed
run keeps its rows) and the same scalars go to TensorBoard (``tb/teacher``).
A rerun skips every phase whose file exists: an interrupted rollout or fit is
redone, nothing finished is. Seeds derive from the run's seed and the
iteration, so a resumed run collects what an uninterrupted one would.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from aclkit import fileio

if TYPE_CHECKING:
    from policy.agent.train import TrainConfig

TEACHER_DIR = "teacher"
TEACHER_CSV = "teacher.csv"
DATA_FORMAT, DATA_VERSION = "aclkit-imitation-data", 1
WEIGHTS_FORMAT = "aclkit-imitation-weights"
SEED_TAG = 0x7EAC4E  # mixed into the run's seed: the imitation's random streams differ from PPO's
# Parameters that belong to the critic alone (SB3 ActorCriticPolicy names); the warm-up trains only these.
CRITIC_PREFIXES = ("mlp_extractor.value_net.", "value_net.", "vf_features_extractor.")


@dataclass
class TeacherConfig:
    """Imitation of the oracle teacher before PPO (``policy.agent.imitation``). Absent from a config: no imitation."""

    bc_episodes: int = 200  # teacher-driven episodes recorded for behaviour cloning (iteration 0)
    dagger_iterations: int = 4  # rounds of student rollouts labelled by the teacher, each followed by a refit
    episodes_per_iteration: int = 100
    epochs: int = 4  # passes over the aggregated dataset per fit
    batch_size: int = 256
    learning_rate: float = 1e-3  # Adam, constant, a fresh optimizer per fit
    # Softens the cross-entropy's targets: the cloned policy keeps some probability on the other actions, so the
    # sampled rollouts of DAgger and PPO still explore (0: plain cross-entropy).
    label_smoothing: float = 0.0
    beta_start: float = 0.0  # DAgger iteration i executes the teacher's action with p = beta_start * beta_decay^(i-1)
    beta_decay: float = 0.5
    student_sampling: bool = True  # the student samples from its distribution (as PPO's rollouts); False: argmax
    value_warmup_steps: int = 0  # PPO's first environment steps update the value head only (0: no warm-up)
    horizon: int = 0  # the teacher's search depth in steps (0: the environment's max_steps)
    max_states: int = 200_000  # search states per teacher query beyond which it falls back (TURN_LEFT)
    search_key_m: float = 0.05  # the teacher's search merges poses this close (policy.agent.teacher.OracleTeacher)
    cache_size: int = 100_000  # teacher answers kept per snapped pose (0: plan every query)

    def __post_init__(self) -> None:
        for name in ("bc_episodes", "dagger_iterations", "value_warmup_steps", "horizon", "cache_size"):
            if getattr(self, name) < 0:
                raise ValueError(f"TeacherConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("episodes_per_iteration", "epochs", "batch_size", "max_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"TeacherConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.bc_episodes + self.dagger_iterations == 0:
            raise ValueError("TeacherConfig: no episode to imitate (bc_episodes and dagger_iterations both 0)")
        if not (self.learning_rate > 0 and self.search_key_m > 0):
            raise ValueError("TeacherConfig.learning_rate and search_key_m must be positive")
        for name in ("label_smoothing", "beta_start", "beta_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"TeacherConfig.{name} must lie in [0, 1], got {getattr(self, name)}")

    def beta(self, iteration: int) -> float:
        """The probability that the teacher's action is executed in ``iteration`` (0: behaviour cloning)."""
        return 1.0 if iteration == 0 else self.beta_start * self.beta_decay ** (iteration - 1)


# ------------------------------------------------------------------ rollouts


def _batch(obs: Sequence[dict[str, np.ndarray]], device) -> dict[str, Any]:
    import torch

    return {k: torch.as_tensor(np.stack([o[k] for o in obs])).to(device) for k in obs[0]}


def action_probabilities(policy, obs: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
    """The actor's distribution (B, A) for a list of observations."""
    import torch

    with torch.no_grad():
        return policy.get_distribution(_batch(obs, policy.device)).distribution.probs.cpu().numpy().astype(np.float64)


def collect(envs, teacher, policy, episodes: int, beta: float, sampling: bool, rng: np.random.Generator,
            desc: str = "", progress: bool = True) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Run ``episodes`` episodes over ``envs`` in lockstep and label every visited state with the teacher's action.

    Each step executes the teacher's action with probability ``beta`` (1: the teacher drives, behaviour cloning;
    ``policy`` may then be None), else the student's (``policy``: sampled or most likely). Returns the arrays
    (``obs.<key>``, ``label``: the teacher's action, ``student``: the student's most likely action, -1 without a
    student, ``executed``, ``episode``, ``step``; ``scene`` and ``pose``, the true state the label was planned
    from, kept for checks and never fed to the student) and the rollout's statistics.
    """
    from tqdm import tqdm

    teacher.reset()  # statistics per rollout; no cached answer from another iteration (a resumed run has none)
    student = policy is not None and beta < 1.0
    samples: dict[str, list] = {key: [] for key in ("obs", "label", "student", "executed", "episode", "step", "scene",
                                                     "pose")}
    outcomes: list[tuple[bool, bool, int]] = []  # (correct stop, stopped, steps) per finished episode
    started = 0
    slots: list[list | None] = [None] * len(envs)  # per environment: [obs, info, episode index] or None (idle)

    def begin(k: int) -> None:
        nonlocal started
        obs, info = envs[k].reset(seed=int(rng.integers(2 ** 31)))
        slots[k] = [obs, info, started]
        started += 1

    for k in range(min(len(envs), episodes)):
        begin(k)
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc=desc, unit="ep", dynamic_ncols=True, mininterval=2.0, disable=not progress)
    while running := [k for k, slot in enumerate(slots) if slot is not None]:
        labels = [teacher.act(slots[k][1]) for k in running]
        if student:  # one batched forward pass for every running environment
            probs = action_probabilities(policy, [slots[k][0] for k in running])
        for j, k in enumerate(running):
            obs, info, ep = slots[k]
            own = chosen = -1
            if student:
                own = int(probs[j].argmax())
                chosen = int(rng.choice(probs.shape[1], p=probs[j] / probs[j].sum())) if sampling else own
            # Drawn at every step whatever beta is, so beta alone does not shift the random stream.
            teacher_turn = bool(rng.random() < beta)
            action = labels[j] if teacher_turn or not student else chosen
            for key, value in (("obs", {name: np.array(v) for name, v in obs.items()}), ("label", labels[j]), ("student", own), ("executed", action),
                               ("episode", ep), ("step", int(info["step"])), ("scene", str(info["scene"])),
                               ("pose", np.asarray(info["pose"], np.float64))):
                samples[key].append(value)
            obs, _, terminated, truncated, info = envs[k].step(action)
            if terminated or truncated:
                outcomes.append((bool(terminated and info["success"]), bool(terminated), int(info["step"])))
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([o[0] for o in outcomes]):.2f}", refresh=False)
                slots[k] = None
                if started < episodes:
                    begin(k)
            else:
                slots[k] = [obs, info, ep]
    bar.close()
    seconds = time.perf_counter() - t0
    n = len(samples["label"])
    arrays = {f"obs.{k}": np.stack([o[k] for o in samples["obs"]]) for k in (samples["obs"][0] if n else {})}
    for key in ("label", "student", "executed", "episode", "step"):
        arrays[key] = np.asarray(samples[key], np.int16 if key != "episode" else np.int32)
    arrays["scene"] = np.asarray(samples["scene"], dtype=str)
    arrays["pose"] = np.asarray(samples["pose"], np.float64).reshape(-1, 3)
    out = np.array(outcomes, np.float64).reshape(-1, 3)
    stats = {"beta": beta, "episodes": float(len(outcomes)), "env_steps": float(n),
             "rollout_success_rate": float(out[:, 0].mean()) if len(out) else math.nan,
             "rollout_stop_rate": float(out[:, 1].mean()) if len(out) else math.nan,
             "rollout_steps_mean": float(out[:, 2].mean()) if len(out) else math.nan,
             # The student's most likely action against the teacher's on the student's own states, before this
             # iteration's refit: how well the last fit generalises to where it leads itself.
             "student_agreement": float(np.mean(arrays["student"] == arrays["label"])) if student and n else math.nan,
             "rollout_seconds": seconds, **teacher.stats.as_dict()}
    return arrays, stats


# ------------------------------------------------------------------ fitting


def actor_logits(policy, obs: dict[str, Any]):
    """The actor's action logits for a batch of tensor observations (the path SB3's ``get_distribution`` takes)."""
    return policy.get_distribution(obs).distribution.logits


def fit(policy, data: dict[str, np.ndarray], config: TeacherConfig, seed: int, desc: str = "",
        progress: bool = True) -> dict[str, float]:
    """Fit the actor of ``policy`` to ``data["label"]`` by cross-entropy: ``config.epochs`` passes in shuffled
    minibatches, Adam on the actor's parameters (the critic's own are left alone). Returns the last epoch's mean
    loss and the agreement of the fitted policy's most likely action with the labels on the whole dataset."""
    import torch
    from torch.nn import functional as F
    from tqdm import tqdm

    labels = data["label"].astype(np.int64)
    obs = {k.removeprefix("obs."): v for k, v in data.items() if k.startswith("obs.")}
    n, bs = len(labels), config.batch_size
    params = [p for name, p in policy.named_parameters() if not name.startswith(CRITIC_PREFIXES)]
    opt = torch.optim.Adam(params, lr=config.learning_rate)
    # Its own generator, and nothing of torch's global one (the fit draws nothing else): PPO's random stream after
    # the imitation is the same whether the imitation ran in this process or in an earlier, interrupted one.
    gen = np.random.default_rng(seed)
    policy.set_training_mode(True)
    t0 = time.perf_counter()
    batches = math.ceil(n / bs)
    bar = tqdm(total=config.epochs * batches, desc=desc, unit="batch", dynamic_ncols=True, mininterval=2.0,
               disable=not progress)
    epoch_loss = math.nan
    for _epoch in range(config.epochs):
        order, total = gen.permutation(n), 0.0
        for b in range(batches):
            idx = order[b * bs:(b + 1) * bs]
            batch = {k: torch.as_tensor(v[idx]).to(policy.device) for k, v in obs.items()}
            target = torch.as_tensor(labels[idx]).to(policy.device)
            loss = F.cross_entropy(actor_logits(policy, batch), target, label_smoothing=config.label_smoothing)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            bar.update(1)
        epoch_loss = total / max(1, n)
        bar.set_postfix(loss=f"{epoch_loss:.3f}", refresh=False)
    bar.close()
    policy.set_training_mode(False)
    with torch.no_grad():
        greedy = np.concatenate([actor_logits(policy, {k: torch.as_tensor(v[a:a + bs]).to(policy.device)
                                                      for k, v in obs.items()}).argmax(dim=1).cpu().numpy()
                                 for a in range(0, n, bs)]) if n else np.zeros(0, np.int64)
    return {"fit_loss": epoch_loss, "fit_accuracy": float(np.mean(greedy == labels)) if n else math.nan,
            "fit_samples": float(n), "fit_seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------ phases on disk


def iterations(config: TeacherConfig) -> list[int]:
    """The imitation's iterations in order: 0 (behaviour cloning, when ``bc_episodes``), then DAgger's 1..N."""
    return ([0] if config.bc_episodes else []) + list(range(1, config.dagger_iterations + 1))


def data_path(run_dir: Path, iteration: int) -> Path:
    return Path(run_dir) / TEACHER_DIR / f"data-{iteration:02d}.npz"


def weights_path(run_dir: Path, iteration: int) -> Path:
    return Path(run_dir) / TEACHER_DIR / f"policy-{iteration:02d}.pt"


def write_data(path: Path, arrays: dict[str, np.ndarray], stats: dict[str, Any]) -> None:
    meta = {"format": DATA_FORMAT, "version": DATA_VERSION, "stats": stats}
    fileio.write_npz(path, {**arrays, "meta": np.array(json.dumps(meta))}, compressed=True)


def read_data(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with fileio.read_npz(path, "imitation data") as z:
        meta = fileio.npz_meta(z, path, DATA_FORMAT, (DATA_VERSION,), "imitation data")
        return {k: z[k] for k in z.files if k != "meta"}, meta["stats"]


def save_weights(path: Path, policy, metrics: dict[str, Any]) -> None:
    import torch

    state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    with fileio.atomic_path(path) as tmp:
        torch.save({"format": WEIGHTS_FORMAT, "policy": state, "metrics": metrics}, tmp)


def read_weights(path: Path) -> dict[str, Any]:
    import torch

    record = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(record, dict) or record.get("format") != WEIGHTS_FORMAT:
        raise fileio.FormatError(path, "not imitation weights")
    return record


def load_weights(policy, path: Path) -> dict[str, Any]:
    """Load the weights of ``path`` into ``policy``; returns the fit's scalars stored with them."""
    record = read_weights(path)
    policy.load_state_dict(record["policy"])
    return record["metrics"]


CSV_COLUMNS = ("iteration", "beta", "episodes", "env_steps", "dataset_size", "rollout_success_rate",
               "rollout_stop_rate", "rollout_steps_mean", "student_agreement", "fit_loss", "fit_accuracy",
               "teacher_fallback_rate", "teacher_over_budget_rate", "teacher_cache_hit_rate", "teacher_steps_per_s",
               "teacher_queries", "rollout_seconds", "fit_seconds")


def finished_rows(run_dir: Path, config: TeacherConfig) -> list[dict[str, float]]:
    """One row of scalars per finished iteration (its rollout's statistics and its fit's), in order."""
    rows = []
    for i in iterations(config):
        if weights_path(run_dir, i).is_file():
            rows.append({"iteration": float(i), **read_weights(weights_path(run_dir, i))["metrics"]})
    return rows


def write_csv(run_dir: Path, rows: list[dict[str, float]]) -> Path:
    path = Path(run_dir) / TEACHER_CSV
    with fileio.atomic_open(path, "w") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows({k: repr(float(r[k])) if k in r else "" for k in CSV_COLUMNS} for r in rows)
    return path


def summary(rows: list[dict[str, float]]) -> dict[str, Any]:
    """What an exported policy records of its imitation (``train.export_policy``'s meta)."""
    if not rows:
        return {}
    last = rows[-1]
    dagger = [r for r in rows if r["iteration"] > 0]
    return {"iterations": len(rows), "env_steps": int(sum(r["env_steps"] for r in rows)),
            "dataset_size": int(last["dataset_size"]), "fit_accuracy": last["fit_accuracy"],
            "student_agreement": dagger[-1]["student_agreement"] if dagger else None,
            "student_success_rate": dagger[-1]["rollout_success_rate"] if dagger else None,
            "teacher_fallback_rate": float(np.average([r["teacher_fallback_rate"] for r in rows],
                                                      weights=[r["teacher_queries"] for r in rows]))
            if sum(r["teacher_queries"] for r in rows) else 0.0}


def pretrain(cfg: TrainConfig, policy, scenes: Sequence[Path], run_dir: Path, progress: bool = True,
             tensorboard: bool = True, resume: bool = True) -> dict[str, Any]:
    """Behaviour cloning and DAgger on ``policy`` (the run's SB3 policy), resuming after the last finished
    phase (``resume=False``: every phase again, overwriting its files); leaves the last iteration's weights in
    ``policy`` and returns ``summary``."""
    from policy.agent.env import ActiveLocalizationEnv
    from policy.agent.teacher import OracleTeacher

    t = cfg.teacher
    assert t is not None
    run_dir = Path(run_dir)
    its = iterations(t)
    todo = [i for i in its if not (resume and weights_path(run_dir, i).is_file())]
    envs, teacher, tb, loaded = None, None, None, {}
    try:
        for i in todo:
            k = its.index(i)
            if k:  # the student of this iteration: the previous fit
                load_weights(policy, weights_path(run_dir, its[k - 1]))
            policy.set_training_mode(False)
            phase = "behaviour cloning" if i == 0 else f"DAgger {i}/{t.dagger_iterations}"
            if not (resume and data_path(run_dir, i).is_file()):
                if envs is None:
                    envs = [ActiveLocalizationEnv([str(s) for s in scenes], cfg.env) for _ in range(cfg.n_envs)]
                    teacher = OracleTeacher(scenes, cfg.env, t.horizon, t.max_states, t.search_key_m, t.cache_size)
                arrays, stats = collect(envs, teacher, policy if i else None,
                                        t.bc_episodes if i == 0 else t.episodes_per_iteration, t.beta(i),
                                        t.student_sampling, np.random.default_rng([cfg.seed, SEED_TAG, i]),
                                        desc=f"{phase}: rollouts", progress=progress)
                write_data(data_path(run_dir, i), arrays, stats)
            for j in its[:k + 1]:  # the aggregate: every iteration's data so far
                if j not in loaded:
                    loaded[j] = read_data(data_path(run_dir, j))
            stats = loaded[i][1]
            data = {key: np.concatenate([loaded[j][0][key] for j in its[:k + 1]]) for key in loaded[i][0]}
            seed = int(np.random.default_rng([cfg.seed, SEED_TAG, i, 1]).integers(2 ** 31))
            metrics = fit(policy, data, t, seed, desc=f"{phase}: fit", progress=progress)
            row = {**stats, **metrics, "dataset_size": float(len(data["label"]))}
            save_weights(weights_path(run_dir, i), policy, row)
            write_csv(run_dir, finished_rows(run_dir, t))
            if tensorboard:
                tb = tb or _tensorboard(run_dir)
                for key in CSV_COLUMNS[1:]:
                    if key in row and math.isfinite(float(row[key])):
                        tb.record(f"imitation/{key}", float(row[key]))
                tb.dump(step=i)
    finally:
        if tb is not None:
            tb.close()
    load_weights(policy, weights_path(run_dir, its[-1]))
    rows = finished_rows(run_dir, t)
    write_csv(run_dir, rows)
    return summary(rows)


def _tensorboard(run_dir: Path):
    from stable_baselines3.common.logger import configure

    return configure(str(Path(run_dir) / "tb" / TEACHER_DIR), ["tensorboard"])


# ------------------------------------------------------------------ PPO's value warm-up


def freeze_actor(policy, frozen: bool) -> None:
    """With ``frozen``, only the critic's own parameters train (``CRITIC_PREFIXES``); else all of them."""
    for name, p in policy.named_parameters():
        p.requires_grad_(not frozen or name.startswith(CRITIC_PREFIXES))


def value_warmup_callback(steps: int):
    """An SB3 callback: PPO's updates of the rollouts collected in the first ``steps`` environment steps train
    the value head alone. Decided from ``num_timesteps`` at each rollout's end, so a resumed run (an SB3
    checkpoint does not keep ``requires_grad``) freezes exactly what an uninterrupted one would."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ValueWarmup(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            frozen = self.model.num_timesteps <= steps
            freeze_actor(self.model.policy, frozen)
            self.logger.record("imitation/actor_frozen", float(frozen))

        def _on_training_end(self) -> None:
            freeze_actor(self.model.policy, False)

    return ValueWarmup()
