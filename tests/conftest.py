"""Shared fixtures: the real 7-Scenes frames in ../shared and small helpers."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SEVEN_SCENES = REPO.parent / "shared" / "data" / "7scenes-redkitchen"


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """The shared real RGB-D frames; CI lays shared/ beside the clone, so absence is a set-up error."""
    if not (SEVEN_SCENES / "frame-000000.pose.txt").is_file():
        raise FileNotFoundError(f"{SEVEN_SCENES}: the shared 7-Scenes frames are missing (expected ../shared beside the repo)")
    return SEVEN_SCENES
