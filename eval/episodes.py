"""Episode records, their JSON-lines files and the metrics computed from them.

An episode is the list of the agent's states from the start frame (step 0)
to its last frame. Each ``StepRecord`` holds the true planar pose, the
*method's* estimate at that step (the relocaliser's hypothesis 0 for most
methods, the belief maximum for Markov localisation), its error against the
truth, the camera uncertainty and the action that led there. ``reported`` is
the index of the step whose estimate the method would give as its answer had
the episode ended after this step: the step itself for every method except
Turn-around, which answers with the pose of smallest camera uncertainty seen
so far. The episode's answer is ``steps[steps[-1].reported]``.

Because no method looks at the step limit, one run at the largest limit
gives the outcome under every smaller limit L (the paper's accuracy-versus-
maximum-step-length curve): an episode that ended by step L keeps its
result; a longer one is cut at step L and answers with
``steps[steps[L].reported]``.

Results file (``<method>/<scene>.jsonl``): line 1 a header
``{"kind": "header", "format": ..., "version": ..., "settings_key": ..., ...}``,
then one ``{"kind": "episode", ...}`` per episode, ordered by start index.
Files are written atomically; readers raise ``FormatError`` naming the file
and line.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from aclkit import fileio
from aclkit.fileio import FormatError

RESULTS_FORMAT = "aclkit-eval-episodes"
RESULTS_VERSION = 1
END_REASONS = ("stop-rule", "policy-stop", "step-limit")


@dataclass(frozen=True)
class Thresholds:
    """Success thresholds: the paper's fine 5 cm / 5 deg and the coarse 20 cm / 90 deg. Both strictly below."""

    fine_cm: float = 5.0
    fine_deg: float = 5.0
    coarse_cm: float = 20.0
    coarse_deg: float = 90.0


@dataclass
class StepRecord:
    """The agent after ``step`` actions. Metres, radians, degrees, centimetres."""

    step: int
    pose: tuple[float, float, float]  # true planar pose x, y, yaw
    estimate: tuple[float, float, float] | None  # the method's estimate projected on the plane (None: no estimate)
    error_deg: float  # of the full 6-DoF estimate against the true pose; inf without an estimate
    error_cm: float
    success: bool  # within the fine thresholds
    coarse_success: bool  # within the coarse thresholds
    cu_deg: float  # camera uncertainty of the relocaliser's estimate at this step (100: none / ICP failed)
    cu_cm: float
    confident: bool  # the stop rule fires here
    action: int | None = None  # the action that led to this step (None at step 0)
    collided: bool = False
    reported: int = -1  # index of the step whose estimate is the answer if the episode ends here (-1: this one)

    def __post_init__(self) -> None:
        if self.reported < 0:
            self.reported = self.step

    def to_json(self) -> list[Any]:
        # A compact row per step: a 100-step episode is ~100 short lists, not 100 dicts.
        return [self.step, [round(v, 5) for v in self.pose],
                None if self.estimate is None else [round(v, 5) for v in self.estimate],
                _num(self.error_deg), _num(self.error_cm), int(self.success), int(self.coarse_success),
                _num(self.cu_deg), _num(self.cu_cm), int(self.confident), self.action, int(self.collided),
                self.reported]

    @classmethod
    def from_json(cls, row: list[Any]) -> "StepRecord":
        (step, pose, est, ed, ec, ok, cok, cud, cuc, conf, action, coll, rep) = row
        return cls(int(step), tuple(float(v) for v in pose), None if est is None else tuple(float(v) for v in est),
                   _unnum(ed), _unnum(ec), bool(ok), bool(cok), _unnum(cud), _unnum(cuc), bool(conf),
                   None if action is None else int(action), bool(coll), int(rep))


STEP_FIELDS = [f.name for f in dataclasses.fields(StepRecord)]


def _num(v: float) -> float | str:
    """JSON has no inf: write it as a string."""
    v = float(v)
    return round(v, 4) if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")


def _unnum(v: float | str) -> float:
    return float(v)


