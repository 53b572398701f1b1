"""Camera models (rays <-> pixels) and the readers of calibration files."""

from .base import Camera, Lens
from .formats import load_camera, load_cameras

__all__ = ["Camera", "Lens", "load_camera", "load_cameras"]
