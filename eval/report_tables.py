"""The report's tables as {"header": [...], "rows": [[...]]} (paper layout under each stop rule, dense vs sparse,
per scene, outcomes, timing), their number formatting and their Markdown and HTML rendering."""

from __future__ import annotations

import html
import math
import re
from typing import Any

from aclkit.uncertainty_format import StartDistance
from eval import methods as M
from eval.report_results import is_sampled, label, method_order, paper_key


def outcome_table(metrics: dict[str, Any], rule: str | None = None) -> dict[str, Any]:
    """How the episodes ended, per stream x method; with ``rule`` a first column names the stop rule."""
    header = ["Data", "Method", "Success", "Stop rule fired on a wrong estimate", "Step limit",
              "Method stopped on a wrong estimate"]
    rows = [[r["stream"], r["label"], *(str(r["outcomes"][k]) for k in ("success", "stopped_wrong", "step_limit",
                                                                       "gave_up"))] for r in metrics["overall"]]
    if rule is not None:
        header, rows = header[:2] + ["Stop rule"] + header[2:], [row[:2] + [rule] + row[2:] for row in rows]
    return {"header": header, "rows": rows}


def fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def interval(ci: list[float] | None, digits: int = 1, sign: bool = False) -> str:
    if not ci:
        return "-"
    f = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f"[{f.format(ci[0])}, {f.format(ci[1])}]"


def paper_cells(table: dict, name: str) -> tuple[str, str]:
    """The paper's Acc and #steps beside a row: only beside a most-likely-action learned row (the paper's test
    script takes the most likely action), never beside the sampled one."""
    v = None if is_sampled(name) else table.get(paper_key(name))
    return (f"{v[0]:.2f}", f"{v[1]:.2f}") if v else ("", "")


def accuracy_table(by_rule: dict[str, dict[str, Any]], primary: str, differences: dict[str, Any] | None = None,
                   scale: str = "fine") -> dict[str, Any]:
    """The paper's Table 1 (``scale="fine"``, 5 cm / 5°) or 2 (``"coarse"``, 20 cm / 90°) on the dense stream:
    per method, Acc (%) with its 95 % interval (Wilson) and #steps under each stop rule of ``by_rule`` (rule ->
    metrics, ``primary`` first), each other rule's paired difference from the primary with its bootstrap
    interval (``differences``: ``report_metrics.rule_differences``), and the paper's numbers."""
    fine = scale == "fine"
    acc, ci, steps = ("accuracy", "accuracy_ci95", "steps") if fine else \
        ("coarse_accuracy", "coarse_accuracy_ci95", "coarse_steps")
    rules = [primary] + [r for r in by_rule if r != primary]
    rows = {rule: {r["method"]: r for r in m["overall"] if r["stream"] == "dense"} for rule, m in by_rule.items()}
    methods = sorted(set().union(*(set(v) for v in rows.values())), key=method_order)
    sub = ["Acc (%)", "95% CI", "#steps"]
    multi = len(rules) > 1
    header = ["Method"] + ([f"{rule}: {h}" for rule in rules for h in sub] if multi else list(sub))
    subheader = ["Method"] + sub * len(rules)
    groups = [["", 1]] + [[f"stop rule '{rule}'", len(sub)] for rule in rules]
    for other in rules[1:]:
        header.append(f"{other} − {primary} (points) [95% CI]")
        subheader.append(f"'{other}' − '{primary}' (points) [95% CI]")
    tail = ["Paper Acc (%)", "Paper #steps", "Episodes"]
    header, subheader = header + tail, subheader + tail
    groups.append(["", len(rules) - 1 + len(tail)])
    out_rows = []
    for m in methods:
        some = next(rows[rule][m] for rule in rules if m in rows[rule])
        row = [some["label"]]
        for rule in rules:
            r = rows[rule].get(m)
            row += [fmt(r[acc]), interval(r.get(ci)), fmt(r[steps])] if r else ["", "", ""]
        for other in rules[1:]:
            d = ((differences or {}).get(other) or {}).get(m)
            d = d and d["fine" if fine else "coarse"]
            row.append(f"{d['difference']:+.1f} {interval(d['ci95'], sign=True)}" if d else "")
        pa, ps = paper_cells(M.PAPER_FINE if fine else M.PAPER_COARSE, m)
        episodes = sorted({str(rows[rule][m]["episodes"]) for rule in rules if m in rows[rule]})
        out_rows.append(row + [pa, ps, " / ".join(episodes)])
    t = {"header": header, "rows": out_rows}
    if multi:
        t.update({"groups": groups, "subheader": subheader})
    return t


