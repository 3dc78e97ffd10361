"""Explicit calibration from one view of a plane: OpenCV's `calibrateCamera` with a choice of
distortion terms, the camera height pinned to a measured value, and checks that the fitted
lens can be inverted over the whole image.

Used as the physical first stage of the hybrid mapper and, unchanged, as the reference a user
would otherwise pick (the benchmark's "opencv" row).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from calib.camera import Camera
from calib.errors import FitDidNotConvergeError, NotEnoughDataError

# Distortion models by complexity. The pinhole ones are fitted by OpenCV's calibrateCamera
# with the flags that free their terms; "fisheye" (OpenCV's equidistant model with an odd
# polynomial in the angle, which also describes ordinary lenses) by our own LM, since
# cv2.fisheye.calibrate does not converge on a single flat view.
DIST_MODELS = ("k2", "fisheye", "k3", "rational", "prism")  # by number of lens terms
_FLAGS = {
    "k2": cv2.CALIB_FIX_K3,
    "k3": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL,
    "prism": cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL,
}
_N_TERMS = {"k2": 5, "k3": 5, "rational": 8, "prism": 12}
# How far beyond the outermost corner (as a factor on the distorted normalised radius) a
# fitted lens must still invert. Beyond the data a polynomial lens is an extrapolation
# anyway; the fit records how far it stays invertible (`valid_rd`).
VALID_MARGIN = 1.03
# Free parameters besides the pose (6): f, cx, cy and the distortion terms.
N_PARAMS = {"k2": 3 + 4 + 6, "k3": 3 + 5 + 6, "rational": 3 + 8 + 6, "prism": 3 + 12 + 6,
            "fisheye": 3 + 4 + 6}


@dataclass(frozen=True)
class ExplicitFit:
    camera: Camera
    dist_model: str
    rms_px: float
    height_pinned: bool
    height_sigma_cm: float = 0.0  # when the height was estimated, its standard deviation
    valid_rd: float = math.inf  # distorted normalised radius up to which the lens inverts

    def to_field(self, px: np.ndarray, z_cm: float = 0.0) -> np.ndarray:
        return self.camera.backproject(px, z_cm)[..., :2]


def _homography_focal(px: np.ndarray, field_xy: np.ndarray, c: tuple[float, float]) -> float:
    """Focal length from one plane-to-image homography with square pixels and a known
    principal point (Zhang's two constraints, least squares in 1/f^2)."""
    h, _ = cv2.findHomography(field_xy.astype(np.float64), px.astype(np.float64), 0)
    if h is None:
        raise NotEnoughDataError("the corners do not determine a homography (degenerate)")
    t = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1.0]])
    hh = t @ h
    h1, h2 = hh[:, 0], hh[:, 1]
    # r1 . r2 = 0 and |r1| = |r2| with K = diag(f, f, 1):
    #   (h1x h2x + h1y h2y) / f^2 + h1z h2z = 0
    #   (h1x^2 + h1y^2 - h2x^2 - h2y^2) / f^2 + h1z^2 - h2z^2 = 0
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = -np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    inv_f2 = float(a @ b / (a @ a)) if a @ a > 0 else 0.0
    if inv_f2 <= 0 or not math.isfinite(inv_f2):
        # A fronto-parallel view leaves f undetermined by the homography: any guess near the
        # image size is as good, since the height constraint or the fit pins it next.
        return float(max(np.ptp(px[:, 0]), np.ptp(px[:, 1])))
    return 1.0 / math.sqrt(inv_f2)


def _calibrate(px: np.ndarray, field_xy: np.ndarray, size: tuple[int, int], k0: np.ndarray,
               flags: int, n_terms: int):
    obj = [np.c_[field_xy, np.zeros(len(field_xy))].astype(np.float32)]
    img = [px.reshape(-1, 1, 2).astype(np.float32)]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, d, rvecs, tvecs, std_in, _, _ = cv2.calibrateCameraExtended(
        obj, img, size, k0.copy(), np.zeros(n_terms), flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=crit)
    r = cv2.Rodrigues(np.asarray(rvecs[0], float))[0]
    t = np.asarray(tvecs[0], float).reshape(3)
    centre = -r.T @ t
    std_f = float(np.asarray(std_in).ravel()[0])
    return float(rms), k, np.asarray(d, float).ravel(), r, centre, std_f


