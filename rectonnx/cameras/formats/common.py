"""What the readers share: the pinhole-style pixel affine and the one-camera index check."""

from __future__ import annotations

import numpy as np

from ...errors import CameraIndexError
from ..base import Camera
from .fields import build


def affine_camera(where: str, lens: object, width: int, height: int, fx: float, fy: float,
                  cx: float, cy: float, skew: float = 0.0,
                  up: np.ndarray | None = None) -> Camera:
    """uv = (fx m_x + skew m_y + cx, fy m_y + cy): the pixel map of every pinhole-style
    calibration (principal point already in our convention, (0, 0) = top-left centre)."""
    kw = {"up": up} if up is not None else {}
    return build(where, Camera, lens=lens, width=width, height=height,
                 A=np.array([[fx, skew], [0.0, fy]]), c=np.array([cx, cy]), source=where,
                 **kw)


def single(where: str, camera: int, what: str) -> None:
    """Refuse a camera index other than 0 for a format that holds one camera."""
    if camera != 0:
        raise CameraIndexError(f"{where}: {what} holds one camera; camera index {camera} is out "
                            "of range")
