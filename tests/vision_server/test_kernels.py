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


_DETECT_AFTER_WARM_UP = """
from calib import setups
from vision_server.config import Config
from vision_server.detect import kernels
from vision_server.frame import Frame
from vision_server.pipeline import Pipeline
from vision_server.sim import SimWorld
from vision_server.startup import fit_sim_mapper

kernels.warm_up()
before = {name: len(getattr(kernels, name).signatures) for name in kernels.KERNELS}
assert all(before.values()), before
cfg = Config()
for camera in ("default", "1280x1024"):
    world = SimWorld(cfg, setups.preset(camera))
    for mapper in (fit_sim_mapper(cfg, world), None):
        pipe = Pipeline(cfg, mapper)
        for i in range(3):
            assert pipe.process(Frame(i, 0.0, world.frame(i * 11))).robots
after = {name: len(getattr(kernels, name).signatures) for name in kernels.KERNELS}
assert after == before, (before, after)
"""


def test_warm_up_compiles_every_signature_the_detector_uses():
    # A kernel compiled on the first frame would stall it for seconds: after warm_up, a
    # detection with and without a model, at full and at reduced windows, compiles nothing
    # more. (In a process of its own: the other tests compile signatures of their own.)
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _DETECT_AFTER_WARM_UP], capture_output=True,
                         text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
