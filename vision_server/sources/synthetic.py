"""The simulated field as a live source: frames rendered at the configured rate. Motion repeats
every `sim.period_s`, so each frame of one period is rendered once and then replayed from
memory. The camera can be moved and the chessboard laid down, as an operator would before a
relearn."""

from __future__ import annotations

import threading
import time

import numpy as np

from calib.board import BoardSpec
from calib.camera import Camera
from vision_server.config import Config
from vision_server.frame import Frame
from vision_server.sim import SimWorld, board_spec
from vision_server.sources import monotonic_pacer


class SimSource:
    def __init__(self, cfg: Config, world: SimWorld | None = None) -> None:
        self.cfg = cfg
        self.name = "sim"
        self.state = "closed"
        self.world = world
        self.fps = cfg.sim.fps
        self.index = 0
        self._cache: dict[int, np.ndarray] = {}
        self._board: BoardSpec | None = None
        self._lock = threading.Lock()
        self._pacer = None

    @property
    def camera(self) -> Camera:
        return self.world.camera

    def open(self) -> None:
        if self.world is None:
            self.world = SimWorld(self.cfg)
        self.state = "open"

    def period_frames(self) -> int:
        # A still scene still gets a few noise draws, as a real sensor would: identical
        # frames are what a frozen camera sends.
        return max(1, round(self.cfg.sim.period_s * self.fps)) if self.cfg.sim.motion else 8

    def move_camera(self, camera: Camera) -> None:
        """The camera was moved: everything rendered so far is stale."""
        with self._lock:
            self.world.set_camera(camera)
            self._cache.clear()

    def show_board(self, on: bool = True, spec: BoardSpec | None = None) -> None:
        """Lay the chessboard on the field (or take it away)."""
        with self._lock:
            self._board = (spec or board_spec(self.cfg)) if on else None
            for k in [k for k in self._cache if isinstance(k, tuple)]:
                del self._cache[k]

    def read(self, timeout_s: float) -> Frame | None:
        if self.state != "open":
            return None
        if not self.cfg.source.fast:
            if self._pacer is None:
                self._pacer = monotonic_pacer(self.fps)
            next(self._pacer)
        with self._lock:
            if self._board is not None:
                # A few noise draws of the board, rendered once: a camera delivers the board at
                # its frame rate, and so must the simulation.
                key = ("board", self.index % 8)
                img = self._cache.get(key)
                if img is None:
                    img = self.world.board_image(self._board, index=self.index % 8)
                    self._cache[key] = img
            else:
                key = self.index % self.period_frames()
                img = self._cache.get(key)
                if img is None:
                    img = self.world.frame(key)
                    self._cache[key] = img
        f = Frame(self.index, time.time(), img, time.monotonic())
        self.index += 1
        return f

    def truth(self, index: int) -> dict:
        return self.world.truth(index % self.period_frames())

    def close(self) -> None:
        self.state = "closed"
