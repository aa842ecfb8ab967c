"""Import from and export to the layouts other relocalisers read.

* 7-Scenes: ``frame-000000.color.png|jpg``, ``frame-000000.depth.png`` (uint16
  mm; 65535 invalid in the original release, 0 in some copies),
  ``frame-000000.pose.txt`` (4x4 ``world_from_cam``), optionally
  ``camera-intrinsics.txt`` (3x3 K).
* ACE / DSAC*: ``<out>/{train,test}/{rgb,depth,poses,calibration}/``, files
  paired by sorted name; calibration is a single focal length when the
  principal point is the image centre and fx == fy, else a 3x3 K.

Our streams keep the 7-Scenes file names, so import and export are
file-by-file: depth PNG values and pose matrices pass through bit-exact.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.scene_format import Frame, frame_paths, list_frames, read_frame, read_intrinsics, write_frame, write_intrinsics

SEVEN_SCENES_INTRINSICS = "camera-intrinsics.txt"
_7S_POSE = re.compile(r"^(frame-\d{6})\.pose\.txt$")


def is_7scenes_folder(folder: Path | str) -> bool:
    """A folder of 7-Scenes frames (pose + depth PNG + colour PNG/JPEG) without our intrinsics.yaml."""
    folder = Path(folder)
    return (folder / SEVEN_SCENES_INTRINSICS).is_file() or (
        any(_7S_POSE.match(p.name) for p in folder.iterdir()) and not (folder / "intrinsics.yaml").is_file()
    )


def list_7scenes_frames(folder: Path | str) -> list[str]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(folder, "folder not found")
    return sorted(m.group(1) for p in folder.iterdir() if (m := _7S_POSE.match(p.name)))


def _7scenes_color(folder: Path, name: str) -> Path:
    for ext in ("png", "jpg"):
        p = folder / f"{name}.color.{ext}"
        if p.is_file():
            return p
    raise FormatError(folder / f"{name}.color.png", "colour image not found (.png or .jpg)")


def read_7scenes_intrinsics(folder: Path | str, width: int, height: int,
                            focal: float | None = None) -> Intrinsics:
    """From ``camera-intrinsics.txt``, else from ``focal`` (principal point at the centre)."""
    path = Path(folder) / SEVEN_SCENES_INTRINSICS
    if path.is_file():
        try:
            return Intrinsics.from_K(fileio.read_matrix(path, (3, 3)), width, height)
        except ValueError as e:
            raise FormatError(path, str(e)) from e
    if focal is None:
        raise FormatError(path, "no calibration file; pass the focal length explicitly")
    return Intrinsics(width, height, focal, focal, width / 2.0, height / 2.0)


def read_7scenes_frame(folder: Path | str, name: str) -> tuple[Frame, np.ndarray]:
    """One 7-Scenes frame as our Frame (depth in metres) and its raw uint16 depth."""
    folder = Path(folder)
    color = fileio.read_color(_7scenes_color(folder, name))
    depth_mm = fileio.read_depth_png(folder / f"{name}.depth.png", color.shape[:2])
    pose = fileio.read_pose(folder / f"{name}.pose.txt")
    return Frame(name, color, fileio.mm_to_depth(depth_mm), pose), depth_mm


def import_7scenes(src: Path | str, stream_dir: Path | str, names: list[str] | None = None,
                   focal: float | None = None) -> list[str]:
    """Copy 7-Scenes frames into a stream folder of our format; returns the frame names.

    Depth passes through metres (float32) and back to millimetres exactly, so
    the uint16 PNG equals the captured one with 65535 rewritten to our
    invalid code 0; the EXR holds the same depth in metres.
    """
    src, stream_dir = Path(src), Path(stream_dir)
    names = list_7scenes_frames(src) if names is None else names
    if not names:
        raise FormatError(src, "no 7-Scenes frames (frame-XXXXXX.pose.txt) found")
    intr = None
    for name in names:
        frame, _ = read_7scenes_frame(src, name)
        if intr is None:
            h, w = frame.depth.shape
            intr = read_7scenes_intrinsics(src, w, h, focal)
            write_intrinsics(stream_dir / "intrinsics.yaml", intr)
        write_frame(stream_dir, frame)
    return names


def export_7scenes(stream_dir: Path | str, out_dir: Path | str, invalid_depth: int = 65535) -> list[str]:
    """Write a stream as 7-Scenes frames (colour PNG, uint16 depth, pose) plus camera-intrinsics.txt.

    ``invalid_depth`` is the code written for invalid pixels: 65535 as in the
    original 7-Scenes release, or 0.
    """
    if invalid_depth not in (0, 65535):
        raise ValueError(f"invalid_depth must be 0 or 65535, got {invalid_depth}")
    stream_dir, out_dir = Path(stream_dir), Path(out_dir)
    intr = read_intrinsics(stream_dir / "intrinsics.yaml")
    names = list_frames(stream_dir)
    for name in names:
        p = frame_paths(stream_dir, name)
        color = fileio.read_color(p["color"], (intr.height, intr.width))
        depth_mm = fileio.read_depth_png(p["depth_png"], (intr.height, intr.width))
        pose = fileio.read_pose(p["pose"])
        fileio.write_color_png(out_dir / f"{name}.color.png", color)
        fileio.write_depth_png(out_dir / f"{name}.depth.png",
                               np.where(depth_mm == 0, invalid_depth, depth_mm).astype(np.uint16))
        fileio.write_pose(out_dir / f"{name}.pose.txt", pose)
    fileio.write_text(out_dir / SEVEN_SCENES_INTRINSICS, fileio.format_matrix(intr.K))
    return names


def ace_calibration_text(intr: Intrinsics) -> str:
    """ACE reads one focal length when the principal point is centred and fx == fy, else a 3x3 K."""
    centred = intr.cx == intr.width / 2.0 and intr.cy == intr.height / 2.0
    if centred and intr.fx == intr.fy:
        return f"{intr.fx!r}\n"
    return fileio.format_matrix(intr.K)


def export_ace(out_dir: Path | str, train_stream: Path | str, test_stream: Path | str | None = None) -> dict[str, int]:
    """Write ``<out>/train`` (and ``<out>/test``) in the ACE / DSAC* layout; returns frame counts."""
    out_dir = Path(out_dir)
    counts = {}
    for split, stream in (("train", train_stream), ("test", test_stream)):
        if stream is None:
            continue
        stream = Path(stream)
        intr = read_intrinsics(stream / "intrinsics.yaml")
        calib = ace_calibration_text(intr)
        names = list_frames(stream)
        for name in names:
            p = frame_paths(stream, name)
            base = out_dir / split
            fileio.write_color_png(base / "rgb" / f"{name}.color.png", fileio.read_color(p["color"]))
            fileio.write_depth_png(base / "depth" / f"{name}.depth.png", fileio.read_depth_png(p["depth_png"]))
            fileio.write_pose(base / "poses" / f"{name}.pose.txt", fileio.read_pose(p["pose"]))
            fileio.write_text(base / "calibration" / f"{name}.calibration.txt", calib)
        counts[split] = len(names)
    return counts


def read_posed_folder(folder: Path | str, focal: float | None = None) -> tuple[Intrinsics, list[Frame]]:
    """Frames of a folder in our stream format or the 7-Scenes layout (detected)."""
    folder = Path(folder)
    if (folder / "intrinsics.yaml").is_file():
        intr = read_intrinsics(folder / "intrinsics.yaml")
        return intr, [read_frame(folder, n, intr) for n in list_frames(folder)]
    names = list_7scenes_frames(folder)
    if not names:
        raise FormatError(folder, "neither our stream format (intrinsics.yaml) nor 7-Scenes frames")
    frames = [read_7scenes_frame(folder, n)[0] for n in names]
    h, w = frames[0].depth.shape
    return read_7scenes_intrinsics(folder, w, h, focal), frames
