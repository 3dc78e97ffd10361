"""Serial output: the binary packet of `serial_codec`, written by its own thread from a bounded
queue in which the newest frame wins, so a slow or blocked port never stalls the frame loop.
At start-up the packet rate is checked against the baud rate (too many: every k-th frame is
sent, and the log says so); a port that disappears (a USB adapter pulled) is reopened with
backoff while the loop goes on.
"""

from __future__ import annotations

import collections
import logging
import math
import threading

import serial

from vision_server.config import SerialConfig
from vision_server.frame import FrameResult
from vision_server.sinks.serial_codec import encode_packet, max_packet_rate_hz, packet_from_result

log = logging.getLogger(__name__)

TYPICAL_ROBOTS = 11  # the rate check assumes a full field


class SerialSink:
    name = "serial"

    def __init__(self, cfg: SerialConfig, frame_rate_hz: float,
                 reconnect_min_s: float = 0.2, reconnect_max_s: float = 2.0) -> None:
        self.cfg = cfg
        self.port = cfg.port
        self.state = "closed"
        self.sent = 0
        self.dropped = 0  # replaced in the queue by a newer frame before the port took it
        self.decimated = 0  # skipped on purpose to fit the baud rate
        self.failures = 0
        self.reconnects = 0
        self.last_error = ""
        self._q: collections.deque = collections.deque(maxlen=cfg.queue)
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ser = None
        self._min_s, self._max_s = reconnect_min_s, reconnect_max_s
        # Every k-th frame when the line cannot carry them all.
        fits = max_packet_rate_hz(cfg.baud, TYPICAL_ROBOTS)
        want = min(frame_rate_hz, cfg.max_rate_hz) if cfg.max_rate_hz else frame_rate_hz
        self.every = max(1, math.ceil(frame_rate_hz / min(want, fits))) if want > 0 else 1
        self._n = 0
        if fits < want:
            log.warning("serial %s: %d baud carries %.0f packets/s of %d robots, the frames come "
                        "at %.0f/s: sending every %d%s frame", self.port, cfg.baud, fits,
                        TYPICAL_ROBOTS, frame_rate_hz, self.every,
                        {2: "nd", 3: "rd"}.get(self.every, "th"))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="serial", daemon=True)
        self._thread.start()

    def publish(self, res: FrameResult) -> None:
        self._n += 1
        if (self._n - 1) % self.every:
            self.decimated += 1
            return
        data = encode_packet(packet_from_result(res))
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(data)
            self._cv.notify()

    def _open(self) -> bool:
        try:
            self._ser = serial.Serial(self.port, self.cfg.baud, timeout=0.5, write_timeout=0.5)
            self.state = "open"
            return True
        except (serial.SerialException, OSError, ValueError) as e:
            self.last_error = str(e)
            self._ser = None
            return False

    def _run(self) -> None:
        wait = self._min_s
        while not self._stop.is_set():
            if self._ser is None:
                if not self._open():
                    if self.state != "lost":
                        log.warning("serial %s: unavailable (%s); retrying", self.port,
                                    self.last_error)
                    self.state = "lost"
                    self._stop.wait(wait)
                    wait = min(wait * 2, self._max_s)
                    continue
                if self.failures:
                    self.reconnects += 1
                    log.info("serial %s: back", self.port)
                wait = self._min_s
                with self._cv:
                    self._q.clear()  # what queued while the port was away is stale
            with self._cv:
                while not self._q and not self._stop.is_set():
                    self._cv.wait(0.2)
                if self._stop.is_set():
                    break
                data = self._q.popleft()
            try:
                written = self._ser.write(data)
                if written != len(data):
                    raise serial.SerialTimeoutException("short write")
                self.sent += 1
            except serial.SerialTimeoutException:
                # The other end does not read: this packet is lost, the next one may fit.
                self.failures += 1
                self.last_error = "write timed out (port blocked)"
                self.state = "blocked"
            except (serial.SerialException, OSError) as e:
                self.failures += 1
                self.last_error = str(e)
                log.warning("serial %s: lost (%s)", self.port, e)
                self.state = "lost"
                try:
                    self._ser.close()
                except Exception:  # noqa: BLE001
                    pass
                self._ser = None
            else:
                if self.state == "blocked":
                    self.state = "open"
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001
                pass

    def status(self) -> dict:
        return {"port": self.port, "state": self.state, "sent": self.sent,
                "dropped": self.dropped, "decimated": self.decimated, "every": self.every,
                "failures": self.failures, "reconnects": self.reconnects,
                "error": self.last_error}

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.state = "closed"
