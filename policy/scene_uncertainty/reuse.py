"""When the ``uncertainty`` stage redoes work: seed streams, settings keys, input fingerprints, cache files.

Each part of the stage (U_wd, the pose lattice) records the settings it was
made with, the SHA-256 of its input files among them; a finished part is
reused on a rerun when the key of its recorded settings matches. Work items (a
few lattice nodes, or a batch of U_wd frames) are written to hidden cache files
``.<part>-<key>-NNNN.npz`` as they finish, so an interrupted stage resumes
where it stopped; a part's caches are removed once the part is written.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio

log = logging.getLogger("aclkit.policy.uncertainty")

# Seed parts under (scene seed, seed_stream): one stream per random draw of the stage.
PART_CD, PART_WD_POSES, PART_WD_POINTS, PART_STARTS = 0, 1, 2, 3


def fingerprint(paths: dict[str, Path]) -> dict[str, str]:
    """SHA-256 of each input file; a folder stands for every file in it (e.g. ``mesh/``: whichever
    mesh the fast renderer picks)."""
    out = {}
    for name, p in paths.items():
        files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")) if p.is_dir() else [p]
        for f in files:
            out[name if f == p else f"{name}/{f.name}"] = fileio.sha256_file(f)
    return out


def settings_key(settings: dict[str, Any]) -> str:
    """The short hash a part's settings are recorded and its cache files named by."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values (arrays as lists, anything else unknown as its string)."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def clear_caches(folder: Path, prefix: str, keep_key: str | None = None) -> None:
    """Remove the hidden work-item files of a part (all, or those of other settings than ``keep_key``)."""
    for p in folder.glob(f".{prefix}-*"):
        if keep_key is None or not p.name.startswith(f".{prefix}-{keep_key}-"):
            p.unlink(missing_ok=True)


def read_cache(path: Path, items: np.ndarray | None = None) -> dict[str, np.ndarray] | None:
    """A finished work item's arrays, or None when missing, damaged or made for other ``items`` (its
    recorded lattice nodes or frame indices differ: the chunk size changed); the item is then redone."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # a damaged file (zipfile.BadZipFile, EOFError, ValueError, ...): redo the item
        log.warning("%s: damaged cache file, recomputing (%s)", path, e)
        return None
    if items is not None and not np.array_equal(arrays.get("items", np.zeros(0)), items):
        return None
    return arrays
