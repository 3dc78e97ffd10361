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


# --- detection ------------------------------------------------------------------------------

import cv2  # noqa: E402 - the spec above is usable without OpenCV's import cost

from calib.errors import (  # noqa: E402
    BoardIncompleteError,
    BoardNotFoundError,
    BoardSizeError,
    NotEnoughDataError,
)

_SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


@dataclass(frozen=True)
class Coverage:
    """Which part of the image the corners cover."""

    hull_fraction: float  # convex hull area over image area
    bbox_px: tuple[float, float, float, float]  # u_min, v_min, u_max, v_max
    cells: tuple[str, ...]  # 4 rows of 4 characters: '#' covered, '.' not

    def text(self) -> str:
        u0, v0, u1, v1 = self.bbox_px
        return (f"corners cover {100 * self.hull_fraction:.0f}% of the image, "
                f"u {u0:.0f}-{u1:.0f} px, v {v0:.0f}-{v1:.0f} px; cells "
                + "/".join(self.cells))


def coverage(px: np.ndarray, image_size: tuple[int, int]) -> Coverage:
    w, h = image_size
    pts = np.asarray(px, np.float32).reshape(-1, 2)
    hull = cv2.convexHull(pts)
    frac = float(cv2.contourArea(hull)) / float(w * h)
    cells = []
    for r in range(4):
        row = ""
        for c in range(4):
            inside = ((pts[:, 0] >= c * w / 4) & (pts[:, 0] < (c + 1) * w / 4)
                      & (pts[:, 1] >= r * h / 4) & (pts[:, 1] < (r + 1) * h / 4))
            row += "#" if inside.any() else "."
        cells.append(row)
    return Coverage(frac, (float(pts[:, 0].min()), float(pts[:, 1].min()),
                           float(pts[:, 0].max()), float(pts[:, 1].max())), tuple(cells))


@dataclass
class Correspondences:
    """Board corners in the image, ordered as `spec.corners_cm()`, averaged over frames."""

    spec: BoardSpec
    px: np.ndarray  # (rows * cols, 2)
    image_size: tuple[int, int]
    frames: int
    spread_px: float  # largest standard deviation of a corner across the frames

    @property
    def field_cm(self) -> np.ndarray:
        return self.spec.corners_cm()

    @property
    def ring(self) -> np.ndarray:
        """The outer ring of corners (kept in every training split)."""
        r = np.zeros((self.spec.rows, self.spec.cols), bool)
        r[0] = r[-1] = r[:, 0] = r[:, -1] = True
        return r.ravel()

    def coverage(self) -> Coverage:
        return coverage(self.px, self.image_size)


def _gray(image: np.ndarray) -> np.ndarray:
    if image is None or not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise ValueError("expected an image array (H x W or H x W x 3)")
    if image.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit image, got {image.dtype}")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _find(gray: np.ndarray, pattern: tuple[int, int], larger: bool):
    flags = _SB_FLAGS | (cv2.CALIB_CB_LARGER if larger else 0)
    ok, corners, meta = cv2.findChessboardCornersSBWithMeta(gray, pattern, flags)
    if not ok or corners is None:
        return None
    corners = np.asarray(corners, float).reshape(-1, 2)  # OpenCV 5 may give (N, 2) or (N, 1, 2)
    shape = meta.shape if meta is not None and meta.size == len(corners) else (pattern[1],
                                                                               pattern[0])
    return corners.reshape(shape[0], shape[1], 2)


def _margin_sides(gray: np.ndarray, grid: np.ndarray) -> list[str]:
    """Sides of the found grid ("top", "bottom", "left", "right" in the grid's own order)
    beyond which the board does not end in a bright quiet margin: there it continues, hidden
    or out of view. Samples one and a half squares beyond the outer corners."""
    h, w = gray.shape
    bright = []
    for j in range(grid.shape[0] - 1):
        for i in range(grid.shape[1] - 1):
            c = grid[j:j + 2, i:i + 2].reshape(-1, 2).mean(axis=0)
            u, v = int(round(c[0])), int(round(c[1]))
            if 0 <= u < w and 0 <= v < h:
                bright.append(float(gray[v, u]))
    if not bright:
        return ["top", "bottom", "left", "right"]
    light = float(np.percentile(bright, 90))
    dark = float(np.percentile(bright, 10))
    cut = []
    sides = (("top", grid[0], grid[1]), ("bottom", grid[-1], grid[-2]),
             ("left", grid[:, 0], grid[:, 1]), ("right", grid[:, -1], grid[:, -2]))
    for side, line, inward in sides:
        probe = line + 1.5 * (line - inward)
        vals = []
        for u, v in probe:
            if not (0 <= u < w - 0.5 and 0 <= v < h - 0.5):
                vals = None
                break
            vals.append(float(gray[int(round(v)), int(round(u))]))
        if vals is None or min(vals) < dark + 0.6 * (light - dark):
            cut.append(side)
    return cut


def _orientations(grid: np.ndarray, spec: BoardSpec) -> list[np.ndarray]:
    """The grid re-indexed in every way that gives spec.rows x spec.cols and keeps the
    image's handedness (a camera does not mirror the field)."""
    out = []
    for g in (grid, grid.transpose(1, 0, 2)):
        if g.shape[:2] != (spec.rows, spec.cols):
            continue
        for cand in (g, g[::-1], g[:, ::-1], g[::-1, ::-1]):
            d_col = (cand[:, -1] - cand[:, 0]).mean(axis=0)   # towards field +x
            d_row = (cand[-1] - cand[0]).mean(axis=0)         # towards field -y
            if d_col[0] * d_row[1] - d_col[1] * d_row[0] > 0:
                out.append(cand)
    return out


