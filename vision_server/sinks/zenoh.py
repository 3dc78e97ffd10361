"""Zenoh output: `{prefix}/frame` (one JSON sample per frame) and `{prefix}/status` (once a
period), from one session that also carries the control plane's queryables.

The session's defaults keep everything on loopback: listen on tcp/127.0.0.1, multicast scouting
off (Zenoh's own default would scout 224.0.0.224). Publishing uses congestion control DROP, so a
slow network drops samples instead of blocking the frame loop.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from vision_server.config import ZenohConfig
from vision_server.frame import FrameResult
from vision_server.messages import encode_frame

log = logging.getLogger(__name__)


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    c = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    c.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    return c


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    return zenoh.open(zenoh_config(cfg))


class ZenohSink:
    name = "zenoh"

    def __init__(self, cfg: ZenohConfig, prefix: str, camera: str = "",
                 status_fn: Callable[[], dict] | None = None, status_period_s: float = 1.0,
                 session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.prefix = prefix
        self.camera = camera
        self.status_fn = status_fn
        self.status_period_s = status_period_s
        self.session = session
        self._own_session = session is None
        self._pub = None
        self._status_pub = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.failed = 0
        self.status_sent = 0
        self.state = "closed"
        self.last_error = ""

    def start(self) -> None:
        if self.session is None:
            self.session = open_session(self.cfg)
        enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP
        self._pub = self.session.declare_publisher(f"{self.prefix}/frame", encoding=enc,
                                                   congestion_control=drop, express=True)
        self._status_pub = self.session.declare_publisher(f"{self.prefix}/status", encoding=enc,
                                                          congestion_control=drop)
        self.state = "open"
        log.info("zenoh: publishing on %s/frame and %s/status (mode %s, listen %s, connect %s, "
                 "multicast scouting %s)", self.prefix, self.prefix, self.cfg.mode,
                 self.cfg.listen, self.cfg.connect, "on" if self.cfg.multicast_scouting else "off")
        if self.status_fn is not None:
            self._thread = threading.Thread(target=self._status_loop, name="zenoh-status",
                                            daemon=True)
            self._thread.start()

    def publish(self, res: FrameResult) -> None:
        if self._pub is None:
            return
        try:
            self._pub.put(encode_frame(res, self.camera))
            self.sent += 1
        except Exception as e:  # noqa: BLE001 - zenoh errors must not reach the loop
            self.failed += 1
            self.last_error = str(e)
            if self.state != "failing":
                log.error("zenoh: publishing failed: %s", e)
            self.state = "failing"

    def _status_loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.wait(max(0.0, nxt - time.monotonic())):
            nxt += self.status_period_s
            try:
                self._status_pub.put(json.dumps(self.status_fn()))
                self.status_sent += 1
            except Exception as e:  # noqa: BLE001
                self.last_error = str(e)
                log.error("zenoh: status not published: %s", e)

    def peers(self) -> int:
        try:
            return len(list(self.session.info.peers_zid())) + len(
                list(self.session.info.routers_zid()))
        except Exception:  # noqa: BLE001 - info is best effort
            return -1

    def status(self) -> dict:
        return {"state": self.state, "sent": self.sent, "failed": self.failed,
                "peers": self.peers() if self.session is not None else 0,
                "error": self.last_error}

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for p in (self._pub, self._status_pub):
            try:
                if p is not None:
                    p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self._own_session and self.session is not None:
            self.session.close()
        self.state = "closed"
