"""The report's matplotlib pictures as PNG bytes: accuracy curves, example trajectories on the U_cd map and
first-person frames of an example episode."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from eval import methods as M
from eval.report_results import Results, label, paper_key

EXAMPLE_STARTS = 4  # episodes drawn per method and scene in the trajectory pictures


@dataclass
class Figure:
    name: str
    caption: str
    png: bytes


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
