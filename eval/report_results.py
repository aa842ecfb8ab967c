"""The results of an evaluation folder by stream and method, and the methods' display order, labels and paper keys."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aclkit.fileio import FormatError
from eval import methods as M
from eval.episodes import Episode, read_results


@dataclass
class Results:
    """Every episode of a results folder, by stream and method."""

    episodes: dict[tuple[str, str], list[Episode]] = field(default_factory=dict)
    scene_dirs: dict[str, Path] = field(default_factory=dict)  # scene id -> its (dense) folder
    headers: list[dict[str, Any]] = field(default_factory=list)

    @property
    def streams(self) -> list[str]:
        return sorted({s for s, _ in self.episodes}, key=lambda s: (s != "dense", s))

    def methods(self, stream: str) -> list[str]:
        found = {m for s, m in self.episodes if s == stream}
        return sorted(found, key=method_order)

    @property
    def scenes(self) -> list[str]:
        return sorted({e.scene for eps in self.episodes.values() for e in eps})


def method_order(name: str) -> tuple[int, str]:
    return (M.BASELINES.index(name), name) if name in M.BASELINES else (len(M.BASELINES), name)


def label(name: str) -> str:
    try:
        return M.spec(name).label
    except (ValueError, FormatError):
        return name


def paper_key(name: str) -> str:
    try:
        return M.spec(name).paper_key
    except (ValueError, FormatError):
        return name


def load_results(results_dir: Path) -> Results:
    res = Results()
    for path in sorted(results_dir.glob("*/*/*.jsonl")):
        head, eps = read_results(path)
        stream, method = head.get("stream", path.parts[-3]), head.get("method", path.parts[-2])
        res.episodes.setdefault((stream, method), []).extend(eps)
        res.headers.append(head)
        if stream == "dense" and head.get("scene_dir"):
            res.scene_dirs[head["scene"]] = Path(head["scene_dir"])
        elif head.get("scene_dir") and head["scene"] not in res.scene_dirs:
            res.scene_dirs[head["scene"]] = Path(head["scene_dir"])
    return res
