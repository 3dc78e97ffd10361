"""The daemon: one frame-loop thread owns the pipeline; the grab thread feeds it the newest
frame; sinks take results without blocking it; control requests reach it as jobs with futures,
run between two frames (picamera2's pattern)."""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from vision_server import __version__
from vision_server.config import Config
from vision_server.frame import Frame, FrameResult
from vision_server.pipeline import Pipeline
from vision_server.sources import FrameSource, GrabThread

log = logging.getLogger(__name__)


@dataclass
class _Capture:
    frames: int
    future: Future
    got: list = field(default_factory=list)


class Daemon:
    def __init__(self, cfg: Config, source: FrameSource, pipeline: Pipeline,
                 sinks: list | None = None, max_frames: int = 0) -> None:
        self.cfg = cfg
        self.source = source
        # A replay "as fast as possible" is processed whole; a camera or a paced source gets
        # the drop-oldest queue (the loop never works on a stale frame).
        replay_fast = cfg.source.fast and getattr(source, "name", "").split(":")[0] in (
            "video", "images")
        self.grab = GrabThread(source, lossless=replay_fast)
        self.pipeline = pipeline
        self.sinks = list(sinks or [])
        self.max_frames = max_frames
        self._jobs: queue.Queue[tuple[Callable, Future]] = queue.Queue()
        self._captures: list[_Capture] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t_start = time.monotonic()
        self.frames_out = 0
        self.last_result: FrameResult | None = None
        self.last_frame: Frame | None = None
        self._latency_s: collections.deque = collections.deque(maxlen=2000)
        self._detect_s: collections.deque = collections.deque(maxlen=500)
        self._map_s: collections.deque = collections.deque(maxlen=500)
        self._total_s: collections.deque = collections.deque(maxlen=500)
        self._out_times: collections.deque = collections.deque(maxlen=2000)
        self.notes: dict[str, str] = {}  # things the operator should know (status shows them)
        self.on_frame: list[Callable[[Frame, FrameResult], None]] = []
        self.done = threading.Event()
        self.health = FrameHealth(stall_s=cfg.source.read_timeout_s)
        self.heartbeat = time.monotonic()  # the loop's last iteration (the watchdog's evidence)

    # --- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        for s in self.sinks:
            s.start()
        self.grab.start()
        self._thread = threading.Thread(target=self._loop, name="frame-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Finish the current frame, then close the source and the sinks."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=timeout_s)
        self.grab.stop()
        for s in self.sinks:
            try:
                s.stop()
            except Exception:  # noqa: BLE001 - closing one sink must not keep the rest open
                log.exception("sink %s did not stop cleanly", getattr(s, "name", s))
        self._fail_pending("the daemon stopped")

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)

    # --- jobs ---------------------------------------------------------------------------

    def submit(self, fn: Callable[[Daemon], object]) -> Future:
        """Run `fn(daemon)` in the frame-loop thread between two frames."""
        fut: Future = Future()
        if self._stop.is_set():
            fut.set_exception(RuntimeError("the daemon is stopping"))
        else:
            self._jobs.put((fn, fut))
        return fut

    def capture_frames(self, n: int) -> Future:
        """The next `n` frames' images, collected in the loop thread (no second reader of
        the camera)."""
        fut: Future = Future()
        self.submit(lambda d: d._captures.append(_Capture(n, fut)))
        return fut

    def _run_jobs(self) -> None:
        while True:
            try:
                fn, fut = self._jobs.get_nowait()
            except queue.Empty:
                return
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn(self))
                except Exception as e:  # noqa: BLE001 - the job's caller gets the error
                    fut.set_exception(e)

    def _fail_pending(self, why: str) -> None:
        while True:
            try:
                _, fut = self._jobs.get_nowait()
            except queue.Empty:
                break
            if not fut.done():
                fut.set_exception(RuntimeError(why))
        for c in self._captures:
            if not c.future.done():
                c.future.set_exception(RuntimeError(why))
        self._captures = []

    # --- the loop -----------------------------------------------------------------------

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self.grab.get(0.02)
                self.heartbeat = time.monotonic()
                self._run_jobs()
                if frame is None:
                    if self.grab.finished:
                        log.info("source %s ended after %d frames", self.source.name,
                                 self.frames_out)
                        break
                    continue
                self._process_(frame)
                if self.max_frames and self.frames_out >= self.max_frames:
                    break
        finally:
            self._run_jobs()
            self._fail_pending("the frame loop ended")
            self.done.set()

    def _process_(self, frame: Frame) -> None:
        """One frame through the pipeline and out to every sink (frame-loop thread only)."""
        taken = time.monotonic()
        res = self.pipeline.process(frame)
        for s in self.sinks:
            s.publish(res)  # sinks never block and never raise (they count their failures)
        now = time.monotonic()
        self.health.check(frame, taken)  # (bookkeeping: after the results are out)
        self.frames_out += 1
        self.last_result = res
        self.last_frame = frame
        self._latency_s.append(now - frame.t_mono_s)
        self._detect_s.append(res.times.detect_s)
        self._map_s.append(res.times.map_s)
        self._total_s.append(res.times.total_s)
        self._out_times.append(now)
        for cb in self.on_frame:
            cb(frame, res)
        if self._captures:
            for c in self._captures:
                c.got.append(frame.bgr)
            for c in [c for c in self._captures if len(c.got) >= c.frames]:
                if not c.future.done():
                    c.future.set_result(c.got[: c.frames])
            self._captures = [c for c in self._captures if len(c.got) < c.frames]

    # --- status -------------------------------------------------------------------------

    def status(self) -> dict:
        now = time.monotonic()
        recent = [t for t in list(self._out_times) if now - t <= 1.0]
        lat = np.array(list(self._latency_s)) * 1e3

        def ms(d):
            a = np.array(list(d)) * 1e3
            return round(float(np.median(a)), 3) if a.size else None

        src = self.source
        camera_state = getattr(src, "state", "?")
        if camera_state == "open":
            camera_state = self.health.state(self.grab, now)
        st = {
            "schema": 1,
            "service": f"vision-server {__version__}",
            "camera": self.cfg.camera.name,
            "t": round(time.time(), 3),
            "uptime_s": round(now - self.t_start, 1),
            "frames_in": self.grab.grabbed,
            "frames_out": self.frames_out,
            "frames_dropped": self.grab.dropped,
            "fps": len(recent),
            "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                           "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None},
            "stages_ms": {"detect": ms(self._detect_s), "map": ms(self._map_s),
                          "total": ms(self._total_s)},
            "source": {"name": src.name, "state": camera_state,
                       "error": self.grab.error or getattr(src, "last_error", "") or ""},
            "model": {"version": self.pipeline.version or None,
                      "calibrated": self.pipeline.mapper is not None},
            "errors": self.pipeline.errors,
            "colors": {"gains_bgr": [round(g, 3) for g in self.pipeline.colors.gains],
                       "rebuilds": self.pipeline.balance.rebuilds if self.pipeline.balance
                       else 0},
            "frame_health": self.health.counts(),
            "sinks": {getattr(s, "name", type(s).__name__): s.status() for s in self.sinks},
            "notes": dict(self.notes),
        }
        if self.pipeline.mapper is None:
            st["notes"]["calibration"] = "uncalibrated: pixel positions only; relearn needed"
        return st