def order_corners(grid: np.ndarray, spec: BoardSpec, x_direction_deg: float = 0.0,
                  model=None) -> np.ndarray:
    """The corners ordered as spec.corners_cm(), whichever end the detector started from.

    The board looks the same after a half turn, so the order comes from outside: the current
    model when given (the candidate it maps closest to the board's field positions), otherwise
    the configured direction of the field's +x in the image (degrees counter-clockwise from
    the image's right, as seen on screen)."""
    cands = _orientations(grid, spec)
    if not cands:
        raise BoardSizeError(f"found a {grid.shape[1]} x {grid.shape[0]} corner grid, expected "
                             f"{spec.size_text}")
    if model is not None:
        field = spec.corners_cm()[:, :2]

        def err(c):
            return float(np.nanmean(np.linalg.norm(model(c.reshape(-1, 2)) - field, axis=1)))

        best = min(cands, key=err)
    else:
        a = np.radians(x_direction_deg)
        want = np.array([np.cos(a), -np.sin(a)])  # image v points down

        def score(c):
            d = (c[:, -1] - c[:, 0]).mean(axis=0)
            return float(d @ want / (np.linalg.norm(d) + 1e-12))

        best = max(cands, key=score)
    return best.reshape(-1, 2).copy()


def detect_corners(image: np.ndarray, spec: BoardSpec, x_direction_deg: float = 0.0,
                   model=None, name: str = "image") -> np.ndarray:
    """The board's inner corners in `image`, sub-pixel, ordered as spec.corners_cm().

    Raises BoardNotFoundError (no board), BoardSizeError (a whole board of another size) or
    BoardIncompleteError (part of the board hidden or out of view), naming what was seen."""
    gray = _gray(image)
    grid = _find(gray, (spec.cols, spec.rows), larger=False)
    if grid is None:
        # Find whatever board is there, to say what is wrong with it: the largest grid that
        # grows from a few seed sizes (with noise, growth from one seed can stop early).
        grids = [g for p in ((3, 3), (5, 5), (7, 7)) if (g := _find(gray, p, larger=True))
                 is not None]
        grid = max(grids, key=lambda g: g.shape[0] * g.shape[1]) if grids else None
        if grid is None:
            raise BoardNotFoundError(f"{name}: no chessboard found (expected {spec.size_text} "
                                     "inner corners)")
        found = f"{grid.shape[1]} x {grid.shape[0]}"
        if grid.shape[0] * grid.shape[1] < max(12, 0.15 * spec.n_corners):
            # A few X-junctions (a robot's marker, crossing lines) are not a board.
            raise BoardNotFoundError(f"{name}: no chessboard found (expected {spec.size_text} "
                                     f"inner corners; only a {found} chessboard-like pattern)")
        dims = sorted(grid.shape[:2])
        want = sorted((spec.rows, spec.cols))
        if dims == want:
            pass  # found the right board with the larger search: use it
        elif dims[0] > want[0] or dims[1] > want[1]:
            raise BoardSizeError(f"{name}: found a {found} corner board, expected "
                                 f"{spec.size_text}")
        else:
            cut = _margin_sides(gray, grid)
            if not cut:
                raise BoardSizeError(f"{name}: found a whole {found} corner board, expected "
                                     f"{spec.size_text} (check calibration.board_cols/rows)")
            raise BoardIncompleteError(
                f"{name}: only {found} of the {spec.size_text} corners are visible; the board "
                f"continues beyond the found part on {len(cut)} side(s): partly hidden or out of "
                "view")
    return order_corners(grid, spec, x_direction_deg, model)


def correspondences(images: list[np.ndarray], spec: BoardSpec, x_direction_deg: float = 0.0,
                    model=None, max_spread_px: float = 1.0, names: list[str] | None = None
                    ) -> Correspondences:
    """Corners detected in each image and averaged; frames that disagree with the median by
    more than `max_spread_px` (the board or camera moved) are an error, not averaged in."""
    if not images:
        raise NotEnoughDataError("no images given")
    names = names or [f"frame {i}" for i in range(len(images))]
    shape = images[0].shape[:2]
    found = []
    for img, name in zip(images, names, strict=True):
        if img.shape[:2] != shape:
            raise ValueError(f"{name}: size {img.shape[1]}x{img.shape[0]} differs from the first "
                             f"image's {shape[1]}x{shape[0]}")
        found.append(detect_corners(img, spec, x_direction_deg, model, name))
    stack = np.stack(found)
    med = np.median(stack, axis=0)
    dev = np.linalg.norm(stack - med, axis=2).max(axis=1)
    if (dev > max_spread_px).any():
        bad = [names[i] for i in np.flatnonzero(dev > max_spread_px)]
        raise NotEnoughDataError(f"the board moved between frames ({', '.join(bad)} differ by "
                                 f"up to {dev.max():.2f} px): capture it again, still")
    spread = float(stack.std(axis=0).max()) if len(stack) > 1 else 0.0
    return Correspondences(spec, stack.mean(axis=0), (shape[1], shape[0]), len(stack), spread)
