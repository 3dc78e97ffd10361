"""The frame message written out directly (`encode_frame`) against the dict it stands for."""

import json

from hypothesis import given
from hypothesis import strategies as st

from vision_server.frame import Ball, FrameResult, Robot
from vision_server.messages import encode_frame, frame_message

_cm = st.floats(-1e4, 1e4, allow_nan=False)
_opt = st.none() | _cm
_robot = st.builds(Robot, st.sampled_from(["yellow", "blue", 'odd "name"']),
                   st.integers(0, 8), _opt, _opt, st.none() | st.floats(-4, 4), _cm, _cm,
                   st.floats(0, 1))
_ball = st.none() | st.builds(Ball, _opt, _opt, _cm, _cm, st.floats(0, 1))


@given(st.lists(_robot, max_size=18), _ball, st.integers(0, 2**40),
       st.floats(0, 2e9, allow_nan=False), st.text(max_size=8), st.text(max_size=8))
def test_encode_frame_is_the_frame_message(robots, ball, index, t, camera, model):
    res = FrameResult(index, t, 0.0, robots, ball, model_version=model)
    assert json.loads(encode_frame(res, camera, 12.5)) == frame_message(res, camera, 12.5)
