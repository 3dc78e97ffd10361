"""Relearn while the loop runs: after the camera moves, from a posted image, every refusal with
its own reason, the token, a dying worker, and a store that a crash cannot corrupt."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from calib.camera import Camera
from calib.onnx_io import OnnxMapper
from tests.vision_server.conftest import fitted_model
from vision_server.config import Config, with_overrides
from vision_server.control import RequestError
from vision_server.daemon import Daemon
from vision_server.evaluate import Accuracy
from vision_server.pipeline import Pipeline
from vision_server.relearn import Relearn
from vision_server.sources.synthetic import SimSource
from vision_server.store import ModelStore


def _no_token(_):
    pass


@pytest.fixture
def live(tmp_path):
    made = []

    def make(overrides=None):
        cfg = with_overrides(Config(), {"sim.fps": 30.0, "sim.period_s": 1.0,
                                        "calibration.frames": 2, **(overrides or {})})
        store = ModelStore(tmp_path / "models", 5)
        first = store.put(fitted_model("default"))
        src = SimSource(cfg)
        src.open()
        pipe = Pipeline(cfg, first.mapper, first.version)
        d = Daemon(cfg, src, pipe)
        rl = Relearn(cfg, d, store)
        results = []
        d.on_frame.append(lambda f, r: results.append((f.index, r)))
        d.start()
        rl.start()
        made.append((d, rl))
        return cfg, src, d, rl, store, results
    yield make
    for d, rl in made:
        rl.stop()
        d.stop()


def _accuracy(src, results, since):
    acc = Accuracy()
    for idx, res in list(results):
        if idx >= since:
            acc.add(res, src.truth(idx))
    return acc.summary()


def _wait_refined(rl, timeout=60):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and rl.last.get("refinement") == "running":
        time.sleep(0.1)


def test_relearn_after_the_camera_moves(live):
    cfg, src, d, rl, store, results = live()
    moved = Camera.overhead(position_cm=(12.0, -8.0), height_cm=215.0, yaw_rad=0.12)
    src.move_camera(moved)
    time.sleep(0.5)
    mark = src.index
    time.sleep(1.5)
    before = _accuracy(src, results, mark)
    assert before["position_cm"]["mean"] is None or before["position_cm"]["mean"] > 1.0
    src.show_board(True)
    time.sleep(0.2)
    frames_before = d.frames_out
    out = rl.handle(json.dumps({"camera_height_cm": 215.0}).encode(), {}, _no_token)
    src.show_board(False)
    assert out["ok"], out
    assert out["version"] == "v000002" and out["heldout_error_cm"] < 0.05
    assert d.pipeline.version == "v000002"
    assert d.frames_out > frames_before  # the loop kept running during the relearn
    _wait_refined(rl)
    time.sleep(0.5)
    mark = src.index
    time.sleep(2.0)
    after = _accuracy(src, results, mark)
    assert after["robots_found"] == after["robots_true"] and after["wrong_id"] == 0, after
    assert after["position_cm"]["mean"] <= 0.25 and after["heading_deg"]["mean"] <= 1.0, after
    assert store.current_version() == d.pipeline.version


def test_relearn_from_a_posted_image(live):
    from vision_server.sim import SimWorld, board_spec

    cfg, src, d, rl, store, _ = live()
    world = SimWorld(cfg, Camera.overhead(height_cm=230.0))
    ok, png = cv2.imencode(".png", world.board_image(board_spec(cfg)))
    out = rl.handle(png.tobytes(), {"camera_height_cm": "230", "force": "1"}, _no_token)
    assert out["ok"], out
    assert json.loads(d.pipeline.mapper.metadata["camera_center_cm"])[2] == pytest.approx(
        230, abs=0.5)


@pytest.mark.parametrize("case, reason", [
    ("no_board", "board_not_found"),
    ("half_hidden", "board_incomplete"),
    ("coverage", "coverage"),
    ("heldout", "heldout_error"),
    ("worse", "worse_than_current"),
])
def test_refusals_keep_the_old_model(live, case, reason):
    overrides = {"coverage": {"calibration.min_coverage": 0.95},
                 "heldout": {"calibration.max_heldout_error_cm": 0.001},
                 "worse": {"calibration.max_heldout_error_cm": 5.0}}.get(case, {})
    cfg, src, d, rl, store, _ = live(overrides)
    from vision_server.sim import board_spec

    payload = b"{}"
    if case == "half_hidden":
        img = src.world.board_image(board_spec(cfg))
        img[:, 320:] = (40, 100, 35)
        payload = cv2.imencode(".png", img)[1].tobytes()
    elif case != "no_board":
        src.show_board(True)
    if case == "worse":
        payload = json.dumps({"model": "homography"}).encode()
    time.sleep(0.2)
    out = rl.handle(payload, {}, _no_token)
    assert not out["ok"] and out["reason"] == reason, out
    assert out["error"]
    assert d.pipeline.version == "v000001" and store.current_version() == "v000001"
    assert store.load_current().version == "v000001"


def test_busy_malformed_and_token(live):
    cfg, src, d, rl, store, _ = live({"control.token": "s3cret"})
    src.show_board(True)
    time.sleep(0.2)

    def check(token):
        if token != "s3cret":
            raise RequestError("not_authorised", "token needed")

    with pytest.raises(RequestError) as e:
        rl.handle(b"{}", {}, check)
    assert e.value.reason == "not_authorised"
    for bad in (b"{oops", b'{"token": "s3cret", "frames": "many"}',
                b'{"token": "s3cret", "colour": 1}', b"GIF89a...."):
        with pytest.raises(RequestError) as e:
            rl.handle(bad, {}, check)
        assert e.value.reason == "malformed"
    results = []
    t = threading.Thread(target=lambda: results.append(
        rl.handle(json.dumps({"token": "s3cret", "force": True}).encode(), {}, check)))
    t.start()
    time.sleep(0.3)
    with pytest.raises(RequestError) as e:
        rl.handle(json.dumps({"token": "s3cret"}).encode(), {}, check)
    assert e.value.reason == "busy"
    t.join(60)
    assert results and results[0]["ok"]


def test_killing_the_worker_mid_fit(live):
    cfg, src, d, rl, store, _ = live()
    src.show_board(True)
    time.sleep(0.2)
    images = d.capture_frames(1).result(10)
    opts = rl._options({})
    pid = rl.worker_pid
    killer = threading.Timer(0.15, lambda: os.kill(pid, signal.SIGKILL))
    killer.start()
    out = rl._run(images, opts["board"], opts, rl._current_params(), "full")  # about 1 s
    killer.join()
    assert not out["ok"] and out["reason"] == "worker_died", out
    assert store.load_current().version == "v000001" and d.pipeline.version == "v000001"
    assert rl.worker_pid != pid  # a fresh worker, warm for the next request
    out = rl.handle(json.dumps({"force": True}).encode(), {}, _no_token)
    assert out["ok"], out


def test_corrupt_current_falls_back_to_the_previous(tmp_path, caplog):
    store = ModelStore(tmp_path / "m")
    store.put(fitted_model("default"))
    store.put(fitted_model("h200"))
    store.path_of("v000002").write_bytes(b"\x00" * 100)
    loaded = store.load_current()
    assert loaded.version == "v000001" and store.current_version() == "v000001"
    assert "unusable" in caplog.text
    assert (tmp_path / "m" / "versions" / "v000002.onnx.corrupt").exists()
    assert store.next_version() == "v000003"


def test_rollback(tmp_path):
    store = ModelStore(tmp_path / "m")
    store.put(fitted_model("default"))
    store.put(fitted_model("h200"))
    assert store.rollback().version == "v000001"
    assert isinstance(store.load_current().mapper, OnnxMapper)


KILLER = """
import sys
from vision_server.store import ModelStore
data = open(sys.argv[2], "rb").read()
s = ModelStore(sys.argv[1])
while True:
    s.put(data)
"""


def test_a_crash_while_writing_leaves_a_complete_current_model(tmp_path):
    model = tmp_path / "model.onnx"
    model.write_bytes(fitted_model("default"))
    store_dir = tmp_path / "store"
    ModelStore(store_dir).put(model.read_bytes())
    for delay in (0.6, 0.9, 1.2, 1.5):
        p = subprocess.Popen([sys.executable, "-c", KILLER, str(store_dir), str(model)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        p.kill()
        p.wait(10)
        loaded = ModelStore(store_dir).load_current()
        assert loaded is not None
        assert np.isfinite(loaded.mapper(np.array([[320.0, 240.0]]))).all()
