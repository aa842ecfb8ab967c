"""The stop-rule analysis's numbers and figure: precision and recall of the rules, the tuning grid, Figure 4.

Every rule of ``policy.camera_uncertainty.stop_rules`` (``StopRule``) is decided
from the rows that ``policy.camera_uncertainty.analysis`` draws by
``StopRule.fires``, the definition the environment uses (``row_evidence``), and
scored against the true error: overall, per sample kind and per scene, at each
of ``THRESHOLDS`` (``summarise``, the numbers of ``stop_rule.json``).

Honesty protocol: the rules' settings are chosen on the train split
(``--split train --grid``: ``rule_grid`` scores a grid of them,
``choose_from_grid`` picks one) and reported on the test split.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio

KINDS = ("relocaliser", "perturbed")  # the sample kinds (analysis.sample_kind), also scored apart
THRESHOLDS = (5.0, 20.0)  # cm and degrees, both strictly below
# Reference-overlap minimums evaluated on top of the paper's rule (policy.camera_uncertainty.icp.CHECKED_ICP uses 0.8)
OVERLAP_GATES = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95)


def _num(v: Any) -> float:
    """A row's number: the string "inf" (how rows store infinity) as infinity."""
    return math.inf if v == "inf" else float(v)


# ------------------------------------------------------------------ statistics


def verdict_stats(true_deg: np.ndarray, true_cm: np.ndarray, cu_deg: np.ndarray, cu_cm: np.ndarray,
                  converged: np.ndarray, threshold: float) -> dict[str, Any]:
    """Precision and recall of "U_cu within threshold" as a predictor of "truly within threshold"."""
    return claim_stats(true_deg, true_cm, converged & (cu_deg < threshold) & (cu_cm < threshold), threshold)


def claim_stats(true_deg: np.ndarray, true_cm: np.ndarray, claimed: np.ndarray, threshold: float) -> dict[str, Any]:
    """Precision and recall of the verdicts ``claimed`` (bool per sample) against "truly within threshold"."""
    claimed = np.asarray(claimed, bool)
    truly = (true_deg < threshold) & (true_cm < threshold)
    tp = int(np.sum(claimed & truly))
    return {"samples": int(len(claimed)), "claimed_within": int(claimed.sum()), "truly_within": int(truly.sum()),
            "claimed_and_truly_within": tp,
            "precision": tp / int(claimed.sum()) if claimed.any() else None,
            "recall": tp / int(truly.sum()) if truly.any() else None}


def _columns(rows: list[dict[str, Any]], prefix: str = "cu", min_overlap: float = 0.0) -> tuple[np.ndarray, ...]:
    """true deg, true cm, U_cu deg, U_cu cm, converged; with ``min_overlap`` a registration whose reference
    overlap is below it counts as failed (``CameraUncertainty`` would be ICP_FAILED)."""
    td = np.array([_num(r["true_deg"]) for r in rows], dtype=np.float64)
    tc = np.array([_num(r["true_cm"]) for r in rows], dtype=np.float64)
    conv_key, overlap_key = ("converged", "overlap") if prefix == "cu" else ("paper_converged", "paper_overlap")
    cd = np.array([_num(r[f"{prefix}_deg"]) for r in rows], dtype=np.float64)
    cc = np.array([_num(r[f"{prefix}_cm"]) for r in rows], dtype=np.float64)
    conv = np.array([bool(r[conv_key]) and float(r[overlap_key]) >= min_overlap for r in rows])
    return td, tc, cd, cc, conv


def row_evidence(r: dict[str, Any]):
    """The ``StopEvidence`` a row holds (refined U_cu and rivals None where they were not measured)."""
    from policy.camera_uncertainty.stop_rules import RivalEvidence, StopEvidence
    from policy.camera_uncertainty.uncertainty import CameraUncertainty

    u = CameraUncertainty(_num(r["cu_deg"]), _num(r["cu_cm"]), bool(r["converged"]))
    refined = (None if r["refined_deg"] is None else
               CameraUncertainty(_num(r["refined_deg"]), _num(r["refined_cm"]), bool(r["refined_converged"])))
    rivals = (None if r["rivals"] is None else tuple(
        RivalEvidence(CameraUncertainty(_num(v["deg"]), _num(v["cm"]), bool(v["converged"])), float(v["overlap"]),
                      _num(v["separation_deg"]), _num(v["separation_cm"])) for v in r["rivals"]))
    return StopEvidence(u, float(r["overlap"]), float(r["source_overlap"]), refined, rivals)


