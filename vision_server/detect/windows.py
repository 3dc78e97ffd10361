"""Full-resolution windows around candidates, unmixed into colour fractions.

All windows have the same size, so they are the rows of (W, P) arrays (see `kernels` for the
layout); the per-pixel work on them is in `kernels`.
"""

from __future__ import annotations

import cv2
import numpy as np

from vision_server.detect import kernels
from vision_server.detect.colors import SEED_BIT, ColorTable


class Windows:
    """(2 half + 1)^2 pixels around each centre, as colour fractions: each pixel is a blend of
    class `c1` (share `alpha`) and class `c2` (share 1 - alpha); c1 == c2 off edges.

    With `k` > 1 the windows are of the image reduced k times (each pixel the mean of a k x k
    block, pixel (i, j) covering full pixels k i .. k i + k - 1), and centres are in reduced
    pixels: only the windows are reduced, never the whole frame."""

    def __init__(self, bgr: np.ndarray, centres: np.ndarray, half: int, colors: ColorTable,
                 k: int = 1):
        n = 2 * half + 1
        self.n, self.half = n, half
        self.centre = np.rint(centres)  # (W, 2) pixels (reduced)
        cu, cv = (self.centre.T.astype(int) - half) * k  # full-resolution top-left corners
        if k == 1:
            src, corners = bgr, np.stack([cu, cv], 1)
        else:
            src, corners = self._reduced(bgr, cu, cv, n, k, colors)
        self.c1, self.c2, self.alpha = kernels.fractions(
            src, corners, n, colors.lut, SEED_BIT, colors.nominal_bgr, colors.background_id,
            colors.ball_id)

    @staticmethod
    def _reduced(bgr, cu, cv, n, k, colors):
        """The windows reduced k times, stacked one below the other as one image, and their
        corners in it."""
        h, w = bgr.shape[:2]
        nw, nk = len(cu), n * k
        col = np.empty((nw, nk, nk, 3), np.uint8)
        border = []
        for i, (u, v) in enumerate(zip(cu.tolist(), cv.tolist(), strict=True)):
            if u >= 0 and v >= 0 and u + nk <= w and v + nk <= h:
                col[i] = bgr[v:v + nk, u:u + nk]  # slicing: far cheaper than fancy indexing
            else:
                border.append(i)
        if border:
            b = np.array(border)
            off = np.arange(nk)
            vv = cv[b, None, None] + off[None, :, None]
            uu = cu[b, None, None] + off[None, None, :]
            part = bgr[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)]
            # Pixels beyond the image are the configured carpet, as in `kernels.fractions`.
            part[(vv < 0) | (vv >= h) | (uu < 0) | (uu >= w)] = colors.nominal_bgr[
                colors.background_id]
            col[b] = part
        # The windows are stacked in rows of nk, a multiple of k: no block spans two.
        stack = cv2.resize(col.reshape(nw * nk, nk, 3), (n, nw * n),
                           interpolation=cv2.INTER_AREA)
        corners = np.zeros((nw, 2), np.int64)
        corners[:, 1] = np.arange(nw) * n
        return stack, corners

    def rows(self, sl: slice) -> Windows:
        """The same windows restricted to rows `sl` (views, no copies)."""
        out = object.__new__(Windows)
        out.__dict__.update(self.__dict__)
        for name in ("centre", "c1", "c2", "alpha"):
            setattr(out, name, getattr(self, name)[sl])
        return out

    def weight(self, k) -> np.ndarray:
        """(W, P) share of each pixel covered by class k (a scalar, or a (W, 1) column)."""
        return self.alpha * (self.c1 == k) + (1 - self.alpha) * (self.c2 == k)
