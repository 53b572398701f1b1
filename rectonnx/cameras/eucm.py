"""Extended Unified Camera Model (Khomutenko, Garcia, Martinet 2016; Basalt "eucm" / "ucm").

    rho = sqrt(beta (x^2 + y^2) + z^2),   m = (x, y) / (alpha rho + (1 - alpha) z)

beta = 1 is the unified model in Basalt's parametrisation (Basalt "ucm"). Radially
symmetric; the valid range is where r(theta) increases (z > -w rho in the paper), pixels past
r(theta_max) (r^2 > 1 / (beta (2 alpha - 1)) for alpha > 0.5) have no ray. Closed-form
inverse from the paper.
"""

from __future__ import annotations

import numpy as np

from ..errors import RectonnxError
from .radial import RadialLens, unit_rays


class EucmLens(RadialLens):
    name = "eucm"

    def __init__(self, alpha: float, beta: float = 1.0):
        if not 0.0 <= alpha <= 1.0:
            raise RectonnxError(f"eucm: alpha must be in [0, 1], got {alpha}")
        if not beta > 0:
            raise RectonnxError(f"eucm: beta must be positive, got {beta}")
        self.alpha, self.beta = float(alpha), float(beta)
        self._setup()

    def params(self) -> dict:
        return {"alpha": self.alpha, "beta": self.beta}

    def _parts(self, theta):
        s, c = np.sin(theta), np.cos(theta)
        q = np.sqrt(self.beta * s * s + c * c)
        den = self.alpha * q + (1 - self.alpha) * c
        return s, c, q, den

    def r_of_theta(self, theta):
        s, _, _, den = self._parts(np.asarray(theta, dtype=np.float64))
        return s / den

    def dr_dtheta(self, theta):
        s, c, q, den = self._parts(np.asarray(theta, dtype=np.float64))
        dden = self.alpha * (self.beta - 1) * s * c / q - (1 - self.alpha) * s
        return (c * den - s * dden) / den ** 2

    def project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Straight from the unit ray, no angles."""
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        return self._divided(rays, self.alpha * np.sqrt(self.beta * (x * x + y * y) + z * z)
                             + (1 - self.alpha) * z)

    def unproject(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = np.asarray(m, dtype=np.float64)
        a, b = self.alpha, self.beta
        r2, valid = self._squared_radius(m)
        mz = (1 - b * a * a * r2) / (
            a * np.sqrt(np.maximum(1 - (2 * a - 1) * b * r2, 0.0)) + 1 - a)
        return unit_rays(m[..., 0], m[..., 1], mz), valid
