"""U_cu as a value: the relative pose ICP finds between observation and reference, and the stop threshold.

Frames and units: ICP maps the observed camera frame onto the reference camera frame, so for a correct
model its transform is ``inv(estimate) @ truth`` and U_cu is exactly the pose error of the estimate
(``aclkit.conventions.pose_error``). A failed registration gives ``ICP_FAILED`` = 100 / 100.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aclkit.conventions import rotation_error_deg

LAMBDA_CU = 5.0  # the paper's stop threshold, cm and degrees


@dataclass(frozen=True)
class CameraUncertainty:
    """U_cu: the relative pose ICP finds between observation and reference.

    rotation_deg: its rotation angle in degrees; translation_cm: its
    translation length in centimetres; converged: False when the registration
    failed (then both are 100).
    """

    rotation_deg: float
    translation_cm: float
    converged: bool

    def confident(self, cm: float = LAMBDA_CU, deg: float = LAMBDA_CU) -> bool:
        """The stop rule: both strictly below the thresholds (a failed registration never is)."""
        return self.converged and self.rotation_deg < deg and self.translation_cm < cm


ICP_FAILED = CameraUncertainty(100.0, 100.0, False)


def uncertainty_from_transform(T: np.ndarray | None) -> CameraUncertainty:
    """U_cu of an ICP transform: rotation angle (deg) and translation length (cm); ICP_FAILED for None."""
    if T is None or not np.all(np.isfinite(T)):
        return ICP_FAILED
    return CameraUncertainty(rotation_error_deg(T[:3, :3], np.eye(3)), 100.0 * float(np.linalg.norm(T[:3, 3])), True)
