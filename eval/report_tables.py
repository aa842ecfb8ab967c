"""The report's tables as {"header": [...], "rows": [[...]]} (paper layout, dense vs sparse, per scene,
outcomes, timing), their number formatting and their Markdown and HTML rendering."""

from __future__ import annotations

import html
import math
from typing import Any

from aclkit.uncertainty_format import StartDistance
from eval import methods as M
from eval.report_results import label, method_order, paper_key


def outcome_table(metrics: dict[str, Any]) -> dict[str, Any]:
    header = ["Data", "Method", "Success", "Stop rule fired on a wrong estimate", "Step limit",
              "Method stopped on a wrong estimate"]
    rows = [[r["stream"], r["label"], *(str(r["outcomes"][k]) for k in ("success", "stopped_wrong", "step_limit",
                                                                       "gave_up"))] for r in metrics["overall"]]
    return {"header": header, "rows": rows}


def fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def paper_cells(table: dict, name: str) -> tuple[str, str]:
    v = table.get(paper_key(name))
    return (f"{v[0]:.2f}", f"{v[1]:.2f}") if v else ("", "")


def main_tables(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The paper-layout tables as {title: {"header": [...], "rows": [[...]]}}."""
    dense = [r for r in metrics["overall"] if r["stream"] == "dense"]
    fine = {"header": ["Method", "Acc (%)", "± s.e.", "#steps", "Paper Acc (%)", "Paper #steps", "Episodes"],
            "rows": []}
    coarse = {"header": ["Method", "Acc (%)", "#steps", "Paper Acc (%)", "Paper #steps", "Episodes"], "rows": []}
    for r in dense:
        pa, ps = paper_cells(M.PAPER_FINE, r["method"])
        fine["rows"].append([r["label"], fmt(r["accuracy"]), fmt(r.get("accuracy_se")), fmt(r["steps"]), pa, ps,
                             str(r["episodes"])])
        pa, ps = paper_cells(M.PAPER_COARSE, r["method"])
        coarse["rows"].append([r["label"], fmt(r["coarse_accuracy"]), fmt(r["coarse_steps"]), pa, ps,
                               str(r["episodes"])])
    tables = {"Fine-scale accuracy, 5 cm / 5°": fine, "Coarse-scale accuracy, 20 cm / 90°": coarse}
    pairs = metrics.get("dense_vs_sparse") or []
    if pairs:
        both = {"header": ["Data", "Method", "Acc (%)", "#steps", "Paper Acc (%)", "Paper #steps", "Starts",
                           "Sparse - dense (points, 95% interval)"], "rows": []}
        for stream in ("dense", "sparse"):
            for r in pairs:
                pa, ps = paper_cells(M.PAPER_FINE if stream == "dense" else M.PAPER_SPARSE, r["method"])
                d = r["sparse_minus_dense"]
                diff = (f"{d['difference']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]"
                        if stream == "sparse" and d else "")
                both["rows"].append([stream.capitalize(), r["label"], fmt(r[stream]["accuracy"]),
                                     fmt(r[stream]["steps"]), pa, ps, str(r["starts"]), diff])
        scenes = sorted({s for r in pairs for s in r["scenes"]})
        n = f"{len(scenes)} scene" + ("" if len(scenes) == 1 else "s")
        tables[f"Dense vs sparse basis stream, 5 cm / 5°, the same starts on both ({n})"] = both
    return tables


def start_distance_cell(d: StartDistance | None) -> str:
    """The test starts' distance from every well-localised cell, flagged when the stage had to relax it."""
    if d is None:
        return "n/a"
    return f"{d.used_m:g}" + (f" (relaxed from {d.requested_m:g})" if d.relaxed else "")


def scene_table(metrics: dict[str, Any], stream: str = "dense",
                start_distance: dict[str, StartDistance | None] | None = None) -> dict[str, Any]:
    """Accuracy and steps per scene and method; with ``start_distance`` (scene id -> the uncertainty stage's
    record) a column says how far from every well-localised cell the scene's test starts are."""
    rows = [r for r in metrics["per_scene"] if r["stream"] == stream]
    methods = sorted({r["method"] for r in rows}, key=method_order)
    scenes = sorted({r["scene"] for r in rows})
    header = ["Scene"] + (["Start distance (m)"] if start_distance is not None else [])
    header += [f"{label(m)} acc / #steps" for m in methods]
    table_rows = []
    for s in scenes:
        row = [s] + ([start_distance_cell(start_distance.get(s))] if start_distance is not None else [])
        for m in methods:
            hit = [r for r in rows if r["scene"] == s and r["method"] == m]
            row.append(f"{fmt(hit[0]['accuracy'], 1)} / {fmt(hit[0]['steps'], 1)}" if hit else "")
        table_rows.append(row)
    return {"header": header, "rows": table_rows}


def timing_table(metrics: dict[str, Any], run: dict[str, Any] | None) -> dict[str, Any]:
    header = ["Data", "Method", "Episodes", "CPU s / episode", "Wall s / episode", "CPU ms / frame",
              "Look-ahead queries / episode", "Mean actions (all episodes)"]
    rows = []
    for r in metrics["overall"]:
        rows.append([r["stream"], r["label"], str(r["episodes"]), fmt(r.get("cpu_s_per_episode"), 3),
                     fmt(r.get("wall_s_per_episode"), 3), fmt(r.get("cpu_ms_per_frame"), 1),
                     fmt(r.get("lookahead_per_episode"), 1), fmt(r.get("steps_all"), 1)])
    return {"header": header, "rows": rows}


def table_md(t: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(t["header"]) + " |", "|" + "---|" * len(t["header"])]
    lines += ["| " + " | ".join(r) + " |" for r in t["rows"]]
    return "\n".join(lines)


def table_html(t: dict[str, Any]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t["header"])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in t["rows"])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
