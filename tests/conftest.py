"""Shared fixtures: the real 7-Scenes frames in ../shared and the default synthetic room, built once per run."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from filelock import FileLock

REPO = Path(__file__).resolve().parents[1]
SEVEN_SCENES = REPO.parent / "shared" / "data" / "7scenes-redkitchen"
SYNTHETIC_ROOM_ID = "synthetic-room"


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """The shared real RGB-D frames; CI lays shared/ beside the clone, so absence is a set-up error."""
    if not (SEVEN_SCENES / "frame-000000.pose.txt").is_file():
        raise FileNotFoundError(f"{SEVEN_SCENES}: the shared 7-Scenes frames are missing (expected ../shared beside the repo)")
    return SEVEN_SCENES


@pytest.fixture(scope="session")
def synthetic_room_source(tmp_path_factory) -> Path:
    """The default ``SyntheticRoom``'s complete scene folder, read-only: copy it (``copy_synthetic_room``) to change it.

    Writing it renders a basis stream and trains a relocaliser (~30 s), so it is
    written once per test run and shared by the xdist workers: the first to
    need it writes it under a lock, in a temporary folder renamed when whole.
    """
    from policy.fixtures.synthetic_scene import write_synthetic_scene

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # the run's folder, not the worker's
    done = shared / "synthetic-room-source"
    with FileLock(str(shared / "synthetic-room-source.lock")):
        if not done.is_dir():
            partial = shared / "synthetic-room-source.partial"
            shutil.rmtree(partial, ignore_errors=True)
            write_synthetic_scene(partial / SYNTHETIC_ROOM_ID)
            partial.rename(done)
    return done / SYNTHETIC_ROOM_ID


@pytest.fixture(scope="session")
def copy_synthetic_room(synthetic_room_source):
    """``copy(parent)``: a private copy of the shared synthetic room as ``parent/synthetic-room``.

    The copy keeps the folder name because the scene's files name its id.
    """
    def copy(parent: Path) -> Path:
        return Path(shutil.copytree(synthetic_room_source, Path(parent) / SYNTHETIC_ROOM_ID))

    return copy
