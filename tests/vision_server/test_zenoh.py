"""Zenoh output and control plane with two real sessions on loopback (multicast scouting off)."""

import json
import threading
import time

import jsonschema
import numpy as np
import pytest
import zenoh

from tests.vision_server.conftest import fitted_model
from vision_server.bench import free_port
from vision_server.config import Config, ZenohConfig
from vision_server.control import Control
from vision_server.daemon import Daemon
from vision_server.frame import Frame
from vision_server.messages import frame_message, schema
from vision_server.pipeline import Pipeline
from vision_server.sim import SimWorld
from vision_server.sinks.zenoh import ZenohSink, open_session


class ListSource:
    """A replay of in-memory frames, paced so that the loop keeps up (no drops by design)."""

    name, state = "list", "open"

    def __init__(self, imgs, fps=25.0):
        self.imgs, self.fps, self.i = imgs, fps, 0

    def open(self):
        pass

    def read(self, timeout_s):
        if self.i >= len(self.imgs):
            self.state = "ended"
            return None
        time.sleep(1.0 / self.fps)
        f = Frame(self.i, time.time(), self.imgs[self.i])
        self.i += 1
        return f

    def close(self):
        pass


@pytest.fixture
def peers():
    port = free_port()
    server = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[]))
    client = open_session(ZenohConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
    yield server, client
    client.close()
    server.close()


def _daemon(session, n=30, fps=25.0):
    from calib.onnx_io import OnnxMapper

    cfg = Config()
    world = SimWorld(cfg)
    imgs = [world.frame(i * 5) for i in range(n)]
    pipe = Pipeline(cfg, OnnxMapper(fitted_model("default")), "v000007")
    d = Daemon(cfg, ListSource(imgs, fps), pipe)
    sink = ZenohSink(ZenohConfig(), "test/vision", "north", d.status, 1.0, session=session)
    d.sinks.append(sink)
    return d


def test_every_frame_arrives_in_order_valid_and_equal(peers):
    server, client = peers
    got, lock = [], threading.Lock()
    sub = client.declare_subscriber("test/vision/frame", lambda s: (
        lock.acquire(), got.append((json.loads(s.payload.to_bytes()), str(s.encoding))),
        lock.release()))
    d = _daemon(server)
    published = []
    d.on_frame.append(lambda f, res: published.append(frame_message(res, "north", 0.0)))
    time.sleep(0.5)
    d.start()
    assert d.wait(30)
    deadline = time.monotonic() + 5
    while len(got) < len(published) and time.monotonic() < deadline:
        time.sleep(0.05)
    d.stop()
    sub.undeclare()
    assert len(published) == 30
    msgs = [m for m, _ in got]
    assert [m["frame"] for m in msgs] == list(range(30))
    assert {e for _, e in got} == {"application/json"}
    fs = schema("frame")
    for m, p in zip(msgs, published, strict=True):
        jsonschema.validate(m, fs)
        m = dict(m, t_sent=0.0)
        assert m == p  # the positions the pipeline computed, unchanged on the wire
    assert sum(len(m["robots"]) for m in msgs) >= 30 * 10


def test_status_once_a_second(peers):
    server, client = peers
    st = []
    sub = client.declare_subscriber("test/vision/status",
                                    lambda s: st.append((time.monotonic(),
                                                         json.loads(s.payload.to_bytes()))))
    d = _daemon(server, n=100, fps=25.0)
    time.sleep(0.3)
    d.start()
    time.sleep(3.6)
    d.stop()
    sub.undeclare()
    assert 3 <= len(st) <= 5
    gaps = np.diff([t for t, _ in st])
    assert np.all(np.abs(gaps - 1.0) < 0.3)
    for _, s in st:
        jsonschema.validate(s, schema("status"))
    last = st[-1][1]
    assert last["frames_out"] > 40 and last["model"]["version"] == "v000007"
    assert last["fps"] > 10 and last["latency_ms"]["p50"] is not None


def _get(client, key, payload=b"", timeout=5.0):
    for r in client.get(key, payload=payload or None, timeout=timeout):
        return json.loads((r.ok or r.err).payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def test_model_and_status_queryables_and_hostile_input(peers):
    server, client = peers
    d = _daemon(server, n=200)
    ctl = Control(server, "test/vision", d, max_payload_bytes=4096)
    ctl.start()
    d.start()
    time.sleep(0.5)
    try:
        m = _get(client, "test/vision/model")
        assert m["ok"] and m["version"] == "v000007" and m["model"]["kind"] == "hybrid"
        assert json.loads(m["model"]["camera_center_cm"])[2] == pytest.approx(240, abs=0.5)
        s = _get(client, "test/vision/status")
        jsonschema.validate(s, schema("status"))
        assert _get(client, "test/vision/model", b"{not json")["reason"] == "malformed"
        assert _get(client, "test/vision/model", b'{"bogus": 1}')["reason"] == "malformed"
        assert _get(client, "test/vision/model", b"[1, 2]")["reason"] == "malformed"
        assert _get(client, "test/vision/status", b"x" * 5000)["reason"] == "too_large"
        assert _get(client, "test/vision/relearn")["reason"] == "unavailable"
        assert ctl.refused >= 4
        before = d.frames_out
        time.sleep(0.3)
        assert d.frames_out > before  # the loop never noticed
    finally:
        ctl.stop()
        d.stop()


def test_sessions_use_only_the_configured_endpoints():
    c = json.loads(__import__("vision_server.sinks.zenoh", fromlist=["zenoh_config"])
                   .zenoh_config(Config().zenoh).get_json("scouting/multicast/enabled"))
    assert c is False
    listen = json.loads(__import__("vision_server.sinks.zenoh", fromlist=["zenoh_config"])
                        .zenoh_config(Config().zenoh).get_json("listen/endpoints"))
    assert listen == ["tcp/127.0.0.1:7447"]
    assert isinstance(zenoh.Config(), zenoh.Config)


def test_service_watch_snapshot_and_relearn_commands(tmp_path):
    """The whole service on loopback, driven by the client commands."""
    import io

    import cv2

    from vision_server.cli import main
    from vision_server.client import snapshot, watch
    from vision_server.config import with_overrides
    from vision_server.service import Service

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    model = tmp_path / "m.onnx"
    model.write_bytes(fitted_model("default"))
    cfg = with_overrides(Config(), {"zenoh.listen": [ep], "store.dir": str(tmp_path / "store"),
                                    "model.path": str(model), "sim.fps": 30.0,
                                    "sim.period_s": 1.0})
    svc = Service(cfg)
    svc.start()
    try:
        time.sleep(1.0)
        out = io.StringIO()
        assert watch(ep, cfg.prefix, seconds=1.5, out=out) == 0
        text = out.getvalue()
        assert "yellow" in text and "blue" in text and "fps" in text
        png = tmp_path / "snap.png"
        assert snapshot(ep, cfg.prefix, str(png)) == 0
        assert cv2.imread(str(png)).shape == (480, 640, 3)
        assert main(["status", "--connect", ep]) == 0
        # no board on the field: the relearn is refused with its reason, exit status 1
        assert main(["relearn", "--connect", ep, "--frames", "1"]) == 1
        assert svc.daemon.pipeline.version == "test"  # the file's own version, unchanged
    finally:
        svc.stop()
