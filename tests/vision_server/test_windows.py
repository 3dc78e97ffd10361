"""The fine stage's windows: the border, unmixing against blends of known colours, and
reduced windows against windows of the reduced image."""

import numpy as np

from vision_server.config import Config
from vision_server.detect import kernels, windows
from vision_server.detect.colors import SEED_BIT, ColorTable
from vision_server.markers import MarkerLayout

COLORS = ColorTable.build(Config().colors, MarkerLayout.from_config(Config().markers))


class Windows:
    """The fine stage's windows as `kernels.fine` reads them, made dense: c1, c2, alpha
    (W, P), the pixels that `fractions` leaves out (neither a marker colour nor the lines')
    as carpet."""

    def __init__(self, img, centres, half, colors, k=1):
        src, corners = windows.source(img, centres, half, k, colors)
        self.n, self.centre = 2 * half + 1, np.rint(centres)
        start, du, dv, c1, c2, alpha = kernels.fractions(
            src, corners, self.n, colors.lut, SEED_BIT, colors.nominal_bgr,
            colors.background_id, colors.ball_id, colors.line_id)
        shape = (len(corners), self.n * self.n)
        self.c1 = np.full(shape, colors.background_id, np.uint8)
        self.c2 = self.c1.copy()
        self.alpha = np.ones(shape, np.float32)
        for w in range(len(corners)):
            e = slice(start[w], start[w + 1])
            p = (dv[e] + half) * self.n + du[e] + half
            self.c1[w, p], self.c2[w, p], self.alpha[w, p] = c1[e], c2[e], alpha[e]

    def weight(self, k):
        return self.alpha * (self.c1 == k) + (1 - self.alpha) * (self.c2 == k)


def _frame(seed=0, h=60, w=80):
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = COLORS.nominal_bgr[COLORS.background_id]
    img += rng.integers(0, 3, img.shape, dtype=np.uint8)
    return img


def test_pixels_beyond_the_image_are_no_marker():
    img = _frame()
    img[:4, :4] = COLORS.nominal_bgr[1]  # team colour in the corner
    win = Windows(img, np.array([[1.0, 1.0]]), 5, COLORS)
    dv, du = (a.ravel() for a in np.mgrid[-5:6, -5:6])
    outside = (1 + du < 0) | (1 + dv < 0)
    assert not win.weight(np.uint8(1))[0][outside].any()
    assert win.weight(np.uint8(1))[0][~outside].sum() > 10


def test_a_blend_of_two_colours_is_unmixed_in_proportion():
    # A vertical edge between the team colour and the carpet, with one column of blends.
    team, carpet = COLORS.nominal_bgr[1], COLORS.nominal_bgr[COLORS.background_id]
    for share in (0.25, 0.5, 0.75):
        img = np.empty((40, 40, 3), np.uint8)
        img[:] = carpet
        img[:, :20] = team
        img[:, 20] = np.rint(share * team + (1 - share) * carpet)
        win = Windows(img, np.array([[20.0, 20.0]]), 8, COLORS)
        w = win.weight(np.uint8(1))[0].reshape(win.n, win.n)
        # the blended column (offset 0) carries the team's share, its neighbours 1 and 0
        assert abs(w[8, 8] - share) < 0.05, (share, w[8, 7:10])
        assert w[8, 7] > 0.97 and w[8, 9] < 0.03


def test_reduced_windows_are_windows_of_the_reduced_image():
    # Windows reduced k times equal windows of the image area-averaged k times, with the
    # centres in reduced pixels, also where a window leaves the image.
    import cv2

    rng = np.random.default_rng(2)
    for k in (2, 3):
        h, w = 30 * k, 40 * k
        img = _frame(3, h, w)
        img[10 * k:16 * k + 1, 12 * k:20 * k] = COLORS.nominal_bgr[1]  # a patch, off the grid
        img[13 * k:15 * k, 14 * k - 1:17 * k] = COLORS.nominal_bgr[3]
        small = cv2.resize(img, (w // k, h // k), interpolation=cv2.INTER_AREA)
        centres = np.array([[15.0, 13.0], [1.0, 28.0], [20.4, 12.6]]) + rng.random((3, 2))
        full = Windows(img, centres, 6, COLORS, k)
        ref = Windows(small, centres, 6, COLORS)
        assert np.array_equal(full.centre, ref.centre)
        for name in ("c1", "c2", "alpha"):
            assert np.array_equal(getattr(full, name)[:2], getattr(ref, name)[:2]), (k, name)
        # the second window leaves the image: beyond it, carpet in both
        assert np.allclose(full.weight(np.uint8(1)), ref.weight(np.uint8(1)), atol=1e-6)
