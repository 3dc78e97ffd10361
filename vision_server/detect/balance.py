"""Colour constancy from the carpet: the carpet is most of every frame and of one known
colour, so its measured colour tells the camera's gains per channel (exposure, lighting and
white balance as they drift through a day or differ between venues). When they move away
from those the colour table was built for, a new table is built in a thread and swapped in
between frames; the frame loop only ever samples a few thousand pixels, every few frames.

Without this, a scene 30 % darker than the configured colours loses the light-green ID
squares, which differ from the carpet only in brightness.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from vision_server.config import ColorsConfig
from vision_server.detect.colors import SEED_BIT, ColorTable
from vision_server.markers import MarkerLayout

log = logging.getLogger(__name__)

SAMPLES = 2048
PERIOD_FRAMES = 15
MIN_CARPET_SHARE = 0.2  # of the samples: fewer, and the frame is no measure of the carpet
TOLERANCE = 0.04  # relative gain change that calls for a new table
GAIN_RANGE = (0.4, 2.5)  # beyond this the camera needs its own settings, not a correction


class CarpetBalance:
    def __init__(self, colors: ColorsConfig, layout: MarkerLayout) -> None:
        self.colors_cfg, self.layout = colors, layout
        self.target = np.asarray(colors.carpet.bgr, float)
        self._frame = 0
        self._size: tuple[int, int] | None = None
        self._uv: tuple[np.ndarray, np.ndarray] | None = None
        self._building = False
        self._ready: ColorTable | None = None
        self._lock = threading.Lock()
        self.rebuilds = 0

    @property
    def building(self) -> bool:
        """A table is being built (it is taken up by a later `observe`)."""
        return self._building

    def _positions(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if self._size != (h, w):
            rng = np.random.default_rng(12345)  # the same pixels every frame and run
            self._uv = (rng.integers(0, h, SAMPLES), rng.integers(0, w, SAMPLES))
            self._size = (h, w)
        return self._uv

    def observe(self, bgr: np.ndarray, table: ColorTable) -> ColorTable | None:
        """Called once per frame with the table in use; returns a new table to use from the
        next frame on, when one is ready."""
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is not None:
            return ready
        self._frame += 1
        if self._frame % PERIOD_FRAMES or self._building:
            return None
        vv, uu = self._positions(*bgr.shape[:2])
        px = bgr[vv, uu]
        carpet = px[(table.classify(px) & ~np.uint8(SEED_BIT)) == table.background_id]
        if len(carpet) < MIN_CARPET_SHARE * SAMPLES:
            return None
        measured = np.median(carpet, axis=0)
        gains = self.target / np.maximum(measured, 1.0)
        if (gains < GAIN_RANGE[0]).any() or (gains > GAIN_RANGE[1]).any():
            return None
        if np.abs(gains / np.asarray(table.gains) - 1).max() <= TOLERANCE:
            return None
        self._building = True
        threading.Thread(target=self._build, args=(tuple(gains.tolist()),), daemon=True,
                         name="color-table").start()
        return None

    def _build(self, gains: tuple[float, float, float]) -> None:
        try:
            table = ColorTable.build(self.colors_cfg, self.layout, gains)
            log.info("carpet colour moved: colour table rebuilt for camera gains B %.2f "
                     "G %.2f R %.2f", *gains)
            with self._lock:
                self._ready = table
                self.rebuilds += 1
        finally:
            self._building = False
