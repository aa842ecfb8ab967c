"""The options of an environment's ``reset(options=...)``: which scene, and where to start.

Shared by ``ActiveLocalizationEnv`` and ANL's training environment (``eval.anl_env``), so both accept and
refuse the same options with the same messages.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit.conventions import PlanarPose
from aclkit.scene_format import TraversableMap


def reset_scene_index(options: dict[str, Any], ids: list[str], rng: np.random.Generator,
                      folders: Sequence[str] = ()) -> int:
    """The scene ``reset(options=...)`` asks for: ``options["scene"]`` as an index, an id of ``ids`` or one of
    the resolved ``folders``; drawn from ``rng`` without it. ValueError naming a bad option."""
    unknown = set(options) - {"scene", "start"}
    if unknown:
        raise ValueError(f"reset options: unknown key(s) {sorted(unknown)}; known: scene, start")
    scene = options.get("scene")
    if scene is None:
        return int(rng.integers(len(ids)))
    if isinstance(scene, (int, np.integer)):
        return int(scene)
    if scene in ids:
        return ids.index(scene)
    if folders and str(Path(scene).resolve()) in folders:
        return list(folders).index(str(Path(scene).resolve()))
    raise ValueError(f"reset options: scene {scene!r} is not one of {ids}")


def reset_start(options: dict[str, Any], tmap: TraversableMap, scene_id: str) -> PlanarPose | None:
    """``options["start"]`` as a pose on a free cell of ``tmap`` (ValueError otherwise); None without it."""
    start = options.get("start")
    if start is None:
        return None
    pose = start if isinstance(start, PlanarPose) else PlanarPose(*(float(v) for v in start))
    if not tmap.is_free(np.array([[pose.x, pose.y]]))[0]:
        raise ValueError(f"reset options: start {pose} is not on a free cell of {scene_id}")
    return pose
