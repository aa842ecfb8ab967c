"""The report's numbers: per stream x method (overall, per scene, curves), how episodes ended, wall pushing,
false stops, and the paired differences (learned vs the best baseline, sparse vs dense, one stop rule vs
another)."""

from __future__ import annotations

from typing import Any

from eval import methods as M
from eval.episodes import Episode, accuracy_curve, paired_difference, summarise
from eval.report_results import Results, headline_learned, label


def compute_metrics(res: Results, max_steps: int) -> dict[str, Any]:
    overall, per_scene, curves = [], [], []
    for stream in res.streams:
        for method in res.methods(stream):
            eps = res.episodes[(stream, method)]
            overall.append({"stream": stream, "method": method, "label": label(method), **summarise(eps),
                            "outcomes": outcomes(eps), "walls": wall_pushing(eps)})
            for scene in sorted({e.scene for e in eps}):
                per_scene.append({"stream": stream, "method": method, "scene": scene,
                                  **summarise([e for e in eps if e.scene == scene])})
            curves.append({"stream": stream, "method": method, **accuracy_curve(eps, max_steps)})
    return {"overall": overall, "per_scene": per_scene, "curves": curves,
            "learned_vs_best_baseline": learned_vs_best_baseline(res, overall),
            "dense_vs_sparse": dense_vs_sparse(res, max_steps)}


def dense_vs_sparse(res: Results, max_steps: int) -> list[dict[str, Any]]:
    """Each method run on both streams, over the starts it ran on both: sparse variants are usually built for
    a few scenes only, and the dense rows over every scene would compare different (and differently hard)
    starts. Accuracy on each stream, the paired sparse-minus-dense difference and both curves."""
    rows = []
    for method in res.methods("sparse"):
        by_stream = {s: res.episodes.get((s, method), []) for s in ("dense", "sparse")}
        common = set.intersection(*({(e.scene, e.start_index) for e in eps} for eps in by_stream.values()))
        if not common:
            continue
        pair = {s: [e for e in eps if (e.scene, e.start_index) in common] for s, eps in by_stream.items()}
        rows.append({"method": method, "label": label(method), "starts": len(common),
                     "scenes": sorted({scene for scene, _ in common}),
                     **{s: summarise(eps) for s, eps in pair.items()},
                     "sparse_minus_dense": paired_difference(pair["sparse"], pair["dense"]),
                     "curves": {s: accuracy_curve(eps, max_steps) for s, eps in pair.items()}})
    return rows


def learned_vs_best_baseline(res: Results, overall: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The headline learned row (``headline_learned``: the full policy's most likely action, as the paper acts)
    against the best baseline on the dense stream, paired over their common starts."""
    dense = [r for r in overall if r["stream"] == "dense" and r["accuracy"] is not None]
    a = headline_learned([r["method"] for r in dense])
    baselines = [r for r in dense if not M.is_learned(r["method"])]
    if a is None or not baselines:
        return None
    b = max(baselines, key=lambda r: r["accuracy"])["method"]
    paired = paired_difference(res.episodes[("dense", a)], res.episodes[("dense", b)])
    return {"learned": a, "baseline": b, **paired} if paired else None


def rule_differences(by_rule: dict[str, Results], primary: str) -> dict[str, dict[str, dict[str, Any]]]:
    """Each other stop rule against ``primary``, per method run under both on the dense stream: the paired
    difference (other rule minus primary, points) over their common starts, at 5 cm / 5° (``fine``) and
    20 cm / 90° (``coarse``). The same starts and seeds under both rules: only the stop decision differs."""
    base = by_rule[primary]
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for rule, res in by_rule.items():
        if rule == primary:
            continue
        rows = {}
        for method in res.methods("dense"):
            if ("dense", method) not in base.episodes:
                continue
            a, b = res.episodes[("dense", method)], base.episodes[("dense", method)]
            fine = paired_difference(a, b)
            if fine:
                rows[method] = {"fine": fine, "coarse": paired_difference(a, b, outcome="coarse_success")}
        out[rule] = rows
    return out


def outcomes(eps: list[Episode]) -> dict[str, int]:
    """How the episodes ended: success, or which way they failed (fine scale)."""
    out = {"success": 0, "stopped_wrong": 0, "step_limit": 0, "gave_up": 0}
    for e in eps:
        if e.success:
            out["success"] += 1
        elif e.end_reason == "stop-rule":
            out["stopped_wrong"] += 1  # the camera-uncertainty stop fired on an estimate that is not within 5 / 5
        elif e.end_reason == "step-limit":
            out["step_limit"] += 1
        else:
            out["gave_up"] += 1  # the method stopped itself on a wrong estimate (No-movement, Turn-around, ...)
    return out


TAIL_STEPS = 20  # the window of an episode's last actions in which the diagnostics look for loops
WALL_LOOP_STEPS = 10  # blocked actions among those that count as pushing into a wall


def wall_pushing(eps: list[Episode]) -> dict[str, int]:
    """How much a method walks into walls: ``actions`` taken, ``blocked`` of them (a wall stopped the step),
    ``capped`` episodes that reached the step limit, and ``wall_loops`` of those that spent at least
    ``WALL_LOOP_STEPS`` of their last ``TAIL_STEPS`` actions blocked (a policy that cannot tell its step failed)."""
    actions = [s for e in eps for s in e.steps[1:]]
    capped = [e for e in eps if e.end_reason == "step-limit"]
    loops = sum(sum(s.collided for s in e.steps[-TAIL_STEPS:]) >= WALL_LOOP_STEPS for e in capped)
    return {"actions": len(actions), "blocked": sum(s.collided for s in actions), "capped": len(capped),
            "wall_loops": loops}


def false_stop_kinds(eps: list[Episode]) -> dict[str, int]:
    """The false stops (the stop rule fired on an estimate not within 5 cm / 5 deg) by how wrong they are:
    ``near`` within 20 cm and 20 deg (the registration settled slightly off), ``far`` at least 50 cm or 30 deg
    off (another place or a symmetric view that registers as well: what the scenes' repeated rooms and
    objects cause), ``between`` the rest."""
    out = {"near": 0, "between": 0, "far": 0}
    for e in eps:
        if e.end_reason != "stop-rule" or e.success:
            continue
        a = e.answer
        kind = ("near" if a.error_cm < 20 and a.error_deg < 20 else
                "far" if a.error_cm >= 50 or a.error_deg >= 30 else "between")
        out[kind] += 1
    return out
