"""Geometric conventions shared by every part of the toolkit.

One place for: camera poses, the Blender-to-OpenCV camera flip, the agent's
planar pose, pinhole intrinsics and pose-error metrics.

Frames and units
----------------
* World frame: right-handed, z up (Blender's), metres.
* Camera frame: OpenCV (x right, y down, z forward), metres.
* A pose is a 4x4 float64 ``world_from_cam`` matrix (camera-to-world): it maps
  homogeneous camera-frame points to the world frame. Files store the same
  matrix (7-Scenes convention).
* Blender cameras look down their local -z with +y up; their matrix_world is
  turned into ``world_from_cam`` by right-multiplying ``BLENDER_FROM_OPENCV``.
* The agent's planar pose is (x, y, yaw): position on the floor plane, camera
  ``AGENT_CAMERA_HEIGHT`` metres above the floor, looking horizontally.
  yaw = 0 looks along +y; moving forward by d is x -= d sin(yaw),
  y += d cos(yaw) (the paper's code); yaw is wrapped to [0, 2 pi).
* Pose errors: rotation in degrees (angle of R_a R_b^T), translation in
  centimetres (Euclidean distance of the camera centres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Right-multiplying a Blender camera matrix by this gives the OpenCV camera
# (flip y and z). The matrix is its own inverse.
BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])

AGENT_CAMERA_HEIGHT = 1.0  # metres above the floor
# Max |R^T R - I| and |det R - 1| accepted as rigid. Captured poses are not
# exactly orthonormal (7-Scenes KinectFusion poses deviate by up to 5e-4);
# a scaled or sheared matrix is off by far more.
RIGID_TOLERANCE = 5e-3


class PoseError(ValueError):
    """A matrix that should be a rigid 4x4 pose is not."""


# --------------------------------------------------------------------------- poses


def check_rigid(pose: np.ndarray, what: str = "pose") -> np.ndarray:
    """Return ``pose`` as a float64 (4, 4) array, or raise PoseError naming ``what``.

    Accepts rotations orthonormal to ``RIGID_TOLERANCE``, a finite translation
    and a last row of exactly (0, 0, 0, 1).
    """
    a = np.asarray(pose, dtype=np.float64)
    if a.shape != (4, 4):
        raise PoseError(f"{what}: expected a 4x4 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PoseError(f"{what}: contains NaN or infinity")
    if not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise PoseError(f"{what}: last row is {a[3].tolist()}, expected [0, 0, 0, 1]")
    r = a[:3, :3]
    orth = np.abs(r.T @ r - np.eye(3)).max()
    det = np.linalg.det(r)
    if orth > RIGID_TOLERANCE or abs(det - 1.0) > RIGID_TOLERANCE:
        raise PoseError(
            f"{what}: rotation part is not rigid (|R^T R - I| = {orth:.2e}, det = {det:.6f})"
        )
    return a


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, exact for rigid input."""
    r = pose[:3, :3]
    t = pose[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def opencv_from_blender_camera(blender_world_from_cam: np.ndarray) -> np.ndarray:
    """Blender camera matrix_world (4, 4) -> OpenCV ``world_from_cam`` (4, 4)."""
    return np.asarray(blender_world_from_cam, dtype=np.float64) @ BLENDER_FROM_OPENCV


def blender_camera_from_opencv(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenCV ``world_from_cam`` (4, 4) -> Blender camera matrix_world (4, 4)."""
    return np.asarray(world_from_cam, dtype=np.float64) @ BLENDER_FROM_OPENCV


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


# --------------------------------------------------------------------- planar pose


def wrap_yaw(yaw: float) -> float:
    """Wrap an angle in radians to [0, 2 pi)."""
    w = math.fmod(yaw, 2.0 * math.pi)
    if w < 0.0:
        w += 2.0 * math.pi
    # fmod of a tiny negative number can round up to exactly 2 pi.
    return 0.0 if w >= 2.0 * math.pi else w


@dataclass(frozen=True)
class PlanarPose:
    """The agent's pose on the floor plane: metres, metres, radians in [0, 2 pi)."""

    x: float
    y: float
    yaw: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PlanarPose.{name} must be finite, got {getattr(self, name)}")
        object.__setattr__(self, "yaw", wrap_yaw(self.yaw))

    def forward(self, distance: float) -> "PlanarPose":
        """Move ``distance`` metres along the viewing direction."""
        return PlanarPose(
            self.x - distance * math.sin(self.yaw), self.y + distance * math.cos(self.yaw), self.yaw
        )

    def turn(self, angle: float) -> "PlanarPose":
        """Turn by ``angle`` radians (positive = left, counter-clockwise seen from above)."""
        return PlanarPose(self.x, self.y, self.yaw + angle)

    def heading(self) -> np.ndarray:
        """Unit viewing direction in the world frame, shape (3,)."""
        return np.array([-math.sin(self.yaw), math.cos(self.yaw), 0.0])


def world_from_cam_planar(pose: PlanarPose, height: float = AGENT_CAMERA_HEIGHT) -> np.ndarray:
    """OpenCV ``world_from_cam`` (4, 4) of a level camera at ``height`` above (x, y).

    Columns of the rotation are the camera axes in the world: x (right),
    y (down = -z world) and z (forward = heading).
    """
    s, c = math.sin(pose.yaw), math.cos(pose.yaw)
    out = np.eye(4)
    out[:3, 0] = [c, s, 0.0]  # right = forward x up
    out[:3, 1] = [0.0, 0.0, -1.0]
    out[:3, 2] = [-s, c, 0.0]
    out[:3, 3] = [pose.x, pose.y, height]
    return out


def world_from_cam_look(position: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """OpenCV ``world_from_cam`` (4, 4) of a camera at ``position`` (3,) with heading ``yaw``
    (the planar convention) tilted up by ``pitch`` radians (negative looks down), no roll."""
    out = world_from_cam_planar(PlanarPose(0.0, 0.0, yaw))
    c, s = math.cos(pitch), math.sin(pitch)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about the camera x axis: z towards -y (up)
    out[:3, :3] = out[:3, :3] @ tilt
    out[:3, 3] = position
    return out


def planar_from_world_from_cam(world_from_cam: np.ndarray) -> PlanarPose:
    """Project an arbitrary camera pose onto the agent's plane: (x, y, yaw).

    The yaw is that of the camera's forward axis projected on the floor; the
    height, pitch and roll are dropped. Raises ValueError for a camera looking
    straight up or down (no defined yaw).
    """
    fwd = np.asarray(world_from_cam)[:3, 2]
    if math.hypot(fwd[0], fwd[1]) < 1e-9:
        raise ValueError("camera looks straight up or down: its yaw is undefined")
    yaw = math.atan2(-fwd[0], fwd[1])
    return PlanarPose(float(world_from_cam[0, 3]), float(world_from_cam[1, 3]), yaw)


# ---------------------------------------------------------------------- intrinsics


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel (u, v) centres are at integer + 0.5.

    The default is the paper's: 640x480, fx = fy = 480, principal point at the
    image centre.
    """

    width: int = 640
    height: int = 480
    fx: float = 480.0
    fy: float = 480.0
    cx: float = 320.0
    cy: float = 240.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics: image size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"Intrinsics.{name} must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics: focal lengths must be positive, got {self.fx}, {self.fy}")

    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]):
            raise ValueError(f"not a skew-free pinhole calibration matrix: {K.tolist()}")
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (e.g. 0.25 for 160x120)."""
        return Intrinsics(
            round(self.width * factor), round(self.height * factor),
            self.fx * factor, self.fy * factor, self.cx * factor, self.cy * factor,
        )

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame rays with z = 1 through every pixel centre."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """Planar depth (H, W) metres -> (H, W, 3) camera-frame points (0 depth -> origin)."""
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth shape {depth.shape} does not match intrinsics {self.height}x{self.width}")
        return self.pixel_rays() * depth[..., None]

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v)."""
        z = points_cam[:, 2]
        return np.stack(
            [self.fx * points_cam[:, 0] / z + self.cx, self.fy * points_cam[:, 1] / z + self.cy], axis=-1
        )


# -------------------------------------------------------------------- error metrics


def rotation_error_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle in degrees of the rotation R_a R_b^T, in [0, 180]."""
    cos = (np.trace(r_a @ r_b.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def pose_error(pose_a: np.ndarray, pose_b: np.ndarray) -> tuple[float, float]:
    """(rotation degrees, translation centimetres) between two ``world_from_cam`` poses.

    Symmetric in its arguments. A pose containing NaN (no estimate) gives
    (inf, inf), so it never counts as within any threshold.
    """
    if not (np.all(np.isfinite(pose_a)) and np.all(np.isfinite(pose_b))):
        return math.inf, math.inf
    rot = rotation_error_deg(pose_a[:3, :3], pose_b[:3, :3])
    trans = 100.0 * float(np.linalg.norm(pose_a[:3, 3] - pose_b[:3, 3]))
    return rot, trans


def within(pose_a: np.ndarray, pose_b: np.ndarray, cm: float = 5.0, deg: float = 5.0) -> bool:
    """True when the poses agree within ``cm`` centimetres AND ``deg`` degrees (strictly below)."""
    rot, trans = pose_error(pose_a, pose_b)
    return rot < deg and trans < cm


NO_ESTIMATE = np.full((4, 4), np.nan)  # the pose written where a localiser gives no estimate
