"""Operations: clean shutdown, SIGHUP reload, the systemd watchdog, faults (camera lost, black,
frozen, late frames, Zenoh peer gone, disk full) and hostile control-plane input."""

import errno
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.vision_server.conftest import fitted_model
from tests.vision_server.test_sources import FakeCapture
from tests.vision_server.test_zenoh import ListSource
from vision_server.config import Config, SourceConfig, with_overrides
from vision_server.control import Control, RequestError, parse_json
from vision_server.daemon import Daemon
from vision_server.frame import Frame
from vision_server.pipeline import Pipeline
from vision_server.relearn import Relearn, decode_image
from vision_server.sim import SimWorld
from vision_server.sources.v4l2 import V4L2Source
from vision_server.store import ModelStore

EXE = [sys.executable, "-m", "vision_server"]


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    world = SimWorld(Config())
    for i in range(20):
        cv2.imwrite(str(d / f"{i:04d}.png"), world.frame(i * 6))
    model = d.parent / "model.onnx"
    model.write_bytes(fitted_model("default"))
    return d, model


def _config(tmp_path, extra=""):
    p = tmp_path / "vs.toml"
    p.write_text(f'[store]\ndir = "{tmp_path / "store"}"\n[zenoh]\nenabled = false\n{extra}')
    return p


def _start(args, env=None):
    return subprocess.Popen(EXE + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, **(env or {})})


def _lines(proc, n, timeout_s=60):
    out, t_end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        line = proc.stdout.readline()
        if line:
            out.append(json.loads(line))
    return out


def test_sigterm_stops_cleanly(tmp_path, replay):
    d, model = replay
    cfg = _config(tmp_path)
    p = _start(["run", "--config", str(cfg), "--source", f"images:{d}", "--loop", "--model",
                str(model), "--print"])
    assert len(_lines(p, 10)) == 10
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "frames in" in err
    leftovers = list(tmp_path.rglob("*.tmp"))
    assert not leftovers


def test_sighup_reloads_colour_thresholds(tmp_path, replay):
    d, model = replay
    cfg = _config(tmp_path)
    p = _start(["run", "--config", str(cfg), "--source", f"images:{d}", "--loop", "--model",
                str(model), "--print"])
    try:
        first = _lines(p, 5)
        assert any(r["team"] == "yellow" for m in first for r in m["robots"])
        # yellow now matches nothing: no yellow robot may be published after the reload
        cfg.write_text(cfg.read_text() + "[colors.yellow]\nhsv_lo = [0, 0, 0]\n"
                       "hsv_hi = [0, 0, 0]\n")
        p.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        later = _lines(p, 40)[-10:]
        assert later and not any(r["team"] == "yellow" for m in later for r in m["robots"])
        assert any(r["team"] == "blue" for m in later for r in m["robots"])
    finally:
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=20)
    assert p.returncode == 0


def test_config_error_exit_status_is_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[serial]\nbaud = 'fast'\n")
    p = subprocess.run(EXE + ["run", "--config", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "serial.baud" in p.stderr and str(bad) in p.stderr


def test_systemd_ready_watchdog_and_stopping(tmp_path, replay):
    d, model = replay
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.5)
    cfg = _config(tmp_path)
    p = _start(["run", "--config", str(cfg), "--source", f"images:{d}", "--loop", "--model",
                str(model)], env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "600000"})
    got = []
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and not (any("READY=1" in g for g in got)
                                            and sum("WATCHDOG=1" in g for g in got) >= 3):
        try:
            got.append(srv.recv(4096).decode())
        except TimeoutError:
            pass
    p.send_signal(signal.SIGTERM)
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end and not any("STOPPING=1" in g for g in got):
        try:
            got.append(srv.recv(4096).decode())
        except TimeoutError:
            pass
    p.communicate(timeout=20)
    srv.close()
    assert any("READY=1" in g for g in got)
    assert sum("WATCHDOG=1" in g for g in got) >= 3
    assert any("STOPPING=1" in g for g in got)


