"""Unified camera model with radial-tangential distortion (Mei & Rives 2007).

Kalibr "omni" (+ "radtan"), camodocal / VINS "MEI". The unit ray is moved along z by xi and
projected, m_u = (x, y) / (z + xi), then distorted (see distortion.py); pixels are
(gamma1, gamma2) times m plus (u0, v0). For xi <= 1 the projection holds for z > -xi; for
xi > 1 (mirrors, very wide lenses) it folds at z = -1 / xi. Both limits are where
r(theta) = sin / (cos + xi) stops increasing, which is how the range is found here.
"""

from __future__ import annotations

import numpy as np

from ..errors import RectonnxError
from .distortion import RadTanLens
from .radial import RadialLens, unit_rays


class UnifiedSphereLens(RadialLens):
    """The undistorted unified projection, with its closed-form inverse."""

    name = "unified_sphere"

    def __init__(self, xi: float):
        if not xi >= 0:
            raise RectonnxError(f"unified: xi must be >= 0, got {xi}")
        self.xi = float(xi)
        self._setup()

    def params(self) -> dict:
        return {"xi": self.xi}

    def r_of_theta(self, theta):
        theta = np.asarray(theta, dtype=np.float64)
        return np.sin(theta) / (np.cos(theta) + self.xi)

    def dr_dtheta(self, theta):
        theta = np.asarray(theta, dtype=np.float64)
        c = np.cos(theta)
        return (1 + self.xi * c) / (c + self.xi) ** 2

    def project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """m_u = (x, y) / (z + xi) of the unit ray."""
        return self._divided(rays, rays[..., 2] + self.xi)

    def unproject(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = np.asarray(m, dtype=np.float64)
        xi = self.xi
        r2, valid = self._squared_radius(m)
        k = (xi + np.sqrt(np.maximum(1 + (1 - xi * xi) * r2, 0.0))) / (1 + r2)
        return unit_rays(k * m[..., 0], k * m[..., 1], k - xi), valid


class UnifiedLens(RadTanLens):
    """Mei's model: unified sphere (xi) + radial-tangential distortion."""

    name = "unified"

    def __init__(self, xi: float, k1: float = 0.0, k2: float = 0.0, p1: float = 0.0,
                 p2: float = 0.0, k3: float = 0.0):
        super().__init__(UnifiedSphereLens(xi), k1, k2, p1, p2, k3)
        self.xi = float(xi)

    def params(self) -> dict:
        return {"xi": self.xi, **self.distortion_params()}
