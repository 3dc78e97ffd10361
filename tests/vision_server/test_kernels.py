"""The compiled kernels against OpenCV and brute force."""

import cv2
import numpy as np
import pytest

from vision_server.detect import kernels
from vision_server.detect.colors import SEED_BIT


def _blobs_by_opencv(cls: np.ndarray) -> list[tuple[int, int, float, float]]:
    out = []
    for c in np.unique(cls[(cls & SEED_BIT) > 0]):
        n, _, stats, cent = cv2.connectedComponentsWithStats((cls == c).view(np.uint8), 8)
        out += [(int(c), int(stats[i, cv2.CC_STAT_AREA]), *cent[i]) for i in range(1, n)]
    return sorted(out)


@pytest.mark.parametrize("seed,shape", [(0, (60, 80)), (1, (37, 53)), (2, (5, 3)), (3, (1, 9))])
def test_coarse_labels_the_seed_blobs_as_opencv_does(seed, shape):
    rng = np.random.default_rng(seed)
    lut = rng.integers(0, 8, 65536).astype(np.uint8)
    lut[rng.random(65536) < 0.5] |= SEED_BIT  # many seed classes, many blobs, odd shapes
    code = rng.integers(0, 65536, shape).astype(np.uint16)
    # blocks of one code, so that some blobs are large and have holes
    code[::3] = code[::3, :1]
    for view in (code, np.repeat(code, 2, axis=1)[:, ::2]):  # contiguous and strided
        cls, kinds, blobs = kernels.coarse(view, lut, SEED_BIT)
        assert np.array_equal(cls, lut[code])
        got = sorted((int(k), int(b[0]), b[1], b[2]) for k, b in zip(kinds, blobs, strict=True))
        want = _blobs_by_opencv(lut[code])
        assert [g[:2] for g in got] == [w[:2] for w in want]
        assert np.allclose([g[2:] for g in got], [w[2:] for w in want])


def test_coarse_with_no_seed_at_all():
    cls, kinds, blobs = kernels.coarse(np.zeros((4, 4), np.uint16), np.zeros(65536, np.uint8),
                                       SEED_BIT)
    assert not cls.any() and len(kinds) == 0 and blobs.shape == (0, 3)
