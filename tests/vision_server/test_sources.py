"""Frame sources: replay (paced, fast, looping, corrupt files), the simulated field, the
drop-oldest grab queue, and the V4L2 source's settings and reconnects against a fake camera."""

import time

import cv2
import numpy as np
import pytest

from vision_server.config import Config, SourceConfig, with_overrides
from vision_server.frame import Frame
from vision_server.sources import GrabThread, SourceError, open_source
from vision_server.sources.replay import ImageFolderSource, VideoSource
from vision_server.sources.v4l2 import V4L2Source


def _frames(n, w=64, h=48):
    return [np.full((h, w, 3), (10 * i) % 256, np.uint8) for i in range(n)]


def _read_all(src, limit=100):
    out = []
    for _ in range(limit):
        f = src.read(0.1)
        if f is None:
            if src.state == "ended":
                break
            continue
        out.append(f)
    return out


def test_image_folder_fast_and_loop(tmp_path):
    for i, img in enumerate(_frames(5)):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), img)
    src = ImageFolderSource(str(tmp_path), SourceConfig(fast=True))
    src.open()
    got = _read_all(src)
    assert [int(f.bgr[0, 0, 0]) for f in got] == [0, 10, 20, 30, 40]
    assert [f.index for f in got] == [0, 1, 2, 3, 4]
    looping = ImageFolderSource(str(tmp_path), SourceConfig(fast=True, loop=True))
    looping.open()
    assert len(_read_all(looping, 12)) == 12


def test_replay_is_paced_at_the_recorded_rate(tmp_path):
    for i, img in enumerate(_frames(6)):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), img)
    src = ImageFolderSource(str(tmp_path), SourceConfig(replay_fps=50.0))
    src.open()
    t0 = time.monotonic()
    assert len(_read_all(src)) == 6
    assert time.monotonic() - t0 >= 5 / 50 * 0.9


def test_unreadable_image_names_the_file_and_frame(tmp_path):
    cv2.imwrite(str(tmp_path / "000.png"), _frames(1)[0])
    (tmp_path / "001.png").write_bytes(b"\x89PNG garbage")
    src = ImageFolderSource(str(tmp_path), SourceConfig(fast=True))
    src.open()
    src.read(0.1)
    with pytest.raises(SourceError, match=r"001.png: not a readable image \(frame 1\)"):
        src.read(0.1)


def _video(path, n=20):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for img in _frames(n):
        w.write(img)
    w.release()


def test_video_replay(tmp_path):
    p = tmp_path / "v.avi"
    _video(p)
    src = VideoSource(str(p), SourceConfig(fast=True))
    src.open()
    assert src.fps == pytest.approx(30)
    assert len(_read_all(src)) == 20 and src.state == "ended"


def test_corrupt_video_names_the_file_and_frame(tmp_path):
    p = tmp_path / "v.avi"
    _video(p, 40)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # truncated mid-stream
    src = VideoSource(str(p), SourceConfig(fast=True))
    src.open()
    with pytest.raises(SourceError, match=r"v.avi: cannot decode frame \d+ of 40"):
        _read_all(src)


def test_missing_files_are_errors(tmp_path):
    with pytest.raises(SourceError, match="no such video file"):
        VideoSource(str(tmp_path / "x.avi"), SourceConfig()).open()
    with pytest.raises(SourceError, match="no images"):
        ImageFolderSource(str(tmp_path), SourceConfig()).open()


def test_source_spec_errors_name_the_key():
    from vision_server.config import ConfigError
    with pytest.raises(ConfigError, match="source.spec"):
        open_source(with_overrides(Config(), {"source.spec": "rtsp://x"}))


def test_sim_source_caches_one_period():
    cfg = with_overrides(Config(), {"source.fast": True, "sim.period_s": 0.1, "sim.fps": 30.0})
    src = open_source(cfg)
    src.open()
    a = [src.read(0.1) for _ in range(6)]
    assert src.period_frames() == 3
    assert np.array_equal(a[0].bgr, a[3].bgr) and not np.array_equal(a[0].bgr, a[1].bgr)
    src.show_board(True)
    board = src.read(0.1).bgr
    assert board.mean() > a[0].bgr.mean() + 20  # the board sheet, half white, covers the field


class _Slow:
    """A source that makes a frame every few milliseconds, forever."""

    name, state, fps = "slow", "open", 500.0

    def __init__(self):
        self.i = 0

    def open(self):
        pass

    def read(self, timeout_s):
        time.sleep(0.002)
        self.i += 1
        return Frame(self.i, time.time(), np.zeros((2, 2, 3), np.uint8))

    def close(self):
        pass


def test_grab_queue_drops_the_oldest_and_counts():
    g = GrabThread(_Slow())
    g.start()
    time.sleep(0.1)  # the loop is "busy": nobody takes frames
    f = g.get(1.0)
    g.stop()
    assert g.dropped >= 10
    # the frame taken is the newest: everything before it was dropped
    assert f.index >= g.grabbed - 2


class FakeCapture:
    """A VideoCapture stand-in: settings it accepts, settings it refuses, reads that fail."""

    def __init__(self, plan):
        self.plan = plan  # shared: {"open": [bools], "fail_after": n, "refuse": {prop: value}}
        self.props = {}
        self.reads = 0
        self.opened = plan["open"].pop(0) if plan["open"] else True

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.opened

    def set(self, prop, value):
        self.props[prop] = self.plan["refuse"].get(prop, value)
        return prop not in self.plan["refuse"]

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def read(self):
        self.reads += 1
        if self.reads > self.plan["fail_after"]:
            return False, None
        # a grey, noisy frame (a black or repeated one would read as a camera fault)
        return True, np.random.default_rng(self.reads).integers(90, 110, (16, 16, 3),
                                                                 dtype=np.uint8)

    def release(self):
        self.opened = False


def test_v4l2_settings_are_read_back_and_refusals_reported(caplog):
    plan = {"open": [True], "fail_after": 99, "refuse": {cv2.CAP_PROP_EXPOSURE: 156.0}}
    cfg = SourceConfig(width_px=1280, height_px=1024, fps=60.0, fourcc="MJPG", exposure=20.0,
                       gain=4.0)
    src = V4L2Source("0", cfg, capture_factory=lambda dev: FakeCapture(plan))
    src.open()
    assert src.state == "open"
    assert src.refused == {"exposure": (20.0, 156.0)}
    assert "refused exposure: asked 20, has 156" in caplog.text
    assert src.read(0.1) is not None


def test_v4l2_reconnects_with_backoff():
    now = [0.0]
    plan = {"open": [True, False, False, True], "fail_after": 3, "refuse": {}}
    caps = []

    def factory(dev):
        caps.append(FakeCapture(plan))
        return caps[-1]

    cfg = SourceConfig(reconnect_min_s=0.01, reconnect_max_s=0.04)
    src = V4L2Source("/dev/video9", cfg, capture_factory=factory, clock=lambda: now[0])
    src.open()
    frames = [src.read(0.01) for _ in range(3)]
    assert all(f is not None for f in frames)
    assert src.read(0.01) is None and src.state == "lost"  # the 4th read fails
    waits = []
    for _ in range(50):  # bounded: the fake clock advances 5 ms per tick
        now[0] += 0.005
        src.read(0.001)
        if src.state == "open":
            waits.append(now[0])
            break
    assert src.state == "open" and src.reconnects == 1
    assert len(caps) == 4  # two failed attempts between, with a growing wait
    assert src.read(0.01) is not None
