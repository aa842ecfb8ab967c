"""Validated, atomic reading and writing of the files a scene folder holds.

Every writer writes to a temporary file in the destination folder and renames
it into place, so a crash never leaves a half-written file under the final
name. Every reader checks what it reads and raises ``FormatError`` naming the
file and the problem.

Array conventions: colour is (H, W, 3) uint8 RGB; depth is (H, W) float32
planar z in metres with 0 meaning invalid; poses are (4, 4) float64
``world_from_cam`` (see ``aclkit.conventions``).
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np
import yaml
from PIL import Image

from aclkit.conventions import PoseError, check_rigid

DEPTH_PNG_SCALE = 1000.0  # uint16 depth PNGs hold millimetres
DEPTH_PNG_MAX_M = 65.534  # deeper values are written as 0 (invalid)
EXR_DEPTH_CHANNEL = "Z"
_UMASK = os.umask(0)
os.umask(_UMASK)


class FormatError(ValueError):
    """A file is missing, unreadable or does not hold what the format says."""

    def __init__(self, path: Path | str, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


# ------------------------------------------------------------------ atomic writes


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary is ``.<stem>.<random>.tmp<suffix>`` (``TEMPORARY_FILE_RE``):
    a writer killed mid-write leaves it, and ``remove_temporaries`` removes it.

    The temporary name keeps the suffix so format-sniffing writers work. On an
    exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def exclusive_lock(path: Path | str) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file ``path`` (created if missing) while the block runs.

    For work that several processes may start at once and only one should do, such as a per-scene cache
    (evaluation workers fitting the same regressor head): the others wait, then find the result. POSIX
    ``flock``: released when the holder exits, even if it is killed; the lock file itself stays (it holds
    nothing).
    """
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


# ------------------------------------------------------------------ temporaries

# The random part tempfile puts in mkstemp / mkdtemp names: 8 of [a-z0-9_].
_TMP_RANDOM = r"[a-z0-9_]{8}"
# atomic_path's file ".<stem>.<random>.tmp<suffix>" (Blender, saving scene.blend to that name, first
# writes it with "@" appended).
TEMPORARY_FILE_RE = re.compile(rf"^\..*\.{_TMP_RANDOM}\.tmp(\.[^./]*)?@?$")
# temporary_folder's work folders ".<tag>-<random>" (the Cycles renderer's, in a basis stream).
TEMPORARY_FOLDER_TAGS = ("render",)
TEMPORARY_FOLDER_RE = re.compile(rf"^\.(?:{'|'.join(TEMPORARY_FOLDER_TAGS)})-{_TMP_RANDOM}$")


def temporary_folder(parent: Path | str, tag: str) -> Path:
    """Make a hidden work folder ``<parent>/.<tag>-<random>``; the caller removes it when done.

    A writer killed before that leaves it behind: ``remove_temporaries`` knows
    the name (``tag`` must be one of ``TEMPORARY_FOLDER_TAGS``).
    """
    if tag not in TEMPORARY_FOLDER_TAGS:
        raise ValueError(f"temporary folder tag {tag!r} is not one of {TEMPORARY_FOLDER_TAGS}")
    Path(parent).mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{tag}-", dir=parent))


def find_temporaries(root: Path | str) -> list[Path]:
    """The temporaries of our writers under ``root`` (``atomic_path`` files, ``temporary_folder`` folders), sorted.

    Only these exact name patterns count, never another hidden file; a
    temporary folder is listed, not what it holds.
    """
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        found += [here / n for n in dirnames if TEMPORARY_FOLDER_RE.match(n)]
        found += [here / n for n in filenames if TEMPORARY_FILE_RE.match(n)]
        dirnames[:] = [n for n in dirnames if not TEMPORARY_FOLDER_RE.match(n)]
    return sorted(found)


def remove_temporaries(root: Path | str) -> list[Path]:
    """Remove what writers killed mid-write left under ``root`` (``find_temporaries``); returns what went.

    Only for a folder no live writer is writing into (a scene's partial folder
    before its build resumes or before its manifest is written).
    """
    found = find_temporaries(root)
    for p in found:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return found


