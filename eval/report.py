"""The evaluation report: a self-contained HTML page, its Markdown twin and machine-readable metrics.

``write_report(out)`` reads ``out/results/`` (``eval.protocol``), or, when several stop rules ran, each
rule's folder ``out/<rule>/results/`` (``eval.cli --stop-rule ambiguity,paper``), and writes::

    report.html       self-contained: every picture base64-embedded, no external file or script
    report.md         the same content; pictures in figures/
    metrics.json      every number of the report (tables, curves, per-scene, timings, settings; per rule), and
                      the oracle ceiling (``eval.oracle``: not a method; its answers cached in oracle_ceiling.json)
    metrics.csv       one row per stop rule x stream x method (overall)
    per_scene.csv     one row per stop rule x stream x method x scene
    curve.csv         accuracy at every maximum step length, per stop rule x stream x method
    figures/*.png

It reads like a paper's results section: Table 1 (5 cm / 5°: Acc (%) with its 95 % interval and #steps,
#steps averaged over the successful episodes, under each stop rule side by side with their paired
difference, the paper's ACL-synthetic numbers beside ours for shape), Figure 1 (the accuracy against the
maximum step length), Table 2 (20 cm / 90°), the gap to the paper and the dense-vs-sparse table; then the
diagnostics in their own sections (how episodes ended, behaviour, per scene, cost, protocol notes) and the
example episodes per scene (trajectories on the U_cd map, first-person frames, the uncertainty maps). With
several rules, the diagnostics and pictures are the primary rule's (the default rule when it ran); each
rule's folder holds its own full report.

This module assembles and writes the files; the parts live beside it:
``report_results`` (loading), ``report_metrics`` (the numbers),
``report_tables``, ``report_findings`` (the sentences) and ``report_plots``.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import logging
import time
from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from eval import methods as M
from eval.oracle import ceiling_line, results_ceilings
from eval.report_findings import cost_lines, diagnostics, gap_lines, missing_methods, settings_summary
from eval.mode_agreement import agreement_table, read_agreement
from eval.report_metrics import compute_metrics, rule_differences
from eval.report_plots import Figure, curve_figure, frames_figure, stream_curve_figure, trajectory_figure
from eval.report_results import Results, default_stop_rule, load_results
from eval.report_tables import main_tables, outcome_table, scene_tables, table_html, table_md, timing_table

log = logging.getLogger("aclkit.eval")

LOOKAHEAD_NOTE = ("The Camera-descent baselines 'try' each action by perceiving at the pose it would reach from "
                  "the agent's true pose, with the action's motion noise and the collision test (the renderer, "
                  "relocaliser and ICP, or in cached mode the scene's pose lattice, used as a look-ahead; a blocked "
                  "step is never taken while a turn is free), as the paper's code does. Apart from the sensors "
                  "simulated at the agent's pose (the Markov baselines' depth scan), this look-ahead is the only "
                  "place where a method reads the true pose. A real robot could not do this: these two "
                  "rows are an optimistic reference, not a deployable method.")

CSS = """
body { font-family: -apple-system, 'DejaVu Sans', Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; line-height: 1.45; padding: 0 1em; }
p, li, figcaption { overflow-wrap: break-word; }
h2 { margin-top: 2em; border-bottom: 1px solid #ddd; } h3 { margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.6em 0 0.6em; font-size: 0.92em; max-width: 100%; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; overflow-wrap: break-word; }
th { background: #f0f0f0; } td:first-child, th:first-child, td.t, th.t { text-align: left; }
th.blank { background: none; border-top: none; border-left: none; border-right: none; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; margin: 0.3em 0; }
figure { margin: 0.8em 0 1.6em; } figcaption { font-size: 0.9em; color: #555; }
.caption { font-size: 0.88em; color: #444; margin: 0.2em 0 1.4em; }
.note { background: #fff8e1; border-left: 4px solid #f0b400; padding: 0.5em 1em; }
code { background: #f4f4f4; padding: 0 0.25em; }
"""


# Counts the pictures that decoded and measures the page's width, so a headless browser can check that the page
# rendered and needs no horizontal scrolling (tests/test_eval_report.py).
CHECK_SCRIPT = """<script>
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-images', ok + '/' + imgs.length);
  document.body.setAttribute('data-tables', String(document.getElementsByTagName('table').length));
  document.body.setAttribute('data-scroll-width', String(document.documentElement.scrollWidth));
  document.body.setAttribute('data-client-width', String(document.documentElement.clientWidth));
});
</script>"""

AGREEMENT_NOTE = ("The same methods, starts and seeds in cached perception (poses snap to the pose lattice, "
                  "perception is looked up) and live (each pose rendered, localised and registered); the difference "
                  "is paired over those starts with a bootstrap 95% interval. 'agree': the interval holds 0, so the "
                  "cached number of that method stands for the live one at this sample size.")
TABLE_NOTE = ("Acc: the share of episodes whose final estimate is within the thresholds; 95% CI: its Wilson score "
              "interval over the episodes; #steps: the actions of the successful episodes, averaged (the paper's). "
              "Learned rows: the policy's most likely action first (the headline row, as the paper's test script "
              "acts), then its actions sampled from the policy's distribution; the paper's numbers stand beside "
              "the first only.")


def _write_csv(path: Path, rows: list[dict[str, Any]], fields: list[str]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    fileio.write_text(path, buf.getvalue())


def rule_folders(out: Path) -> dict[str, Path]:
    """The evaluation folders of ``out`` by stop rule, the primary first: ``out`` itself when it holds
    ``results/`` (one rule), else each ``out/<rule>/`` with a ``results/`` folder (``eval.cli`` with several
    rules), in the order of that run's ``out/run.json`` (else the default rule first)."""
    from policy.agent.env import STOP_RULES

    out = Path(out)
    if (out / "results").is_dir():
        return {load_results(out / "results").stop_rule: out}
    found = {rule: out / rule for rule in STOP_RULES if (out / rule / "results").is_dir()}
    record = fileio.read_json(out / "run.json") if (out / "run.json").is_file() else {}
    order = list(record.get("stop_rules") or []) if isinstance(record, dict) else []  # as the run gave them
    return dict(sorted(found.items(), key=lambda kv: (kv[0] not in order, order.index(kv[0]) if kv[0] in order
                                                      else 0, kv[0] != default_stop_rule())))


def _max_steps(res: Results) -> int:
    return max(int(h.get("protocol", {}).get("max_steps", 100)) for h in res.headers)


def _scene_figures(res: Results, frames: bool) -> dict[str, list[Figure]]:
    from aclkit.uncertainty_format import read_camera_driven

    dense_methods = res.methods("dense")
    frame_method = next((m for m in dense_methods if M.is_learned(m)), None) or \
        next((m for m in ("camera-descent-t1", "scene-descent") if m in dense_methods), None)
    scene_figs: dict[str, list[Figure]] = {}
    for scene in res.scenes:
        d = res.scene_dirs.get(scene)
        figs = []
        if d is not None and d.is_dir():
            try:
                u, tmap = read_camera_driven(d)
                if dense_methods:
                    figs.append(Figure(f"trajectories-{scene}", f"{scene}: example trajectories on the U_cd map.",
                                       trajectory_figure(res, scene, u, tmap)))
            except FormatError as e:
                log.warning("%s: no U_cd map for the trajectory picture (%s)", scene, e)
            if frames and frame_method:
                try:
                    png = frames_figure(res, scene, d, frame_method)
                    if png:
                        figs.append(Figure(f"frames-{scene}", f"{scene}: first-person frames of an example episode.",
                                           png))
                except (FormatError, OSError, RuntimeError) as e:
                    log.warning("%s: no example frames (%s)", scene, e)
            for pic, cap in (("camera_driven.png", "camera-driven uncertainty U_cd"),
                             ("world_driven.png", "world-driven uncertainty U_wd"),
                             ("agreement.png", "U_cd and U_wd side by side and their agreement")):
                p = d / "uncertainty" / pic
                if p.is_file():
                    figs.append(Figure(f"{Path(pic).stem}-{scene}", f"{scene}: {cap} (from the uncertainty stage).",
                                       p.read_bytes()))
        scene_figs[scene] = figs
    return scene_figs


def _mode_note(res: Results) -> list[str]:
    if res.headers[0].get("protocol", {}).get("mode") != "cached":
        return []
    return ["Perception mode 'cached': every true pose is snapped to the scene's pose lattice (the uncertainty "
            "stage's nodes and 12 headings) and gets that lattice frame's relocaliser result and camera "
            "uncertainty, its error carried to the true pose. With 25 cm nodes a 20 cm forward step stays on the "
            "same lattice entry about a quarter of the time, so the look-ahead of the descent baselines and the "
            "stop rule see coarser changes than live perception would; `--mode live` renders, localises and "
            "runs ICP at every pose instead (about 0.1-0.4 s per frame here)."]


def _other_rule_lines(rule: str, metrics: dict[str, Any]) -> list[str]:
    """The headline sentences of another stop rule's results (its stop precision, the learned row's rank)."""
    keep = ("Shape: the learned", "The camera-uncertainty stop")
    return [f"Under stop rule '{rule}': {g}" for g in gap_lines(metrics) if g.startswith(keep)]


def write_report(out: Path, title: str = "Active camera localisation: evaluation", frames: bool = True,
                 notes: list[str] | None = None, rules: dict[str, Path] | None = None) -> dict[str, Path]:
    """Write the report files into ``out``; returns their paths.

    ``rules``: stop rule -> its evaluation folder (holding ``results/``), the primary first; default
    ``rule_folders(out)``. With several, Table 1 and 2 set the rules side by side with their paired difference.
    """
    from aclkit.uncertainty_format import read_start_distance

    out = Path(out)
    folders = dict(rules) if rules else rule_folders(out)
    by_res = {rule: load_results(Path(folder) / "results") for rule, folder in folders.items()}
    if not folders or not all(r.episodes for r in by_res.values()):
        raise FormatError(out / "results", "no results files: run the evaluation first")
    for rule, r in by_res.items():
        if r.stop_rule != rule:
            raise FormatError(Path(folders[rule]) / "results", f"holds results of stop rule {r.stop_rule!r}, "
                                                               f"not {rule!r}")
    primary = next(iter(folders))
    multi = len(folders) > 1
    res = by_res[primary]
    runs = {rule: fileio.read_json(Path(f) / "run.json") if (Path(f) / "run.json").is_file() else None
            for rule, f in folders.items()}
    by_metrics = {rule: compute_metrics(r, _max_steps(r)) for rule, r in by_res.items()}
    metrics = by_metrics[primary]
    differences = rule_differences(by_res, primary) if multi else {}
    tables = main_tables(metrics, by_metrics, primary, differences)
    tag = (lambda rule: f", stop rule '{rule}'") if multi else (lambda rule: "")
    curves = [Figure("curve" if rule == primary else f"curve-{rule}",
                     f"Accuracy against the maximum step length, dense basis stream{tag(rule)}.",
                     curve_figure(m)) for rule, m in by_metrics.items()]
    sparse_png = stream_curve_figure(metrics)
    sparse_fig = [Figure("curve-dense-sparse", "Accuracy against the maximum step length: dense (solid) and sparse "
                                               "(dashed) basis stream, the same starts on both.", sparse_png)
                  ] if sparse_png else []
    scene_figs = _scene_figures(res, frames)
    fig_dir = out / "figures"
    for f in curves + sparse_fig + [f for fs in scene_figs.values() for f in fs]:
        with fileio.atomic_path(fig_dir / f"{f.name}.png") as tmp:
            tmp.write_bytes(f.png)

    # The ceiling of any policy on these starts (the primary rule's; not a method: eval/oracle.py), cached
    # beside the report so that rewriting the report does not search again.
    ceiling = results_ceilings(res, cache=out / "oracle_ceiling.json")
    settings = res.headers[0].get("protocol", {})
    summary_text, _ = settings_summary(settings, res)
    if multi:
        others = ", ".join(f"'{r}'" for r in folders if r != primary)
        summary_text += (f" Stop rules: '{primary}' (primary: the diagnostics and pictures below are its) and "
                         f"{others}, over the same starts and seeds; each rule's full report is in its folder ("
                         + ", ".join(f"{r}/report.html" for r in folders) + ").")
    else:
        summary_text += f" Stop rule '{primary}'."
    warnings = list(notes or []) + missing_methods(res.methods("dense"))
    gap = gap_lines(metrics) + [x for rule, m in by_metrics.items() if rule != primary
                                for x in _other_rule_lines(rule, m)]
    table_notes = [TABLE_NOTE, LOOKAHEAD_NOTE]
    if multi:
        table_notes.insert(1, "The differences are paired: each method ran the same starts with the same seeds "
                              "under each rule, so only the stop decision differs; their 95% intervals come from a "
                              "bootstrap over those starts.")
    titles = list(tables)
    blocks: list[tuple] = [("h1", title), ("p", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}."),
                           ("p", summary_text)] + [("note", n) for n in warnings]
    blocks += [("h2", "Results"), ("h3", f"Table 1. {titles[0]}"), ("table", tables[titles[0]])]
    blocks += [("caption", n) for n in table_notes]
    blocks += [("caption", ceiling_line(ceiling, _max_steps(res)))]
    blocks += [("h3", "Figure 1. Accuracy against the maximum step length")] + [("fig", f) for f in curves]
    blocks += [("h3", f"Table 2. {titles[1]}"), ("table", tables[titles[1]])]
    blocks += [("h3", "Where we stand against the paper"), ("ul", gap)]
    if len(titles) > 2:
        blocks += [("h3", f"Table 3. {titles[2]}"), ("table", tables[titles[2]])] + [("fig", f) for f in sparse_fig]
    agreement = read_agreement(Path(folders[primary]))
    if agreement is not None:
        blocks += [("h3", f"Live against cached perception (stop rule '{agreement['stop_rule']}')"),
                   ("table", agreement_table(agreement)), ("caption", AGREEMENT_NOTE)]

    per_scene = scene_tables(metrics, start_distance={
        scene: read_start_distance(d) if d is not None and d.is_dir() else None for scene, d in
        ((scene, res.scene_dirs.get(scene)) for scene in res.scenes)}, ceiling=ceiling["scenes"])
    outcomes = {"header": [], "rows": []}
    for rule, m in by_metrics.items():
        t = outcome_table(m, rule if multi else None)
        outcomes = {"header": t["header"], "rows": outcomes["rows"] + t["rows"]}
    blocks += [("h2", "Diagnostics"), ("h3", "How the episodes ended (5 cm / 5°)"), ("table", outcomes),
               ("h3", "Behaviour"), ("ul", diagnostics(res, metrics)),
               ("h3", "Per scene (5 cm / 5°: accuracy % / #steps)")] + [("table", t) for t in per_scene]
    blocks += [("h3", "Cost")]
    timing = timing_table(metrics, runs[primary])
    for rule, m in by_metrics.items():
        blocks += [("p", (f"Stop rule '{rule}': " if multi else "") + line) for line in cost_lines(m, runs[rule])]
    blocks += [("table", timing), ("h3", "Protocol notes")] + [("p", n) for n in _mode_note(res)]
    blocks += [("p", "Success is judged on the method's final estimate; the step limit applies to every method "
                     "alike, and no method sees it (so one run gives the outcome under every smaller limit, "
                     "Figure 1).")]
    blocks += [("h2", "Example episodes")]
    for scene, figs in scene_figs.items():
        blocks += [("h3", scene)] + [("fig", f) for f in figs]

    paths = {"html": out / "report.html", "md": out / "report.md", "metrics": out / "metrics.json",
             "csv": out / "metrics.csv", "per_scene_csv": out / "per_scene.csv", "curve_csv": out / "curve.csv"}
    fileio.write_text(paths["html"], render_html(blocks, title))
    fileio.write_text(paths["md"], render_md(blocks))
    extra = {"stop_rules": list(folders), "primary_stop_rule": primary}
    if multi:
        extra.update({"by_rule": by_metrics, "rule_differences": differences})
    fileio.write_json(paths["metrics"], {"tables": tables, "per_scene_table": per_scene, "timing_table": timing,
                                         "outcome_table": outcomes, "gap": gap, "notes": table_notes + warnings,
                                         "run": runs[primary], "protocol": settings,
                                         "oracle_ceiling": ceiling, **extra, **metrics})
    if agreement is not None:
        extra["live_vs_cached"] = agreement
    _write_metric_csvs(paths, by_metrics)
    return paths


def _write_metric_csvs(paths: dict[str, Path], by_metrics: dict[str, dict[str, Any]]) -> None:
    fields = ["stop_rule", "stream", "method", "label", "episodes", "accuracy", "accuracy_se", "steps",
              "coarse_accuracy", "coarse_steps", "steps_all", "cpu_s_per_episode", "wall_s_per_episode",
              "cpu_ms_per_frame", "lookahead_per_episode"]
    tagged = {k: [{"stop_rule": rule, **r} for rule, m in by_metrics.items() for r in m[k]]
              for k in ("overall", "per_scene", "curves")}
    _write_csv(paths["csv"], tagged["overall"], fields)
    _write_csv(paths["per_scene_csv"], tagged["per_scene"], ["stop_rule", "stream", "method", "scene"] + fields[4:])
    curve_rows = [{"stop_rule": c["stop_rule"], "stream": c["stream"], "method": c["method"], "limit": L,
                   "accuracy": a, "coarse_accuracy": ca}
                  for c in tagged["curves"] for L, a, ca in zip(c["limit"], c["accuracy"], c["coarse_accuracy"])]
    _write_csv(paths["curve_csv"], curve_rows, ["stop_rule", "stream", "method", "limit", "accuracy",
                                                "coarse_accuracy"])


def render_md(blocks: list[tuple]) -> str:
    """The report's blocks as Markdown (pictures linked from figures/)."""
    md: list[str] = []
    for kind, *args in blocks:
        if kind in ("h1", "h2", "h3"):
            md += ["#" * int(kind[1]) + " " + args[0], ""]
        elif kind == "p":
            md += [args[0], ""]
        elif kind == "note":
            md += [f"> {args[0]}", ""]
        elif kind == "caption":
            md += [f"*{args[0]}*", ""]
        elif kind == "ul":
            md += [f"- {x}" for x in args[0]] + [""]
        elif kind == "table":
            md += [table_md(args[0]), ""]
        elif kind == "fig":
            f = args[0]
            md += [f"![{f.name}](figures/{f.name}.png)", "", f"*{f.caption}*", ""]
    return "\n".join(md)


def render_html(blocks: list[tuple], title: str) -> str:
    """The report's blocks as one self-contained HTML page (pictures embedded)."""
    h = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
         f"<meta name='viewport' content='width=device-width, initial-scale=1'><title>{html.escape(title)}</title>"
         f"<style>{CSS}</style></head><body>"]
    for kind, *args in blocks:
        if kind in ("h1", "h2", "h3"):
            h.append(f"<{kind}>{html.escape(args[0])}</{kind}>")
        elif kind == "p":
            h.append(f"<p>{html.escape(args[0])}</p>")
        elif kind == "note":
            h.append(f"<p class='note'>{html.escape(args[0])}</p>")
        elif kind == "caption":
            h.append(f"<p class='caption'>{html.escape(args[0])}</p>")
        elif kind == "ul":
            h.append("<ul>" + "".join(f"<li>{html.escape(x)}</li>" for x in args[0]) + "</ul>")
        elif kind == "table":
            h.append(table_html(args[0]))
        elif kind == "fig":
            f = args[0]
            b64 = base64.b64encode(f.png).decode("ascii")
            h.append(f'<figure><img alt="{html.escape(f.name)}" src="data:image/png;base64,{b64}">'
                     f"<figcaption>{html.escape(f.caption)}</figcaption></figure>")
    h += [CHECK_SCRIPT, "</body></html>"]
    return "\n".join(h)
