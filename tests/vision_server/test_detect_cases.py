"""Detection edge cases: ambiguous patterns, robots touching, objects outside the field mask,
a robot at the image's edge, and nothing published where there is nothing."""

import math

import numpy as np
import pytest

from calib.onnx_io import OnnxMapper
from tests.vision_server.conftest import fitted_model
from vision_server.config import Config, with_overrides
from vision_server.frame import Frame
from vision_server.markers import MarkerLayout
from vision_server.pipeline import Pipeline
from vision_server.sim import BallState, RobotState, Scene, SimWorld

LAYOUT = MarkerLayout.from_config(Config().markers)


def _run(robots, ball=None, camera=None, cfg=None, preset="default"):
    from calib import setups

    cfg = cfg or Config()
    scene = Scene.fixed(LAYOUT, robots, ball)
    world = SimWorld(cfg, camera or setups.preset(preset), scene)
    img = world.frame(0)
    pipe = Pipeline(cfg, OnnxMapper(fitted_model(preset)), "t")
    return pipe.process(Frame(0, 0.0, img)), world


def _by_key(res):
    return {(r.team, r.id): r for r in res.robots}


def test_the_same_pattern_twice_is_not_published():
    res, _ = _run([RobotState("yellow", 4, -40.0, 20.0, 0.3),
                   RobotState("yellow", 4, 50.0, -30.0, 2.0),
                   RobotState("blue", 4, 0.0, 50.0, -1.0)])
    keys = _by_key(res)
    assert ("yellow", 4) not in keys and ("blue", 4) in keys
    assert res.dropped_patterns == 2


TOUCHING = {
    "side by side, same team": [RobotState("yellow", 1, 0.0, 0.0, 0.0),
                                RobotState("yellow", 2, 0.0, 7.5, 0.0)],
    "side by side, turned": [RobotState("blue", 4, 30.0, 20.0, 1.0),
                             RobotState("blue", 8, 30.0 - 7.5 * math.sin(1.0),
                                        20.0 + 7.5 * math.cos(1.0), 1.0)],
    "side by side, two teams": [RobotState("yellow", 1, 0.0, 0.0, 0.0),
                                RobotState("blue", 2, 0.0, 7.5, 0.0)],
    "nose to nose": [RobotState("yellow", 1, 0.0, 0.0, 0.0),
                     RobotState("blue", 3, 7.5, 0.0, math.pi)],
    "back to back": [RobotState("yellow", 1, 0.0, 0.0, 0.0),
                     RobotState("yellow", 3, -7.5, 0.0, math.pi)],
    "corner to corner": [RobotState("yellow", 1, 0.0, 0.0, 0.3),
                         RobotState("blue", 5, 8.0, 8.0, 2.0)],
}


# 1280 x 1024 runs the fine stage on windows reduced twice
@pytest.mark.parametrize("preset", ["default", "1280x1024"])
@pytest.mark.parametrize("name", list(TOUCHING))
def test_robots_touching_each_other(name, preset):
    robots = TOUCHING[name]
    res, _ = _run(robots, preset=preset)
    got = _by_key(res)
    assert set(got) == {(r.team, r.id) for r in robots}, name
    for r in robots:
        g = got[(r.team, r.id)]
        # A neighbour's patches pull a pose by up to a centimetre, and the heading by up to
        # about 12 degrees when the robots touch side by side (apart: 0.33 degrees mean).
        assert math.hypot(g.x_cm - r.x_cm, g.y_cm - r.y_cm) < 1.0
        e = (g.theta_rad - r.theta_rad + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(e)) < 20


def test_a_pattern_pulled_onto_its_neighbour_is_dropped_not_misread():
    # robot 2's team patch lies against robot 6's ID squares: its pose is ambiguous
    robots = [RobotState("yellow", 6, 0.0, 0.0, 0.0),
              RobotState("yellow", 2, 7.5, 0.0, math.pi / 2)]
    res, _ = _run(robots)
    got = _by_key(res)
    assert ("yellow", 6) in got
    assert set(got) <= {("yellow", 6), ("yellow", 2)}  # never another id
    assert res.dropped_patterns + len(got) == 2


def test_objects_outside_the_field_mask_are_ignored():
    cfg = with_overrides(Config(), {"field.mask_margin_cm": 0.0})
    robots = [RobotState("yellow", 0, 50.0, 20.0, 0.0),
              RobotState("blue", 1, 117.0, 0.0, 0.0)]   # beyond the goal line at x = 110
    res, _ = _run(robots, BallState(-118.0, 40.0, 2.135), cfg=cfg)
    assert set(_by_key(res)) == {("yellow", 0)}
    assert res.ball is None and res.outside_mask == 2


def test_a_field_mask_that_is_not_a_rectangle():
    # A pentagon (the corner x > 60, y > 20 cut off): the even-odd test, not the box's.
    cfg = with_overrides(Config(), {"field.mask_cm": [[-110.0, -90.0], [110.0, -90.0],
                                                       [110.0, 20.0], [60.0, 90.0],
                                                       [-110.0, 90.0]]})
    robots = [RobotState("yellow", 0, 50.0, 20.0, 0.0),
              RobotState("blue", 1, 95.0, 70.0, 0.0),    # in the cut-off corner
              RobotState("blue", 2, -60.0, 60.0, 1.0)]
    res, _ = _run(robots, BallState(100.0, 60.0, 2.135), cfg=cfg)
    assert set(_by_key(res)) == {("yellow", 0), ("blue", 2)}
    assert res.ball is None and res.outside_mask == 2


