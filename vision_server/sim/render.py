"""Renders the simulated field through a camera model: the carpet, its lines, a chessboard,
and the robots and ball as 3-D objects, with noise, blur, motion blur and uneven lighting.

Pixel centres sit at integer coordinates (OpenCV's convention). Flat things (carpet, lines,
chessboard) are anti-aliased analytically: each edge's signed distance is divided by the
pixel's footprint across it, a box filter that is symmetric about the edge, so corners land
where the camera model puts them. Objects are ray-traced with `supersample` x `supersample`
samples per pixel inside small windows around them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.board import BoardSpec
from calib.camera import Camera
from vision_server.config import ColorsConfig, FieldConfig
from vision_server.markers import MarkerLayout
from vision_server.sim.scene import SceneState

LINE_WIDTH_CM = 2.0
CARPET_BEYOND_CM = 15.0  # carpet beyond the outer line, up to the wall
WALL_BGR = np.array([55.0, 55.0, 60.0])
BOARD_DARK = 25.0
BOARD_LIGHT = 235.0
_HARD = 1e-6  # footprint for point samples: an edge with no blur


@dataclass(frozen=True)
class Effects:
    noise_sigma: float = 0.0
    blur_px: float = 0.0
    lighting_gradient: float = 0.0
    exposure_s: float = 0.0
    blur_steps: int = 5


def _stroke_segments(length_cm: float, width_cm: float) -> list[tuple[float, float, float, float]]:
    """The straight field lines of a MiroSot-like field: boundary, halfway line, penalty and
    goal areas (scaled with the field)."""
    hx, hy = length_cm / 2, width_cm / 2
    pen_d, pen_w = 0.16 * length_cm, 0.45 * width_cm
    goal_d, goal_w = 0.07 * length_cm, 0.28 * width_cm
    segs = [(-hx, -hy, hx, -hy), (hx, -hy, hx, hy), (hx, hy, -hx, hy), (-hx, hy, -hx, -hy),
            (0.0, -hy, 0.0, hy)]
    for sgn in (-1.0, 1.0):
        for d, w in ((pen_d, pen_w), (goal_d, goal_w)):
            x_in = sgn * (hx - d)
            segs += [(sgn * hx, w / 2, x_in, w / 2), (x_in, w / 2, x_in, -w / 2),
                     (x_in, -w / 2, sgn * hx, -w / 2)]
    return segs


class FieldPainter:
    """Colour of the field surface at field points, anti-aliased over a given footprint."""

    def __init__(self, colors: ColorsConfig, field: FieldConfig) -> None:
        self.carpet = np.array(colors.carpet.bgr, float)
        self.line = np.array(colors.line.bgr, float)
        self.length_cm, self.width_cm = field.length_cm, field.width_cm
        s = np.array(_stroke_segments(field.length_cm, field.width_cm), float)
        self._seg_a, self._seg_b = s[:, :2], s[:, 2:]
        self._circle_r = 0.11 * field.length_cm

    def _line_distance(self, x: np.ndarray, y: np.ndarray):
        """Signed distance (cm, negative on a line) and unit normal of the nearest line."""
        best = np.full(x.shape, np.inf)
        nx = np.zeros(x.shape)
        ny = np.zeros(x.shape)
        for (ax, ay), (bx, by) in zip(self._seg_a, self._seg_b, strict=True):
            dx, dy = bx - ax, by - ay
            t = np.clip(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0, 1)
            ex, ey = x - (ax + t * dx), y - (ay + t * dy)
            d = np.hypot(ex, ey)
            closer = d < best
            with np.errstate(invalid="ignore", divide="ignore"):
                nx = np.where(closer, ex / np.maximum(d, 1e-12), nx)
                ny = np.where(closer, ey / np.maximum(d, 1e-12), ny)
            best = np.minimum(best, d)
        r = np.hypot(x, y)
        d = np.abs(r - self._circle_r)
        closer = d < best
        sgn = np.sign(r - self._circle_r)
        nx = np.where(closer, sgn * x / np.maximum(r, 1e-12), nx)
        ny = np.where(closer, sgn * y / np.maximum(r, 1e-12), ny)
        best = np.minimum(best, d)
        return best - LINE_WIDTH_CM / 2, nx, ny

    def paint(self, x: np.ndarray, y: np.ndarray, ju: np.ndarray | None, jv: np.ndarray | None,
              board: BoardSpec | None = None) -> np.ndarray:
        """BGR float colours at field points (x, y). `ju`, `jv` (..., 2): the field-plane
        change per pixel step in u and v (the pixel's footprint); None for point samples."""
        def width(nx, ny):
            if ju is None:
                return _HARD
            return np.maximum(np.abs(nx * ju[..., 0] + ny * ju[..., 1])
                              + np.abs(nx * jv[..., 0] + ny * jv[..., 1]), _HARD)

        def ramp(dist_inside, w):  # coverage of a region, given the signed distance inside
            return np.clip(0.5 + dist_inside / w, 0.0, 1.0)[..., None]

        wx, wy = width(1.0, 0.0), width(0.0, 1.0)
        hx, hy = self.length_cm / 2 + CARPET_BEYOND_CM, self.width_cm / 2 + CARPET_BEYOND_CM
        cov = ramp(hx - np.abs(x), wx) * ramp(hy - np.abs(y), wy)
        out = WALL_BGR + cov * (self.carpet - WALL_BGR)
        d, nx, ny = self._line_distance(x, y)
        out = out + ramp(-d, width(nx, ny)) * (self.line - out)
        if board is not None:
            out = self._paint_board(out, x, y, wx, wy, board)
        return out

    @staticmethod
    def _paint_board(out, x, y, wx, wy, board: BoardSpec):
        s = board.square_cm
        x0, x1, y0, y1 = board.extent_cm()

        def ramp(dist_inside, w):
            return np.clip(0.5 + dist_inside / w, 0.0, 1.0)

        # The sheet: a white margin one square wide around the printed squares, which
        # findChessboardCornersSB wants.
        sheet = ramp(np.minimum(x - (x0 - s), (x1 + s) - x), wx) * ramp(
            np.minimum(y - (y0 - s), (y1 + s) - y), wy)
        out = out + sheet[..., None] * (BOARD_LIGHT - out)

        def square_wave(t_cm, w, n_corners):
            # Clamped to the outer squares' middles: the board's outer edge is the `inside`
            # ramp's job, and blurring it twice would move the outer corners.
            u = np.clip(t_cm / s, -0.5, n_corners - 0.5)
            n = np.round(u)
            sign = np.where(np.mod(n, 2) == 0, 1.0, -1.0)
            return sign * np.clip(2 * (u - n) * s / w, -1.0, 1.0)

        checker = (square_wave(x - board.origin_cm[0], wx, board.cols)
                   * square_wave(board.origin_cm[1] - y, wy, board.rows))
        inside = ramp(np.minimum(x - x0, x1 - x), wx) * ramp(np.minimum(y - y0, y1 - y), wy)
        # checker = +1 on the reference corner's outer square: dark, as on the paper's board.
        grey = BOARD_LIGHT + (BOARD_DARK - BOARD_LIGHT) * (0.5 + 0.5 * checker)
        return out + (inside * (grey - BOARD_LIGHT))[..., None]


class Renderer:
    """Frames of one camera. The background (carpet and lines, or the board) is rendered once;
    each frame ray-traces only the windows around the objects."""

    def __init__(self, camera: Camera, colors: ColorsConfig, field: FieldConfig,
                 layout: MarkerLayout, supersample: int = 4, ball_diameter_cm: float = 4.27
                 ) -> None:
        self.camera = camera
        self._ball_d = float(ball_diameter_cm)
        self.colors = colors
        self.layout = layout
        self.supersample = int(supersample)
        self.painter = FieldPainter(colors, field)
        w, h = camera.width_px, camera.height_px
        # World ray directions at pixel corners (for sub-samples) and at pixel centres.
        uc, vc = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5)
        self._corner_rays = camera.rays(np.stack([uc, vc], -1)) @ camera.R
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        self._centre_rays = camera.rays(np.stack([u, v], -1)) @ camera.R
        self._origin = np.asarray(camera.center_cm, float)
        self._backgrounds: dict = {}
        self._id_bgr = [np.array(getattr(colors, c).bgr, float) for c in layout.id_colors]
        self._team_bgr = {t: np.array(getattr(colors, t).bgr, float) for t in layout.team_colors}
        self._body_bgr = np.array(colors.body.bgr, float)
        self._ball_bgr = np.array(colors.orange.bgr, float)
        self._gain: dict = {}

    # --- flat surfaces ---------------------------------------------------------------

    def _plane(self, rays: np.ndarray, z_cm: float) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (z_cm - self._origin[2]) / rays[..., 2]
        s = np.where(s > 0, s, np.nan)
        return self._origin[:2] + s[..., None] * rays[..., :2]

    def _flat(self, board: BoardSpec | None) -> np.ndarray:
        key = None if board is None else board
        if key in self._backgrounds:
            return self._backgrounds[key]
        z = 0.0 if board is None else board.z_cm
        c = self._plane(self._corner_rays, z)
        p = self._plane(self._centre_rays, z)
        # Footprint: the field-plane step per pixel along u and v, from the corner grid.
        ju = 0.5 * ((c[:-1, 1:] - c[:-1, :-1]) + (c[1:, 1:] - c[1:, :-1]))
        jv = 0.5 * ((c[1:, :-1] - c[:-1, :-1]) + (c[1:, 1:] - c[:-1, 1:]))
        img = self.painter.paint(p[..., 0], p[..., 1], ju, jv, board)
        if board is not None and board.z_cm != 0.0:
            # A raised board hides the field only where it is; elsewhere the field shows.
            below = self._flat(None)
            x0, x1, y0, y1 = board.extent_cm()
            s = board.square_cm
            on = ((p[..., 0] > x0 - s) & (p[..., 0] < x1 + s) & (p[..., 1] > y0 - s)
                  & (p[..., 1] < y1 + s))
            img = np.where(on[..., None], img, below)
        img = np.nan_to_num(img, nan=0.0).astype(np.float32)
        self._backgrounds[key] = img
        return img

    def _lighting(self, gradient: float) -> np.ndarray:
        if gradient not in self._gain:
            p = self._plane(self._centre_rays, 0.0)
            x = np.nan_to_num(p[..., 0], nan=0.0)
            half = self.painter.length_cm / 2
            g = 1.0 + gradient * np.clip(x / (2 * half), -0.6, 0.6)
            self._gain[gradient] = g[..., None].astype(np.float32)
        return self._gain[gradient]

    # --- objects ---------------------------------------------------------------------

    def _robot_boxes(self, state: SceneState):
        h = self.layout.half
        return [(r, np.array([r.x_cm, r.y_cm]), r.theta_rad, h, self.layout.height_cm)
                for r in state.robots]

    def _window(self, corners_cm: np.ndarray):
        uv = self.camera.project(corners_cm)
        if np.isnan(uv).any():
            return None
        u0 = max(int(math.floor(uv[:, 0].min())) - 2, 0)
        v0 = max(int(math.floor(uv[:, 1].min())) - 2, 0)
        u1 = min(int(math.ceil(uv[:, 0].max())) + 3, self.camera.width_px)
        v1 = min(int(math.ceil(uv[:, 1].max())) + 3, self.camera.height_px)
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def _sample_rays(self, win) -> np.ndarray:
        """Sub-sample ray directions (h, w, s, s, 3) in a window, bilinear in the corner rays
        (rays vary smoothly; the error inside one pixel is far below 1e-6 px)."""
        u0, v0, u1, v1 = win
        s = self.supersample
        f = (np.arange(s) + 0.5) / s
        c = self._corner_rays[v0:v1 + 1, u0:u1 + 1]
        c00, c01, c10, c11 = c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]
        fy = f[:, None, None]
        fx = f[None, :, None]
        return ((1 - fy) * (1 - fx) * c00[:, :, None, None] + (1 - fy) * fx * c01[:, :, None, None]
                + fy * (1 - fx) * c10[:, :, None, None] + fy * fx * c11[:, :, None, None])

    def _trace(self, rays: np.ndarray, state: SceneState, board: BoardSpec | None,
               robots: list | None = None, with_ball: bool = True) -> np.ndarray:
        o = self._origin
        n = rays.shape[0]
        t_best = np.full(n, np.inf)
        col = np.zeros((n, 3))
        lay = self.layout
        tp, lp, rp = lay.team_patch, lay.left_patch, lay.right_patch
        for robot, c_xy, th, half, height in (self._robot_boxes(state) if robots is None
                                              else robots):
            ct, st = math.cos(th), math.sin(th)
            # Into the robot's frame: a forward, b left, z up from the floor.
            ox, oy = o[0] - c_xy[0], o[1] - c_xy[1]
            oa, ob = ct * ox + st * oy, -st * ox + ct * oy
            da = ct * rays[:, 0] + st * rays[:, 1]
            db = -st * rays[:, 0] + ct * rays[:, 1]
            dz = rays[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                a1, a2 = (-half - oa) / da, (half - oa) / da
                b1, b2 = (-half - ob) / db, (half - ob) / db
                z1, z2 = (0.0 - o[2]) / dz, (height - o[2]) / dz
            # Slab method: enter where the last slab is entered, leave where the first is left.
            ta, tb, tz = np.minimum(a1, a2), np.minimum(b1, b2), np.minimum(z1, z2)
            t_in = np.maximum(np.maximum(ta, tb), tz)
            t_out = np.minimum(np.minimum(np.maximum(a1, a2), np.maximum(b1, b2)),
                               np.maximum(z1, z2))
            hit = (t_out >= t_in) & (t_in > 0) & (t_in < t_best)
            if not hit.any():
                continue
            face = np.where(t_in == tz, 2, np.where(t_in == ta, 0, 1))
            a = oa + t_in * da
            b = ob + t_in * db
            top = hit & (face == 2)
            side = hit & (face != 2)
            c = np.empty((n, 3))
            left, right = lay.colors_of(robot.id)
            team_bgr = self._team_bgr[robot.team]
            in_team = a < tp.a_max
            c[:] = np.where((b >= 0)[:, None], self._id_bgr[left], self._id_bgr[right])
            c[in_team] = team_bgr
            # Points of the top outside every patch (a layout with a margin) show the body.
            outside = ~(((a >= tp.a_min) & (a <= tp.a_max)) | ((a >= lp.a_min) & (a <= lp.a_max)
                                                               & (b >= rp.b_min) & (b <= lp.b_max)))
            c[outside] = self._body_bgr
            shade = np.where(face == 0, 0.75, 0.6)[:, None]
            c[side] = (self._body_bgr * shade)[side]
            col[top | side] = c[top | side]
            t_best[hit] = t_in[hit]
        if state.ball is not None and with_ball:
            b = state.ball
            r = 0.5 * self._ball_d
            oc = o - np.array([b.x_cm, b.y_cm, b.z_cm])
            bb = rays @ oc
            cc = oc @ oc - r * r
            disc = bb * bb - cc
            with np.errstate(invalid="ignore"):
                t = -bb - np.sqrt(disc)
            hit = (disc > 0) & (t > 0) & (t < t_best)
            if hit.any():
                p = o + t[hit, None] * rays[hit]
                nz = (p[:, 2] - b.z_cm) / r
                shade = 0.5 + 0.5 * np.clip(nz, 0, 1)
                col[hit] = self._ball_bgr * shade[:, None]
                t_best[hit] = t[hit]
        miss = ~np.isfinite(t_best)
        if miss.any():
            z = 0.0 if board is None else board.z_cm
            p = self._plane(rays[miss], z)
            col[miss] = np.nan_to_num(self.painter.paint(p[:, 0], p[:, 1], None, None, board))
        return col

    def _object_windows(self, state: SceneState) -> list[tuple[object, tuple[int, ...]]]:
        """(robot box or "ball", pixel window (u0, v0, u1, v1)) of every object in view."""
        wins = []
        for box in self._robot_boxes(state):
            _, c_xy, th, half, height = box
            ct, st = math.cos(th), math.sin(th)
            pts = []
            for sa in (-1, 1):
                for sb in (-1, 1):
                    a, b = sa * half, sb * half
                    for z in (0.0, height):
                        pts.append((c_xy[0] + ct * a - st * b, c_xy[1] + st * a + ct * b, z))
            w = self._window(np.array(pts))
            if w:
                wins.append((box, w))
        if state.ball is not None:
            b = state.ball
            r = 0.5 * self._ball_d + 0.2
            pts = [(b.x_cm + sx * r, b.y_cm + sy * r, b.z_cm + sz * r)
                   for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
            w = self._window(np.array(pts))
            if w:
                wins.append(("ball", w))
        return wins

    def _render_objects(self, img: np.ndarray, state: SceneState, board: BoardSpec | None) -> None:
        s = self.supersample
        wins = self._object_windows(state)
        for _, win in wins:
            u0, v0, u1, v1 = win
            # Only the objects whose windows overlap this one can be hit in it.
            near = [obj for obj, w in wins
                    if w[0] < u1 and u0 < w[2] and w[1] < v1 and v0 < w[3]]
            robots = [obj for obj in near if obj != "ball"]
            rays = self._sample_rays(win)
            shape = rays.shape
            flat = rays.reshape(-1, 3)
            ok = np.isfinite(flat).all(axis=1)
            col = np.zeros((flat.shape[0], 3))
            col[ok] = self._trace(flat[ok], state, board, robots, "ball" in near)
            col = col.reshape(shape[0], shape[1], s * s, 3).mean(axis=2)
            img[v0:v1, u0:u1] = col

    # --- frames ------------------------------------------------------------------------

    def render_float(self, state: SceneState, board: BoardSpec | None = None) -> np.ndarray:
        img = self._flat(board).copy()
        self._render_objects(img, state, board)
        return img

    def frame(self, states: list[SceneState] | SceneState, effects: Effects = Effects(),
              rng: np.random.Generator | None = None, board: BoardSpec | None = None
              ) -> np.ndarray:
        """One 8-bit BGR frame. Several states (sub-frames over the exposure) are averaged:
        motion blur."""
        states = [states] if isinstance(states, SceneState) else states
        img = self.render_float(states[0], board)
        for st in states[1:]:
            img += self.render_float(st, board)
        img /= len(states)
        return self.finish(img, effects, rng)

    def finish(self, img: np.ndarray, effects: Effects, rng: np.random.Generator | None
               ) -> np.ndarray:
        import cv2  # only for the blur; keeps this module importable without it in tools

        if effects.lighting_gradient:
            img = img * self._lighting(effects.lighting_gradient)
        if effects.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), effects.blur_px)
        if effects.noise_sigma > 0:
            rng = rng or np.random.default_rng()
            img = img + rng.normal(0.0, effects.noise_sigma, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def board_image(self, board: BoardSpec, effects: Effects = Effects(),
                    rng: np.random.Generator | None = None) -> np.ndarray:
        """The chessboard lying on the (empty) field."""
        return self.finish(self._flat(board).copy(), effects, rng)