class ScriptSource(ListSource):
    """Frames from a function of the index, paced."""

    def __init__(self, fn, n, fps=100.0):
        super().__init__([None] * n, fps)
        self.fn = fn

    def read(self, timeout_s):
        if self.i >= len(self.imgs):
            self.state = "ended"
            return None
        time.sleep(1.0 / self.fps)
        f = Frame(self.i, time.time(), self.fn(self.i))
        self.i += 1
        return f


def _wait_state(d, want, timeout_s=5):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if d.status()["source"]["state"] == want:
            return True
        time.sleep(0.02)
    return False


def test_black_and_frozen_frames_are_reported_and_recover():
    rng = np.random.default_rng(0)
    # grey frames with sensor noise: nothing to detect, so the loop keeps up with the source
    live = [np.repeat(rng.integers(90, 110, (48, 64, 1), dtype=np.uint8), 3, axis=2)
            for _ in range(4)]
    black = np.zeros((48, 64, 3), np.uint8)

    def frame(i):
        if 20 <= i < 60:
            return black
        if 100 <= i < 160:
            return live[0]  # the driver repeats one buffer
        return live[i % 4]

    d = Daemon(Config(), ScriptSource(frame, 260, fps=100.0), Pipeline(Config()))
    d.start()
    assert _wait_state(d, "black")
    assert _wait_state(d, "open")
    assert _wait_state(d, "frozen")
    assert _wait_state(d, "open")
    d.wait(10)
    h = d.status()["frame_health"]
    d.stop()
    assert h["black"] >= 30 and h["frozen"] >= 20


def test_late_frames_are_counted():
    def old(i):
        return np.full((48, 64, 3), 100 + i % 50, np.uint8)

    class Late(ScriptSource):
        def read(self, timeout_s):
            f = super().read(timeout_s)
            if f is not None:
                f.t_mono_s -= 0.2  # delivered 200 ms after it was captured
            return f

    d = Daemon(Config(), Late(old, 30), Pipeline(Config()))
    d.start()
    d.wait(10)
    d.stop()
    assert d.status()["frame_health"]["late"] == 30


class PacedCapture(FakeCapture):
    """A camera at 100 frames/s whose first connection breaks after 40 frames."""

    made = 0

    def __init__(self, plan):
        super().__init__(plan)
        PacedCapture.made += 1
        self.first = PacedCapture.made == 1

    def read(self):
        time.sleep(0.01)
        ok, img = super().read()
        return (ok, img) if self.first else (True, img if img is not None else
                                             np.full((16, 16, 3), 99, np.uint8))


def test_camera_lost_and_back_while_the_loop_runs():
    PacedCapture.made = 0
    plan = {"open": [True, False, True], "fail_after": 40, "refuse": {}}
    src = V4L2Source("7", SourceConfig(reconnect_min_s=0.05, reconnect_max_s=0.1),
                     capture_factory=lambda dev: PacedCapture(plan))
    d = Daemon(Config(), src, Pipeline(Config()))
    d.start()
    assert _wait_state(d, "lost")
    assert _wait_state(d, "open")
    n = d.frames_out
    time.sleep(0.2)
    d.stop()
    assert n >= 40 and src.reconnects == 1 and d.frames_out > n


def test_zenoh_peer_gone_and_back():
    from vision_server.bench import free_port
    from vision_server.client import client_session
    from vision_server.config import ZenohConfig
    from vision_server.sinks.zenoh import ZenohSink

    port = free_port()
    sink = ZenohSink(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[]), "ops/vision")
    world = SimWorld(Config())
    imgs = [world.frame(0)] * 2000
    d = Daemon(Config(), ListSource(imgs, 100.0), Pipeline(Config()), [sink])
    d.start()
    for _ in range(2):  # a subscriber comes, receives, and goes away; then another
        got = []
        s = client_session(f"tcp/127.0.0.1:{port}")
        sub = s.declare_subscriber("ops/vision/frame", lambda x, got=got: got.append(1))
        t_end = time.monotonic() + 10
        while len(got) < 20 and time.monotonic() < t_end:
            time.sleep(0.05)
        sub.undeclare()
        s.close()
        assert len(got) >= 20
    n = d.frames_out
    time.sleep(0.3)
    assert d.frames_out > n and sink.failed == 0
    d.stop()