def test_robot_at_the_image_edge():
    from calib.board import BoardSpec, Correspondences
    from calib.camera import Camera
    from calib.mappers import fit_mapper
    from calib.onnx_io import to_onnx

    # a long lens: the image's edges fall inside the field
    cam = Camera.overhead(f_px=900.0, height_cm=240.0, dist=(-0.1, 0.01))
    x_edge = float(cam.backproject(np.array([[0.0, 239.5]]), 7.5)[0, 0])
    assert -100 < x_edge < -60
    robots = [RobotState("yellow", 3, x_edge + 1.0, 0.0, 0.4),   # half out of view
              RobotState("blue", 6, x_edge + 25.0, 10.0, 1.0),
              RobotState("yellow", 5, x_edge + 5.5, -30.0, 1.57)]  # whole, window is not
    world = SimWorld(Config(), cam, Scene.fixed(LAYOUT, robots, None))
    spec = BoardSpec(15, 11, 10.0, (-70.0, 50.0))  # a board this view sees whole
    px = cam.project(spec.corners_cm())
    ring = Correspondences(spec, px, (640, 480), 1, 0.0).ring
    m = fit_mapper("hybrid", px, spec.corners_cm(), image_size=(640, 480),
                   camera_height_cm=240.0, ring=ring, residual="off")
    pipe = Pipeline(Config(), OnnxMapper(to_onnx(m).SerializeToString()), "t")
    res = pipe.process(Frame(0, 0.0, world.frame(0)))
    keys = _by_key(res)
    assert ("yellow", 3) not in keys  # half a marker is not guessed at
    assert set(keys) == {("blue", 6), ("yellow", 5)}
    near = keys[("yellow", 5)]  # its window reaches beyond the image: nothing read there
    assert math.hypot(near.x_cm - robots[2].x_cm, near.y_cm - robots[2].y_cm) < 0.1
    assert abs(near.theta_rad - robots[2].theta_rad) < math.radians(1.0)


def test_nothing_published_on_an_empty_field():
    res, _ = _run([])
    assert res.robots == [] and res.ball is None


def test_ball_next_to_a_robot_and_no_false_ball_from_seams():
    # yellow next to magenta can blend into orange-ish pixels: not a ball
    robots = [RobotState("yellow", 0, 0.0, 0.0, 0.7), RobotState("yellow", 1, 30.0, 0.0, 1.9)]
    res, _ = _run(robots)
    assert res.ball is None
    res, _ = _run(robots, BallState(6.5, 0.0, 2.135))
    assert res.ball is not None and math.hypot(res.ball.x_cm - 6.5, res.ball.y_cm) < 0.5


def test_scale_map_local_matrix():
    # A mapper that stretches x twice as much as y and turns y over (as image rows run
    # against the field's y): the scale map's local matrix is its inverse Jacobian.
    from vision_server.detect import ScaleMap

    def mapper(px, z_cm=0.0):
        px = np.asarray(px, float)
        return np.stack([px[:, 0] / 2.0 + 0.001 * px[:, 1], -px[:, 1] / 1.0], -1)

    sm = ScaleMap((320, 240), mapper)
    m = sm.jac(np.array([[10.0, 10.0], [300.0, 200.0]]))
    assert m.shape == (2, 2, 2)
    assert np.allclose(m[0], [[0.5, 0.001], [0.0, -1.0]], atol=1e-5)
    assert np.allclose(sm.at(np.array([[50.0, 50.0]])), 1 / np.sqrt(0.5), rtol=1e-4)
    assert ScaleMap((320, 240)).jac(np.zeros((1, 2))) is None


@pytest.mark.parametrize("preset", ["default", "1280x1024"])
def test_ball_with_a_highlight_and_on_a_line(preset):
    # A lit ball shows a white highlight: it is still ball, and its centre must not be
    # pulled away from it (leaving it out cost 0.3-0.5 cm). A field line is white too, and
    # a ball lying across one must not be pulled towards it.
    import cv2

    from calib import setups

    cfg = Config()
    camera = setups.preset(preset)
    pipe = Pipeline(cfg, OnnxMapper(fitted_model(preset)), "t")
    errs = []
    for x, y, spot in [(0.0, -40.0, False), (2.0, 25.0, False), (-2.5, 60.0, False),
                       (40.0, -30.0, True), (-60.0, 20.0, True), (75.0, 55.0, True)]:
        world = SimWorld(cfg, camera, Scene.fixed(LAYOUT, [], BallState(x, y, 2.135)))
        img = world.frame(0).copy()
        if spot:
            u, v = camera.project(np.array([[x, y, 2.135]]))[0]
            r_px = np.linalg.norm(camera.project(np.array([[x + 2.135, y, 2.135]]))[0] - (u, v))
            cv2.circle(img, (round((u - 0.3 * r_px) * 16), round((v - 0.3 * r_px) * 16)),
                       round(0.45 * r_px * 16), (245, 245, 245), -1, cv2.LINE_AA, 4)
        res = pipe.process(Frame(0, 0.0, img))
        assert res.ball is not None, (x, y, spot)
        errs.append(math.hypot(res.ball.x_cm - x, res.ball.y_cm - y))
    assert max(errs) < 0.35 and sum(errs) / len(errs) < 0.2, errs
