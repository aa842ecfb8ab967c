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
"""

from __future__ import annotations

import base64
import csv
import html
import io
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.fileio import FormatError
from eval import methods as M
from eval.episodes import Episode, accuracy_curve, paired_difference, read_results, summarise

log = logging.getLogger("aclkit.eval")

EXAMPLE_STARTS = 4  # episodes drawn per method and scene in the trajectory pictures
LOOKAHEAD_NOTE = ("The Camera-descent baselines 'try' each action by perceiving at the pose it would reach from "
                  "the agent's true pose (the renderer, or in cached mode the scene's pose lattice, used as a "
                  "look-ahead), as the paper's code does. A real robot could not do this: these two rows are an "
                  "optimistic reference, not a deployable method.")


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


# ---------------------------------------------------------------------- metrics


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
    """The best learned policy against the best baseline on the dense stream, paired over their common starts."""
    dense = [r for r in overall if r["stream"] == "dense" and r["accuracy"] is not None]
    learned = [r for r in dense if M.is_learned(r["method"])]
    baselines = [r for r in dense if not M.is_learned(r["method"])]
    if not learned or not baselines:
        return None
    a = max(learned, key=lambda r: r["accuracy"])["method"]
    b = max(baselines, key=lambda r: r["accuracy"])["method"]
    paired = paired_difference(res.episodes[("dense", a)], res.episodes[("dense", b)])
    return {"learned": a, "baseline": b, **paired} if paired else None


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


def outcome_table(metrics: dict[str, Any]) -> dict[str, Any]:
    header = ["Data", "Method", "Success", "Stop rule fired on a wrong estimate", "Step limit",
              "Method stopped on a wrong estimate"]
    rows = [[r["stream"], r["label"], *(str(r["outcomes"][k]) for k in ("success", "stopped_wrong", "step_limit",
                                                                       "gave_up"))] for r in metrics["overall"]]
    return {"header": header, "rows": rows}


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def _paper(table: dict, name: str) -> tuple[str, str]:
    v = table.get(paper_key(name))
    return (f"{v[0]:.2f}", f"{v[1]:.2f}") if v else ("", "")


def main_tables(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The paper-layout tables as {title: {"header": [...], "rows": [[...]]}}."""
    dense = [r for r in metrics["overall"] if r["stream"] == "dense"]
    fine = {"header": ["Method", "Acc (%)", "± s.e.", "#steps", "Paper Acc (%)", "Paper #steps", "Episodes"],
            "rows": []}
    coarse = {"header": ["Method", "Acc (%)", "#steps", "Paper Acc (%)", "Paper #steps", "Episodes"], "rows": []}
    for r in dense:
        pa, ps = _paper(M.PAPER_FINE, r["method"])
        fine["rows"].append([r["label"], _fmt(r["accuracy"]), _fmt(r.get("accuracy_se")), _fmt(r["steps"]), pa, ps,
                             str(r["episodes"])])
        pa, ps = _paper(M.PAPER_COARSE, r["method"])
        coarse["rows"].append([r["label"], _fmt(r["coarse_accuracy"]), _fmt(r["coarse_steps"]), pa, ps,
                               str(r["episodes"])])
    tables = {"Fine-scale accuracy, 5 cm / 5°": fine, "Coarse-scale accuracy, 20 cm / 90°": coarse}
    pairs = metrics.get("dense_vs_sparse") or []
    if pairs:
        both = {"header": ["Data", "Method", "Acc (%)", "#steps", "Paper Acc (%)", "Paper #steps", "Starts",
                           "Sparse - dense (points, 95% interval)"], "rows": []}
        for stream in ("dense", "sparse"):
            for r in pairs:
                pa, ps = _paper(M.PAPER_FINE if stream == "dense" else M.PAPER_SPARSE, r["method"])
                d = r["sparse_minus_dense"]
                diff = (f"{d['difference']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]"
                        if stream == "sparse" and d else "")
                both["rows"].append([stream.capitalize(), r["label"], _fmt(r[stream]["accuracy"]),
                                     _fmt(r[stream]["steps"]), pa, ps, str(r["starts"]), diff])
        scenes = sorted({s for r in pairs for s in r["scenes"]})
        n = f"{len(scenes)} scene" + ("" if len(scenes) == 1 else "s")
        tables[f"Dense vs sparse basis stream, 5 cm / 5°, the same starts on both ({n})"] = both
    return tables