def test_disk_full_when_a_model_is_written(tmp_path, monkeypatch):
    store = ModelStore(tmp_path / "m")
    first = store.put(fitted_model("default"))
    cfg = with_overrides(Config(), {"sim.fps": 30.0})
    from vision_server.sources.synthetic import SimSource

    src = SimSource(cfg)
    src.open()
    src.show_board(True)
    d = Daemon(cfg, src, Pipeline(cfg, first.mapper, first.version))
    rl = Relearn(cfg, d, store)
    d.start()
    rl.start()

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    import vision_server.store as store_mod
    monkeypatch.setattr(store_mod, "atomic_write", full)
    try:
        out = rl.handle(json.dumps({"force": True, "model": "mlp"}).encode(), {}, lambda t: None)
    finally:
        rl.stop()
        d.stop()
    assert not out["ok"] and out["reason"] == "store_failed"
    assert "No space left on device" in out["error"]
    assert store.versions() == ["v000001"] and store.load_current().version == "v000001"
    assert d.pipeline.version == "v000001"


def _png_header(w, h):
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk)))


def test_hostile_images():
    with pytest.raises(RequestError) as e:
        decode_image(_png_header(100000, 100000) + b"\x00" * 100, 40_000_000)
    assert e.value.reason == "too_large"
    with pytest.raises(RequestError) as e:
        decode_image(_png_header(64, 64) + b"garbage", 40_000_000)
    assert e.value.reason == "malformed"
    with pytest.raises(RequestError) as e:
        decode_image(b"GIF89a" + b"\x00" * 50, 40_000_000)
    assert e.value.reason == "malformed"


class FakeQuery:
    def __init__(self, payload: bytes, params=None):
        self.payload = type("P", (), {"to_bytes": lambda s, p=payload: p})()
        self.parameters = params or {}
        self.replies = []

    def reply(self, key, body, encoding=None):
        self.replies.append(body)


@pytest.fixture(scope="module")
def control():
    cfg = Config()
    d = Daemon(cfg, ListSource([np.zeros((8, 8, 3), np.uint8)] * 1, 10.0), Pipeline(cfg))

    class NoRelearn(Relearn):
        def _relearn(self, image, opts):  # the parsing and checks are what is fuzzed
            return {"ok": True, "checked": True}

    rl = NoRelearn(cfg, d, ModelStore("/nonexistent-store"))
    return Control(None, "fuzz", d, lambda: b"\x89PNG", rl, "tok", 4096)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["status", "model", "snapshot", "relearn", "rollback"]),
       st.one_of(st.binary(max_size=6000), st.dictionaries(
           st.text(max_size=12), st.one_of(st.integers(), st.text(max_size=20), st.none(),
                                           st.floats(allow_nan=True), st.lists(st.integers())),
           max_size=6).map(lambda d: json.dumps(d).encode())),
       st.dictionaries(st.text(max_size=8), st.text(max_size=8), max_size=3))
def test_control_plane_fuzz(control, route, payload, params):
    q = FakeQuery(payload, params)
    fn = {"status": control._status, "model": control._model, "snapshot": control._snapshot,
          "relearn": control._relearn, "rollback": control._rollback}[route]
    control._answer(q, fn, f"fuzz/{route}")
    assert len(q.replies) == 1  # always exactly one answer, never an exception
    body = q.replies[0]
    if isinstance(body, str):
        msg = json.loads(body)
        if msg.get("ok") is False:
            assert msg["reason"] in ("malformed", "too_large", "not_authorised", "unavailable",
                                     "no_previous", "internal") and msg["error"]
            assert msg["reason"] != "internal", msg


def test_parse_json_limits():
    with pytest.raises(RequestError, match="exceeds the limit"):
        parse_json(b"{" + b" " * 5000 + b"}", set(), 4096)
    assert parse_json(b"  ", set(), 10) == {}


def test_soak_bench_runs_small():
    from vision_server.soak import run_soak

    r = run_soak(400, warmup=100, fps=100.0)
    assert r["processed"] >= 500 and r["errors"] == 0
    assert r["unaccounted"] <= 1
    assert r["serial"]["sent"] + r["serial"]["dropped"] == r["processed"]
    assert r["zenoh_sent"] == r["processed"]
    assert abs(r["rss_growth_mb"]) < 50
    threading.Event().wait(0.1)