def _camera(size, k, d, r, centre) -> Camera:
    return Camera(size[0], size[1], float(k[0, 0]), float(k[1, 1]), float(k[0, 2]),
                  float(k[1, 2]), tuple(d[:12]), "pinhole", tuple(map(tuple, r)), tuple(centre))


def fold_radius(cam: Camera, r_max: float = 4.0, steps: int = 4000) -> float:
    """The distorted (normalised) radius up to which the lens's radial map r -> r g(r) keeps
    increasing; infinity if it never folds below ideal radius `r_max`. Beyond it pixels have
    no unique ray: a rational model fitted on few corners can hide such a pole inside the
    image while its reprojection error looks fine."""
    r = np.linspace(0.0, r_max, steps)
    g, dg = cam._radial(r * r)
    bad = np.flatnonzero(~((g > 0) & (g + 2 * r * r * dg > 0)))
    if bad.size == 0:
        return math.inf
    k = max(int(bad[0]) - 1, 0)
    return float(r[k] * g[k])


def fit_explicit(px: np.ndarray, field_cm: np.ndarray, image_size: tuple[int, int], *,
                 dist_model: str = "k3", camera_height_cm: float | None = None,
                 principal_px: tuple[float, float] | None = None,
                 check_fold: bool = True) -> ExplicitFit:
    """A pinhole camera with `dist_model` distortion fitted to plane points (z = 0).

    With `camera_height_cm`, the focal length is fixed at the value that puts the fitted
    optical centre at that height (found by the secant method): one flat view cannot tell the
    focal length from the height, a measurement can.
    """
    if dist_model not in DIST_MODELS:
        raise ValueError(f"dist_model must be one of {DIST_MODELS}, got {dist_model!r}")
    if dist_model == "fisheye":
        return _fit_fisheye(px, field_cm, image_size, camera_height_cm)
    px = np.asarray(px, float).reshape(-1, 2)
    field_xy = np.asarray(field_cm, float)[:, :2]
    if len(px) < N_PARAMS[dist_model]:
        raise NotEnoughDataError(f"{len(px)} corners are too few for the {dist_model} lens "
                                 f"model ({N_PARAMS[dist_model]} parameters)")
    w, h = image_size
    c = principal_px or ((w - 1) / 2, (h - 1) / 2)
    f0 = _homography_focal(px, field_xy, c)
    base = _FLAGS[dist_model] | cv2.CALIB_FIX_ASPECT_RATIO
    n_terms = _N_TERMS[dist_model]

    def run(f: float, fix_f: bool):
        k0 = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
        flags = base | (cv2.CALIB_FIX_FOCAL_LENGTH if fix_f else 0)
        return _calibrate(px, field_xy, (w, h), k0, flags, n_terms)

    try:
        if camera_height_cm:
            # The centre's height grows with f (h ~ f * size on the field / size in pixels):
            # a few secant steps on h(f) = measured height.
            f_a, res_a = f0, run(f0, True)
            f_b = f0 * camera_height_cm / max(res_a[4][2], 1e-6)
            res_b = run(f_b, True)
            for _ in range(8):
                h_a, h_b = res_a[4][2] - camera_height_cm, res_b[4][2] - camera_height_cm
                if abs(h_b) < 1e-3 or h_b == h_a:
                    break
                f_c = f_b - h_b * (f_b - f_a) / (h_b - h_a)
                if not (0.2 * f0 < f_c < 5 * f0):
                    break
                f_a, res_a, f_b, res_b = f_b, res_b, f_c, run(f_c, True)
            rms, k, d, r, centre, _ = res_b
            height_sigma = 0.0
        else:
            rms, k, d, r, centre, _ = run(f0, False)
            # calibrateCamera's covariance claims f to a few thousandths of a pixel even where a
            # flat view leaves it free. The honest test is the profile: refit with f (so the
            # height) halved and doubled; if the fit barely gets worse, the capture does not
            # determine the height, and sigma says so (infinite).
            f_fit = float(k[0, 0])
            worse = [run(f_fit * s_, True)[0] / max(rms, 1e-12) - 1 for s_ in (0.5, 2.0)]
            height_sigma = math.inf if min(worse) < 0.05 else float(
                centre[2] * 0.5 / math.sqrt(max(min(worse), 1e-12)) * math.sqrt(0.05))
    except cv2.error as e:
        raise FitDidNotConvergeError(f"calibrateCamera failed: {e.err}") from None
    if not (np.isfinite(k).all() and np.isfinite(d).all() and centre[2] > 0):
        raise FitDidNotConvergeError("calibrateCamera returned no usable camera")
    cam = _camera((w, h), k, d, r, centre)
    # The lens model must invert beyond the board (robots stand up to a square or two
    # outside it), though not necessarily out to the image's corners, where a polynomial
    # fitted on the board is extrapolated and means nothing.
    rd = np.hypot((px[:, 0] - cam.cx_px) / cam.fx_px, (px[:, 1] - cam.cy_px) / cam.fy_px)
    need = VALID_MARGIN * float(rd.max())
    valid_rd = fold_radius(cam)
    if check_fold and valid_rd < need:
        raise FitDidNotConvergeError(f"the fitted {dist_model} lens folds over just beyond the "
                                     "board (its radial map is not monotone there)")
    return ExplicitFit(cam, dist_model, rms, bool(camera_height_cm), height_sigma, valid_rd)