class FrameHealth:
    """What a camera can do wrong while still delivering frames: black frames (lens cap,
    dead sensor), frozen ones (a driver repeating its last buffer), late ones (a frame older than
    `late_s` when the loop takes it), and silence (no frame for `stall_s`)."""

    def __init__(self, black_level: float = 8.0, frozen_after: int = 30, late_s: float = 0.05,
                 stall_s: float = 1.0) -> None:
        self.black_level, self.frozen_after = black_level, frozen_after
        self.late_s, self.stall_s = late_s, stall_s
        self.black = self.frozen = self.late = 0
        self._black_run = self._same_run = 0
        self._last_sig: bytes | None = None
        self._last_t = time.monotonic()
        self._was = "open"

    def check(self, frame: Frame, taken_s: float | None = None) -> None:
        """After each frame; taken_s: when the loop took it (monotonic; default now)."""
        now = time.monotonic() if taken_s is None else taken_s
        self._last_t = now
        if now - frame.t_mono_s > self.late_s:
            self.late += 1
        small = frame.bgr[::16, ::16]
        if float(small.mean()) < self.black_level:
            self.black += 1
            self._black_run += 1
        else:
            self._black_run = 0
        sig = small.tobytes()
        if sig == self._last_sig:
            self._same_run += 1
            if self._same_run >= self.frozen_after:
                self.frozen += 1
        else:
            self._same_run = 0
        self._last_sig = sig

    def state(self, grab, now: float) -> str:
        if self._black_run >= 3:
            st = "black"
        elif self._same_run >= self.frozen_after:
            st = "frozen"
        elif grab.grabbed and now - self._last_t > self.stall_s:
            st = "stalled"
        else:
            st = "open"
        if st != self._was:
            (log.warning if st != "open" else log.info)("camera: %s", st)
            self._was = st
        return st

    def counts(self) -> dict:
        return {"black": self.black, "frozen": self.frozen, "late": self.late}