def scene_table(metrics: dict[str, Any], stream: str = "dense") -> dict[str, Any]:
    rows = [r for r in metrics["per_scene"] if r["stream"] == stream]
    methods = sorted({r["method"] for r in rows}, key=method_order)
    scenes = sorted({r["scene"] for r in rows})
    header = ["Scene"] + [f"{label(m)} acc / #steps" for m in methods]
    table_rows = []
    for s in scenes:
        row = [s]
        for m in methods:
            hit = [r for r in rows if r["scene"] == s and r["method"] == m]
            row.append(f"{_fmt(hit[0]['accuracy'], 1)} / {_fmt(hit[0]['steps'], 1)}" if hit else "")
        table_rows.append(row)
    return {"header": header, "rows": table_rows}


def timing_table(metrics: dict[str, Any], run: dict[str, Any] | None) -> dict[str, Any]:
    header = ["Data", "Method", "Episodes", "CPU s / episode", "Wall s / episode", "CPU ms / frame",
              "Look-ahead queries / episode", "Mean actions (all episodes)"]
    rows = []
    for r in metrics["overall"]:
        rows.append([r["stream"], r["label"], str(r["episodes"]), _fmt(r.get("cpu_s_per_episode"), 3),
                     _fmt(r.get("wall_s_per_episode"), 3), _fmt(r.get("cpu_ms_per_frame"), 1),
                     _fmt(r.get("lookahead_per_episode"), 1), _fmt(r.get("steps_all"), 1)])
    return {"header": header, "rows": rows}


def cost_lines(metrics: dict[str, Any], run: dict[str, Any] | None) -> list[str]:
    """What the results cost in all, summed over their episodes (so incremental runs add up), and the runs."""
    lines = []
    for stream in sorted({r["stream"] for r in metrics["overall"]}):
        rows = [r for r in metrics["overall"] if r["stream"] == stream and r.get("cpu_s_per_episode") is not None]
        n_scenes = len({r["scene"] for r in metrics["per_scene"] if r["stream"] == stream})
        for group, keep in (("the heuristic baselines", lambda m: not M.is_learned(m)),
                            ("the learned policies", M.is_learned)):
            part = [r for r in rows if keep(r["method"])]
            if not part:
                continue
            cpu = sum(r["cpu_s_per_episode"] * r["episodes"] for r in part)
            wall = sum(r["wall_s_per_episode"] * r["episodes"] for r in part)
            lines.append(f"{stream}: {group} ({len(part)} method{'s' if len(part) > 1 else ''}, {sum(r['episodes'] for r in part)} episodes) "
                         f"took {cpu / 3600:.2f} CPU-hours summed over their episodes ({wall / 3600:.2f} "
                         f"worker-hours of wall time as run, {cpu / 60 / max(1, n_scenes):.1f} CPU-minutes "
                         f"per scene over {n_scenes}).")
    if run:
        history = run.get("history") or []
        if len(history) > 1:
            hours = sum(h["wall_s"] for h in history) / 3600
            episodes = sum(h["episodes_run"] for h in history)
            workers = "/".join(sorted({str(h["workers"]) for h in history}))
            lines.append(f"The results came from {len(history)} runs, together {hours:.2f} hours of wall time "
                         f"({episodes} episodes; worker processes: {workers}).")
        lines.append(f"Last run: {run.get('episodes_run', 0)} episodes in {run.get('wall_s', 0):.1f} s wall on "
                     f"{run.get('workers')} worker process(es) ({run.get('units_skipped', 0)} results files "
                     f"reused, {run.get('units_run', 0)} computed).")
    return lines