@contextlib.contextmanager
def atomic_open(path: Path | str, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file for writing that is renamed onto ``path`` when closed cleanly."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def write_text(path: Path | str, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


class _Dumper(yaml.SafeDumper):
    """Safe YAML that writes a configuration's enum options (``enum.StrEnum``) as their plain values."""


_Dumper.add_multi_representer(enum.Enum, lambda dumper, value: dumper.represent_data(value.value))


def yaml_text(data: Any, flow: bool | None = None) -> str:
    """``data`` as safe YAML, keys in their order; enum options as their values (read back as plain strings)."""
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=flow)


def write_yaml(path: Path | str, data: Any) -> None:
    write_text(path, yaml_text(data))


def write_json(path: Path | str, data: Any) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def read_yaml(path: Path | str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise FormatError(path, f"invalid YAML: {e}") from e


def read_json(path: Path | str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise FormatError(path, f"invalid JSON: {e}") from e


def write_npz(path: Path | str, arrays: dict[str, np.ndarray], compressed: bool = False) -> None:
    """An ``.npz`` archive written whole or not at all (a temporary file renamed into place)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)


@contextlib.contextmanager
def read_npz(path: Path | str, what: str, missing_hint: str = "") -> Iterator[Any]:
    """Open an ``.npz`` archive (no pickles) for the ``with`` block.

    A missing, truncated or incomplete file, a missing array or a value the
    block cannot convert is a FormatError naming the file and ``what`` it should
    hold; a FormatError raised in the block passes through unchanged.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, f"{what} not found" + (f" ({missing_hint})" if missing_hint else ""))
    try:
        with np.load(path, allow_pickle=False) as z:
            yield z
    except FormatError:
        raise
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
        raise FormatError(path, f"unreadable {what}: {e}") from e


def npz_meta(z: Any, path: Path | str, fmt: str, versions: tuple[int, ...], what: str) -> dict[str, Any]:
    """The archive's JSON ``meta`` record, checked to be format ``fmt`` at one of ``versions``."""
    meta = json.loads(str(z["meta"]))
    if not isinstance(meta, dict):
        raise FormatError(path, f"not {what} (its meta record is not a JSON object)")
    if meta.get("format") != fmt:
        raise FormatError(path, f"not {what} (format {meta.get('format')!r})")
    if meta.get("version") not in versions:
        raise FormatError(path, f"{what} format version {meta.get('version')}, this reader knows {list(versions)}")
    return meta


def sha256_file(path: Path | str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------ colour


def write_color_png(path: Path | str, color: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB as an 8-bit PNG."""
    color = np.asarray(color)
    if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise FormatError(path, f"colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(color, mode="RGB").save(tmp, format="PNG")


def read_color(path: Path | str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a colour image (PNG or JPEG) as (H, W, 3) uint8 RGB; ``shape`` = (H, W) to check."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        with Image.open(path) as im:
            if im.mode not in ("RGB", "RGBA", "L"):
                raise FormatError(path, f"colour image has unsupported mode {im.mode}")
            arr = np.asarray(im.convert("RGB"))
    except (OSError, SyntaxError) as e:
        raise FormatError(path, f"unreadable image: {e}") from e
    if shape is not None and arr.shape[:2] != tuple(shape):
        raise FormatError(path, f"image is {arr.shape[1]}x{arr.shape[0]}, expected {shape[1]}x{shape[0]}")
    return arr


# ------------------------------------------------------------------------- depth


def _check_depth(path: Path | str, depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype != np.float32:
        raise FormatError(path, f"depth must be (H, W) float32 metres, got {depth.shape} {depth.dtype}")
    if np.isnan(depth).any():
        raise FormatError(path, "depth contains NaN (use 0 for invalid pixels)")
    if (depth < 0).any() or np.isinf(depth).any():
        raise FormatError(path, "depth contains negative or infinite values (use 0 for invalid pixels)")
    return depth


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float32 metres (0 = invalid) -> uint16 millimetres (0 = invalid, too deep -> 0)."""
    mm = np.rint(depth.astype(np.float64) * DEPTH_PNG_SCALE)
    mm[(depth <= 0) | (depth > DEPTH_PNG_MAX_M)] = 0
    return mm.astype(np.uint16)


def write_depth_exr(path: Path | str, depth: np.ndarray) -> None:
    """Write (H, W) float32 planar depth in metres as a single-channel ("Z") OpenEXR."""
    import OpenEXR

    depth = _check_depth(path, depth)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        OpenEXR.File(header, {EXR_DEPTH_CHANNEL: np.ascontiguousarray(depth)}).write(str(tmp))


def read_depth_exr(path: Path | str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read planar depth (H, W) float32 metres from an OpenEXR file's "Z" channel."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        channels = OpenEXR.File(str(path)).channels()
    except Exception as e:  # the bindings raise a bare RuntimeError
        raise FormatError(path, f"unreadable OpenEXR: {e}") from e
    if EXR_DEPTH_CHANNEL not in channels:
        raise FormatError(path, f"no '{EXR_DEPTH_CHANNEL}' channel (has {sorted(channels)})")
    depth = np.asarray(channels[EXR_DEPTH_CHANNEL].pixels)
    if depth.dtype != np.float32:
        raise FormatError(path, f"depth channel is {depth.dtype}, expected float32")
    if shape is not None and depth.shape != tuple(shape):
        raise FormatError(path, f"depth is {depth.shape[1]}x{depth.shape[0]}, expected {shape[1]}x{shape[0]}")
    return _check_depth(path, depth)


def write_depth_png(path: Path | str, depth_mm: np.ndarray) -> None:
    """Write (H, W) uint16 millimetres (0 = invalid) as a 16-bit PNG."""
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise FormatError(path, f"depth PNG data must be (H, W) uint16 mm, got {depth_mm.shape} {depth_mm.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(depth_mm).save(tmp, format="PNG")


def read_depth_png(path: Path | str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit depth PNG as (H, W) uint16 millimetres, unchanged."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except (OSError, SyntaxError) as e:
        raise FormatError(path, f"unreadable image: {e}") from e
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint8):
        raise FormatError(path, f"depth PNG must be single-channel 16-bit, got {arr.shape} {arr.dtype}")
    if arr.dtype != np.uint16:  # PIL gives int32 for mode I;16 on some versions
        arr = arr.astype(np.uint16)
    if shape is not None and arr.shape != tuple(shape):
        raise FormatError(path, f"depth is {arr.shape[1]}x{arr.shape[0]}, expected {shape[1]}x{shape[0]}")
    return arr


def mm_to_depth(depth_mm: np.ndarray, invalid: tuple[int, ...] = (0, 65535)) -> np.ndarray:
    """uint16 millimetres -> float32 metres; the ``invalid`` codes become 0."""
    depth = depth_mm.astype(np.float32) / np.float32(DEPTH_PNG_SCALE)
    depth[np.isin(depth_mm, invalid)] = 0.0
    return depth


# ------------------------------------------------------------------------- poses


def format_matrix(matrix: np.ndarray) -> str:
    """Text for a matrix, one row a line, with every float written exactly (repr)."""
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.asarray(matrix))


def write_pose(path: Path | str, pose: np.ndarray, allow_nan: bool = False) -> None:
    """Write a (4, 4) ``world_from_cam`` pose as text; ``allow_nan`` for "no estimate"."""
    pose = np.asarray(pose, dtype=np.float64)
    if allow_nan and np.isnan(pose).all():
        write_text(path, format_matrix(pose))
        return
    try:
        check_rigid(pose, "pose")
    except PoseError as e:
        raise FormatError(path, str(e)) from e
    write_text(path, format_matrix(pose))


def read_matrix(path: Path | str, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated float matrix of the given shape."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise FormatError(path, f"not a numeric matrix: {e}") from e
    if m.shape != shape:
        raise FormatError(path, f"expected a {shape[0]}x{shape[1]} matrix, got {m.shape[0]}x{m.shape[1]}")
    return m


def read_pose(path: Path | str, allow_nan: bool = False) -> np.ndarray:
    """Read a rigid (4, 4) pose; ``allow_nan`` accepts an all-NaN "no estimate" pose."""
    m = read_matrix(path, (4, 4))
    if allow_nan and np.isnan(m).all():
        return m
    try:
        return check_rigid(m, "pose")
    except PoseError as e:
        raise FormatError(path, str(e).removeprefix("pose: ")) from e


# -------------------------------------------------------------------------- mesh

_PLY_VERTEX = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
_PLY_FACE = np.dtype([("k", "u1"), ("i", "<i4", 3)])


def _ply_header(n_vertices: int, n_faces: int, comment: str = "") -> bytes:
    return (
        "ply\nformat binary_little_endian 1.0\n"
        + (f"comment {comment}\n" if comment else "")
        + f"element vertex {n_vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")


def write_mesh_ply(path: Path | str, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
                   comment: str = "") -> None:
    """The scene mesh format: binary PLY, float32 xyz + uint8 rgb (sRGB) per vertex, int32 triangles.

    The bytes depend only on the arrays and the optional one-line ``comment``
    (no timestamps), so the same scene gives the same checksum. Open3D,
    Mitsuba (colours as the mesh attribute ``vertex_color``, 0-255) and
    Blender read it.
    """
    if "\n" in comment:
        raise FormatError(path, "a PLY comment must be one line")
    vertices, triangles, colors = np.asarray(vertices), np.asarray(triangles), np.asarray(colors)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise FormatError(path, f"vertices must be finite (N, 3), got {vertices.shape}")
    if colors.shape != vertices.shape or colors.dtype != np.uint8:
        raise FormatError(path, f"colours must be (N, 3) uint8 like the vertices, got {colors.shape} {colors.dtype}")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or (len(triangles) and (
            triangles.min() < 0 or triangles.max() >= len(vertices))):
        raise FormatError(path, "triangles must be (M, 3) indices into the vertices")
    v = np.empty(len(vertices), _PLY_VERTEX)
    v["p"] = vertices
    v["c"] = colors
    f = np.empty(len(triangles), _PLY_FACE)
    f["k"] = 3
    f["i"] = triangles
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(_ply_header(len(v), len(f), comment))
            fh.write(v.tobytes())
            fh.write(f.tobytes())


def read_mesh_ply(path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a mesh written by ``write_mesh_ply``: vertices (N, 3) float32, triangles (M, 3) int32, colours (N, 3) uint8."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FormatError(path, "not a PLY file")
    header = data[: end + len(b"end_header\n")]
    lines = header.decode("ascii", "replace").splitlines()
    try:
        n_v = int(next(l.split()[2] for l in lines if l.startswith("element vertex")))
        n_f = int(next(l.split()[2] for l in lines if l.startswith("element face")))
    except (StopIteration, ValueError, IndexError) as e:
        raise FormatError(path, "PLY header lacks vertex or face counts") from e
    comment = next((l[len("comment "):] for l in lines if l.startswith("comment ")), "")
    if header != _ply_header(n_v, n_f, comment):
        raise FormatError(path, "PLY layout differs from the scene mesh format (xyz float, rgb uchar, int faces)")
    body = np.frombuffer(data, np.uint8, offset=len(header))
    need = n_v * _PLY_VERTEX.itemsize + n_f * _PLY_FACE.itemsize
    if body.size != need:
        raise FormatError(path, f"PLY body has {body.size} bytes, expected {need}")
    v = body[: n_v * _PLY_VERTEX.itemsize].view(_PLY_VERTEX)
    f = body[n_v * _PLY_VERTEX.itemsize:].view(_PLY_FACE)
    if n_f and (f["k"] != 3).any():
        raise FormatError(path, "PLY faces must all be triangles")
    return v["p"].copy(), f["i"].astype(np.int32), v["c"].copy()


def yaml_names(folder: Path) -> list[str]:
    """The names (stems) of the YAML files in ``folder``, sorted."""
    return sorted(p.stem for p in Path(folder).glob("*.yaml"))


def named_yaml(name_or_path: str | Path, folder: Path, what: str) -> Path:
    """A YAML file given by name (``mini``: ``folder/mini.yaml``) or by path; ``what`` names it in errors."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise FormatError(p, f"{what} file not found")
        return p
    p = Path(folder) / f"{name_or_path}.yaml"
    if not p.is_file():
        raise FormatError(p, f"no {what} named {str(name_or_path)!r}; available: {yaml_names(folder)}")
    return p