def named_rules() -> dict[str, Any]:
    """The rules scored in every block: the paper's, the old overlap check, ours and its two halves."""
    from policy.camera_uncertainty.stop_rules import AMBIGUITY_RULE, CHECKED_RULE, PAPER_RULE

    return {"paper": PAPER_RULE, "checked": CHECKED_RULE, "ambiguity": AMBIGUITY_RULE,
            "ambiguity_without_refine": dataclasses.replace(AMBIGUITY_RULE, refine=None),
            "ambiguity_without_rivals": dataclasses.replace(AMBIGUITY_RULE, check_rivals=False)}


def rule_claims(evidence: list[Any], rule: Any, threshold: float) -> np.ndarray:
    """The rule's verdicts at ``threshold`` cm / deg (its overlap minimums and rival settings kept)."""
    r = rule.with_thresholds(threshold, threshold)
    return np.array([r.fires(e) for e in evidence], dtype=bool)


# The rules scored on the train split to choose the new rule's settings (--grid)
GRID_REFERENCE_OVERLAP = (0.0, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9)
GRID_SOURCE_OVERLAP = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9)
GRID_RIVAL_FACTOR = (1.0, 2.0)


def rule_grid(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Precision / recall, overall and per kind at both thresholds, of every rule of the grid."""
    from policy.camera_uncertainty.stop_rules import REFINE_ICP, StopRule

    evidence = [row_evidence(r) for r in rows]
    td, tc = _columns(rows)[:2]
    kinds = np.array([r["kind"] for r in rows])
    out = []
    for ro in GRID_REFERENCE_OVERLAP:
        for so in GRID_SOURCE_OVERLAP:
            for refine in (False, True):
                for rivals, factor in [(False, 1.0)] + [(True, f) for f in GRID_RIVAL_FACTOR]:
                    rule = StopRule(min_reference_overlap=ro, min_source_overlap=so,
                                    refine=REFINE_ICP if refine else None, check_rivals=rivals, rival_factor=factor)
                    entry: dict[str, Any] = {"min_reference_overlap": ro, "min_source_overlap": so,
                                             "refine": refine, "check_rivals": rivals, "rival_factor": factor}
                    for t in THRESHOLDS:
                        c = rule_claims(evidence, rule, t)
                        entry[f"{t:g}/{t:g}"] = {
                            "overall": claim_stats(td, tc, c, t),
                            **{k: claim_stats(td[kinds == k], tc[kinds == k], c[kinds == k], t) for k in KINDS}}
                    out.append(entry)
    return out


# How the new rule's settings were chosen from the grid (train split only): the highest recall at 5/5 among
# the rules whose 5/5 precision has a 95% Wilson lower bound of at least the target (issue #6: 94%); ties go
# to the rule with fewer checks.
CHOICE_TARGET_PRECISION = 0.94


def wilson_lower(k: int, n: int, z: float = 1.96) -> float:
    """Lower end of the Wilson score interval of a proportion k / n (0 for n = 0)."""
    if n == 0:
        return 0.0
    p = k / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n)


def choose_from_grid(grid: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The grid entry CHOICE_TARGET_PRECISION's rule picks (None when no entry qualifies)."""
    def lower(e: dict[str, Any]) -> float:
        s = e["5/5"]["overall"]
        return wilson_lower(s["claimed_and_truly_within"], s["claimed_within"])

    ok = [e for e in grid if lower(e) >= CHOICE_TARGET_PRECISION]
    if not ok:
        return None
    checks = lambda e: (int(e["refine"]) + int(e["check_rivals"]), e["min_reference_overlap"] + e["min_source_overlap"],
                        e["rival_factor"])  # noqa: E731
    best = max(ok, key=lambda e: (e["5/5"]["overall"]["recall"] or 0.0, tuple(-v for v in checks(e))))
    return {"criterion": f"highest 5/5 recall with a 95% Wilson lower bound of 5/5 precision >= "
                         f"{CHOICE_TARGET_PRECISION}", "qualifying": len(ok), "lower_bound": lower(best),
            "chosen": best}


def summarise(rows_by_scene: dict[str, list[dict[str, Any]]], grid: bool = False) -> dict[str, Any]:
    """All the numbers: overall, per kind and per scene, at both thresholds, for the paper's rule, the
    overlap checks and the named rules; paper-config agreement; with ``grid`` the tuning grid too."""
    all_rows = [r for rows in rows_by_scene.values() for r in rows]
    rules = named_rules()

    def block(rows: list[dict[str, Any]]) -> dict[str, Any]:
        if not rows:
            return {"samples": 0}
        td, tc, cd, cc, conv = _columns(rows)
        out: dict[str, Any] = {f"{t:g}/{t:g}": verdict_stats(td, tc, cd, cc, conv, t) for t in THRESHOLDS}
        evidence = [row_evidence(r) for r in rows]
        out["rules"] = {name: {f"{t:g}/{t:g}": claim_stats(td, tc, rule_claims(evidence, rule, t), t)
                               for t in THRESHOLDS} for name, rule in rules.items()}
        out["with_overlap_check"] = {
            f"{g:g}": {f"{t:g}/{t:g}": verdict_stats(*_columns(rows, min_overlap=g), t) for t in THRESHOLDS}
            for g in OVERLAP_GATES}
        out["samples"] = len(rows)
        out["no_estimate"] = int(np.sum(~np.isfinite(td)))
        out["icp_failed_with_estimate"] = int(np.sum(np.isfinite(td) & ~conv))
        ok = np.isfinite(td) & conv & (td < 20) & (tc < 20)
        out["median_abs_error_where_truly_within_20"] = (
            {"deg": float(np.median(np.abs(cd[ok] - td[ok]))), "cm": float(np.median(np.abs(cc[ok] - tc[ok])))}
            if ok.any() else None)
        return out

    summary: dict[str, Any] = {"overall": block(all_rows),
                               "by_kind": {k: block([r for r in all_rows if r["kind"] == k]) for k in KINDS},
                               "by_scene": {s: block(rows) for s, rows in rows_by_scene.items()}}
    ms = np.array([r["ms"] for r in all_rows if math.isfinite(_num(r["true_deg"]))])  # U_cu was computed
    summary["ms_per_cu"] = ({"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90))}
                            if len(ms) else None)
    summary["extra_evidence"] = extra_cost(all_rows, rules["ambiguity"])
    if grid:
        summary["rule_grid"] = rule_grid(all_rows)
        summary["grid_choice"] = choose_from_grid(summary["rule_grid"])
    paired = [r for r in all_rows if r["paper_deg"] is not None]
    if paired:
        td, tc, cd, cc, conv = _columns(paired)
        _, _, pd, pc, pconv = _columns(paired, "paper")
        comp: dict[str, Any] = {"samples": len(paired)}
        ov = np.array([[r["overlap"], r["paper_overlap"]] for r in paired if r["converged"] and r["paper_converged"]])
        if len(ov):
            comp["reference_overlap_median_abs_diff"] = float(np.median(np.abs(ov[:, 0] - ov[:, 1])))
        for t in THRESHOLDS:
            ours = conv & (cd < t) & (cc < t)
            paper = pconv & (pd < t) & (pc < t)
            comp[f"{t:g}/{t:g}"] = {"verdict_agreement": float(np.mean(ours == paper)),
                                    "ours": verdict_stats(td, tc, cd, cc, conv, t),
                                    "paper_config": verdict_stats(td, tc, pd, pc, pconv, t)}
        pms = np.array([r["paper_ms"] for r in paired])
        oms = np.array([r["ms"] for r in paired])
        comp["ms_median"] = {"ours": float(np.median(oms)), "paper_config": float(np.median(pms)),
                             "ratio": float(np.median(pms) / np.median(oms))}
        summary["paper_config_comparison"] = comp
    return summary


def extra_cost(rows: list[dict[str, Any]], rule: Any, threshold: float = 5.0) -> dict[str, Any]:
    """How often ``rule`` needs its extra evidence at ``threshold`` (its candidates) and what that cost.

    The analysis checks every rival; the environment stops at the first that refuses, so its rival
    cost is at most this.
    """
    r = rule.with_thresholds(threshold, threshold)
    cand = [row for row in rows if r.candidate(row_evidence(row))]
    out: dict[str, Any] = {"samples": len(rows), "threshold": threshold, "candidates": len(cand),
                           "candidate_share": len(cand) / len(rows) if rows else None}
    if cand:
        refine = np.array([row["refine_ms"] for row in cand], dtype=np.float64)
        rivals = np.array([row["rivals_ms"] for row in cand], dtype=np.float64)
        out.update(refine_ms_median=float(np.median(refine)), rivals_ms_median=float(np.median(rivals)),
                   extra_ms_median=float(np.median(refine + rivals)),
                   extra_ms_p90=float(np.percentile(refine + rivals, 90)),
                   rivals_per_candidate_mean=float(np.mean([len(row["rivals"]) for row in cand])))
    return out


# ------------------------------------------------------------------ the figure


def plot_histograms(rows: list[dict[str, Any]], path: Path, limit: float = 30.0) -> None:
    """2D histograms of true error against U_cu (rotation, translation, max of the two), counts in log colour.

    Values beyond ``limit`` (ICP failures at 100 among them) are drawn in the last bin.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    td, tc, cd, cc, conv = _columns(rows)
    ok = np.isfinite(td)
    panels = (("rotation (deg)", td[ok], cd[ok]), ("translation (cm)", tc[ok], cc[ok]),
              ("max(deg, cm): the stop rule", np.maximum(td[ok], tc[ok]), np.maximum(cd[ok], cc[ok])))
    bins = np.linspace(0.0, limit, 61)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), constrained_layout=True)
    for ax, (name, truth, est) in zip(axes, panels):
        h, _, _, im = ax.hist2d(np.clip(truth, 0, limit - 1e-6), np.clip(est, 0, limit - 1e-6), bins=[bins, bins],
                                norm=LogNorm(), cmap="viridis")
        ax.plot([0, limit], [0, limit], color="white", lw=0.6, ls=":")
        for t in THRESHOLDS:
            ax.axvline(t, color="red", lw=0.7, ls="--")
            ax.axhline(t, color="red", lw=0.7, ls="--")
        ax.set_xlabel(f"true {name}")
        ax.set_ylabel(f"U_cu {name}")
        ax.set_title(name)
        fig.colorbar(im, ax=ax, label="samples")
    evidence = [row_evidence(r) for r in rows]
    # Where the paper's rule stops but ours refuses (in the stop rule's panel): what the new checks removed.
    paper, ours = (rule_claims(evidence, named_rules()[n], 5.0)[ok] for n in ("paper", "ambiguity"))
    truth, est = panels[2][1], panels[2][2]
    refused = paper & ~ours
    axes[2].scatter(np.clip(truth[refused], 0, limit - 1e-6), np.clip(est[refused], 0, limit - 1e-6), s=9,
                    marker="x", color="orange", lw=0.8,
                    label=f"paper's rule stops, ours refuses ({int(refused.sum())})")
    axes[2].legend(loc="upper left", fontsize=8)
    parts = []
    for name, rule in named_rules().items():
        if name in ("paper", "checked", "ambiguity"):
            s = claim_stats(td, tc, rule_claims(evidence, rule, 5.0), 5.0)
            parts.append(f"{name} {pct(s['precision'])} ({s['claimed_and_truly_within']}/{s['claimed_within']}, "
                         f"recall {pct(s['recall'])})")
    fig.suptitle(f"Camera uncertainty vs true error: {int(ok.sum())} samples with an estimate ({len(rows)} drawn)."
                 f"\nPrecision of the stop rule at 5/5: " + ", ".join(parts))
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def pct(v: float | None) -> str:
    """A share as a percentage, two decimals ("n/a" for None)."""
    return "n/a" if v is None else f"{100 * v:.2f}%"
