"""Full-resolution windows around candidates, unmixed into colour fractions.

All windows have the same size, so a window is a row of a (W, P) matrix and every pixel's
offset from its window's centre is shared: sums over a window (areas, centroids, moments) are
one matrix product with the offsets. Everything is float32 and branch-free (no `np.where` or
boolean indexing on random masks, which cost ten times an arithmetic pass here).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from vision_server.detect.colors import SEED_BIT, ColorTable

CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
# A pixel's 4-neighbours in the windows' image padded by a row above and below, as multiples
# of the row length plus a column offset: up, down, left, right.
_NEIGHBOURS = np.array([0, 2, 1, 1])[:, None]
_NEIGHBOURS_1 = np.array([0, 0, -1, 1])[:, None]


@functools.lru_cache(maxsize=4)
def _every(size: int, step: int) -> np.ndarray:
    """A boolean mask of every step-th index (cached: it only depends on the sizes)."""
    m = np.zeros(size, bool)
    m[::step] = True
    m.flags.writeable = False
    return m


@functools.lru_cache(maxsize=8)
def _offsets(half: int) -> tuple[np.ndarray, ...]:
    """A window's pixel offsets from its centre: (2, P) du, dv; (P,) du^2 + dv^2; (P, 3)
    [1, du, dv], with which one product gives a window's weight and first moments; and (P, 6)
    [1, du, dv, du^2, dv^2, du dv] for the second moments too."""
    off = np.arange(-half, half + 1, dtype=np.float32)
    n = len(off)
    du = np.broadcast_to(off[None, :], (n, n)).ravel()
    dv = np.broadcast_to(off[:, None], (n, n)).ravel()
    one = np.ones_like(du)
    out = (np.stack([du, dv]), du * du + dv * dv, np.stack([one, du, dv], 1),
           np.stack([one, du, dv, du * du, dv * dv, du * dv], 1))
    for a in out:
        a.flags.writeable = False
    return out


class Windows:
    """(2 half + 1)^2 pixels around each centre, as colour fractions: each pixel is a blend of
    class `c1` (share `alpha`) and class `c2` (share `beta` = 1 - alpha); c1 == c2 off edges.

    With `k` > 1 the windows are of the image reduced k times (each pixel the mean of a k x k
    block, pixel (i, j) covering full pixels k i .. k i + k - 1), and centres are in reduced
    pixels: only the windows are reduced, never the whole frame."""

    def __init__(self, bgr: np.ndarray, centres: np.ndarray, half: int, colors: ColorTable,
                 k: int = 1):
        h, w = bgr.shape[:2]
        n = 2 * half + 1
        nk = n * k
        self.n, self.half = n, half
        self.centre = np.rint(centres).astype(np.float32)  # (W, 2) pixels (reduced)
        cu, cv = (self.centre.T.astype(int) - half) * k  # full-resolution top-left corners
        nw = len(cu)
        col = np.empty((nw, nk, nk, 3), np.uint8)
        border = []
        for i, (u, v) in enumerate(zip(cu.tolist(), cv.tolist(), strict=True)):
            if u >= 0 and v >= 0 and u + nk <= w and v + nk <= h:
                col[i] = bgr[v:v + nk, u:u + nk]  # slicing: far cheaper than fancy indexing
            else:
                border.append(i)
        self.duv, self.r2, self.m1, self._m2 = _offsets(half)
        if border:
            b = np.array(border)
            off = np.arange(nk)
            vv = cv[b, None, None] + off[None, :, None]
            uu = cu[b, None, None] + off[None, None, :]
            part = bgr[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)]
            # Pixels beyond the image are the configured carpet: a clipped copy of the edge
            # would read as more of whatever marker touches it.
            part[(vv < 0) | (vv >= h) | (uu < 0) | (uu >= w)] = colors.nominal_bgr[
                colors.background_id]
            col[b] = part
        if k > 1:
            # The windows are stacked in rows of nk, a multiple of k: no block spans two.
            col = cv2.resize(col.reshape(nw * nk, nk, 3), (n, nw * n),
                             interpolation=cv2.INTER_AREA).reshape(nw, n, n, 3)
        cls = (colors.classify(col.reshape(nw * n, n, 3)) & ~np.uint8(SEED_BIT)).reshape(
            nw, n, n)
        self.c1, self.c2, self.alpha = _unmix(col, cls, colors)
        self.beta = 1.0 - self.alpha

    def rows(self, sl: slice) -> Windows:
        """The same windows restricted to rows `sl` (views, no copies)."""
        out = object.__new__(Windows)
        out.__dict__.update(self.__dict__)
        for name in ("centre", "c1", "c2", "alpha", "beta"):
            setattr(out, name, getattr(self, name)[sl])
        return out

    def moments2(self, w: np.ndarray) -> np.ndarray:
        """(W, 6) sums of w times [1, du, dv, du^2, dv^2, du dv] (offsets from the centre)."""
        return w @ self._m2

    def weight(self, k) -> np.ndarray:
        """(W, P) share of each pixel covered by class k (a scalar, or a (W, 1) column)."""
        return self.alpha * (self.c1 == k) + self.beta * (self.c2 == k)

    def sums(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weight and centroid (absolute pixels; NaN where the weight is 0) of each row of w,
        (W, P) or stacked (G, W, P)."""
        s = w @ self.m1
        with np.errstate(invalid="ignore", divide="ignore"):
            return s[..., 0], self.centre + s[..., 1:] / s[..., :1]

    def disk(self, c: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
        """(W, P) mask of the pixels within radius_px of c (absolute, one per row)."""
        d = c - self.centre
        # |p - d|^2 = |p|^2 - 2 p.d + |d|^2, one product for all rows
        q = (-2.0 * d).astype(np.float32) @ self.duv + (
            (d * d).sum(1) - radius_px * radius_px).astype(np.float32)[:, None]
        return (q + self.r2) < 0


def _unmix(col: np.ndarray, cls: np.ndarray, colors: ColorTable):
    """Each pixel as a blend of two classes (c1, c2 and the share alpha of c1), by projecting
    its colour onto the line between the two classes' colours as measured on the window's pure
    pixels (a per-robot colour model: lighting and compression shift colours away from the
    configured ones). Of the candidate pairs (below), the one that explains the colour best
    (least residual off the line) is taken. Only pixels next to a different class, with a
    marker colour among them, are unmixed; the rest are pure."""
    nw, n = cls.shape[:2]
    k = len(colors.names)
    # The windows as one image: a pixel's vertical neighbour across two windows' seam is of
    # the other window, which only ever touches background rows far from any marker.
    # Unclassified pixels are blends at a marker's edge: their other end is the window's
    # background (the carpet), so they are counted as it.
    bg = np.uint8(colors.background_id)
    img = cls.reshape(nw * n, n)
    img = img + (img == 0).view(np.uint8) * bg
    lo_x, hi_x = cv2.erode(img, CROSS), cv2.dilate(img, CROSS)
    flat = img.ravel()
    pure = (lo_x == hi_x).ravel()
    # Only blends with a marker colour matter (the carpet's own speckle never does): the
    # pixels of a marker class or next to one. Classes 1..ball_id are the marker colours.
    marker = ((img - np.uint8(1)) < np.uint8(colors.ball_id)).view(np.uint8)
    e = np.flatnonzero(~pure & cv2.dilate(marker, CROSS).view(bool).ravel())
    rid = np.repeat(np.arange(nw, dtype=np.int32) * k, n * n)
    idx = rid + flat
    colf = col.reshape(-1, 3)
    # Mean colour of each class's pure pixels per window: every pure marker pixel and every
    # fifth pure pixel of the rest (the background's means hardly change, and it is most
    # of the window).
    smp = np.flatnonzero(pure & (marker.ravel().view(bool) | _every(len(flat), 5)))
    ix = idx[smp]
    cs = colf[smp].T.astype(np.float32)
    count = np.bincount(ix, minlength=nw * k)
    mu = np.stack([np.bincount(ix, weights=cs[c], minlength=nw * k) for c in range(3)])
    nominal = colors.nominal_bgr.T.astype(np.float32)[:, None, :]  # (3, 1, k)
    mu = np.where((count > 0).reshape(nw, k), (mu / np.maximum(count, 1)).reshape(3, nw, k),
                  nominal).astype(np.float32).reshape(3, nw * k)
    own = flat[e]
    pad = np.concatenate([flat[:n], flat, flat[-n:]])
    nb = pad[e + _NEIGHBOURS * n + _NEIGHBOURS_1]  # (4, E): up, down, left, right
    same = (nb == own).view(np.uint8) * np.uint8(255)
    lo = (nb | same).min(0)  # the smallest differing neighbour class (one exists)
    hi = (nb & ~same).max(0)  # the largest (0 when there is one only: then lo == hi)
    # The candidate pairs (first, second), stacked (Q, E) and fitted at once: the pixel's
    # class with its smallest and its largest differing neighbour class, and the classes on
    # either side of it (a yellow-cyan seam can read as a third colour, light green).
    first = np.stack([own, own, nb[0], nb[2]])
    second = np.stack([lo, hi, nb[1], nb[3]])
    re = rid[e]
    ce = colf[e].T.astype(np.float32)[:, None, :]  # (3, 1, E): channels as contiguous rows
    ma = np.take(mu, re + first, axis=1)  # (3, Q, E) the pairs' colours
    mb = np.take(mu, re + second, axis=1)
    off, d = ce - ma, ma - mb
    dd = np.maximum((d * d).sum(0), 1e-3)
    od = (off * d).sum(0)
    # colour = mb + t (ma - mb)  <=>  colour - ma = (t - 1) d
    tm1 = np.minimum(np.maximum(od / dd, -1.0), 0.0)  # t - 1
    res = (off * off).sum(0) - (2 * od - tm1 * dd) * tm1
    res += (first == second) * np.float32(1e30)  # not a pair
    pick = res.argmin(0) * len(e) + np.arange(len(e))  # flat index of each best pair
    c1e, c2e = first.ravel()[pick], second.ravel()[pick]
    ae = tm1.ravel()[pick] + 1.0
    c1, c2 = flat.copy(), flat.copy()
    alpha = np.ones(len(flat), np.float32)
    c1[e], c2[e], alpha[e] = c1e, c2e, ae
    shape = (nw, n * n)
    return c1.reshape(shape), c2.reshape(shape), alpha.reshape(shape)
