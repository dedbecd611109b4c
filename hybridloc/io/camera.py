"""Camera models: pinhole intrinsics with OpenCV distortion, and the TUM RGB-D cameras."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels and the image size; ``dist``: k1 k2 p1 p2 k3 (OpenCV)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return Camera(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                      (self.cy + 0.5) * sy - 0.5, self.dist)


#: TUM RGB-D freiburg1 (640x480), with its distortion.
FREIBURG1 = Camera(640, 480, 517.3, 516.5, 318.6, 255.3,
                   (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
