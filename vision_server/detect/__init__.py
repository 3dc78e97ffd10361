"""Detection of robots and the ball in pixels, coarse to fine.

1. Candidates: a class map of every `step`-th pixel (one BGR565 conversion and one table
   lookup), whose team-colour and orange blobs are labelled in the same pass (`kernels`).
2. All robot windows at full resolution in one batch: colour classes, then colour fractions
   per pixel (each pixel unmixed between its class and its neighbour's, with colours measured
   in the same window), so centroids are sub-pixel and blended seams do not read as a third
   colour (`windows`). The marker's pose is refined inside oriented masks of its own patches,
   which keeps touching robots apart; the masks are laid out in field centimetres through the
   model's local 2 x 2 map at the robot (a wide lens squeezes a marker along the radius). Each
   ID colour is voted inside its own front square, and the front point is the midpoint of the
   two squares' own centroids. Where the marker's top spans several times the pixels this
   needs, the windows are area-reduced first (`detect.fine_top_px`).
3. The ball: the best orange candidate by size, roundness and continuity with the last frame.

Everything here is in pixels; `pipeline` maps the results to the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vision_server.config import DetectConfig
from vision_server.detect import kernels, windows
from vision_server.detect.colors import SEED_BIT, ColorTable
from vision_server.markers import MarkerLayout

GROW_ACROSS_PX = 0.8


def _full(px: np.ndarray, k: int) -> np.ndarray:
    """Points in pixels reduced k times, in full pixels (reduced pixel i covers k i .. k i +
    k - 1, so its centre is at k i + (k - 1) / 2)."""
    return px * k + (k - 1) / 2


@dataclass
class Detections:
    """A frame's robots (R) and ball, in pixels; the points as one array, as the map stage
    takes them."""

    team: np.ndarray  # (R,) index into the layout's team colours
    id: np.ndarray  # (R,)
    points_px: np.ndarray  # (3 R + 1, 2): the markers' centres, the team patches' centres
    # (rear points), the ID patches' centres (front points), then the ball's (NaN: none)
    confidence: np.ndarray  # (R,)
    ball_confidence: float = 0.0
    candidates: int = 0
    dropped: int = 0  # patterns seen but not published (ambiguous, incomplete, duplicate)

    @classmethod
    def none(cls) -> Detections:
        return cls(np.zeros(0, int), np.zeros(0, int), np.full((1, 2), np.nan), np.zeros(0))

    @property
    def centre_px(self) -> np.ndarray:
        return self.points_px[:len(self.team)]

    @property
    def ball_px(self) -> tuple[float, float] | None:
        u, v = self.points_px[-1].tolist()
        return (u, v) if math.isfinite(u) else None


class ScaleMap:
    """The model's local scale at the robots' top height across the image, on a grid of
    about 16 px cells (looked up nearest): pixels per centimetre, and the 2 x 2 matrix of
    centimetres per pixel (a wide lens images a marker stretched more along one direction
    than the other); one value when there is no model."""

    CELL_PX = 16

    def __init__(self, image_size: tuple[int, int], mapper=None, z_cm: float = 7.5,
                 default_px_per_cm: float = 0.0) -> None:
        w, h = image_size
        self.default = default_px_per_cm
        self.grid = None
        self.sx = self.sy = 0.0  # grid cells per pixel
        if mapper is not None:
            nu = int(math.ceil((w - 1) / self.CELL_PX)) + 1
            nv = int(math.ceil((h - 1) / self.CELL_PX)) + 1
            gu, gv = np.linspace(0, w - 1, nu), np.linspace(0, h - 1, nv)
            u, v = np.meshgrid(gu, gv)
            px = np.stack([u.ravel(), v.ravel()], -1)
            d = 1.0
            fx = (mapper(px + [d, 0], z_cm) - mapper(px - [d, 0], z_cm)) / (2 * d)
            fy = (mapper(px + [0, d], z_cm) - mapper(px - [0, d], z_cm)) / (2 * d)
            det = np.abs(fx[:, 0] * fy[:, 1] - fx[:, 1] * fy[:, 0])
            with np.errstate(divide="ignore", invalid="ignore"):
                s = 1.0 / np.sqrt(det)
            jac = np.stack([fx, fy], -1)  # (N, 2, 2): field cm per pixel, columns u and v
            good = np.isfinite(s) & (s > 0) & np.isfinite(jac).all(axis=(1, 2))
            if good.any():
                # Where the model gives nothing usable, the median scale, isotropic.
                s = np.where(good, s, np.nanmedian(s[good]))
                jac[~good] = np.median(jac[good], axis=0)
                self.grid = s.reshape(nv, nu)
                self.jac_grid = jac.reshape(nv, nu, 2, 2)
                self.sx, self.sy = (nu - 1) / max(w - 1, 1), (nv - 1) / max(h - 1, 1)

    def lookup(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Pixels per cm (N,) and field cm per pixel (N, 2, 2; None without a model) at each
        point."""
        px = np.ascontiguousarray(np.asarray(px, float).reshape(-1, 2))
        if self.grid is None:
            return np.full(len(px), self.default), None
        return kernels.grid_lookup(self.grid, self.jac_grid, px, self.sx, self.sy)

    def at(self, px: np.ndarray) -> np.ndarray:
        return self.lookup(px)[0]

    def jac(self, px: np.ndarray) -> np.ndarray | None:
        """(N, 2, 2) field centimetres per pixel at each point; None without a model."""
        return self.lookup(px)[1]

    @property
    def known(self) -> bool:
        return self.grid is not None or self.default > 0


