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
    root: Path | None = None  # the results folder it was loaded from

    @property
    def streams(self) -> list[str]:
        return sorted({s for s, _ in self.episodes}, key=lambda s: (s != "dense", s))

    def methods(self, stream: str) -> list[str]:
        found = {m for s, m in self.episodes if s == stream}
        return sorted(found, key=method_order)

    @property
    def scenes(self) -> list[str]:
        return sorted({e.scene for eps in self.episodes.values() for e in eps})

    @property
    def stop_rules(self) -> list[str]:
        """The stop rules its results files ran with (one, in a folder ``eval.cli`` wrote)."""
        return sorted({header_stop_rule(h) for h in self.headers})

    @property
    def stop_rule(self) -> str:
        """The folder's one stop rule; FormatError when its files mix rules (their numbers are not one table)."""
        rules = self.stop_rules
        if len(rules) > 1:
            raise FormatError(self.root or Path("."), f"results of several stop rules in one folder ({', '.join(rules)}): "
                                                      f"rerun them into separate folders (--stop-rule "
                                                      f"{','.join(rules)} writes <out>/<rule>/)")
        return rules[0] if rules else default_stop_rule()


def default_stop_rule() -> str:
    from policy.agent.env import EnvConfig

    return EnvConfig().stop_rule


def header_stop_rule(head: dict[str, Any]) -> str:
    """The stop rule a results file ran with: its header's ``stop_rule`` (written since the field was added), else
    the protocol's ``stop_rule`` override, else the environment's default."""
    if head.get("stop_rule"):
        return str(head["stop_rule"])
    for key, value in (head.get("protocol") or {}).get("env_overrides") or []:
        if key == "stop_rule":
            return str(value)
    return default_stop_rule()


def method_order(name: str) -> tuple[int, str, int]:
    """Baselines in the paper's order, then each learned policy: its most likely action (the headline, as the
    paper's test script acts) right before its sampled actions."""
    if name in M.BASELINES:
        return (M.BASELINES.index(name), name, 0)
    if M.is_learned(name):
        sampled = name.startswith(M.SAMPLED_PREFIX)
        return (len(M.BASELINES), name[len(M.SAMPLED_PREFIX if sampled else M.LEARNED_PREFIX):], int(sampled))
    return (len(M.BASELINES), name, 0)


def is_sampled(name: str) -> bool:
    return name.startswith(M.SAMPLED_PREFIX)


def headline_learned(methods: list[str]) -> str | None:
    """The learned row the report ranks against the baselines: the full policy's most likely action (the paper's
    "Ours"), else the first most-likely-action policy, else the first sampled one (None: no learned method).
    Chosen by name, never by accuracy, so the headline is not the luckiest of several rows."""
    learned = sorted((m for m in methods if M.is_learned(m)), key=method_order)
    greedy = [m for m in learned if not is_sampled(m)]
    full = [m for m in greedy if paper_key(m) == "learned"]
    return (full or greedy or learned or [None])[0]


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
    res = Results(root=Path(results_dir))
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
