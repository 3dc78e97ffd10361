"""The frame pipeline: detect (pixels), then map (field centimetres) with the ONNX model, each
stage timed; a stage that fails on a frame is counted and logged at a limited rate, and the
result carries what the other stages produced.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from vision_server.config import Config
from vision_server.detect import Detections, Detector, ScaleMap, kernels
from vision_server.detect.balance import CarpetBalance
from vision_server.detect.colors import ColorTable
from vision_server.frame import Ball, Frame, FrameResult, Robot
from vision_server.markers import MarkerLayout

log = logging.getLogger(__name__)


class RateLimitedLog:
    """At most one message per `period_s` per key, with the count of those suppressed."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, level: int, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self.period_s:
            n = self._suppressed.pop(key, 0)
            suffix = f" ({n} more since the last report)" if n else ""
            log.log(level, msg + suffix, *args)
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1


def field_polygon(cfg: Config) -> np.ndarray:
    if cfg.field.mask_cm:
        return np.asarray(cfg.field.mask_cm, float)
    hx = cfg.field.length_cm / 2 + cfg.field.mask_margin_cm
    hy = cfg.field.width_cm / 2 + cfg.field.mask_margin_cm
    return np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]], float)


def points_in_polygon(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd test for each point (any simple polygon; an axis-aligned rectangle, the
    default mask, by four comparisons)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    if len(poly) == 4 and _axis_aligned(poly):
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        return ((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1])
                & (pts[:, 1] <= hi[1]))
    x, y = pts[:, 0:1], pts[:, 1:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    cond = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1])
    return (cond & (x < xint)).sum(axis=1) % 2 == 1


def _axis_aligned(poly: np.ndarray) -> bool:
    xs, ys = np.unique(poly[:, 0]), np.unique(poly[:, 1])
    return len(xs) == 2 and len(ys) == 2


