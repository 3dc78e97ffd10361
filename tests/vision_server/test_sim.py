"""The simulated field: chessboard corners where the camera model puts them, markers where the
ground truth says, and the `sim` command's files."""

import json
import math

import cv2
import numpy as np
import pytest

from calib import setups
from calib.board import BoardSpec
from vision_server.cli import main
from vision_server.config import Config
from vision_server.markers import MarkerLayout
from vision_server.sim import BallState, RobotState, Scene, SimWorld


# (The strong "fisheye" preset bends the squares so much that findChessboardCornersSB itself
# is off by up to 0.4 px there: the renderer is checked on lenses the detector handles.)
@pytest.mark.parametrize("camera", ["default", "h200-rot30", "fisheye-mild", "mild"])
def test_rendered_board_found_at_every_corner(camera):
    world = SimWorld(Config(), setups.preset(camera))
    spec = BoardSpec()
    img = world.board_image(spec, effects=world.effects.__class__())  # clean frame
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCornersSB(
        gray, (spec.cols, spec.rows), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    assert ok
    found = corners.reshape(-1, 2)
    truth = world.camera.project(spec.corners_cm())
    dist = np.linalg.norm(found[:, None] - truth[None], axis=2)
    # every detected corner is near one model corner, and every model corner is taken
    assert len(set(dist.argmin(axis=1))) == spec.n_corners
    err = dist.min(axis=1)
    assert err.max() < 0.1, f"max corner error {err.max():.3f} px"
    assert err.mean() < 0.04


def _marker_scene(layout):
    robots = [RobotState("yellow", 0, 0.0, 0.0, 0.0),
              RobotState("blue", 4, 60.0, -40.0, math.radians(135)),
              RobotState("yellow", 8, -85.0, 65.0, math.radians(-100)),
              RobotState("blue", 5, 95.0, 70.0, math.radians(30))]
    return Scene.fixed(layout, robots, BallState(-30.0, -50.0, 2.135))


@pytest.mark.parametrize("camera", ["default", "h200-rot30", "1280x1024"])
def test_marker_truth_projects_onto_its_patches(camera):
    cfg = Config()
    layout = MarkerLayout.from_config(cfg.markers)
    scene = _marker_scene(layout)
    world = SimWorld(cfg, setups.preset(camera), scene)
    img = world.renderer.frame(scene.at(0.0))
    state = scene.at(0.0)
    for r in state.robots:
        left, right = layout.colors_of(r.id)
        expect = [(layout.team_patch, r.team), (layout.left_patch, layout.id_colors[left]),
                  (layout.right_patch, layout.id_colors[right])]
        for patch, colour in expect:
            a, b = patch.centre
            ct, st = math.cos(r.theta_rad), math.sin(r.theta_rad)
            p = np.array([[r.x_cm + ct * a - st * b, r.y_cm + st * a + ct * b,
                           layout.height_cm]])
            u, v = np.rint(world.camera.project(p)[0]).astype(int)
            got = img[v, u].astype(float)
            want = np.array(getattr(cfg.colors, colour).bgr, float)
            assert np.abs(got - want).max() < 30, (r, colour, got, want)
    b = state.ball
    u, v = np.rint(world.camera.project(np.array([[b.x_cm, b.y_cm, 2 * b.z_cm]]))[0]).astype(int)
    hsv = cv2.cvtColor(img[v:v + 1, u:u + 1], cv2.COLOR_BGR2HSV)[0, 0]
    lo, hi = cfg.colors.orange.hsv_lo, cfg.colors.orange.hsv_hi
    assert lo[0] <= hsv[0] <= hi[0] and hsv[1] >= lo[1]


def test_motion_is_periodic_and_stays_on_the_field():
    cfg = Config()
    world = SimWorld(cfg)
    period = cfg.sim.period_s
    for t in np.linspace(0, period, 37):
        s = world.scene.at(t)
        for r in s.robots:
            assert abs(r.x_cm) < 110 and abs(r.y_cm) < 90
        again = world.scene.at(t + period)
        assert np.allclose([r.x_cm for r in s.robots], [r.x_cm for r in again.robots])
    # robots never overlap: centres further apart than the robot's diagonal
    s = world.scene.at(1.234)
    xy = np.array([[r.x_cm, r.y_cm] for r in s.robots])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 1e9
    assert d.min() > 7.5 * math.sqrt(2)


def test_sim_command_writes_frames_truth_camera_and_board(tmp_path):
    out = tmp_path / "sim"
    assert main(["sim", "--out", str(out), "--frames", "3", "--camera", "h200",
                 "--seed", "4"]) == 0
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == 3
    truth = [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]
    assert [t["frame"] for t in truth] == [0, 1, 2]
    assert len(truth[0]["robots"]) == 11 and truth[0]["ball"]["z_cm"] == pytest.approx(2.135)
    cam = json.loads((out / "camera.json").read_text())
    assert cam["center_cm"][2] == 200
    assert cv2.imread(str(out / "chessboard.png")).shape == (480, 640, 3)


def test_sim_command_video(tmp_path):
    out = tmp_path / "v"
    assert main(["sim", "--out", str(out), "--frames", "4", "--video", "FFV1"]) == 0
    cap = cv2.VideoCapture(str(out / "video.avi"))
    n = 0
    while n < 10 and cap.read()[0]:
        n += 1
    assert n == 4
