"""Mappers: one contract for all kinds, accuracy on simulated cameras, parallax, the centre."""

import numpy as np
import pytest

from calib import setups
from calib.board import BoardSpec, detect_corners
from calib.errors import CalibError, NotEnoughDataError
from calib.mappers import KINDS, HybridMapper, fit_mapper, parallax
from tests.calib.conftest import rendered_board, ring_mask

SPEC = BoardSpec()


def _test_points(cam, n=300, seed=9):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-95, 95, n), rng.uniform(-75, 75, n), np.zeros(n)]
    return cam.project(p), p


@pytest.mark.parametrize("kind, limit_cm", [("mlp", 0.1), ("hybrid", 0.05)])
@pytest.mark.parametrize("camera", ["default", "h200-rot30", "mild"])
def test_accuracy_with_corner_noise(noisy_corners, kind, limit_cm, camera):
    for seed in (0, 1):
        cam, px, field, ring = noisy_corners(camera, seed)
        m = fit_mapper(kind, px, field, image_size=(cam.width_px, cam.height_px),
                       camera_height_cm=cam.center_cm[2], ring=ring, seed=seed)
        tpx, tp = _test_points(cam)
        err = m.residuals(tpx, tp)
        assert err.mean() < limit_cm, (kind, camera, seed, err.mean())


def test_homography_is_the_linear_method(noisy_corners):
    cam, px, field, ring = noisy_corners("default", 0, noise=0.0)
    m = fit_mapper("homography", px, field, image_size=(640, 480), camera_height_cm=240)
    # a homography cannot follow k1 = -0.3 barrel distortion: centimetres off at the edge
    tpx, tp = _test_points(cam)
    assert 0.3 < m.residuals(tpx, tp).mean() < 3
    # but it is exact for a distortion-free camera
    cam0 = setups.preset("default").__class__.overhead(dist=())
    px0 = cam0.project(field)
    m0 = fit_mapper("homography", px0, field, image_size=(640, 480), camera_height_cm=240)
    t0, p0 = _test_points(cam0)
    assert m0.residuals(t0, p0).max() < 1e-6


@pytest.mark.parametrize("kind", KINDS)
def test_too_few_points_is_a_calib_error(kind):
    px = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 7.0]])
    with pytest.raises(NotEnoughDataError, match="3 correspondences; at least 4 are needed"):
        fit_mapper(kind, px, px, image_size=(640, 480))


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_points_are_a_calib_error(kind):
    t = np.linspace(0, 100, 40)
    px = np.c_[t, 2 * t]  # all on one line
    with pytest.raises(CalibError):
        fit_mapper(kind, px, np.c_[t, t, 0 * t], image_size=(640, 480), camera_height_cm=240)


def test_mismatched_arrays_are_value_errors():
    with pytest.raises(ValueError, match="5 pixel points but 4 field points"):
        fit_mapper("mlp", np.zeros((5, 2)), np.zeros((4, 2)), image_size=(640, 480))
    with pytest.raises(ValueError, match="model kind must be one of"):
        fit_mapper("svm", np.zeros((5, 2)), np.zeros((5, 2)), image_size=(640, 480))


def test_parallax_of_a_robot_top():
    cam = setups.preset("default")
    top = np.array([[80.0, 50.0, 7.5], [-100.0, -60.0, 7.5], [0.0, 0.0, 7.5]])
    px = cam.project(top)
    ground = cam.backproject(px, 0.0)[:, :2]
    # a point seen at 7.5 cm appears farther out on the field by d * 7.5 / (H - 7.5)
    d = np.linalg.norm(top[:, :2] - np.asarray(cam.center_cm[:2]), axis=1)
    shift = np.linalg.norm(ground - top[:, :2], axis=1)
    assert np.allclose(shift, d * 7.5 / (240 - 7.5), atol=1e-9)
    assert np.allclose(parallax(ground, np.asarray(cam.center_cm), 7.5), top[:, :2], atol=1e-9)
    # and a fitted mapper undoes it
    spec_px = cam.project(SPEC.corners_cm())
    m = fit_mapper("hybrid", spec_px, SPEC.corners_cm(), image_size=(640, 480),
                   camera_height_cm=240, ring=ring_mask(SPEC))
    assert np.abs(m(px, 7.5) - top[:, :2]).max() < 0.02
    assert np.abs(m(px, 0.0) - ground).max() < 0.02


# (A lens with little distortion pins the principal point, and with it the centre's x and y,
# only loosely from one flat view: the "mild" preset's centre comes out 1-4 cm off.)
@pytest.mark.parametrize("camera", ["default", "h200-rot30", "1280x1024", "h240-rot30"])
def test_camera_centre_with_measured_height(camera):
    cam = setups.preset(camera)
    px = detect_corners(rendered_board(camera), SPEC,
                        x_direction_deg=-np.degrees(np.arctan2(cam.R[0, 1], cam.R[0, 0])))
    for kind in ("hybrid", "mlp"):
        m = fit_mapper(kind, px, SPEC.corners_cm(), image_size=(cam.width_px, cam.height_px),
                       camera_height_cm=cam.center_cm[2], ring=ring_mask(SPEC))
        assert np.linalg.norm(m.camera_center_cm - np.asarray(cam.center_cm)) < 2.0, kind


def test_hybrid_beats_the_five_coefficient_model_on_a_fisheye(noisy_corners):
    from calib.explicit import fit_explicit, opencv_reference_to_field

    cam, px, field, ring = noisy_corners("fisheye", 0)
    m = fit_mapper("hybrid", px, field, image_size=(640, 480), camera_height_cm=100, ring=ring)
    assert isinstance(m, HybridMapper) and "fisheye" in m.architecture
    tpx, tp = _test_points(cam)
    ocv = fit_explicit(px, field, (640, 480), dist_model="k3", camera_height_cm=100,
                       check_fold=False)
    e_ocv = np.linalg.norm(opencv_reference_to_field(ocv, tpx) - tp[:, :2], axis=1).mean()
    assert m.residuals(tpx, tp).mean() < 0.7 * e_ocv


def test_residual_network_switches_on_for_a_warped_lens(noisy_corners):
    cam, px, field, ring = noisy_corners("warp", 0)
    m = fit_mapper("hybrid", px, field, image_size=(640, 480), camera_height_cm=240, ring=ring)
    assert m.net is not None and m.info["residual"] == "on"
    cam2, px2, field2, ring2 = noisy_corners("default", 0)
    m2 = fit_mapper("hybrid", px2, field2, image_size=(640, 480), camera_height_cm=240,
                    ring=ring2)
    assert m2.net is None and m2.info["residual"] == "off"


def test_estimated_height_is_flagged(noisy_corners, caplog):
    cam, px, field, ring = noisy_corners("default", 0, noise=0.05)
    m = fit_mapper("hybrid", px, field, image_size=(640, 480), ring=ring, residual="off")
    assert m.info["camera_height_source"] in ("estimated", "undetermined")
    assert "camera_height_cm" in caplog.text
