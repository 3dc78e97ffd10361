"""Chessboard spec, corner detection, ordering and averaging: images in, correspondences out.

The default board is the one of 001_affa00cbb594a16f.txt: 21 x 17 inner corners, 10 cm squares,
the reference (top-left) corner at field (-100, 80) cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BoardSpec:
    """Inner-corner grid of a chessboard lying on the field.

    Corner (row j, column i) sits at field (origin_x + i * square, origin_y - j * square, z_cm):
    columns run along the field's +x, rows along its -y, so that the reference corner is the
    top-left one in the image when the field's +x points to the image's right.
    """

    cols: int = 21
    rows: int = 17
    square_cm: float = 10.0
    origin_cm: tuple[float, float] = (-100.0, 80.0)
    z_cm: float = 0.0

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"a board needs at least 3 x 3 inner corners, got {self.cols} x "
                             f"{self.rows}")
        if not self.square_cm > 0:
            raise ValueError(f"square_cm must be positive, got {self.square_cm}")
        object.__setattr__(self, "origin_cm", (float(self.origin_cm[0]),
                                               float(self.origin_cm[1])))

    @classmethod
    def parse(cls, size: str, square_cm: float = 10.0,
              origin_cm: tuple[float, float] = (-100.0, 80.0)) -> BoardSpec:
        """`"21x17"` (inner corners, columns x rows) and the square and reference corner."""
        try:
            cols, rows = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise ValueError(f"board size must look like 21x17, got {size!r}") from None
        return cls(cols, rows, square_cm, origin_cm)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def size_text(self) -> str:
        return f"{self.cols} x {self.rows}"

    def corners_cm(self) -> np.ndarray:
        """Field positions (rows * cols, 3) of the inner corners in row-major order."""
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        x = self.origin_cm[0] + i * self.square_cm
        y = self.origin_cm[1] - j * self.square_cm
        return np.stack([x.ravel(), y.ravel(), np.full(x.size, self.z_cm)], axis=1).astype(float)

    def square_centres_cm(self) -> np.ndarray:
        """Field positions of the centres of the squares between inner corners: points that
        are not corners, for testing a fit between its training points."""
        i, j = np.meshgrid(np.arange(self.cols - 1) + 0.5, np.arange(self.rows - 1) + 0.5)
        x = self.origin_cm[0] + i * self.square_cm
        y = self.origin_cm[1] - j * self.square_cm
        return np.stack([x.ravel(), y.ravel(), np.full(x.size, self.z_cm)], axis=1).astype(float)

    def extent_cm(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the printed squares (one square beyond the corners)."""
        x0, y0, s = self.origin_cm[0], self.origin_cm[1], self.square_cm
        return (x0 - s, x0 + self.cols * s, y0 - self.rows * s, y0 + s)

    def radius_cm(self) -> float:
        return 0.5 * math.hypot((self.cols - 1) * self.square_cm, (self.rows - 1) * self.square_cm)