class Pipeline:
    """Frames to results. `set_mapper_` swaps the model: frame-loop thread only."""

    def __init__(self, cfg: Config, mapper=None, version: str = "") -> None:
        kernels.warm_up()  # compiled before the first frame, not on it
        self.reconfigure_(cfg)
        self.errors = 0
        self._rlog = RateLimitedLog()
        self.mapper = None
        self.version = ""
        self.detector: Detector | None = None
        self._image_size: tuple[int, int] | None = None
        self.set_mapper_(mapper, version)

    def set_mapper_(self, mapper, version: str = "") -> None:
        """Use another model from the next frame on (frame-loop thread only)."""
        self.mapper = mapper
        self.version = version if mapper is not None else ""
        self._camera_cm = (np.asarray(mapper.camera_center_cm, float) if mapper is not None
                           else None)
        self._image_size = None  # rebuild the detector's scale map for the new model

    def reconfigure_(self, cfg: Config) -> None:
        """New colour thresholds and marker settings (SIGHUP), from the next frame on."""
        self.cfg = cfg
        self.layout = MarkerLayout.from_config(cfg.markers)
        self.colors = ColorTable.build(cfg.colors, self.layout)
        self.balance = (CarpetBalance(cfg.colors, self.layout) if cfg.detect.carpet_balance
                        else None)
        self.mask = field_polygon(cfg)
        self._mask_box = ((self.mask.min(axis=0), self.mask.max(axis=0))
                          if len(self.mask) == 4 and _axis_aligned(self.mask) else None)
        # (for any other mask the kernel's box test is of the whole plane)
        self._box = self._mask_box or (np.full(2, -np.inf), np.full(2, np.inf))
        self._no_mask = np.zeros((0, 0), bool)
        # the points' heights by their count: 3 R (no ball) or 3 R + 1 (the ball last)
        self._heights: dict[int, np.ndarray] = {}
        self.robot_z_cm = cfg.markers.robot_height_cm
        self.ball_z_cm = cfg.markers.ball_diameter_cm / 2
        self._image_size = None

    def _detector_for(self, size: tuple[int, int]) -> Detector:
        if self.detector is None or self._image_size != size:
            scale = ScaleMap(size, self.mapper, self.robot_z_cm)
            self.detector = Detector(self.colors, self.layout, self.cfg.detect,
                                     self.cfg.markers.ball_diameter_cm, scale)
            self._image_size = size
        return self.detector

    def process(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        res = FrameResult(frame.index, frame.t_capture_s, frame.t_mono_s,
                          model_version=self.version)
        try:
            det = self._detector_for(frame.size).detect(frame.bgr)
        except Exception as e:  # noqa: BLE001 - one bad frame must not stop the loop
            self.errors += 1
            res.error = f"detect: {type(e).__name__}: {e}"
            self._rlog("detect", logging.ERROR, "detection failed on frame %d: %s", frame.index,
                       e)
            res.times.total_s = time.perf_counter() - t0
            return res
        t1 = time.perf_counter()
        res.times.detect_s = t1 - t0
        if self.balance is not None:
            table = self.balance.observe(frame.bgr, self.colors)
            if table is not None:  # built in a thread; used from the next frame on
                self.colors = self.detector.colors = table
        try:
            self._map(det, res)
        except Exception as e:  # noqa: BLE001
            self.errors += 1
            res.error = f"map: {type(e).__name__}: {e}"
            self._rlog("map", logging.ERROR, "mapping failed on frame %d: %s", frame.index, e)
            self._pixels_only(det, res)
        t2 = time.perf_counter()
        res.times.map_s = t2 - t1
        res.times.total_s = t2 - t0
        res.dropped_patterns = det.dropped
        return res

    def _pixels_only(self, det: Detections, res: FrameResult) -> None:
        teams = self.layout.team_colors
        res.robots = [Robot(teams[t], i, None, None, None, c[0], c[1], q) for t, i, c, q in zip(
            det.team.tolist(), det.id.tolist(), det.centre_px.tolist(), det.confidence.tolist(),
            strict=True)]
        b = det.ball_px
        res.ball = Ball(None, None, b[0], b[1], det.ball_confidence) if b else None

    def _map(self, det: Detections, res: FrameResult) -> None:
        if self.mapper is None:
            self._pixels_only(det, res)
            return
        n = len(det.team)
        ball = det.ball_px
        px = det.points_px if ball else det.points_px[:-1]
        if not len(px):
            return
        z = self._heights.get(len(px))
        if z is None:  # the robots' tops, then the ball's centre
            z = self._heights[len(px)] = np.full(len(px), self.robot_z_cm)
            z[3 * n:] = self.ball_z_cm
        # All of a frame's points in one run of the model, then down from their heights.
        valid_mask = getattr(self.mapper, "valid_mask", None)
        plane = np.ascontiguousarray(self.mapper.map_plane(px))  # (as the kernel is compiled)
        field, inside, theta = kernels.place(
            px, plane, self._camera_cm, z,
            self._no_mask if valid_mask is None else valid_mask, *self._box, n)
        if valid_mask is None and hasattr(self.mapper, "valid"):
            inside &= self.mapper.valid(px)
        if self._mask_box is None:
            inside &= points_in_polygon(self.mask, field)
        # Plain floats from here on (numpy scalars cost more than the arithmetic).
        theta, ok = theta.tolist(), inside.tolist()
        centre, pix = field[:n].tolist(), px[:n].tolist()
        teams = self.layout.team_colors
        robots = []
        for i, (t, rid, q) in enumerate(zip(det.team.tolist(), det.id.tolist(),
                                            det.confidence.tolist(), strict=True)):
            if not ok[i]:
                res.outside_mask += 1
                continue
            robots.append(Robot(teams[t], rid, centre[i][0], centre[i][1], theta[i], pix[i][0],
                                pix[i][1], q))
        res.robots = robots
        if ball:
            if ok[-1]:
                b = field[-1].tolist()
                res.ball = Ball(b[0], b[1], ball[0], ball[1], det.ball_confidence)
            else:
                res.outside_mask += 1