@dataclass
class Episode:
    """One episode of one method from one stored test start."""

    method: str
    scene: str
    start_index: int
    seed: int
    steps: list[StepRecord]
    end_reason: str  # stop-rule | policy-stop | step-limit
    wall_s: float = 0.0  # the episode's wall time in its worker
    cpu_s: float = 0.0  # its process CPU time (a fairer cost on a shared machine)
    lookahead_queries: int = 0  # perception queries at hypothetical poses (descent baselines)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.steps:
            raise ValueError(f"episode {self.method}/{self.scene}/{self.start_index}: no steps")
        if self.end_reason not in END_REASONS:
            raise ValueError(f"episode end_reason must be one of {END_REASONS}, got {self.end_reason!r}")

    @property
    def n_steps(self) -> int:
        """Actions taken."""
        return len(self.steps) - 1

    @property
    def answer(self) -> StepRecord:
        return self.steps[self.steps[-1].reported]

    @property
    def success(self) -> bool:
        return self.answer.success

    @property
    def coarse_success(self) -> bool:
        return self.answer.coarse_success

    def outcome_at_limit(self, limit: int) -> tuple[bool, bool, int]:
        """(fine success, coarse success, actions taken) had the step limit been ``limit``."""
        last = min(self.n_steps, limit)
        ans = self.steps[self.steps[last].reported]
        return ans.success, ans.coarse_success, last

    def to_json(self) -> dict[str, Any]:
        return {"kind": "episode", "method": self.method, "scene": self.scene, "start_index": self.start_index,
                "seed": self.seed, "end_reason": self.end_reason, "n_steps": self.n_steps,
                "success": self.success, "coarse_success": self.coarse_success,
                "wall_s": round(self.wall_s, 4), "cpu_s": round(self.cpu_s, 4), "lookahead_queries": self.lookahead_queries, "extra": self.extra,
                "step_fields": STEP_FIELDS, "steps": [s.to_json() for s in self.steps]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Episode":
        if d.get("step_fields") != STEP_FIELDS:
            raise ValueError(f"step fields {d.get('step_fields')} differ from this reader's {STEP_FIELDS}")
        return cls(str(d["method"]), str(d["scene"]), int(d["start_index"]), int(d["seed"]),
                   [StepRecord.from_json(r) for r in d["steps"]], str(d["end_reason"]), float(d["wall_s"]),
                   float(d["cpu_s"]), int(d["lookahead_queries"]), dict(d.get("extra") or {}))


# ------------------------------------------------------------------------- files


def write_results(path: Path | str, header: dict[str, Any], episodes: Sequence[Episode]) -> Path:
    """Header line + one line per episode (sorted by start index), written atomically."""
    head = {"kind": "header", "format": RESULTS_FORMAT, "version": RESULTS_VERSION, **header,
            "episodes": len(episodes)}
    lines = [json.dumps(head)] + [json.dumps(e.to_json()) for e in sorted(episodes, key=lambda e: e.start_index)]
    fileio.write_text(path, "\n".join(lines) + "\n")
    return Path(path)


def read_header(path: Path | str) -> dict[str, Any]:
    """The header of a results file (FormatError when missing or damaged)."""
    path = Path(path)
    try:
        with open(path) as f:
            first = f.readline()
    except OSError as e:
        raise FormatError(path, f"unreadable results file: {e}") from e
    return _check_header(path, first)


def _check_header(path: Path, line: str) -> dict[str, Any]:
    try:
        head = json.loads(line)
    except json.JSONDecodeError as e:
        raise FormatError(path, f"line 1: not JSON ({e})") from e
    if not isinstance(head, dict) or head.get("kind") != "header" or head.get("format") != RESULTS_FORMAT:
        raise FormatError(path, "line 1: not an evaluation results header")
    if head.get("version") != RESULTS_VERSION:
        raise FormatError(path, f"results version {head.get('version')}, this reader knows {RESULTS_VERSION}")
    return head


def read_results(path: Path | str) -> tuple[dict[str, Any], list[Episode]]:
    """(header, episodes) of a results file; FormatError naming the file and line on any damage."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "results file not found")
    lines = path.read_text().splitlines()
    if not lines:
        raise FormatError(path, "empty results file")
    head = _check_header(path, lines[0])
    episodes = []
    for i, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            if d.get("kind") != "episode":
                raise ValueError(f"kind {d.get('kind')!r}, expected 'episode'")
            episodes.append(Episode.from_json(d))
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as e:
            raise FormatError(path, f"line {i}: bad episode record ({e})") from e
    if head.get("episodes") != len(episodes):
        raise FormatError(path, f"header says {head.get('episodes')} episodes, the file holds {len(episodes)}")
    return head, episodes


# ----------------------------------------------------------------------- metrics


def paired_difference(a: Iterable[Episode], b: Iterable[Episode], resamples: int = 10_000,
                      seed: int = 0, outcome: str = "success") -> dict[str, Any] | None:
    """Fine-scale accuracy of ``a`` minus ``b`` (points) over the starts both ran, with a paired bootstrap 95 %
    interval: the starts are resampled together, so the hardness they share cancels. None: no common start.
    ``outcome="coarse_success"``: the same at the coarse thresholds."""
    if outcome not in ("success", "coarse_success"):
        raise ValueError(f"outcome must be 'success' or 'coarse_success', got {outcome!r}")
    sa = {(e.scene, e.start_index): float(getattr(e, outcome)) for e in a}
    sb = {(e.scene, e.start_index): float(getattr(e, outcome)) for e in b}
    keys = sorted(sa.keys() & sb.keys())
    if not keys:
        return None
    d = np.array([sa[k] - sb[k] for k in keys])
    rng = np.random.default_rng(seed)
    batches = [min(1000, resamples - i) for i in range(0, resamples, 1000)]  # bound the index array's memory
    means = np.concatenate([d[rng.integers(0, len(d), (n, len(d)))].mean(axis=1) for n in batches])
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"starts": len(keys), "difference": 100.0 * float(d.mean()), "ci95": [100.0 * lo, 100.0 * hi],
            "resamples": resamples, "seed": seed}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> list[float] | None:
    """The Wilson score 95 % interval of an accuracy of ``successes`` in ``n`` episodes, in percent (None: n = 0).

    Unlike the normal approximation it stays inside [0, 100] and is not empty at 0 % or 100 %; it treats the
    episodes as independent draws (starts of one scene share its hardness, so it is if anything narrow)."""
    if n <= 0:
        return None
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)]


def summarise(episodes: Iterable[Episode], limit: int | None = None) -> dict[str, Any]:
    """Accuracy (%) at the fine and coarse thresholds and #steps averaged over the successful episodes.

    ``limit``: evaluate as if the step limit were this (None: as run).
    """
    eps = list(episodes)
    n = len(eps)
    if limit is None:
        outcomes = [(e.success, e.coarse_success, e.n_steps) for e in eps]
    else:
        outcomes = [e.outcome_at_limit(limit) for e in eps]
    fine = [s for ok, _, s in outcomes if ok]
    coarse = [s for _, ok, s in outcomes if ok]
    out: dict[str, Any] = {
        "episodes": n,
        "accuracy": 100.0 * len(fine) / n if n else None,
        "steps": float(np.mean(fine)) if fine else None,
        "coarse_accuracy": 100.0 * len(coarse) / n if n else None,
        "coarse_steps": float(np.mean(coarse)) if coarse else None,
    }
    if limit is None and n:
        out["steps_all"] = float(np.mean([e.n_steps for e in eps]))
        out["end_reasons"] = {r: sum(e.end_reason == r for e in eps) for r in END_REASONS}
        out["wall_s_per_episode"] = float(np.mean([e.wall_s for e in eps]))
        out["cpu_s_per_episode"] = float(np.mean([e.cpu_s for e in eps]))
        frames = sum(e.n_steps + 1 for e in eps)  # perceived frames, the start included
        out["wall_ms_per_frame"] = 1e3 * float(sum(e.wall_s for e in eps)) / frames
        out["cpu_ms_per_frame"] = 1e3 * float(sum(e.cpu_s for e in eps)) / frames
        out["lookahead_per_episode"] = float(np.mean([e.lookahead_queries for e in eps]))
        # Binomial standard error of the accuracy, so a small test set's numbers carry their spread.
        p = len(fine) / n
        out["accuracy_se"] = 100.0 * math.sqrt(p * (1 - p) / n)
    if n:  # the 95 % interval of each accuracy (Wilson score), also under a smaller step limit
        out["accuracy_ci95"] = wilson_interval(len(fine), n)
        out["coarse_accuracy_ci95"] = wilson_interval(len(coarse), n)
    return out


def accuracy_curve(episodes: Sequence[Episode], max_limit: int) -> dict[str, list[float]]:
    """Accuracy (%) at every step limit 0..max_limit, fine and coarse."""
    eps = list(episodes)
    if not eps:
        return {"limit": list(range(max_limit + 1)), "accuracy": [], "coarse_accuracy": []}
    fine = np.zeros(max_limit + 1)
    coarse = np.zeros(max_limit + 1)
    for e in eps:
        for L in range(max_limit + 1):
            ok, cok, _ = e.outcome_at_limit(L)
            fine[L] += ok
            coarse[L] += cok
    n = len(eps)
    return {"limit": list(range(max_limit + 1)), "accuracy": (100.0 * fine / n).round(3).tolist(),
            "coarse_accuracy": (100.0 * coarse / n).round(3).tolist()}
