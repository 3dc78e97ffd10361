"""Chessboard detection: order, errors that say what is wrong, coverage, averaging."""

import math

import numpy as np
import pytest

from calib.board import BoardSpec, correspondences, detect_corners, order_corners
from calib.camera import Camera
from calib.errors import (
    BoardIncompleteError,
    BoardNotFoundError,
    BoardSizeError,
    NotEnoughDataError,
)
from tests.calib.conftest import rendered_board
from vision_server.config import Config
from vision_server.sim import SimWorld
from vision_server.sim.render import Effects

SPEC = BoardSpec()


def _board(cam: Camera, spec=SPEC, noise=0.0):
    return SimWorld(Config(), cam).board_image(spec, effects=Effects(noise_sigma=noise))


@pytest.mark.parametrize("yaw_deg", [0, 30, -30, 150, -100, 180])
def test_labels_follow_the_field_orientation(yaw_deg):
    cam = Camera.overhead(yaw_rad=math.radians(yaw_deg))
    px = detect_corners(_board(cam), SPEC, x_direction_deg=-yaw_deg)
    err = np.linalg.norm(px - cam.project(SPEC.corners_cm()), axis=1)
    assert err.max() < 0.15


def test_order_does_not_depend_on_the_detectors_start():
    cam = Camera.default()
    truth = cam.project(SPEC.corners_cm()).reshape(SPEC.rows, SPEC.cols, 2)
    starts = [truth, truth[::-1, ::-1], truth[::-1], truth[:, ::-1],
              truth.transpose(1, 0, 2), truth[::-1, ::-1].transpose(1, 0, 2)]
    for grid in starts:
        got = order_corners(grid, SPEC, 0.0)
        assert np.array_equal(got, truth.reshape(-1, 2))


def test_order_from_the_current_model():
    # A camera turned half-way round: the direction hint (right) would pick the wrong end,
    # the current model picks the right one.
    cam = Camera.overhead(yaw_rad=math.radians(178))
    truth = cam.project(SPEC.corners_cm()).reshape(SPEC.rows, SPEC.cols, 2)

    def model(px):
        return cam.backproject(px)[:, :2]

    assert np.array_equal(order_corners(truth[::-1, ::-1], SPEC, 0.0, model=model),
                          truth.reshape(-1, 2))
    assert not np.array_equal(order_corners(truth[::-1, ::-1], SPEC, 0.0), truth.reshape(-1, 2))


def test_wrong_board_size():
    img = _board(Camera.default(), BoardSpec(9, 6, 10.0, (-40.0, 25.0)))
    with pytest.raises(BoardSizeError, match="found a whole 6 x 9 corner board, expected 21 x 17"):
        detect_corners(img, SPEC, name="small.png")


def test_half_hidden_board():
    img = rendered_board("default").copy()
    img[:, 320:] = (40, 100, 35)  # a green cloth over the right half
    with pytest.raises(BoardIncompleteError, match=r"only 10 x 17 of the 21 x 17 corners"):
        detect_corners(img, SPEC)


def test_board_partly_out_of_view():
    img = _board(Camera.overhead(position_cm=(100, -80), height_cm=160))
    with pytest.raises(BoardIncompleteError, match="partly hidden or out of view"):
        detect_corners(img, SPEC)


def test_no_board():
    img = SimWorld(Config()).frame(0)
    with pytest.raises(BoardNotFoundError, match="no chessboard found"):
        detect_corners(img, SPEC, name="field.png")


def test_bad_image_argument():
    with pytest.raises(ValueError, match="8-bit"):
        detect_corners(np.zeros((10, 10), np.float32), SPEC)


def test_averaging_frames_and_coverage():
    cam = Camera.default()
    world = SimWorld(Config(), cam)
    imgs = [world.board_image(SPEC, index=i, effects=Effects(noise_sigma=3.0)) for i in range(4)]
    corr = correspondences(imgs, SPEC)
    assert corr.frames == 4 and 0 < corr.spread_px < 0.2
    err = np.linalg.norm(corr.px - cam.project(SPEC.corners_cm()), axis=1)
    assert err.mean() < 0.05
    cov = corr.coverage()
    assert 0.2 < cov.hull_fraction < 0.5
    assert cov.cells == (".##.", ".##.", ".##.", ".##.")


def test_moved_board_between_frames_is_refused():
    a = rendered_board("default")
    b = SimWorld(Config(), Camera.overhead(position_cm=(3, 0))).board_image(SPEC,
                                                                           effects=Effects())
    with pytest.raises(NotEnoughDataError, match="the board moved between frames"):
        correspondences([a, b], SPEC)