def opencv_reference_to_field(fit: ExplicitFit, px: np.ndarray, z_cm: float = 0.0) -> np.ndarray:
    """What a user of OpenCV would do with the same fit: `undistortPoints` (with criteria, or
    the five default iterations leave half a pixel at k1 = -0.3) and a ray-plane intersection."""
    cam = fit.camera
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    und = cv2.undistortPoints(np.asarray(px, np.float64).reshape(-1, 1, 2), cam.K,
                              cam.dist_array, None, None, None, crit).reshape(-1, 2)
    d = np.c_[und, np.ones(len(und))] @ cam.R
    c = np.asarray(cam.center_cm)
    s = (z_cm - c[2]) / d[:, 2]
    return (c + s[:, None] * d)[:, :2]


def _fit_fisheye(px, field_cm, image_size, camera_height_cm) -> ExplicitFit:
    """OpenCV's fisheye model (r_d = theta (1 + k1 theta^2 + ... + k4 theta^8)) fitted by LM on
    the reprojection error, started from the pinhole fit; with a measured height the centre's
    z is held at it and the focal length is free (the same pin as the pinhole fits)."""
    from calib.train import least_squares_lm

    px = np.asarray(px, float).reshape(-1, 2)
    pts = np.c_[np.asarray(field_cm, float)[:, :2], np.zeros(len(px))]
    if len(px) < N_PARAMS["fisheye"]:
        raise NotEnoughDataError(f"{len(px)} corners are too few for the fisheye lens model")
    start = fit_explicit(px, field_cm, image_size, dist_model="k2",
                         camera_height_cm=camera_height_cm, check_fold=False).camera
    w, h = image_size
    pin = camera_height_cm or None

    def unpack(p):
        rvec, c = p[7:10], p[10:13] if pin is None else np.r_[p[10:12], pin]
        return Camera(w, h, p[0], p[0], p[1], p[2], tuple(p[3:7]), "fisheye",
                      tuple(map(tuple, _rodrigues(rvec))), tuple(c))

    def residual(p):
        try:
            cam = unpack(p)
        except ValueError:
            return np.full(2 * len(px), 1e6)
        r = (cam.project(pts) - px).ravel()
        return np.where(np.isfinite(r), r, 1e6)

    c0 = np.asarray(start.center_cm)
    p0 = np.r_[start.fx_px, start.cx_px, start.cy_px, 0.0, 0.0, 0.0, 0.0, start.rvec,
               c0 if pin is None else c0[:2]]
    p, ss, _ = least_squares_lm(residual, p0, max_iter=300)
    try:
        cam = unpack(p)
    except ValueError:
        raise FitDidNotConvergeError("the fisheye fit left the camera's domain") from None
    rms = math.sqrt(ss / len(px))
    if not math.isfinite(rms) or rms > 50:
        raise FitDidNotConvergeError(f"the fisheye fit did not converge (rms {rms:.1f} px)")
    # theta_d(theta) must increase over the board's angles (else pixels share rays)
    th = np.linspace(0, math.atan(float(np.max(np.hypot(*(cam.rays(px)[:, :2].T /
                                                            cam.rays(px)[:, 2])))) * 1.2), 400)
    k1, k2, k3, k4 = cam.dist
    t2 = th * th
    if np.any(1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4))) <= 0):
        raise FitDidNotConvergeError("the fitted fisheye lens folds over near the board")
    return ExplicitFit(cam, "fisheye", rms, bool(pin), 0.0)


def _rodrigues(rvec) -> np.ndarray:
    from calib.camera import rodrigues_to_matrix

    return rodrigues_to_matrix(rvec)
