"""The evaluation report: a self-contained HTML page, its Markdown twin and machine-readable metrics.

``write_report(out)`` reads ``out/results/`` (``eval.protocol``) and writes::

    report.html       self-contained: every picture base64-embedded, no external file or script
    report.md         the same content; pictures in figures/
    metrics.json      every number of the report (tables, curves, per-scene, timings, settings)
    metrics.csv       one row per stream x method (overall)
    per_scene.csv     one row per stream x method x scene
    curve.csv         accuracy at every maximum step length, per stream x method
    figures/*.png

Tables follow the paper's layout (Acc (%) and #steps, #steps averaged over
the successful episodes), with the paper's ACL-synthetic numbers beside ours
for shape. Pictures: the accuracy against the maximum step length, per
scene the trajectories of example episodes on the U_cd map (start, path
coloured by time, end green on success and red on failure), first-person
frames of an example episode and the scene's uncertainty maps.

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
from eval.report_findings import cost_lines, diagnostics, gap_lines, missing_methods, settings_summary
from eval.report_metrics import compute_metrics
from eval.report_plots import Figure, curve_figure, frames_figure, stream_curve_figure, trajectory_figure
from eval.report_results import load_results
from eval.report_tables import main_tables, outcome_table, scene_table, table_html, table_md, timing_table

log = logging.getLogger("aclkit.eval")

LOOKAHEAD_NOTE = ("The Camera-descent baselines 'try' each action by perceiving at the pose it would reach from "
                  "the agent's true pose (the renderer, or in cached mode the scene's pose lattice, used as a "
                  "look-ahead), as the paper's code does. A real robot could not do this: these two rows are an "
                  "optimistic reference, not a deployable method.")

CSS = """
body { font-family: -apple-system, 'DejaVu Sans', Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; line-height: 1.45; padding: 0 1em; }
table { border-collapse: collapse; margin: 0.6em 0 1.4em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.3em 0; }
figure { margin: 0.8em 0 1.6em; } figcaption { font-size: 0.9em; color: #555; }
.note { background: #fff8e1; border-left: 4px solid #f0b400; padding: 0.5em 1em; }
code { background: #f4f4f4; padding: 0 0.25em; }
"""


# Counts the pictures that decoded, so a headless browser can check the page rendered (tests/test_eval_report.py).
CHECK_SCRIPT = """<script>
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-images', ok + '/' + imgs.length);
  document.body.setAttribute('data-tables', String(document.getElementsByTagName('table').length));
});
</script>"""


def _write_csv(path: Path, rows: list[dict[str, Any]], fields: list[str]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    fileio.write_text(path, buf.getvalue())


def write_report(out: Path, title: str = "Active camera localisation: evaluation", frames: bool = True,
                 notes: list[str] | None = None) -> dict[str, Path]:
    """Write the report files into ``out`` from ``out/results``; returns their paths."""
    from aclkit.uncertainty_format import read_camera_driven, read_start_distance

    out = Path(out)
    res = load_results(out / "results")
    if not res.episodes:
        raise FormatError(out / "results", "no results files: run the evaluation first")
    run = fileio.read_json(out / "run.json") if (out / "run.json").is_file() else None
    max_steps = max(int(h.get("protocol", {}).get("max_steps", 100)) for h in res.headers)
    metrics = compute_metrics(res, max_steps)
    tables = main_tables(metrics)
    figures: list[Figure] = [Figure("curve", "Accuracy against the maximum step length (dense basis stream).",
                                    curve_figure(metrics))]
    sparse_png = stream_curve_figure(metrics)
    if sparse_png:
        figures.append(Figure("curve-dense-sparse", "Accuracy against the maximum step length: dense (solid) and "
                                                    "sparse (dashed) basis stream, the same starts on both.",
                                  sparse_png))
    scene_figs: dict[str, list[Figure]] = {}
    dense_methods = res.methods("dense")
    frame_method = next((m for m in dense_methods if M.is_learned(m)), None) or \
        next((m for m in ("camera-descent-t1", "scene-descent") if m in dense_methods), None)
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

    missing = missing_methods(dense_methods)
    mode_note = []
    if res.headers[0].get("protocol", {}).get("mode") == "cached":
        mode_note.append(
            "Perception mode 'cached': every true pose is snapped to the scene's pose lattice (the uncertainty "
            "stage's nodes and 12 headings) and gets that lattice frame's relocaliser result and camera "
            "uncertainty, its error carried to the true pose. With 25 cm nodes a 20 cm forward step stays on the "
            "same lattice entry about a quarter of the time, so the look-ahead of the descent baselines and the "
            "stop rule see coarser changes than live perception would; `--mode live` renders, localises and "
            "runs ICP at every pose instead (about 0.1-0.4 s per frame here).")
    all_notes = [LOOKAHEAD_NOTE] + mode_note + list(notes or []) + missing
    gap = gap_lines(metrics) + diagnostics(res, metrics)
    fig_dir = out / "figures"
    for f in figures + [f for fs in scene_figs.values() for f in fs]:
        with fileio.atomic_path(fig_dir / f"{f.name}.png") as tmp:
            tmp.write_bytes(f.png)

    per_scene = scene_table(metrics, start_distance={
        scene: read_start_distance(d) if d is not None and d.is_dir() else None for scene, d in
        ((scene, res.scene_dirs.get(scene)) for scene in res.scenes)})
    timing = timing_table(metrics, run)
    modes = outcome_table(metrics)
    settings = res.headers[0].get("protocol", {})
    run_lines = cost_lines(metrics, run)
    summary_md, summary_html = settings_summary(settings, res)

    md = [f"# {title}", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}.", "", summary_md, ""]
    for note in all_notes:
        md += [f"> {note}", ""]
    md += ["## Where we stand against the paper", ""] + [f"- {g}" for g in gap] + [""]
    for name, t in tables.items():
        md += [f"## {name}", "", table_md(t), ""]
    md += ["## Accuracy against the maximum step length", ""]
    for f in figures:
        md += [f"![{f.name}](figures/{f.name}.png)", "", f"*{f.caption}*", ""]
    md += ["## How the episodes ended (5 cm / 5°)", "", table_md(modes), ""]
    md += ["## Per scene (5 cm / 5°: accuracy % / #steps)", "", table_md(per_scene), ""]
    md += ["## Cost", ""] + run_lines + ["", table_md(timing), ""]
    for scene, figs in scene_figs.items():
        md += [f"## {scene}", ""]
        for f in figs:
            md += [f"![{f.name}](figures/{f.name}.png)", "", f"*{f.caption}*", ""]

    def img(f: Figure) -> str:
        b64 = base64.b64encode(f.png).decode("ascii")
        return (f'<figure><img alt="{html.escape(f.name)}" src="data:image/png;base64,{b64}">'
                f"<figcaption>{html.escape(f.caption)}</figcaption></figure>")

    h = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
         f"<style>{CSS}</style></head><body>", f"<h1>{html.escape(title)}</h1>",
         f"<p>Generated {time.strftime('%Y-%m-%d %H:%M:%S')}.</p>", summary_html]
    h += [f"<p class='note'>{html.escape(n)}</p>" for n in all_notes]
    h += ["<h2>Where we stand against the paper</h2><ul>"] + [f"<li>{html.escape(g)}</li>" for g in gap] + ["</ul>"]
    for name, t in tables.items():
        h += [f"<h2>{html.escape(name)}</h2>", table_html(t)]
    h += ["<h2>Accuracy against the maximum step length</h2>"] + [img(f) for f in figures]
    h += ["<h2>How the episodes ended (5 cm / 5°)</h2>", table_html(modes)]
    h += ["<h2>Per scene (5 cm / 5°: accuracy % / #steps)</h2>", table_html(per_scene)]
    h += ["<h2>Cost</h2>"] + [f"<p>{html.escape(x)}</p>" for x in run_lines] + [table_html(timing)]
    for scene, figs in scene_figs.items():
        h += [f"<h2>{html.escape(scene)}</h2>"] + [img(f) for f in figs]
    h += [CHECK_SCRIPT, "</body></html>"]

    paths = {"html": out / "report.html", "md": out / "report.md", "metrics": out / "metrics.json",
             "csv": out / "metrics.csv", "per_scene_csv": out / "per_scene.csv", "curve_csv": out / "curve.csv"}
    fileio.write_text(paths["html"], "\n".join(h))
    fileio.write_text(paths["md"], "\n".join(md))
    fileio.write_json(paths["metrics"], {"tables": tables, "per_scene_table": per_scene, "timing_table": timing,
                                         "outcome_table": modes,
                                         "gap": gap, "notes": all_notes, "run": run, "protocol": settings,
                                         **metrics})
    fields = ["stream", "method", "label", "episodes", "accuracy", "accuracy_se", "steps", "coarse_accuracy",
              "coarse_steps", "steps_all", "cpu_s_per_episode", "wall_s_per_episode", "cpu_ms_per_frame",
              "lookahead_per_episode"]
    _write_csv(paths["csv"], metrics["overall"], fields)
    _write_csv(paths["per_scene_csv"], metrics["per_scene"], ["stream", "method", "scene"] + fields[3:])
    curve_rows = [{"stream": c["stream"], "method": c["method"], "limit": L, "accuracy": a, "coarse_accuracy": ca}
                  for c in metrics["curves"] for L, a, ca in zip(c["limit"], c["accuracy"], c["coarse_accuracy"])]
    _write_csv(paths["curve_csv"], curve_rows, ["stream", "method", "limit", "accuracy", "coarse_accuracy"])
    return paths
