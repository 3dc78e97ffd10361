"""Frame sources: a V4L2 camera, a replayed video or image folder, and the simulated field.

Every source has `open()`, `read(timeout_s) -> Frame | None` (None: no frame this tick) and
`close()`, and reports its `state` ("open", "lost", "ended", ...). `GrabThread` runs one in its
own thread and hands the loop only the newest frame (a drop-oldest queue of one).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Protocol

from vision_server.config import Config, ConfigError
from vision_server.frame import Frame

log = logging.getLogger(__name__)


class SourceError(Exception):
    """A source that cannot deliver what it promised (a corrupt file, a missing device)."""


class FrameSource(Protocol):
    name: str
    state: str
    fps: float

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> Frame | None: ...

    def close(self) -> None: ...


class GrabThread:
    """Reads a source as fast as it delivers; the loop takes the newest frame. A frame that is
    replaced before the loop takes it is dropped and counted: the loop never works on a stale
    frame, and a slow loop never makes the source wait."""

    def __init__(self, source: FrameSource, lossless: bool = False) -> None:
        """`lossless`: wait for the loop instead of dropping (a replay "as fast as possible"
        should be processed whole, not raced)."""
        self.source = source
        self.lossless = lossless
        self._q: queue.Queue[Frame] = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.grabbed = 0
        self.dropped = 0
        self.error: str = ""

    def start(self) -> None:
        if getattr(self.source, "state", "") != "open":
            self.source.open()
        self._thread = threading.Thread(target=self._run, name="grab", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.source.read(0.2)
            except SourceError as e:
                self.error = str(e)
                log.error("source %s: %s", self.source.name, e)
                break
            except Exception as e:  # noqa: BLE001 - a source bug must not kill the thread silently
                self.error = f"{type(e).__name__}: {e}"
                log.exception("source %s failed", self.source.name)
                break
            if frame is None:
                if self.source.state == "ended":
                    break
                continue
            self.grabbed += 1
            self.put(frame)

    def put(self, frame: Frame) -> None:
        """Offer a frame: the older waiting one, if any, is dropped (unless lossless)."""
        if self.lossless:
            while not self._stop.is_set():
                try:
                    self._q.put(frame, timeout=0.1)
                    return
                except queue.Full:
                    continue
            return
        try:
            self._q.put_nowait(frame)
        except queue.Full:
            try:
                self._q.get_nowait()
                self.dropped += 1
            except queue.Empty:
                pass
            self._q.put_nowait(frame)

    def get(self, timeout_s: float) -> Frame | None:
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    @property
    def finished(self) -> bool:
        """The source has ended (or failed) and every frame it gave has been taken."""
        return (self._thread is not None and not self._thread.is_alive() and self._q.empty())

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.source.close()


def open_source(cfg: Config, config_file: str = "command line") -> FrameSource:
    """The source that `cfg.source.spec` names (not yet opened)."""
    spec = cfg.source.spec
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        from vision_server.sources.synthetic import SimSource

        return SimSource(cfg)
    if kind == "video":
        from vision_server.sources.replay import VideoSource

        return VideoSource(arg, cfg.source)
    if kind == "images":
        from vision_server.sources.replay import ImageFolderSource

        return ImageFolderSource(arg, cfg.source)
    if kind == "v4l2":
        from vision_server.sources.v4l2 import V4L2Source

        return V4L2Source(arg, cfg.source)
    raise ConfigError(config_file, "source.spec",
                      f"{spec!r} is not sim, v4l2:DEVICE, video:PATH or images:DIR")


def monotonic_pacer(fps: float):
    """A generator that sleeps so that successive yields are 1 / fps apart (no drift)."""
    period = 1.0 / fps
    nxt = time.monotonic()
    while True:
        now = time.monotonic()
        if nxt > now:
            time.sleep(nxt - now)
        else:
            nxt = now  # fell behind: do not try to catch up with a burst
        yield
        nxt += period
