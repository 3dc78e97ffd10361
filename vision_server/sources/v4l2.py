"""A V4L2 camera through OpenCV. Resolution, rate, pixel format, exposure, gain and white
balance are set from the config and read back (a camera that refuses a setting is reported,
not ignored). A failed read closes the device and reopens it with backoff; meanwhile the state
is "lost" and `read` returns None, so the loop and the outputs keep running.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import cv2

from vision_server.config import SourceConfig
from vision_server.frame import Frame

log = logging.getLogger(__name__)


def _device(arg: str) -> int | str:
    return int(arg) if arg.isdigit() else arg


class V4L2Source:
    def __init__(self, device: str, cfg: SourceConfig,
                 capture_factory: Callable[[int | str], object] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.device = _device(device) if device else 0
        self.cfg = cfg
        self.name = f"v4l2:{device}"
        self.state = "closed"
        self.fps = cfg.fps
        self._factory = capture_factory or (lambda dev: cv2.VideoCapture(dev, cv2.CAP_V4L2))
        self._clock = clock
        self._cap = None
        self._backoff_s = cfg.reconnect_min_s
        self._next_try = 0.0
        self._last_frame = 0.0
        self.index = 0
        self.reconnects = 0
        self.refused: dict[str, tuple[float, float]] = {}  # setting -> (asked, got)
        self.last_error = ""

    # --- opening and settings -------------------------------------------------------------

    def _settings(self) -> list[tuple[str, int, float]]:
        c = self.cfg
        s = []
        if c.fourcc:
            s.append(("fourcc", cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter_fourcc(*c.fourcc))))
        s += [("width", cv2.CAP_PROP_FRAME_WIDTH, float(c.width_px)),
              ("height", cv2.CAP_PROP_FRAME_HEIGHT, float(c.height_px)),
              ("fps", cv2.CAP_PROP_FPS, float(c.fps))]
        if c.exposure >= 0:
            # V4L2's auto-exposure menu: 1 is manual; OpenCV passes the value through.
            s += [("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0),
                  ("exposure", cv2.CAP_PROP_EXPOSURE, float(c.exposure))]
        if c.gain >= 0:
            s.append(("gain", cv2.CAP_PROP_GAIN, float(c.gain)))
        if c.white_balance_k >= 0:
            s += [("auto_wb", cv2.CAP_PROP_AUTO_WB, 0.0),
                  ("wb_temperature", cv2.CAP_PROP_WB_TEMPERATURE, float(c.white_balance_k))]
        return s

    def _apply_settings(self) -> None:
        self.refused = {}
        for _, prop, value in self._settings():
            self._cap.set(prop, value)
        for name, prop, value in self._settings():
            got = float(self._cap.get(prop))
            if abs(got - value) > max(1e-3, 1e-3 * abs(value)):
                self.refused[name] = (value, got)
        report = ", ".join(f"{n} {self._fmt(n, self._cap.get(p))}" for n, p, _ in self._settings())
        log.info("camera %s: %s", self.name, report)
        for name, (asked, got) in self.refused.items():
            log.warning("camera %s refused %s: asked %s, has %s", self.name, name,
                        self._fmt(name, asked), self._fmt(name, got))

    @staticmethod
    def _fmt(name: str, v: float) -> str:
        if name == "fourcc":
            code = int(v)
            return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)) if code else "?"
        return f"{v:g}"

    def _try_open(self) -> bool:
        try:
            cap = self._factory(self.device)
            ok = cap.isOpened()
        except Exception as e:  # noqa: BLE001 - a driver error is a failed attempt
            self.last_error = f"{type(e).__name__}: {e}"
            ok, cap = False, None
        if not ok:
            if cap is not None:
                cap.release()
            self.last_error = self.last_error or f"cannot open {self.device}"
            return False
        self._cap = cap
        self._apply_settings()
        self.state = "open"
        self._backoff_s = self.cfg.reconnect_min_s
        self._last_frame = self._clock()
        return True

    def open(self) -> None:
        if not self._try_open():
            log.error("camera %s: %s; retrying every %.1f-%.1f s", self.name, self.last_error,
                      self.cfg.reconnect_min_s, self.cfg.reconnect_max_s)
            self._lost()

    def _lost(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self.state != "lost":
            log.warning("camera %s: lost", self.name)
        self.state = "lost"
        self._next_try = self._clock() + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2, self.cfg.reconnect_max_s)

    # --- frames ----------------------------------------------------------------------------

    def read(self, timeout_s: float) -> Frame | None:
        if self.state == "lost":
            now = self._clock()
            if now < self._next_try:
                time.sleep(min(timeout_s, self._next_try - now))
                return None
            if not self._try_open():
                self._lost()
                return None
            self.reconnects += 1
            log.info("camera %s: back after reconnect %d", self.name, self.reconnects)
        if self.state != "open":
            return None
        ok, img = self._cap.read()
        t_wall, t_mono = time.time(), time.monotonic()
        if not ok or img is None:
            self.last_error = "read failed"
            self._lost()
            return None
        self._last_frame = self._clock()
        f = Frame(self.index, t_wall, img, t_mono)
        self.index += 1
        return f

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self.state = "closed"
