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
from vision_server.detect import kernels
from vision_server.detect.colors import SEED_BIT, ColorTable
from vision_server.detect.windows import Windows
from vision_server.markers import MarkerLayout

GROW_ACROSS_PX = 0.8


def _full(p: tuple[float, float], k: int) -> tuple[float, float]:
    """A point in pixels reduced k times, in full pixels (reduced pixel i covers k i .. k i +
    k - 1, so its centre is at k i + (k - 1) / 2)."""
    return (p[0] * k + (k - 1) / 2, p[1] * k + (k - 1) / 2)


def _reduced(px: np.ndarray, k: int) -> np.ndarray:
    """Points in full pixels, in pixels reduced k times (the inverse of `_full`)."""
    return (px - (k - 1) / 2) / k


@dataclass(frozen=True)
class RobotObs:
    team: str
    id: int
    rear_px: tuple[float, float]  # team patch centre
    front_px: tuple[float, float]  # centre of the two ID patches
    centre_px: tuple[float, float]  # centre of the marker (the robot's top)
    confidence: float


@dataclass(frozen=True)
class BallObs:
    px: tuple[float, float]
    confidence: float


@dataclass
class Detections:
    robots: list[RobotObs]
    ball: BallObs | None
    candidates: int = 0
    dropped: int = 0  # patterns seen but not published (ambiguous, incomplete, duplicate)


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
                self.jac_grid = jac.reshape(nv, nu, 2, 2).astype(np.float32)
                self._sx, self._sy = (nu - 1) / max(w - 1, 1), (nv - 1) / max(h - 1, 1)

    def _cells(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # (np.clip costs ten times minimum and maximum on a few points)
        i = np.minimum(np.maximum(np.rint(px[:, 1] * self._sy), 0), self.grid.shape[0] - 1)
        j = np.minimum(np.maximum(np.rint(px[:, 0] * self._sx), 0), self.grid.shape[1] - 1)
        return i.astype(int), j.astype(int)

    def at(self, px: np.ndarray) -> np.ndarray:
        px = np.asarray(px, float).reshape(-1, 2)
        if self.grid is None:
            return np.full(len(px), self.default)
        return self.grid[self._cells(px)]

    def jac(self, px: np.ndarray) -> np.ndarray | None:
        """(N, 2, 2) field centimetres per pixel at each point; None without a model."""
        if self.grid is None:
            return None
        return self.jac_grid[self._cells(np.asarray(px, float).reshape(-1, 2))]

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
        self._last_ball: tuple[float, float] | None = None  # in full pixels
        self._auto_scale = 0.0  # running px/cm estimate when there is no model
        self._probe: float | None = None  # px/cm at the image's centre
        self.reduction = 1  # the fine stage's, on the last frame (see `detect`)
        lay = layout
        tp, lp = lay.team_patch, lay.left_patch
        self._team_area_cm2 = tp.area_cm2
        self._id_area_cm2 = lp.area_cm2 * 2
        self._a_team, self._a_front = tp.centre[0], lp.centre[0]
        self._lever_cm = lay.lever_cm
        self._team_rect = (tp.a_min, tp.a_max, tp.b_min, tp.b_max)
        self._front_rect = (lp.a_min, lp.a_max, lay.right_patch.b_min, lp.b_max)
        self.n_classes = len(colors.names)
        self._id_index = np.full(256, -1, np.int64)  # class -> index among the ID colours
        self._id_index[list(colors.id_ids)] = np.arange(len(colors.id_ids))
        self._geo = np.array([self._lever_cm, lay.half, self._a_team, *self._team_rect,
                              *self._front_rect[:2], GROW_ACROSS_PX], float)

    # --- scale ---------------------------------------------------------------------------

    def _px_per_cm(self, px: np.ndarray, coarse_areas_px: np.ndarray) -> np.ndarray:
        if self.scale.known:
            return self.scale.at(px)
        # No model: the team patches' own size tells the scale (smoothed over frames).
        if len(coarse_areas_px):
            est = math.sqrt(float(np.median(coarse_areas_px)) / self._team_area_cm2)
            self._auto_scale = est if not self._auto_scale else 0.9 * self._auto_scale + 0.1 * est
        return np.full(len(px), self._auto_scale or 1.0)

    def _cm_per_px(self, px: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(N, 2, 2) field cm per pixel at px: the model's, else 1 / s (pixels per cm) in
        every direction."""
        m = self.scale.jac(px)
        if m is None:
            m = np.eye(2, dtype=np.float32)[None] / np.maximum(s, 1e-9).astype(
                np.float32)[:, None, None]
        return m

    # --- the frame -----------------------------------------------------------------------

    def detect(self, bgr: np.ndarray) -> Detections:
        h, w = bgr.shape[:2]
        if self._probe is None or not self.scale.known:
            self._probe = self.scale.at(np.array([[w / 2, h / 2]]))[0] if self.scale.known else (
                self._auto_scale or 0.0)
        probe = self._probe
        top_px = self.layout.size_cm * probe if probe > 0 else 12.0
        step = int(max(1, min(8, top_px // 5)))
        # The fine stage works on windows reduced `red` times where the marker's top is large
        # (more pixels than it needs): heading and position hardly change, the cost does.
        fine = self.cfg.fine_top_px
        red = self.reduction = int(max(1, top_px // fine)) if fine > 0 else 1
        # The class of every step-th pixel (rows and columns): BGR565 of every step-th row (a
        # view; each row is contiguous, so OpenCV reads it in place), then the table at every
        # step-th column, and the team-colour and orange blobs labelled in the same pass.
        code = cv2.cvtColor(bgr[::step], cv2.COLOR_BGR2BGR565).view(np.uint16)[:, ::step, 0]
        cls, kinds, blobs = kernels.coarse(code, self.colors.lut, SEED_BIT)
        seeds: list[tuple[float, float, float, int]] = []  # u, v, area px, team class
        ball_cands: list[tuple[float, float, float]] = []
        ball_code = self.colors.ball_id | SEED_BIT
        for kind, (count, u, v) in zip(kinds.tolist(), blobs.tolist(), strict=True):
            if kind == ball_code:
                ball_cands.append((u * step, v * step, count * step * step))
            else:
                seeds.append((u * step, v * step, count * step * step, kind & ~SEED_BIT))
        centres = np.array([s_[:2] for s_ in seeds]).reshape(-1, 2)
        areas = np.array([s_[2] for s_ in seeds])
        sc = self._px_per_cm(centres, areas)
        expect = self._team_area_cm2 * sc * sc
        ratio = areas / np.maximum(expect, 1e-9)
        seeds_px, seeds_cls, seeds_s, seeds_alt = [], [], [], []
        for i, (u, v, area, k) in enumerate(seeds):
            if ratio[i] < self.cfg.min_patch_fraction * 0.5:
                continue  # a speck, not a patch
            n = int(round(ratio[i])) if ratio[i] > 1.6 else 1
            if n > 1:
                # Several same-team patches in one blob (touching robots): split it. Where
                # the blob's shape leaves two ways to split it, both go to the fine stage and
                # the one whose patterns read best wins.
                for alt, centres in enumerate(self._split(cls, u, v, area, step, k, n)):
                    for c in centres:
                        seeds_px.append(c)
                        seeds_cls.append(k)
                        seeds_s.append(sc[i])
                        seeds_alt.append((i, alt))
            else:
                seeds_px.append((u, v))
                seeds_cls.append(k)
                seeds_s.append(sc[i])
                seeds_alt.append(None)
        # From here on in the fine stage's pixels (reduced `red` times; see `Windows`).
        seeds_px = np.array(seeds_px, float).reshape(-1, 2)
        seeds_s = np.array(seeds_s, float)
        seeds_m = self._cm_per_px(seeds_px, seeds_s) * np.float32(red)
        seeds_px, seeds_s = _reduced(seeds_px, red), seeds_s / red
        balls = self._ball_candidates(ball_cands, red)
        if not len(seeds_px) and balls is None:
            return Detections([], None, 0, 0)
        # One batch of full-resolution windows for the robots and the ball candidates.
        lay = self.layout
        r = len(seeds_px)
        half = 0
        if r:
            # The marker lies within 7.2 cm of its team patch's centre (lever/2 +
            # half-diagonal).
            half = int(math.ceil(float(seeds_s.max()) * (0.5 * self._lever_cm
                                                         + lay.half * math.sqrt(2)) + 1.5))
        centres = seeds_px
        if balls is not None:
            half = max(half, int(math.ceil(float(balls[2].max()) * 1.6 + 2)))
            centres = np.concatenate([seeds_px, balls[0]])
        win = Windows(bgr, centres, half, self.colors, red)
        robots, dropped = self._robots(seeds_px, np.array(seeds_cls, int), seeds_s, seeds_m,
                                       win.rows(slice(0, r)), seeds_alt)
        ball = None
        if balls is not None:
            ball = self._ball(balls, win.rows(slice(r, None)), robots, red)
        if red > 1:
            robots = [RobotObs(o.team, o.id, _full(o.rear_px, red), _full(o.front_px, red),
                               _full(o.centre_px, red), o.confidence) for o in robots]
            if ball is not None:
                ball = BallObs(_full(ball.px, red), ball.confidence)
        return Detections(robots, ball, r + len(ball_cands), dropped)

    def _ball_candidates(self, cands: list, k: int = 1):
        """(centres, px/cm, radius px) of the coarse orange blobs near the ball's size, in the
        fine stage's pixels (reduced k times)."""
        if not cands:
            return None
        pts = np.array([[c[0], c[1]] for c in cands])
        s = self._px_per_cm(pts, np.zeros(0))
        area0 = np.array([c[2] for c in cands]) / (math.pi * (self.ball_r_cm * s) ** 2)
        keep = (area0 > 0.3 * self.cfg.ball_min_fraction) & (area0 < 2 * self.cfg.ball_max_fraction)
        if not keep.any():
            return None
        s = s[keep] / k
        return _reduced(pts[keep], k), s, self.ball_r_cm * s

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

    def _robots(self, seeds: np.ndarray, seed_cls: np.ndarray, s: np.ndarray,
                cm_per_px: np.ndarray, win: Windows, alts: list | None = None
                ) -> tuple[list[RobotObs], int]:
        """Robots from team seeds; s is pixels per cm and cm_per_px the (R, 2, 2) local
        map from pixel offsets to field cm at each seed (both in the windows' pixels)."""
        if len(seeds) == 0:
            return [], 0
        lay = self.layout
        r = len(seeds)
        # The steps, per robot (in `kernels.poses`):
        # 0. the team patch's core around the seed, then the ID colour around that, pulled
        #    towards its densest part (mean shift);
        # 1, 2. oriented masks of the team patch and the front squares in the current pose,
        #    laid out in cm through the local map, reaching most of a pixel beyond the patch
        #    edges for the partial pixels (they keep touching robots apart); the second pass
        #    starts from the first's pose. (Ending them at the edges across the robot, where
        #    a touching neighbour's patch lies, was tried: it costs isolated robots more than
        #    it gives touching ones.)
        # 3. each ID colour's vote inside the left and the right square, and the front point
        #    as the midpoint of each square's own colour's centroid.
        t, f, team_area, id_area, votes_l, votes_r, lever_cm = kernels.poses(
            win.c1, win.c2, win.alpha, win.half, win.centre, seeds, seed_cls, s,
            cm_per_px.astype(float), self._id_index, self._geo)
        with np.errstate(invalid="ignore", divide="ignore"):
            purity = np.minimum(votes_l.max(1) / votes_l.sum(1), votes_r.max(1) / votes_r.sum(1))
            team_ratio = team_area / (self._team_area_cm2 * s * s)
            id_ratio = id_area / (self._id_area_cm2 * s * s)
            lever_ratio = lever_cm / self._lever_cm
            conf = np.minimum.reduce([purity, 1 - np.abs(lever_ratio - 1),
                                      np.minimum(team_ratio, 1 / team_ratio),
                                      np.minimum(id_ratio, 1 / id_ratio)])
        lo, hi = self.cfg.min_patch_fraction, self.cfg.max_patch_fraction
        ok = (np.isfinite(conf) & (team_ratio >= lo) & (team_ratio <= hi) & (id_ratio >= lo)
              & (id_ratio <= hi) & (conf >= self.cfg.min_confidence))
        centre = t + (f - t) * (-self._a_team / self._lever_cm)
        ids = np.argmax(votes_l, 1) * votes_l.shape[1] + np.argmax(votes_r, 1)
        # Of the ways a merged blob was split, keep the one whose patterns read best.
        groups: dict[int, dict[int, list[int]]] = {}
        for i, ga in enumerate(alts or []):
            if ga is not None:
                groups.setdefault(ga[0], {}).setdefault(ga[1], []).append(i)
        n_alt_seeds = 0
        for ways in groups.values():
            if len(ways) < 2:
                continue
            def score(members):
                return float(np.mean(np.where(ok[members], conf[members], -1.0)))
            best = max(ways, key=lambda a: score(ways[a]))
            for a, members in ways.items():
                if a != best:
                    ok[members] = False
                    n_alt_seeds += len(members)
        # Two tops cannot overlap: centres closer than most of a side mean that one pose was
        # pulled onto a touching neighbour's patches; the less certain one is not published.
        idx = np.flatnonzero(ok)
        if len(idx) > 1:
            cc = centre[idx]
            dist = np.linalg.norm(cc[:, None] - cc[None], axis=2) / s[idx][:, None]
            np.fill_diagonal(dist, np.inf)
            close = dist < 0.75 * lay.size_cm
            for a_, b_ in zip(*np.nonzero(np.triu(close)), strict=True) if close.any() else ():
                ok[idx[a_ if conf[idx[a_]] < conf[idx[b_]] else b_]] = False
        out: list[RobotObs] = []
        keys: dict[tuple[str, int], int] = {}
        tl, fl, cl, confl = t.tolist(), f.tolist(), centre.tolist(), conf.tolist()
        for i in np.flatnonzero(ok).tolist():
            key = (lay.team_colors[seed_cls[i] - 1], int(ids[i]))
            keys[key] = keys.get(key, 0) + 1
            out.append(RobotObs(key[0], key[1], tuple(tl[i]), tuple(fl[i]), tuple(cl[i]),
                                confl[i]))
        # The same pattern twice: which one is real would be a guess, so neither is published.
        kept = [o for o in out if keys[(o.team, o.id)] == 1]
        return kept, r - n_alt_seeds - len(kept)

    # --- ball ----------------------------------------------------------------------------

    def _ball(self, balls, win: Windows, robots: list[RobotObs], k: int = 1) -> BallObs | None:
        pts, s, r_px = balls
        # The centre: the orange within the ball's radius (and its edge pixel) of the orange's
        # centroid, and the white well inside it. A highlight on the ball is white (the line
        # colour), and leaving it out would pull the centre away from it by up to half a
        # centimetre; a field line is white too, but it only reaches that far in where the
        # ball hides it.
        mo, c0 = kernels.ball_moments(win.c1, win.c2, win.alpha, win.half, win.centre, pts, r_px,
                                      self.colors.ball_id, self.colors.line_id)
        # The few candidates' scores in plain floats (numpy's per-call cost is most of the time
        # on arrays of one or two).
        mo, centres = mo.tolist(), c0.tolist()
        s_l, r_l = s.tolist(), r_px.tolist()
        robot_c = [o.centre_px for o in robots]
        near_px = self.layout.half  # orange on a robot's top is a misread marker, not the ball
        cfg = self.cfg
        best, best_score = None, 0.0
        for i, (m0, m1u, m1v, m2u, m2v, m2uv) in enumerate(mo):
            if not m0 > 0:
                continue
            mu, mv = m1u / m0, m1v / m0
            suu, svv, suv = m2u / m0 - mu * mu, m2v / m0 - mv * mv, m2uv / m0 - mu * mv
            # Roundness: the ratio of the second moments' eigenvalues (a seam is long and thin).
            tr, det = suu + svv, suu * svv - suv * suv
            disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
            roundness = (tr / 2 - disc) / (tr / 2 + disc) if tr > 0 else 0.0
            ratio = m0 / (math.pi * r_l[i] ** 2)
            if not (cfg.ball_min_fraction <= ratio <= cfg.ball_max_fraction
                    and roundness >= 0.35):
                continue
            cu, cv_ = centres[i]
            if any(math.hypot(cu - rc[0], cv_ - rc[1]) < near_px * s_l[i] for rc in robot_c):
                continue
            score = min(ratio, 1 / ratio) * min(1.0, roundness / 0.7)
            if self._last_ball is not None:  # (kept in full pixels: k may change)
                fu, fv = _full((cu, cv_), k)
                jump_cm = math.hypot(fu - self._last_ball[0], fv - self._last_ball[1]) / max(
                    s_l[i] * k, 1e-9)
                score = score / (1.0 + jump_cm / 50.0)
            if score > best_score:
                best, best_score = (cu, cv_), score
        if best is None:
            return None
        self._last_ball = _full(best, k)
        return BallObs(best, min(1.0, best_score))