# ---------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def curve_figure(metrics: dict[str, Any]) -> bytes:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    styles = ["-", "--", "-.", ":"]
    tab20 = plt.get_cmap("tab20").colors  # 20 distinct colours (the default 10 repeat with 12 methods):
    colours = tab20[0::2] + tab20[1::2]  # the dark shades first, then the light
    for i, c in enumerate(x for x in metrics["curves"] if x["stream"] == "dense" and x["accuracy"]):
        kw = {"label": label(c["method"]), "ls": styles[i % len(styles)], "lw": 1.6,
              "color": colours[i % len(colours)]}
        axes[0].plot(c["limit"], c["accuracy"], **kw)
        axes[1].plot(c["limit"], c["coarse_accuracy"], **kw)
    for ax, title in zip(axes, ("5 cm / 5°", "20 cm / 90°")):
        ax.set_xlabel("maximum step length")
        ax.set_title(f"accuracy at {title}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))  # beside the plots, not over them
    return _png(fig)


def stream_curve_figure(metrics: dict[str, Any]) -> bytes | None:
    """Dense (solid) against sparse (dashed) accuracy curves of the methods run on both, over the same starts."""
    pairs = metrics.get("dense_vs_sparse") or []
    if not pairs:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, r in enumerate(pairs):
        for stream, style in (("dense", "-"), ("sparse", "--")):
            c = r["curves"][stream]
            ax.plot(c["limit"], c["accuracy"], style, color=f"C{i}", label=f"{r['label']}, {stream}")
    ax.set_xlabel("maximum step length")
    ax.set_ylabel("accuracy at 5 cm / 5° (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))  # beside the plot, not over it
    return _png(fig)


def _draw_ucd(ax, u: np.ndarray, tmap) -> Any:
    plt = _plt()
    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad="#d9d9d9")
    h, w = tmap.shape
    x0, y0 = tmap.origin
    ext = [x0, x0 + w * tmap.resolution, y0, y0 + h * tmap.resolution]
    im = ax.imshow(np.ma.masked_where(~tmap.free, u), cmap=cmap, vmin=0, vmax=1, extent=ext,
                   interpolation="nearest", alpha=0.75)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return im


def example_starts(res: Results, scene: str, n: int = EXAMPLE_STARTS) -> list[int]:
    """Start indices shown for a scene, the same in every panel: run by every method and, where there are
    enough, starts the relocaliser alone fails on (No-movement), where moving matters."""
    common = None
    for (stream, _), eps in res.episodes.items():
        if stream != "dense":
            continue
        idx = {e.start_index for e in eps if e.scene == scene}
        common = idx if common is None else common & idx
    common = sorted(common or [])
    still = {e.start_index for e in res.episodes.get(("dense", "no-movement"), []) if e.scene == scene and
             not e.success}
    hard = [i for i in common if i in still]
    return (hard if len(hard) >= n else common)[:n]


def trajectory_figure(res: Results, scene: str, u: np.ndarray, tmap) -> bytes:
    plt = _plt()
    methods = res.methods("dense")
    starts = example_starts(res, scene)
    cols = min(4, max(1, len(methods)))
    rows = math.ceil(len(methods) / cols)
    aspect = tmap.shape[0] / tmap.shape[1]
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows * max(0.45, aspect) + 0.9), squeeze=False)
    cmap = plt.get_cmap("plasma")
    im = None
    for ax, method in zip(axes.flat, methods):
        im = _draw_ucd(ax, u, tmap)
        coarse = paper_key(method) in M.PAPER_COARSE and paper_key(method) not in M.PAPER_FINE  # the Markov rows
        eps = {e.start_index: e for e in res.episodes[("dense", method)] if e.scene == scene}
        ok = 0
        for i in starts:
            e = eps.get(i)
            if e is None:
                continue
            xy = np.array([s.pose[:2] for s in e.steps])
            t = np.linspace(0, 1, len(xy))
            ax.plot(xy[:, 0], xy[:, 1], "-", color="k", lw=0.5, alpha=0.5)
            ax.scatter(xy[:, 0], xy[:, 1], c=cmap(t), s=7, zorder=3)
            s0, s1 = e.steps[0].pose, e.answer.pose
            ax.quiver([s0[0]], [s0[1]], [-math.sin(s0[2])], [math.cos(s0[2])], color="white", edgecolor="k",
                      linewidth=0.6, scale=18, width=0.012, zorder=4)
            good = e.coarse_success if coarse else e.success
            colour = "#1a9641" if good else "#d7191c"
            ax.quiver([s1[0]], [s1[1]], [-math.sin(s1[2])], [math.cos(s1[2])], color=colour, edgecolor="k",
                      linewidth=0.6, scale=18, width=0.012, zorder=5)
            est = e.answer.estimate
            if est is not None and not good:  # where the method believed it was
                ax.plot([s1[0], est[0]], [s1[1], est[1]], ":", color=colour, lw=1.0, zorder=5)
                ax.plot([est[0]], [est[1]], "x", color=colour, ms=7, mew=2, zorder=6)
            ok += good
        scale = "20 cm / 90°" if coarse else "5 cm / 5°"
        ax.set_title(f"{label(method)}\n{ok}/{len(starts)} shown succeed at {scale}", fontsize=9)
    for ax in list(axes.flat)[len(methods):]:
        ax.axis("off")
    if im is not None:
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="U_cd")
    fig.suptitle(f"{scene}: example episodes (white arrow: start; dots: path, dark = early, yellow = late; "
                 f"end arrow green = success, red = failure, x = the failed answer's estimate)", fontsize=10)
    return _png(fig)


