"""What a built dataset's scenes say about themselves: pose QA (can pycolmap vouch?), keyframes, stage costs.

Reads the complete scenes (``manifest.json`` present) of a dataset folder built by ``make dataset``; builds
nothing. Per scene:

- **QA** (``qa/report.json``, ``aclkit.qa``): passed or not, which checks could vouch, and how much pycolmap
  registers: the keyframes alone by incremental mapping (``mapping.registered_fraction``: textureless walls
  defeat it), and with the tracking stream rendered along the scan path (``tracking``: the share of tracking
  instants and of all images registered in one model, and of the keyframes registered by their own images);
- **scan** (``basis/scan.json``): keyframes, per room;
- **uncertainty** (``uncertainty/info.json``): lattice frames, the share localised, U_cd from the scene model
  against U_cd from the world;
- **cost** (``build.json``, written since 2026-12-24): wall and CPU seconds per stage; scenes built before it
  lack it, and the metrics say how many scenes they average.

Environment: ``ACL_BENCH_DATA`` (default ``data/acl-synthetic``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.recipe import REPO_ROOT

REGISTERED_BOUND = 0.9  # the bar: pycolmap registers at least 90 % of the frames of every scene


def scene_row(root: Path) -> dict[str, Any]:
    from aclkit.scene_format import SceneLayout, read_metadata

    lay = SceneLayout(root)
    meta = read_metadata(lay)
    row: dict[str, Any] = {"scene": root.name, "split": meta.split}
    qa = fileio.read_json(root / "qa" / "report.json") if (root / "qa" / "report.json").is_file() else None
    if qa:
        tr = qa.get("tracking") or {}
        row["qa"] = {"passed": bool(qa["passed"]), "vouched_by": qa.get("vouched_by"), "frames": qa["num_frames"],
                     "keyframes_alone_registered": (qa.get("mapping") or {}).get("registered_fraction"),
                     "tracking_instants_registered": tr.get("registered_instants_fraction"),
                     "tracking_images_registered": tr.get("registered_images_fraction"),
                     "tracking_keyframes_registered": tr.get("keyframes_registered_fraction"),
                     "tracking_keyframe_ate_cm": tr.get("ate_cm"), "tracking_models": tr.get("num_models")}
    plan = fileio.read_json(lay.scan_plan)
    row["keyframes"] = len(plan["keyframes"])
    row["rooms"] = {r["name"]: r["keyframes"] for r in plan.get("rooms", [])}
    info_path = root / "uncertainty" / "info.json"
    if info_path.is_file():
        info = fileio.read_json(info_path)
        cd = (info.get("camera_driven") or {}).get("world_vs_model") or {}
        row["uncertainty"] = {"lattice_frames": (info.get("lattice") or {}).get("frames"),
                              "frames_localised_world": cd.get("frames_localised_world"),
                              "u_cd_model_vs_world_r": cd.get("pearson_r"), "stage_wall_s": info["timings_s"]["total_s"]}
    build = root / "build.json"
    if build.is_file():
        row["build"] = fileio.read_json(build)["stages"]
    return row


def run() -> dict:
    from aclkit.scene_format import verify_manifest

    data = Path(os.environ.get("ACL_BENCH_DATA", REPO_ROOT / "data" / "acl-synthetic"))
    scenes = sorted(p for p in (data / "scenes").glob("*") if p.is_dir() and not p.name.startswith(".")
                    and (p / "manifest.json").is_file() and not verify_manifest(p))
    if not scenes:
        raise FileNotFoundError(f"{data}: no complete scene (run `make dataset` first)")
    rows = [scene_row(p) for p in scenes]
    metrics: dict[str, dict[str, Any]] = {}

    def put(name: str, value: Any, unit: str) -> None:
        if value is not None:
            metrics[name] = {"value": round(value, 4) if isinstance(value, float) else value, "unit": unit}

    put("scenes", len(rows), "complete scenes")
    for split in ("train", "val", "test"):
        n = sum(r["split"] == split for r in rows)
        if n:
            put(f"scenes_{split}", n, "complete scenes")
            put(f"keyframes_{split}_mean", float(np.mean([r["keyframes"] for r in rows if r["split"] == split])),
                "keyframes per scene")
    put("rooms_without_keyframes", int(sum(v == 0 for r in rows for v in r["rooms"].values())), "rooms")
    qa = [r["qa"] for r in rows if "qa" in r]
    put("qa_passed", int(sum(q["passed"] for q in qa)), f"of {len(qa)} scenes")
    for key in ("keyframes_alone_registered", "tracking_instants_registered", "tracking_images_registered",
                "tracking_keyframes_registered"):
        vals = [q[key] for q in qa if q[key] is not None]
        if vals:
            put(f"{key}_mean", float(np.mean(vals)), "share")
            put(f"{key}_min", float(np.min(vals)), "share")
    put("scenes_tracking_images_registered_at_least_0.9",
        int(sum((q["tracking_images_registered"] or 0.0) >= REGISTERED_BOUND for q in qa)),
        f"of {len(qa)} scenes (pycolmap with the tracking stream)")
    put("scenes_keyframes_alone_registered_at_least_0.9",
        int(sum((q["keyframes_alone_registered"] or 0.0) >= REGISTERED_BOUND for q in qa)),
        f"of {len(qa)} scenes (pycolmap on the keyframes alone)")
    put("scenes_vouched_by_pycolmap", int(sum(any("pycolmap" in v for v in (q["vouched_by"] or [])) for q in qa)),
        f"of {len(qa)} scenes")
    unc = [r["uncertainty"] for r in rows if "uncertainty" in r]
    if unc:
        put("u_cd_model_vs_world_r_mean", float(np.mean([u["u_cd_model_vs_world_r"] for u in unc])), "Pearson r")
        put("lattice_frames_mean", float(np.mean([u["lattice_frames"] for u in unc])), "frames per scene")
    built = [r["build"] for r in rows if "build" in r]
    put("scenes_with_stage_times", len(built), "scenes (build.json)")
    if built:
        stages = sorted({s for b in built for s in b}, key=lambda s: list(built[0]).index(s) if s in built[0] else 99)
        for s in stages:
            have = [b[s] for b in built if s in b]
            put(f"stage_{s}_wall_s_mean", float(np.mean([h["wall_s"] for h in have])), f"s ({len(have)} scenes)")
            put(f"stage_{s}_cpu_s_mean", float(np.mean([h["cpu_s"] for h in have])), f"s ({len(have)} scenes)")
        put("scene_wall_s_mean", float(np.mean([sum(h["wall_s"] for h in b.values()) for b in built])),
            f"s, every stage ({len(built)} scenes)")
        put("scene_cpu_s_mean", float(np.mean([sum(h["cpu_s"] for h in b.values()) for b in built])),
            f"s, every stage ({len(built)} scenes)")
    return {"name": "dataset_qa", "metrics": metrics, "settings": {"data": str(data), "scenes": rows,
                                                                     "registered_bound": REGISTERED_BOUND}}