def main_tables(metrics: dict[str, Any], by_rule: dict[str, dict[str, Any]] | None = None,
                primary: str | None = None, differences: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """The paper-layout tables as {title: {"header": [...], "rows": [[...]]}}: fine, coarse (each under every
    stop rule of ``by_rule`` when given; ``metrics`` is the primary rule's) and dense vs sparse."""
    primary = primary or "this run"
    by_rule = by_rule or {primary: metrics}
    tables = {"Fine-scale accuracy, 5 cm / 5°": accuracy_table(by_rule, primary, differences, "fine"),
              "Coarse-scale accuracy, 20 cm / 90°": accuracy_table(by_rule, primary, differences, "coarse")}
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


CEILING_COLUMN = "Oracle ceiling (not a method) acc / #steps"


def ceiling_cell(c: dict[str, Any] | None) -> str:
    """A scene's oracle ceiling (``eval.oracle.scene_ceiling``) as "acc / #steps"; n/a when it has none."""
    if not c or "unavailable" in c:
        return "n/a"
    return f"{fmt(c['accuracy'], 1)} / {fmt(c['steps'], 1)}"


def scene_table(metrics: dict[str, Any], stream: str = "dense",
                start_distance: dict[str, StartDistance | None] | None = None,
                methods: list[str] | None = None, ceiling: dict[str, Any] | None = None) -> dict[str, Any]:
    """Accuracy and steps per scene and method (``methods``: those only); with ``start_distance`` (scene id ->
    the uncertainty stage's record) a column says how far from every well-localised cell the scene's test
    starts are; with ``ceiling`` (scene id -> ``eval.oracle.scene_ceiling``) a column gives the oracle's
    ceiling, beside the methods and never as one of them."""
    rows = [r for r in metrics["per_scene"] if r["stream"] == stream]
    methods = methods or sorted({r["method"] for r in rows}, key=method_order)
    scenes = sorted({r["scene"] for r in rows})
    header = ["Scene"] + (["Start distance (m)"] if start_distance is not None else [])
    header += [CEILING_COLUMN] if ceiling is not None else []
    header += [f"{label(m)} acc / #steps" for m in methods]
    table_rows = []
    for s in scenes:
        row = [s] + ([start_distance_cell(start_distance.get(s))] if start_distance is not None else [])
        row += [ceiling_cell(ceiling.get(s))] if ceiling is not None else []
        for m in methods:
            hit = [r for r in rows if r["scene"] == s and r["method"] == m]
            row.append(f"{fmt(hit[0]['accuracy'], 1)} / {fmt(hit[0]['steps'], 1)}" if hit else "")
        table_rows.append(row)
    return {"header": header, "rows": table_rows}


SCENE_TABLE_METHODS = 5  # methods per per-scene table: a table per group keeps each within a 1280 px page


def scene_tables(metrics: dict[str, Any], stream: str = "dense",
                 start_distance: dict[str, StartDistance | None] | None = None,
                 per_table: int = SCENE_TABLE_METHODS, ceiling: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """``scene_table`` split into tables of at most ``per_table`` methods each (every one with the scene,
    start-distance and ceiling columns), in method order."""
    methods = sorted({r["method"] for r in metrics["per_scene"] if r["stream"] == stream}, key=method_order)
    return [scene_table(metrics, stream, start_distance, methods[i:i + per_table], ceiling)
            for i in range(0, len(methods), per_table)] or [scene_table(metrics, stream, start_distance,
                                                                       ceiling=ceiling)]


def timing_table(metrics: dict[str, Any], run: dict[str, Any] | None) -> dict[str, Any]:
    header = ["Data", "Method", "Episodes", "CPU s / episode", "Wall s / episode", "CPU ms / frame",
              "Look-ahead queries / episode", "Mean actions (all episodes)"]
    rows = []
    for r in metrics["overall"]:
        rows.append([r["stream"], r["label"], str(r["episodes"]), fmt(r.get("cpu_s_per_episode"), 3),
                     fmt(r.get("wall_s_per_episode"), 3), fmt(r.get("cpu_ms_per_frame"), 1),
                     fmt(r.get("lookahead_per_episode"), 1), fmt(r.get("steps_all"), 1)])
    return {"header": header, "rows": rows}


NUMERIC = re.compile(r"^(?:[-+−\[]?\d|-$|$)")  # a number, an interval, '-' (none) or empty: right-aligned in HTML


def table_md(t: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(t["header"]) + " |", "|" + "---|" * len(t["header"])]
    lines += ["| " + " | ".join(r) + " |" for r in t["rows"]]
    return "\n".join(lines)


def table_html(t: dict[str, Any]) -> str:
    """A table; with ``groups`` ([label, span], ...) and ``subheader`` a two-row head (a stop rule over its
    columns) instead of the flat ``header`` the Markdown uses."""
    head = ""
    if t.get("groups"):
        head += "<tr>" + "".join(f"<th colspan='{span}'>{html.escape(g)}</th>" if g else
                                 f"<th colspan='{span}' class='blank'></th>" for g, span in t["groups"]) + "</tr>"
    text = {i for i, c in enumerate(t["rows"][0] if t["rows"] else []) if not NUMERIC.match(c)}  # left-aligned
    head += "<tr>" + "".join(f"<th class='t'>{html.escape(h)}</th>" if i in text else f"<th>{html.escape(h)}</th>"
                             for i, h in enumerate(t.get("subheader") or t["header"])) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" if NUMERIC.match(c) else
                                    f"<td class='t'>{html.escape(c)}</td>" for c in r) + "</tr>" for r in t["rows"])
    return f"<table><thead>{head}</thead><tbody>{body}</tbody></table>"
