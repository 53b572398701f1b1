"""Double Sphere (Usenko, Demmel, Cremers 2018; Basalt "ds", Kalibr "ds").

A unit ray p is moved along z by xi onto a second unit sphere, then projected by a unified
camera of parameter alpha:

    d2 = |(x, y, z + xi)|,   m = (x, y) / (alpha d2 + (1 - alpha)(z + xi))

The projection is radially symmetric, r(theta) = sin / (alpha d2 + (1 - alpha)(cos + xi)),
and is injective only while r grows with theta; past that angle (z > -w2 in the paper) rays
have no pixel and pixels beyond r(theta_max) (r^2 > 1 / (2 alpha - 1) for alpha > 0.5) have
no ray. The range is found from r(theta) itself, so it is the model's true one. The inverse
is the paper's closed form.
"""

from __future__ import annotations

import numpy as np

from ..errors import RectonnxError
from .radial import RadialLens, unit_rays


class DoubleSphereLens(RadialLens):
    name = "double_sphere"

    def __init__(self, xi: float, alpha: float):
        if not 0.0 <= alpha <= 1.0:
            raise RectonnxError(f"double_sphere: alpha must be in [0, 1], got {alpha}")
        if not xi > -1.0:
            raise RectonnxError(f"double_sphere: xi must be greater than -1, got {xi}")
        self.xi, self.alpha = float(xi), float(alpha)
        self._setup()

    def params(self) -> dict:
        return {"xi": self.xi, "alpha": self.alpha}

    def _parts(self, theta):
        s, c = np.sin(theta), np.cos(theta)
        u = c + self.xi
        d2 = np.sqrt(s * s + u * u)
        den = self.alpha * d2 + (1 - self.alpha) * u
        return s, c, d2, den

    def r_of_theta(self, theta):
        s, _, _, den = self._parts(np.asarray(theta, dtype=np.float64))
        return s / den

    def dr_dtheta(self, theta):
        s, c, d2, den = self._parts(np.asarray(theta, dtype=np.float64))
        return (c * den + s * s * (self.alpha * self.xi / d2 + 1 - self.alpha)) / den ** 2

    def project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Straight from the unit ray, no angles: the paper's formula with d1 = 1."""
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        u = z + self.xi
        return self._divided(rays, self.alpha * np.sqrt(x * x + y * y + u * u)
                             + (1 - self.alpha) * u)

    def unproject(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = np.asarray(m, dtype=np.float64)
        a, xi = self.alpha, self.xi
        r2, valid = self._squared_radius(m)
        mz = (1 - a * a * r2) / (a * np.sqrt(np.maximum(1 - (2 * a - 1) * r2, 0.0)) + 1 - a)
        k = (mz * xi + np.sqrt(np.maximum(mz * mz + (1 - xi * xi) * r2, 0.0))) / (mz * mz + r2)
        return unit_rays(k * m[..., 0], k * m[..., 1], k * mz - xi), valid