class Detector:
    """Robots and ball in one BGR frame; see the module docstring. Not thread-safe: one per
    frame loop (it remembers the last ball)."""

    def __init__(self, colors: ColorTable, layout: MarkerLayout, cfg: DetectConfig,
                 ball_diameter_cm: float, scale: ScaleMap) -> None:
        self.colors = colors
        self.layout = layout
        self.cfg = cfg
        self.ball_r_cm = ball_diameter_cm / 2
        self.scale = scale
        self._last_ball = np.full(2, np.nan)  # in full pixels (NaN: none yet)
        self._auto_scale = 0.0  # running px/cm estimate when there is no model
        self._probe: float | None = None  # px/cm at the image's centre
        self.reduction = 1  # the fine stage's, on the last frame (see `detect`)
        lay = layout
        tp, lp = lay.team_patch, lay.left_patch
        self._team_area_cm2 = tp.area_cm2
        self._id_area_cm2 = lp.area_cm2 * 2
        self._a_team = tp.centre[0]
        self._lever_cm = lay.lever_cm
        self._team_rect = (tp.a_min, tp.a_max, tp.b_min, tp.b_max)
        self._id_index = np.full(256, -1, np.int64)  # class -> index among the ID colours
        self._id_index[list(colors.id_ids)] = np.arange(len(colors.id_ids))
        self._geo = np.array([self._lever_cm, lay.half, self._a_team, *self._team_rect,
                              lp.a_min, lp.a_max, GROW_ACROSS_PX], float)
        self._limits = np.array([self._team_area_cm2, self._id_area_cm2, cfg.min_patch_fraction,
                                 cfg.max_patch_fraction, cfg.min_confidence], float)
        self._ball_area_cm2 = math.pi * self.ball_r_cm ** 2
        self._ball_par = np.array([lay.half, cfg.ball_min_fraction, cfg.ball_max_fraction])
        self._plan_consts = np.array([self._team_area_cm2, cfg.min_patch_fraction * 0.5,
                                      self._ball_area_cm2, 0.3 * cfg.ball_min_fraction,
                                      2 * cfg.ball_max_fraction])
        self._no_grid, self._no_jac = np.zeros((0, 0)), np.zeros((0, 0, 2, 2))
        # (the same in every table built for this layout, also after the light changes)
        self._class_ids = np.array([colors.background_id, colors.ball_id, colors.line_id])

    # --- scale ---------------------------------------------------------------------------

    # --- the frame -----------------------------------------------------------------------

    def _steps(self, size: tuple[int, int]) -> tuple[int, int]:
        """The coarse map's step and the fine stage's reduction, from the marker's size at
        the image's centre."""
        w, h = size
        if self._probe is None or not self.scale.known:
            self._probe = self.scale.at(np.array([[w / 2, h / 2]]))[0] if self.scale.known else (
                self._auto_scale or 0.0)
        top_px = self.layout.size_cm * self._probe if self._probe > 0 else 12.0
        step = int(max(1, min(8, top_px // 5)))
        # The fine stage works on windows reduced `red` times where the marker's top is large
        # (more pixels than it needs): heading and position hardly change, the cost does.
        fine = self.cfg.fine_top_px
        red = int(max(1, top_px // fine)) if fine > 0 else 1
        return step, red

    def detect(self, bgr: np.ndarray) -> Detections:
        step, red = self._steps((bgr.shape[1], bgr.shape[0]))
        self.reduction = red
        lay = self.layout
        # The class of every step-th pixel (rows and columns): BGR565 of every step-th row (a
        # view; each row is contiguous, so OpenCV reads it in place), then the table at every
        # step-th column, and the team-colour and orange blobs labelled in the same pass.
        code = cv2.cvtColor(bgr[::step], cv2.COLOR_BGR2BGR565).view(np.uint16)[:, ::step, 0]
        cls, kinds, blobs = kernels.coarse(code, self.colors.lut, SEED_BIT)
        ball_code = self.colors.ball_id | SEED_BIT
        if not self.scale.known:
            # No model: the team patches' own size tells the scale (smoothed over frames).
            team = blobs[kinds != ball_code, 0] * step * step
            if len(team):
                est = math.sqrt(float(np.median(team)) / self._team_area_cm2)
                self._auto_scale = est if not self._auto_scale else (0.9 * self._auto_scale
                                                                     + 0.1 * est)
        sm = self.scale
        role, s, jac = kernels.candidates(
            kinds, blobs, step, sm.grid if sm.grid is not None else self._no_grid,
            sm.jac_grid if sm.grid is not None else self._no_jac, sm.sx, sm.sy,
            sm.default or self._auto_scale or 1.0, ball_code, self._plan_consts)
        seed_blob = np.flatnonzero(role > 0)
        if (role > 1).any():
            seed_blob, seed_px, alt_blob, alt_way = self._split_blobs(cls, kinds, blobs, role,
                                                                      seed_blob, step)
        else:
            seed_px = blobs[seed_blob, 1:]
            alt_blob = alt_way = np.full(len(seed_blob), -1)
        # From here on in the fine stage's pixels (reduced `red` times; see `windows`).
        centres, seed_cls, seeds_s, seeds_m, ball_s, ball_r, half = kernels.fine_inputs(
            kinds, blobs, role, s, jac, seed_blob, seed_px, red, SEED_BIT, self.ball_r_cm,
            0.5 * self._lever_cm + lay.half * math.sqrt(2))
        r, nb = len(seed_blob), len(ball_s)
        if not r and not nb:
            return Detections.none()
        src, corners = windows.source(bgr, centres, half, red, self.colors)
        # The fine stage (`kernels.fine`; the why of each step is there): per robot, the
        # team patch's core, the ID colour around it, two passes of oriented masks, each ID
        # colour's vote in its own square, the confidence, the best way to split a merged
        # blob, no overlapping tops and no pattern twice; then the ball's centre and the best
        # candidate by size, roundness and continuity with the last ball.
        keep, points, conf, ids, dropped, best, score = kernels.fine(
            src, corners, centres, r, 2 * half + 1, self.colors.lut, SEED_BIT,
            self.colors.nominal_bgr, self._class_ids, seed_cls, seeds_s, seeds_m,
            self._id_index, self._geo, self._limits, alt_blob,
            alt_way, 0.75 * lay.size_cm, ball_s, ball_r, self._ball_par, self._last_ball, red)
        det = Detections(seed_cls[keep] - 1, ids, _full(points, red) if red > 1 else points,
                         conf, candidates=r + nb, dropped=dropped)
        if best >= 0:
            self._last_ball = det.points_px[-1].copy()
            det.ball_confidence = min(1.0, score)
        return det

    def _split_blobs(self, cls, kinds, blobs, role, seed_idx, step):
        """Seeds where some blobs hold several same-team patches (touching robots): each such
        blob split. Where the blob's shape leaves two ways to split it, both go to the fine
        stage and the one whose patterns read best wins. Returns each seed's blob and point,
        and the blob it was split from and the way (both -1 where it was not split)."""
        idx, pts, alt_blob, alt_way = [], [], [], []
        for i in seed_idx.tolist():
            if role[i] == 1:
                idx.append(i)
                pts.append(blobs[i, 1:])
                alt_blob.append(-1)
                alt_way.append(-1)
                continue
            k = int(kinds[i]) & ~SEED_BIT
            area, u, v = blobs[i].tolist()
            for alt, way in enumerate(self._split(cls, u, v, area, step, k, int(role[i]))):
                for c in way:
                    idx.append(i)
                    pts.append(c)
                    alt_blob.append(i)
                    alt_way.append(alt)
        return (np.array(idx, int), np.array(pts, float).reshape(-1, 2), np.array(alt_blob, int),
                np.array(alt_way, int))

    def _split(self, cls, u, v, area, step, k, n) -> list[list[tuple[float, float]]]:
        """Ways to split a blob that holds n team patches: lists of n centres each."""
        r = int(math.ceil(math.sqrt(area) / step)) + 2
        y0, x0 = max(int(v / step) - r, 0), max(int(u / step) - r, 0)
        sub = cls[y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1]
        ys, xs = np.nonzero(sub == (k | SEED_BIT))
        if len(xs) < 2 * n:
            return [[(u, v)]]
        pts = (np.c_[xs + x0, ys + y0] * step).astype(np.float32)
        if n == 2:
            # Two patches side by side: split across an axis of the blob at the median. A long
            # blob has one way; a square one (two patches back to back) has two.
            c = pts.mean(axis=0)
            vals, vecs = np.linalg.eigh(np.cov((pts - c).T))
            axes = [vecs[:, 1]] if vals[1] > 2.0 * max(vals[0], 1e-9) else [vecs[:, 1],
                                                                            vecs[:, 0]]
            out = []
            for ax in axes:
                proj = (pts - c) @ ax
                cut = np.median(proj)
                out.append([tuple(pts[proj <= cut].mean(axis=0)),
                            tuple(pts[proj > cut].mean(axis=0))])
            return out
        cv2.setRNGSeed(1)  # k-means++ draws its start: the same frame must give the same split
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.1)
        _, _, cen = cv2.kmeans(pts, n, None, crit, 3, cv2.KMEANS_PP_CENTERS)
        return [[tuple(c) for c in cen]]
