"""Camera models over the field: pinhole with OpenCV's distortion terms, and OpenCV's fisheye.

The simulator renders through them and the calibration fits them. Conventions (guide, section 4):
world = field frame in cm, z up; camera frame as OpenCV's (x right, y down, z forward); pixel
centres at integer coordinates.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

# OpenCV's order for the pinhole model's 12 coefficients (tilt terms excluded).
PINHOLE_TERMS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")
FISHEYE_TERMS = ("k1", "k2", "k3", "k4")
MODELS = ("pinhole", "fisheye")

_NEWTON_STEPS = 30
_NEWTON_TOL = 1e-14


def rotation_overhead(yaw_rad: float = 0.0, tilt_x_rad: float = 0.0,
                      tilt_y_rad: float = 0.0) -> np.ndarray:
    """World-to-camera rotation of a camera looking straight down, turned by `yaw_rad`.

    At yaw 0 the field's +x runs to the image's right and +y to the image's top. A positive yaw
    turns the camera counter-clockwise about the world's z axis (the field appears turned
    clockwise in the image). The tilts then turn the camera about its own x and y axes.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    nadir = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    cx, sx = math.cos(tilt_x_rad), math.sin(tilt_x_rad)
    cy, sy = math.cos(tilt_y_rad), math.sin(tilt_y_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return rx @ ry @ nadir


def rotation_look_at(position_cm: np.ndarray, target_cm: np.ndarray,
                     yaw_rad: float = 0.0) -> np.ndarray:
    """World-to-camera rotation aiming the optical axis at `target_cm`, image x near `yaw_rad`."""
    z = np.asarray(target_cm, float) - np.asarray(position_cm, float)
    z /= np.linalg.norm(z)
    x_hint = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    x = x_hint - (x_hint @ z) * z
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look-at direction is parallel to the yaw direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    rvec = np.asarray(rvec, float).reshape(3)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-15:
        return np.eye(3)
    k = rvec / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def matrix_to_rodrigues(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, float)
    cos_t = min(1.0, max(-1.0, (np.trace(r) - 1) / 2))
    theta = math.acos(cos_t)
    if theta < 1e-12:
        return np.zeros(3)
    if math.pi - theta < 1e-6:
        # Near a half turn the antisymmetric part vanishes: take the axis from R + I.
        m = (r + np.eye(3)) / 2
        axis = m[int(np.argmax(np.diag(m)))]
        axis = axis / np.linalg.norm(axis)
        return axis * theta
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w * theta / (2 * math.sin(theta))


@dataclass(frozen=True)
class Camera:
    """An intrinsic model plus a pose. `rotation` maps world to camera; `center_cm` is the
    camera's optical centre in the field frame. `dist` holds the model's terms in OpenCV order.

    `warp_px` = (amplitude_x, amplitude_y, period) adds a smooth non-radial displacement of the
    image, u += ax sin(2 pi v / period), v += ay sin(2 pi u / period): a lens or sensor
    imperfection that no radial model describes, used to test models that claim generality.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = ()
    model: str = "pinhole"
    rotation: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    center_cm: tuple[float, float, float] = (0.0, 0.0, 240.0)
    warp_px: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"camera model must be one of {MODELS}, got {self.model!r}")
        n = len(PINHOLE_TERMS) if self.model == "pinhole" else len(FISHEYE_TERMS)
        d = tuple(float(v) for v in self.dist)
        if len(d) > n:
            raise ValueError(f"{self.model} camera takes at most {n} distortion terms, "
                             f"got {len(d)}")
        object.__setattr__(self, "dist", d + (0.0,) * (n - len(d)))
        if self.width_px <= 0 or self.height_px <= 0 or self.fx_px <= 0 or self.fy_px <= 0:
            raise ValueError("camera size and focal lengths must be positive")
        r = np.asarray(self.rotation, float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9):
            raise ValueError("camera rotation must be a 3x3 orthonormal matrix")
        object.__setattr__(self, "rotation", tuple(tuple(float(v) for v in row) for row in r))
        object.__setattr__(self, "center_cm", tuple(float(v) for v in self.center_cm))
        object.__setattr__(self, "warp_px", tuple(float(v) for v in self.warp_px))

    # --- construction -------------------------------------------------------------------

    @classmethod
    def overhead(cls, width_px: int = 640, height_px: int = 480, f_px: float = 378.0,
                 position_cm: tuple[float, float] = (0.0, 0.0), height_cm: float = 240.0,
                 yaw_rad: float = 0.0, tilt_x_rad: float = 0.0, tilt_y_rad: float = 0.0,
                 dist: tuple[float, ...] = (-0.30, 0.09, 0.001, 0.001),
                 model: str = "pinhole", principal_px: tuple[float, float] | None = None,
                 look_at_cm: tuple[float, float] | None = None, aspect: float = 1.0,
                 warp_px: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Camera:
        """A camera above the field, as the set-ups of Table 1 of 001 describe them.

        Defaults: the guide's Basler Scout with a 2.8 mm lens (f = 378 px at 640 x 480).
        `look_at_cm`, when given, aims the optical axis at that field point instead of nadir.
        """
        cx, cy = principal_px if principal_px is not None else ((width_px - 1) / 2,
                                                                 (height_px - 1) / 2)
        center = np.array([position_cm[0], position_cm[1], height_cm], float)
        if look_at_cm is not None:
            if tilt_x_rad or tilt_y_rad:
                raise ValueError("give either look_at_cm or tilts, not both")
            r = rotation_look_at(center, np.array([look_at_cm[0], look_at_cm[1], 0.0]), yaw_rad)
        else:
            r = rotation_overhead(yaw_rad, tilt_x_rad, tilt_y_rad)
        return cls(width_px, height_px, f_px, f_px * aspect, cx, cy, tuple(dist), model,
                   tuple(map(tuple, r)), tuple(center), warp_px)

    @classmethod
    def default(cls) -> Camera:
        return cls.overhead()

    def scaled(self, factor: float) -> Camera:
        """The same lens and pose on a sensor with `factor` times the pixels (e.g. 2 for the
        1280 x 1024 variant of the guide: f doubles, the principal point scales about the
        pixel-centre convention)."""
        return replace(self, width_px=round(self.width_px * factor),
                       height_px=round(self.height_px * factor),
                       fx_px=self.fx_px * factor, fy_px=self.fy_px * factor,
                       cx_px=(self.cx_px + 0.5) * factor - 0.5,
                       cy_px=(self.cy_px + 0.5) * factor - 0.5,
                       warp_px=(self.warp_px[0] * factor, self.warp_px[1] * factor,
                                self.warp_px[2] * factor), _cache={})

    def with_size(self, width_px: int, height_px: int) -> Camera:
        """Another sensor size behind the same lens, centred the same way."""
        return replace(self, width_px=width_px, height_px=height_px,
                       cx_px=self.cx_px + (width_px - self.width_px) / 2,
                       cy_px=self.cy_px + (height_px - self.height_px) / 2, _cache={})

    # --- OpenCV views -----------------------------------------------------------------

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the camera matrix
        return np.array([[self.fx_px, 0, self.cx_px], [0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    @property
    def R(self) -> np.ndarray:  # noqa: N802
        return np.asarray(self.rotation, float)

    @property
    def rvec(self) -> np.ndarray:
        return matrix_to_rodrigues(self.R)

    @property
    def tvec(self) -> np.ndarray:
        return -self.R @ np.asarray(self.center_cm, float)

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, float)

    @property
    def has_warp(self) -> bool:
        return self.warp_px[0] != 0.0 or self.warp_px[1] != 0.0

    # --- normalised-plane distortion ---------------------------------------------------

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (x/z, y/z) to distorted normalised coordinates."""
        xy = np.asarray(xy, float)
        x, y = xy[..., 0], xy[..., 1]
        if self.model == "fisheye":
            k1, k2, k3, k4 = self.dist
            r = np.hypot(x, y)
            th = np.arctan(r)
            th2 = th * th
            thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 1e-15, thd / r, 1.0)
            return np.stack([x * scale, y * scale], axis=-1)
        g, _ = self._radial(x * x + y * y)
        return np.stack(self._pinhole_tail(x, y, g), axis=-1)

    def _radial(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist[:8]
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        return num / den, (dnum * den - num * dden) / (den * den)

    def _pinhole_tail(self, x, y, g):
        _, _, p1, p2, _, _, _, _, s1, s2, s3, s4 = self.dist
        r2 = x * x + y * y
        xd = x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
        yd = y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
        return xd, yd

    def undistort(self, xyd: np.ndarray) -> np.ndarray:
        """Distorted normalised coordinates back to ideal ones (pinhole), by Newton's method
        with the analytic Jacobian. NaN where the model has no inverse (it folds over)."""
        if self.model == "fisheye":
            raise ValueError("use rays() for the fisheye model: its inverse is an angle")
        xyd = np.asarray(xyd, float)
        xd, yd = xyd[..., 0], xyd[..., 1]
        x, y = xd.copy(), yd.copy()
        _, _, p1, p2, _, _, _, _, s1, s2, s3, s4 = self.dist
        for _ in range(_NEWTON_STEPS):
            r2 = x * x + y * y
            g, dg = self._radial(r2)
            fx, fy = self._pinhole_tail(x, y, g)
            ex, ey = fx - xd, fy - yd
            a = g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x + 2 * x * (s1 + 2 * s2 * r2)
            b = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y + 2 * y * (s1 + 2 * s2 * r2)
            c = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y + 2 * x * (s3 + 2 * s4 * r2)
            d = g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x + 2 * y * (s3 + 2 * s4 * r2)
            det = a * d - b * c
            with np.errstate(invalid="ignore", divide="ignore"):
                x = x - (d * ex - b * ey) / det
                y = y - (a * ey - c * ex) / det
            if np.nanmax(np.abs(ex) + np.abs(ey), initial=0.0) < _NEWTON_TOL:
                break
        out = np.stack([x, y], axis=-1)
        g, dg = self._radial(x * x + y * y)
        resid = np.abs(np.stack(self._pinhole_tail(x, y, g), axis=-1) - xyd).max(axis=-1)
        # A solution on the far side of the fold is not the ray that made the pixel: the radial
        # map must still be increasing there (d(r g)/dr = g + 2 r^2 g' > 0).
        bad = ~(resid < 1e-9) | ~(g + 2 * (x * x + y * y) * dg > 0) | ~(g > 0)
        out[bad] = np.nan
        return out

    # --- pixels ------------------------------------------------------------------------

    def _warp(self, uv: np.ndarray) -> np.ndarray:
        ax, ay, period = self.warp_px
        u, v = uv[..., 0], uv[..., 1]
        w = 2 * math.pi / period
        return np.stack([u + ax * np.sin(w * v), v + ay * np.sin(w * u)], axis=-1)

    def _unwarp(self, uv: np.ndarray) -> np.ndarray:
        ax, ay, period = self.warp_px
        w = 2 * math.pi / period
        if max(abs(ax), abs(ay)) * w >= 0.5:
            raise ValueError("warp_px too strong to invert (amplitude * 2 pi / period >= 0.5)")
        out = uv.copy()
        for _ in range(60):  # a contraction with factor <= 0.5: 60 steps reach 1e-15 px
            out = np.stack([uv[..., 0] - ax * np.sin(w * out[..., 1]),
                            uv[..., 1] - ay * np.sin(w * out[..., 0])], axis=-1)
        return out

    def project(self, points_cm: np.ndarray) -> np.ndarray:
        """Field points (N, 3) in cm to pixels (N, 2). NaN for points behind the camera."""
        p = np.asarray(points_cm, float)
        if p.shape[-1] == 2:
            p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
        pc = (p - np.asarray(self.center_cm)) @ self.R.T
        z = pc[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = pc[..., :2] / np.where(z > 1e-12, z, np.nan)[..., None]
        xyd = self.distort(xy)
        uv = np.stack([self.fx_px * xyd[..., 0] + self.cx_px,
                       self.fy_px * xyd[..., 1] + self.cy_px], axis=-1)
        return self._warp(uv) if self.has_warp else uv

    def rays(self, px: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) to unit ray directions in the camera frame (N, 3); NaN where none."""
        uv = np.asarray(px, float)
        if self.has_warp:
            uv = self._unwarp(uv)
        xd = (uv[..., 0] - self.cx_px) / self.fx_px
        yd = (uv[..., 1] - self.cy_px) / self.fy_px
        if self.model == "fisheye":
            rd = np.hypot(xd, yd)
            th = self._fisheye_theta(rd)
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(rd > 1e-15, np.sin(th) / rd, 1.0)
            return np.stack([xd * s, yd * s, np.cos(th)], axis=-1)
        xy = self.undistort(np.stack([xd, yd], axis=-1))
        d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def _fisheye_theta(self, rd: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.dist
        th = np.clip(rd, 0, math.pi / 2)
        for _ in range(_NEWTON_STEPS):
            t2 = th * th
            f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            th = th - f / df
        t2 = th * th
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
        ok = (np.abs(f) < 1e-9) & (df > 0) & (th >= 0) & (th < math.pi / 2)
        return np.where(ok, th, np.nan)

    def backproject(self, px: np.ndarray, z_cm: float | np.ndarray = 0.0) -> np.ndarray:
        """Pixels (N, 2) to the field points (N, 3) where their rays meet the plane z = z_cm."""
        d = self.rays(px) @ self.R  # camera to world: R^T d, written for row vectors
        c = np.asarray(self.center_cm)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (np.asarray(z_cm, float) - c[2]) / d[..., 2]
        s = np.where(s > 0, s, np.nan)
        return c + s[..., None] * d

    def in_image(self, px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        px = np.asarray(px, float)
        return ((px[..., 0] >= -0.5 + margin_px) & (px[..., 0] <= self.width_px - 0.5 - margin_px)
                & (px[..., 1] >= -0.5 + margin_px)
                & (px[..., 1] <= self.height_px - 0.5 - margin_px))

    # --- files -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        terms = PINHOLE_TERMS if self.model == "pinhole" else FISHEYE_TERMS
        return {
            "model": self.model,
            "width_px": self.width_px, "height_px": self.height_px,
            "fx_px": self.fx_px, "fy_px": self.fy_px, "cx_px": self.cx_px, "cy_px": self.cy_px,
            "dist": dict(zip(terms, self.dist, strict=True)),
            "rotation": [list(r) for r in self.rotation],
            "center_cm": list(self.center_cm),
            "warp_px": list(self.warp_px),
            # OpenCV's view of the same camera, for users who feed it to cv2 directly.
            "opencv": {"K": self.K.tolist(), "dist": list(self.dist),
                       "rvec": self.rvec.tolist(), "tvec": self.tvec.tolist()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        model = d.get("model", "pinhole")
        terms = PINHOLE_TERMS if model == "pinhole" else FISHEYE_TERMS
        dist = d.get("dist", {})
        if isinstance(dist, dict):
            unknown = set(dist) - set(terms)
            if unknown:
                raise ValueError(f"unknown distortion terms for {model}: {sorted(unknown)}")
            dist = tuple(float(dist.get(t, 0.0)) for t in terms)
        return cls(int(d["width_px"]), int(d["height_px"]), float(d["fx_px"]), float(d["fy_px"]),
                   float(d["cx_px"]), float(d["cy_px"]), tuple(dist), model,
                   tuple(map(tuple, d.get("rotation", cls.rotation))),
                   tuple(d.get("center_cm", (0.0, 0.0, 240.0))),
                   tuple(d.get("warp_px", (0.0, 0.0, 0.0))))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> Camera:
        return cls.from_dict(json.loads(text))
