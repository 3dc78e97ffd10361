"""The camera model against OpenCV's projectPoints, and its inverse."""

import math

import cv2
import numpy as np
import pytest

from calib import setups
from calib.camera import Camera

PINHOLE_LENSES = [
    (-0.30, 0.09, 0.001, 0.001),
    (-0.45, 0.55, 0.002, -0.001, -0.15, 0.25, 0.0, 0.0, 0.004, -0.002, 0.003, 0.001),
    (0.12, -0.05, -0.002, 0.003, 0.01, 0.02, -0.01, 0.005),
    (),
]


def _points(rng, n=400):
    return np.c_[rng.uniform(-110, 110, n), rng.uniform(-90, 90, n), rng.uniform(0, 25, n)]


@pytest.mark.parametrize("dist", PINHOLE_LENSES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pinhole_matches_opencv(dist, seed):
    rng = np.random.default_rng(seed)
    cam = Camera.overhead(width_px=int(rng.choice([640, 1280])), f_px=rng.uniform(300, 800),
                          position_cm=tuple(rng.uniform(-60, 60, 2)),
                          height_cm=rng.uniform(180, 300), yaw_rad=rng.uniform(-math.pi, math.pi),
                          tilt_x_rad=rng.uniform(-0.1, 0.1), tilt_y_rad=rng.uniform(-0.1, 0.1),
                          dist=dist, principal_px=tuple(rng.uniform(300, 340, 2)),
                          aspect=rng.uniform(0.98, 1.02))
    p = _points(rng)
    ref, _ = cv2.projectPoints(p.reshape(-1, 1, 3), cam.rvec, cam.tvec, cam.K, cam.dist_array)
    assert np.abs(cam.project(p) - ref.reshape(-1, 2)).max() < 1e-6


@pytest.mark.parametrize("seed", [0, 1])
def test_fisheye_matches_opencv(seed):
    rng = np.random.default_rng(seed)
    cam = Camera.overhead(f_px=rng.uniform(200, 300), height_cm=rng.uniform(140, 240),
                          yaw_rad=rng.uniform(-3, 3), model="fisheye",
                          dist=tuple(rng.uniform(-0.03, 0.03, 4)))
    p = _points(rng)
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), cam.rvec.reshape(1, 1, 3),
                                       cam.tvec.reshape(1, 1, 3), cam.K, cam.dist_array)
    assert np.abs(cam.project(p) - ref.reshape(-1, 2)).max() < 1e-6


@pytest.mark.parametrize("name", setups.preset_names())
def test_backproject_inverts_project(name):
    cam = setups.preset(name)
    p = _points(np.random.default_rng(3))
    px = cam.project(p)
    keep = cam.in_image(px)
    back = cam.backproject(px[keep], p[keep, 2])
    assert np.abs(back - p[keep]).max() < 1e-6


def test_table1_setups_see_the_board_centre():
    cams = setups.table1_setups()
    assert len(cams) == 20
    for name, cam in cams:
        px = cam.project(np.array([[0.0, 0.0, 0.0]]))
        assert cam.in_image(px).all(), name


def test_default_camera_orientation():
    # Field +x to the image's right, +y to the image's top; reference corner top-left.
    cam = Camera.default()
    c, x, y = cam.project(np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0.0]]))
    # (the tangential terms p1 = p2 = 0.001 shear the image by a few hundredths of a pixel)
    assert x[0] > c[0] + 50 and abs(x[1] - c[1]) < 0.1
    assert y[1] < c[1] - 50 and abs(y[0] - c[0]) < 0.1


def test_json_round_trip():
    cam = setups.preset("moustache")
    again = Camera.from_json(cam.to_json())
    p = _points(np.random.default_rng(4))
    assert np.array_equal(again.project(p), cam.project(p))


def test_folded_lens_has_no_inverse_there():
    # Strong pincushion with a negative r^4 term folds over at large radius.
    cam = Camera.overhead(dist=(0.0, -0.5))
    far = np.array([[cam.cx_px + 0.95 * cam.fx_px, cam.cy_px]])  # beyond the fold at r = 0.82
    assert np.isnan(cam.backproject(far)).all()


def test_bad_arguments():
    with pytest.raises(ValueError, match="distortion terms"):
        Camera(640, 480, 300, 300, 320, 240, dist=(0.0,) * 13)
    with pytest.raises(ValueError, match="orthonormal"):
        Camera(640, 480, 300, 300, 320, 240, rotation=((1, 0, 0), (0, 1, 0), (0, 0, 2)))
