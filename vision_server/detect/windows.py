"""Where the fine stage reads its windows from: the frame itself, or, where the marker's top
spans several times the pixels the fine stage needs, the windows reduced k times (each pixel
the mean of a k x k block, pixel (i, j) covering full pixels k i .. k i + k - 1), stacked one
below the other as one small image. Only the windows are reduced, never the whole frame.
The per-pixel work on them is in `kernels` (`fractions`, `fine`).
"""

from __future__ import annotations

import cv2
import numpy as np

from vision_server.detect.colors import ColorTable


def source(bgr: np.ndarray, centres: np.ndarray, half: int, k: int, colors: ColorTable
           ) -> tuple[np.ndarray, np.ndarray]:
    """The image holding the (2 half + 1)^2-pixel windows around centres (in pixels reduced
    k times), and each window's top-left corner (u, v) in it."""
    n = 2 * half + 1
    corners = np.rint(centres).astype(np.int64) - half
    if k == 1:
        return bgr, corners
    h, w = bgr.shape[:2]
    nw, nk = len(corners), n * k
    cu, cv = (corners * k).T  # full-resolution top-left corners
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
    stack = cv2.resize(col.reshape(nw * nk, nk, 3), (n, nw * n), interpolation=cv2.INTER_AREA)
    corners = np.zeros((nw, 2), np.int64)
    corners[:, 1] = np.arange(nw) * n
    return stack, corners