def frames_figure(res: Results, scene: str, scene_dir: Path, method: str) -> bytes | None:
    """Start, middle and end frames of an example episode of ``method`` (rendered at the true poses)."""
    from aclkit.conventions import PlanarPose, world_from_cam_planar
    from aclkit.scene_format import SceneLayout, read_intrinsics
    from policy.scene.renderer import scene_renderer

    eps = sorted((e for e in res.episodes.get(("dense", method), []) if e.scene == scene),
                 key=lambda e: (not e.success, -e.n_steps, e.start_index))
    if not eps:
        return None
    e = eps[0]  # the longest successful episode (or the longest one)
    plan = fileio.read_json(SceneLayout(scene_dir).scan_plan)
    intr = read_intrinsics(SceneLayout(scene_dir).stream(plan["stream"]) / "intrinsics.yaml")
    intr = intr.scaled(min(1.0, 320 / intr.width))
    renderer = scene_renderer(scene_dir, intr)
    picks = sorted({0, e.n_steps // 2, e.n_steps})
    plt = _plt()
    fig, axes = plt.subplots(1, len(picks), figsize=(4 * len(picks), 3.4), squeeze=False)
    for ax, k in zip(axes[0], picks):
        s = e.steps[k]
        frame = renderer.render(world_from_cam_planar(PlanarPose(*s.pose)))
        ax.imshow(frame.color)
        ax.axis("off")
        err = "no estimate" if s.estimate is None else f"error {s.error_cm:.1f} cm / {s.error_deg:.1f}°"
        ax.set_title(f"step {k}: {err}\nU_cu {s.cu_cm:.1f} cm / {s.cu_deg:.1f}°", fontsize=9)
    fig.suptitle(f"{scene}, {label(method)}, start {e.start_index} ({'success' if e.success else 'failure'}, "
                 f"{e.n_steps} steps, {e.end_reason})", fontsize=10)
    return _png(fig)


# ------------------------------------------------------------------------ writers


@dataclass
class Figure:
    name: str
    caption: str
    png: bytes


def _table_md(t: dict[str, Any]) -> str:
    lines = ["| " + " | ".join(t["header"]) + " |", "|" + "---|" * len(t["header"])]
    lines += ["| " + " | ".join(r) + " |" for r in t["rows"]]
    return "\n".join(lines)


def _table_html(t: dict[str, Any]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t["header"])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in t["rows"])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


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
    from aclkit.uncertainty_format import read_camera_driven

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

    per_scene = scene_table(metrics)
    timing = timing_table(metrics, run)
    modes = outcome_table(metrics)
    settings = res.headers[0].get("protocol", {})
    run_lines = cost_lines(metrics, run)
    summary_md, summary_html = _summary(settings, res)

    md = [f"# {title}", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}.", "", summary_md, ""]
    for note in all_notes:
        md += [f"> {note}", ""]
    md += ["## Where we stand against the paper", ""] + [f"- {g}" for g in gap] + [""]
    for name, t in tables.items():
        md += [f"## {name}", "", _table_md(t), ""]
    md += ["## Accuracy against the maximum step length", ""]
    for f in figures:
        md += [f"![{f.name}](figures/{f.name}.png)", "", f"*{f.caption}*", ""]
    md += ["## How the episodes ended (5 cm / 5°)", "", _table_md(modes), ""]
    md += ["## Per scene (5 cm / 5°: accuracy % / #steps)", "", _table_md(per_scene), ""]
    md += ["## Cost", ""] + run_lines + ["", _table_md(timing), ""]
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
        h += [f"<h2>{html.escape(name)}</h2>", _table_html(t)]
    h += ["<h2>Accuracy against the maximum step length</h2>"] + [img(f) for f in figures]
    h += ["<h2>How the episodes ended (5 cm / 5°)</h2>", _table_html(modes)]
    h += ["<h2>Per scene (5 cm / 5°: accuracy % / #steps)</h2>", _table_html(per_scene)]
    h += ["<h2>Cost</h2>"] + [f"<p>{html.escape(x)}</p>" for x in run_lines] + [_table_html(timing)]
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


def _summary(settings: dict[str, Any], res: Results) -> tuple[str, str]:
    th = settings.get("thresholds", {})
    n_scenes = len(res.scenes)
    per = sorted({len([e for e in eps if e.scene == s]) for eps in res.episodes.values() for s in res.scenes} - {0})
    text = (f"{n_scenes} test scene(s), {'/'.join(map(str, per))} start(s) per scene, step limit "
            f"{settings.get('max_steps')}, perception mode '{settings.get('mode')}', seed {settings.get('seed')}. "
            f"Success: the final estimate within {th.get('fine_cm')} cm / {th.get('fine_deg')}° of the truth "
            f"(coarse: {th.get('coarse_cm')} cm / {th.get('coarse_deg')}°); #steps is averaged over the "
            f"successful episodes. Scenes: {', '.join(res.scenes)}.")
    overrides = [f"{k}={v}" for k, v in settings.get("env_overrides") or []]
    if overrides:
        text += f" Environment settings changed from the defaults: {', '.join(overrides)}."
    return text, f"<p>{html.escape(text)}</p>"


def missing_methods(dense_methods: list[str]) -> list[str]:
    lines = []
    if not any(M.is_learned(m) for m in dense_methods):
        found = M.exported_policies()
        lines.append("No learned policy in this report: " + (
            "none was requested." if found else "no exported PPO policy (policy/artifacts/policy-*.zip) exists yet; "
                                                "its rows and the ablation rows are missing, not estimated."))
    else:
        keys = {paper_key(m) for m in dense_methods}
        absent = [k for k in ("learned-no-re", "learned-no-re-no-mcd", "learned-no-re-no-mwd") if k not in keys]
        if absent:
            lines.append("Ablations without a checkpoint (rows missing, not estimated): " + ", ".join(absent) + ".")
    return lines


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


def diagnostics(res: Results, metrics: dict[str, Any]) -> list[str]:
    """Facts behind the numbers: how good the start estimates are, how often greedy descent cycles, how
    often a method pushes into walls (the ``walls`` of ``metrics``' overall rows), how far Scene-descent walks."""
    out = []
    # The relocaliser's start estimates: from any method that answers with it (not the Markov beliefs).
    any_eps = res.episodes.get(("dense", "no-movement")) or next(
        (eps for (st, m), eps in sorted(res.episodes.items()) if st == "dense" and m not in ("markov", "active-markov")),
        [])
    if any_eps:
        first = [e.steps[0] for e in any_eps]
        near = sum(s.error_cm < 100 and s.error_deg < 30 for s in first)
        none = sum(s.estimate is None for s in first)
        out.append(f"Start frames: the relocaliser's estimate is within 1 m / 30° of the truth at {near} of "
                   f"{len(first)} test starts, missing at {none} (the starts are chosen >= 1 m from every "
                   f"well-localised position, so most start estimates are far off: Scene-descent plans from them).")
    for m in ("camera-descent-t1", "camera-descent-t2"):
        eps = res.episodes.get(("dense", m), [])
        capped = [e for e in eps if e.end_reason == "step-limit"]
        if capped:
            cyc = sum(len({(round(s.pose[0], 1), round(s.pose[1], 1)) for s in e.steps[-TAIL_STEPS:]}) <= 3
                      for e in capped)
            out.append(f"{label(m)}: {len(capped)} of {len(eps)} episodes reach the step limit; {cyc} of them spend "
                       f"their last {TAIL_STEPS} steps on at most 3 positions (greedy descent cycling between poses).")
    walls = []
    for row in metrics["overall"]:  # already in method order
        w = row["walls"]
        if row["stream"] == "dense" and w["actions"]:
            walls.append(f"{row['label']} {100 * w['blocked'] / w['actions']:.1f}% of {w['actions']} actions, "
                         f"{w['wall_loops']} wall loops in {w['capped']} capped episodes")
    if walls:
        out.append(f"Walls (actions a wall blocked; episodes at the step limit with at least {WALL_LOOP_STEPS} of "
                   f"their last {TAIL_STEPS} actions blocked): " + "; ".join(walls) + ".")
    stopping = [e for (st, m), eps in sorted(res.episodes.items()) if st == "dense" and m not in ("markov", "active-markov")
                for e in eps]
    kinds = false_stop_kinds(stopping)
    if sum(kinds.values()):
        out.append(f"False stops by error: {kinds['far']} of {sum(kinds.values())} are at least 50 cm or 30° off "
                   f"(another place, or a symmetric view, registers as well as the truth would), {kinds['near']} "
                   f"within 20 cm / 20° (the registration settled slightly off), {kinds['between']} between.")
    eps = res.episodes.get(("dense", "scene-descent"), [])
    if eps:
        paths = [e.extra.get("path_m", 0.0) for e in eps if "path_m" in e.extra]
        planned_ok = sum(e.steps[e.extra.get("planned_at_step", 0)].error_cm < 100 for e in eps if "path_m" in e.extra)
        out.append(f"Scene-descent: {len(paths)} of {len(eps)} episodes planned a path (mean {np.mean(paths):.2f} m), "
                   f"{planned_ok} of them from an estimate within 1 m of the truth; "
                   f"{sum(e.extra.get('bumps', 0) > 0 for e in eps)} bumped into obstacles while following it.")
    return out


def gap_lines(metrics: dict[str, Any]) -> list[str]:
    """Plain sentences: each dense method's accuracy against the paper's, and the shape checks of the issue."""
    dense = {r["method"]: r for r in metrics["overall"] if r["stream"] == "dense"}
    out = []
    for m, r in dense.items():
        key = paper_key(m)
        if key in M.PAPER_FINE:
            p = M.PAPER_FINE[key][0]
            out.append(f"{label(m)}: {_fmt(r['accuracy'])}% at 5 cm / 5° (paper {p:.2f}%, "
                       f"difference {r['accuracy'] - p:+.2f} points) over {r['episodes']} episodes.")
        elif key in M.PAPER_COARSE:
            p = M.PAPER_COARSE[key][0]
            out.append(f"{label(m)}: {_fmt(r['coarse_accuracy'])}% at 20 cm / 90° (paper {p:.2f}%, "
                       f"difference {r['coarse_accuracy'] - p:+.2f} points).")
    stopping = [r for m, r in dense.items() if m not in ("markov", "active-markov")]
    if stopping:
        n = sum(r["episodes"] for r in stopping)
        wrong = sum(r["outcomes"]["stopped_wrong"] for r in stopping)
        fails = sum(r["episodes"] - r["outcomes"]["success"] for r in stopping)
        out.append(f"The camera-uncertainty stop fired on a wrong estimate in {wrong} of {n} episodes "
                   f"({100 * wrong / max(1, n):.1f}%; {100 * wrong / max(1, fails):.1f}% of the failures) of the "
                   f"methods that use it (the stop rule's false positives).")
    nm = dense.get("no-movement")
    desc = [dense[m] for m in ("camera-descent-t1", "camera-descent-t2", "scene-descent") if m in dense]
    if nm and desc:
        lo = min(d["accuracy"] for d in desc)
        out.append(f"Shape: descent baselines {'all above' if lo > nm['accuracy'] else 'NOT all above'} "
                   f"No-movement ({lo:.2f}% lowest vs {nm['accuracy']:.2f}%).")
    learned = [r["accuracy"] for m, r in dense.items() if M.is_learned(m)]
    baselines = [r["accuracy"] for m, r in dense.items() if not M.is_learned(m)]
    if learned and baselines:
        best, best_base = max(learned), max(baselines)
        paired = metrics.get("learned_vs_best_baseline")
        interval = (f"; paired bootstrap over {paired['starts']} starts, 95% interval "
                    f"[{paired['ci95'][0]:+.1f}, {paired['ci95'][1]:+.1f}]" if paired else "")
        out.append(f"Shape: the learned policy is {'best' if best > best_base else 'NOT best'} "
                   f"({best:.2f}% vs the best baseline's {best_base:.2f}%: {best - best_base:+.2f} points"
                   f"{interval}; our goal is +20).")
    elif learned:
        out.append("Shape: no baseline in this report, so the learned policy's rank is not judged.")
    return out
