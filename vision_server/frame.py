"""What flows through the frame loop: a captured `Frame`, and the `FrameResult` built from it
(robots and ball in field centimetres, per-stage timings, the model in use)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np


@dataclass
class Frame:
    """One captured image. `t_capture_s` is wall-clock UNIX time taken at the grab;
    `t_mono_s` the monotonic clock at the same moment (latencies use it)."""

    index: int
    t_capture_s: float
    bgr: np.ndarray
    t_mono_s: float = field(default_factory=time.monotonic)
    _hsv: np.ndarray | None = field(default=None, repr=False)

    @property
    def hsv(self) -> np.ndarray:
        """HSV, computed once on first use (only the snapshot and tools need it)."""
        if self._hsv is None:
            import cv2

            self._hsv = cv2.cvtColor(self.bgr, cv2.COLOR_BGR2HSV)
        return self._hsv

    @property
    def size(self) -> tuple[int, int]:
        return self.bgr.shape[1], self.bgr.shape[0]


class Robot(NamedTuple):  # (a tuple: a frame's dozen are made in a third of the time)
    team: str
    id: int
    x_cm: float | None  # None when there is no calibration (pixels only)
    y_cm: float | None
    theta_rad: float | None
    px: float
    py: float
    confidence: float


class Ball(NamedTuple):
    x_cm: float | None
    y_cm: float | None
    px: float
    py: float
    confidence: float


@dataclass
class StageTimes:
    """Seconds spent in each stage of one frame (monotonic clock)."""

    detect_s: float = 0.0
    map_s: float = 0.0
    total_s: float = 0.0


@dataclass
class FrameResult:
    frame: int
    t_capture_s: float
    t_mono_s: float
    robots: list[Robot] = field(default_factory=list)
    ball: Ball | None = None
    model_version: str = ""
    times: StageTimes = field(default_factory=StageTimes)
    dropped_patterns: int = 0  # seen but not published (ambiguous, incomplete, duplicate)
    outside_mask: int = 0  # found outside the field mask, ignored
    error: str = ""  # a stage failed on this frame; the result carries what was done
