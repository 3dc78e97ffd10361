"""Stereo back-projection by the four methods of 000_c2ca2155d1e19cc4.txt on its simulated
two-camera set-up, and the bench that puts our errors beside its Table 1 and the noise floor.

Methods: I the 11-parameter DLT per camera and linear triangulation; II a direct network from
(i1, j1, i2, j2) to (x, y, z); III method I plus a network trained on its 3D error; IV one network
per camera from distorted to ideal image points before method I. The corrections of III and IV
are gated by cross-validation: they are kept only when they beat method I on held-out
(interior) calibration points by more than one standard error, so that they cannot fit the
noise; the networks of the folds, averaged, are the correction.

Readings of the garbled OCR (also in READINGS, which the bench prints):
- image 512 x 480 pixels (OCR "5120x4800"), pixel 11.25 um along i by 15.00 um along j, optical
  centre (i, j) = (250, 230) px, i along the camera's x axis;
- z-y-x Euler angles (a, b, c): camera-to-world rotation Rz(a) Ry(b) Rx(c) of a camera looking
  along its own -z axis (so (180, 0, +-5) looks down, tilted 5 degrees about x);
- calibration on z = 0 and z = 100 mm (OCR "FO and 100"), test on z = 50 mm (OCR "A 0");
  each plane a 6 x 5 grid over the part of the field both cameras see (60 + 30 points);
- equations 5a/5b are Weng's: di = s1 r^2 + 3 d1 i'^2 + d1 j'^2 + 2 d2 i'j' + k i' r^2,
  dj = s2 r^2 + 2 d1 i'j' + d2 i'^2 + 3 d2 j'^2 + k j' r^2, with (i', j') the ideal image point
  in sensor millimetres from the optical centre, and distorted = ideal + (di, dj);
- noise: Gaussian of variance q^2 / 12 per axis, q = 1/5 pixel for "1/5 sub-pixel accuracy"
  (types I and II) and q = 1 pixel for plain quantisation (type III).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from calib.errors import NotEnoughDataError
from calib.train import MLP, nguyen_widrow, train_backprop, train_lm

log = logging.getLogger(__name__)

PAPER = "000_c2ca2155d1e19cc4.txt"
DATA_TYPES = ("I", "II", "III")
# Table 1 of the paper: mean 3D error (mm) on data types I, II, III.
PAPER_TABLE1_MM = {
    "I": (1.52186, 1.81813, 5.32947),
    "II": (7.08586, 12.31885, 15.15561),
    "III": (0.88862, 0.90571, 4.42610),
    "IV": (0.79186, 0.95434, 4.24230),
}

READINGS = {
    "image size": "512 x 480 px (OCR '5120x4800'; 5120 x 4800 would not fit a 1999 camera and "
                  "the optical centre (250, 230) sits near the middle of 512 x 480)",
    "pixel size": "11.25 um along i (512 px, 5.76 mm) by 15.00 um along j (480 px, 7.20 mm) "
                  "(OCR '11.25x15.OOpm')",
    "optical centre": "(i, j) = (250, 230) px",
    "euler angles": "z-y-x: camera-to-world Rz(a) Ry(b) Rx(c), the camera looking along its -z "
                    "axis; (180, 0, 5) and (180, 0, -5) degrees look down, tilted +-5 degrees "
                    "about x (OCR '(180, O\", 5\" )')",
    "camera positions": "(500, 260, 1000) and (550, 300, 1000) mm (OCR '1OOO')",
    "planes": "calibration on z = 0 and z = 100 mm (OCR 'FO and 100'), test on z = 50 mm "
              "(OCR 'A 0')",
    "point grids": "not given: a 6 x 5 grid per plane over x 390..660 mm, y 190..390 mm (both "
                   "cameras see it at every depth): 60 calibration and 30 test points, the "
                   "test grid at the same (x, y) as the calibration grids",
    "distortion": "Weng's model (eq. 5a, 5b) on the ideal image point in sensor mm from the "
                  "optical centre; distorted = ideal + offset; at the image corners 2 to 4 px",
    "type I": "k = 0.0003, s1 = s2 = d1 = d2 = 0, noise of 1/5-pixel quantisation",
    "type II": "k = 0.0003, s1 = 0.0002, s2 = 0.0005, d1 = 0.0002, d2 = 0.0001 (OCR 'H.0003', "
               "'~=0.0005' read as k and s2), noise of 1/5-pixel quantisation",
    "type III": "k = 0.0003 (OCR 'M.0003'), rest 0, noise of 1-pixel quantisation",
    "noise": "Gaussian, variance q^2/12 per image axis, q = 0.2 px (types I, II) or 1 px (III)",
    "networks": "16 tanh hidden nodes, linear outputs; back-propagation: 30000 batch steps, "
                "learning rate 0.05, momentum 0.9 (the paper gives neither); inputs and "
                "outputs scaled to [-1, 1]; III and IV learn the correction (zero = none)",
    "method IV targets": "the ideal image point is the DLT camera's projection of the known "
                         "3D point (the true ideal point is not observable)",
}


# --- the simulated set-up -----------------------------------------------------------------

@dataclass(frozen=True)
class Distortion:
    """Equations 5a and 5b: radial k, decentering d1, d2, thin prism s1, s2, on the ideal image
    point (i', j') in sensor millimetres from the optical centre."""

    k: float = 0.0
    d1: float = 0.0
    d2: float = 0.0
    s1: float = 0.0
    s2: float = 0.0

    def offset_mm(self, ideal_mm: np.ndarray) -> np.ndarray:
        i, j = ideal_mm[..., 0], ideal_mm[..., 1]
        r2 = i * i + j * j
        di = self.s1 * r2 + 3 * self.d1 * i * i + self.d1 * j * j + 2 * self.d2 * i * j \
            + self.k * i * r2
        dj = self.s2 * r2 + 2 * self.d1 * i * j + self.d2 * i * i + 3 * self.d2 * j * j \
            + self.k * j * r2
        return np.stack([di, dj], axis=-1)

    def apply_mm(self, ideal_mm: np.ndarray) -> np.ndarray:
        ideal_mm = np.asarray(ideal_mm, float)
        return ideal_mm + self.offset_mm(ideal_mm)

    def remove_mm(self, distorted_mm: np.ndarray, steps: int = 60) -> np.ndarray:
        """The ideal point whose distortion is `distorted_mm`: a fixed-point iteration, which
        contracts fast because the offset's slope is below 1e-2 over the sensor."""
        distorted_mm = np.asarray(distorted_mm, float)
        ideal = distorted_mm.copy()
        for _ in range(steps):
            ideal = distorted_mm - self.offset_mm(ideal)
        return ideal

    def scaled(self, factor: float) -> Distortion:
        return Distortion(*(factor * v for v in (self.k, self.d1, self.d2, self.s1, self.s2)))


@dataclass(frozen=True)
class DataType:
    name: str
    distortion: Distortion
    quantum_px: float  # the measurement's quantisation step; noise sigma = quantum / sqrt(12)

    @property
    def noise_px(self) -> float:
        return self.quantum_px / math.sqrt(12.0)


PAPER_DATA = {
    "I": DataType("I", Distortion(k=3e-4), 0.2),
    "II": DataType("II", Distortion(k=3e-4, d1=2e-4, d2=1e-4, s1=2e-4, s2=5e-4), 0.2),
    "III": DataType("III", Distortion(k=3e-4), 1.0),
}


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


@dataclass(frozen=True)
class SimCamera:
    """The paper's camera: a pinhole with sensor pixels of `pixel_mm` and image axes (i, j)
    along the camera's x and y (OpenCV's frame: z forward, y down)."""

    position_mm: tuple[float, float, float]
    euler_zyx_deg: tuple[float, float, float]
    focal_mm: float = 15.0
    pixel_mm: tuple[float, float] = (0.01125, 0.015)
    size_px: tuple[int, int] = (512, 480)
    centre_px: tuple[float, float] = (250.0, 230.0)

    @property
    def rotation(self) -> np.ndarray:
        """World-to-camera rotation (OpenCV frame). The paper's camera looks along its -z: flip
        y and z to get OpenCV's z-forward frame."""
        a, b, c = self.euler_zyx_deg
        cam_to_world = _rot(2, a) @ _rot(1, b) @ _rot(0, c)
        return np.diag([1.0, -1.0, -1.0]) @ cam_to_world.T

    @property
    def projection_matrix(self) -> np.ndarray:
        """The true 3 x 4 matrix from world mm to ideal (undistorted) pixels."""
        k = np.array([[self.focal_mm / self.pixel_mm[0], 0.0, self.centre_px[0]],
                      [0.0, self.focal_mm / self.pixel_mm[1], self.centre_px[1]],
                      [0.0, 0.0, 1.0]])
        r = self.rotation
        return k @ np.c_[r, -r @ np.asarray(self.position_mm, float)]

    def sensor_mm(self, px: np.ndarray) -> np.ndarray:
        return (np.asarray(px, float) - self.centre_px) * self.pixel_mm

    def pixels(self, sensor_mm: np.ndarray) -> np.ndarray:
        return np.asarray(sensor_mm, float) / self.pixel_mm + self.centre_px

    def observe_px(self, points_mm: np.ndarray, distortion: Distortion) -> np.ndarray:
        """Distorted image points (px) of world points, without noise."""
        ideal = project_px(self.projection_matrix, points_mm)
        return self.pixels(distortion.apply_mm(self.sensor_mm(ideal)))

    def undistort_px(self, px: np.ndarray, distortion: Distortion) -> np.ndarray:
        return self.pixels(distortion.remove_mm(self.sensor_mm(px)))

    def in_image(self, px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        px = np.asarray(px, float)
        w, h = self.size_px
        return ((px[:, 0] >= margin_px) & (px[:, 0] <= w - 1 - margin_px)
                & (px[:, 1] >= margin_px) & (px[:, 1] <= h - 1 - margin_px))


PAPER_CAMERAS = (SimCamera((500.0, 260.0, 1000.0), (180.0, 0.0, 5.0)),
                 SimCamera((550.0, 300.0, 1000.0), (180.0, 0.0, -5.0)))
GRID_X_MM = (390.0, 660.0)
GRID_Y_MM = (190.0, 390.0)
CALIB_Z_MM = (0.0, 100.0)
TEST_Z_MM = 50.0


def paper_points(grid: tuple[int, int] = (6, 5)) -> tuple[np.ndarray, np.ndarray]:
    """Calibration points (a grid on each of z = 0 and 100 mm) and test points (the same grid
    on z = 50 mm, half-way between the calibration planes)."""
    nx, ny = grid
    if nx < 2 or ny < 2:
        raise ValueError(f"a grid needs at least 2 x 2 points, got {grid}")
    xs = np.linspace(*GRID_X_MM, nx)
    ys = np.linspace(*GRID_Y_MM, ny)
    gx, gy = np.meshgrid(xs, ys)
    plane = np.c_[gx.ravel(), gy.ravel()]
    calib = np.concatenate([np.c_[plane, np.full(len(plane), z)] for z in CALIB_Z_MM])
    test = np.c_[plane, np.full(len(plane), TEST_Z_MM)]
    return calib, test


@dataclass
class StereoData:
    """One simulated experiment: image points (px) in both cameras, shape (2, N, 2)."""

    data_type: str
    calib_mm: np.ndarray
    calib_px: np.ndarray
    test_mm: np.ndarray
    test_px: np.ndarray
    floor_mm: np.ndarray  # the test points located by the true cameras from the same images


def simulate(data_type: str | DataType, seed: int, *, double_distortion: bool = False,
             grid: tuple[int, int] = (6, 5),
             cameras: tuple[SimCamera, SimCamera] = PAPER_CAMERAS) -> StereoData:
    """The paper's data of one type (a name of PAPER_DATA, or any DataType) with noise drawn
    from `seed`. The same seed gives the same standard-normal draws for every type (only
    their scale differs), so the types compare on common noise."""
    if isinstance(data_type, DataType):
        dt = data_type
    elif data_type in PAPER_DATA:
        dt = PAPER_DATA[data_type]
    else:
        raise ValueError(f"unknown data type {data_type!r}; known: {', '.join(PAPER_DATA)}")
    dist = dt.distortion.scaled(2.0) if double_distortion else dt.distortion
    calib, test = paper_points(grid)
    rng = np.random.default_rng([seed, 8])  # 8: this bench's stream, apart from others' seeds
    noise = rng.standard_normal((2, len(calib) + len(test), 2)) * dt.noise_px
    pts = np.concatenate([calib, test])
    obs = np.stack([cam.observe_px(pts, dist) for cam in cameras]) + noise
    for cam, o in zip(cameras, obs, strict=True):
        if not cam.in_image(o).all():
            raise ValueError("a simulated point falls outside an image: grid too large")
    n = len(calib)
    ideal = [cam.undistort_px(o[n:], dist) for cam, o in zip(cameras, obs, strict=True)]
    floor = triangulate_mm(cameras[0].projection_matrix, cameras[1].projection_matrix, *ideal)
    return StereoData(dt.name, calib, obs[:, :n], test, obs[:, n:], floor)


# --- method I: DLT and linear triangulation -----------------------------------------------

def _similarity(x: np.ndarray) -> np.ndarray:
    """Hartley's normalisation: centroid to the origin, mean distance sqrt(dim)."""
    d = x.shape[1]
    c = x.mean(axis=0)
    s = math.sqrt(d) / max(float(np.mean(np.linalg.norm(x - c, axis=1))), 1e-300)
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * c
    return t


def dlt_calibrate(points_mm: np.ndarray, image_px: np.ndarray) -> np.ndarray:
    """The 11-parameter direct linear transform: the 3 x 4 projection matrix (up to scale,
    11 degrees of freedom) that best fits the points in the algebraic sense, on Hartley-
    normalised coordinates. Scaled so that its third row gives the depth in mm."""
    x = np.asarray(points_mm, float).reshape(-1, 3)
    u = np.asarray(image_px, float).reshape(-1, 2)
    if len(x) != len(u):
        raise ValueError(f"{len(x)} world points but {len(u)} image points")
    if len(x) < 6:
        raise NotEnoughDataError(f"the DLT needs at least 6 points, got {len(x)}")
    if np.linalg.matrix_rank(x - x.mean(axis=0), tol=1e-9 * max(np.ptp(x), 1.0)) < 3:
        raise NotEnoughDataError("the DLT needs non-coplanar calibration points")
    t3, t2 = _similarity(x), _similarity(u)
    xh = np.c_[x, np.ones(len(x))] @ t3.T
    uh = np.c_[u, np.ones(len(u))] @ t2.T
    a = np.zeros((2 * len(x), 12))
    a[0::2, 0:4] = xh
    a[0::2, 8:12] = -uh[:, :1] * xh
    a[1::2, 4:8] = xh
    a[1::2, 8:12] = -uh[:, 1:2] * xh
    p = np.linalg.svd(a)[2][-1].reshape(3, 4)
    p = np.linalg.solve(t2, p) @ t3
    p /= np.linalg.norm(p[2, :3])
    if np.median(np.c_[x, np.ones(len(x))] @ p[2]) < 0:
        p = -p
    return p


def project_px(p: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    xh = np.c_[np.asarray(points_mm, float).reshape(-1, 3), np.ones(len(points_mm))] @ p.T
    return xh[:, :2] / xh[:, 2:]


def triangulate_mm(p1: np.ndarray, p2: np.ndarray, px1: np.ndarray, px2: np.ndarray
                   ) -> np.ndarray:
    """Linear triangulation: the least-squares (x, y, z) of the four equations
    u p3.X = p1.X, v p3.X = p2.X of the two cameras, each row scaled to unit norm."""
    px1, px2 = np.asarray(px1, float).reshape(-1, 2), np.asarray(px2, float).reshape(-1, 2)
    rows = []
    for p, px in ((p1, px1), (p2, px2)):
        rows.append(px[:, :1] * p[2] - p[0])
        rows.append(px[:, 1:] * p[2] - p[1])
    a = np.stack(rows, axis=1)  # (N, 4, 4)
    a /= np.linalg.norm(a[:, :, :3], axis=2, keepdims=True)
    with threadpool_limits(limits=1, user_api="blas"):
        return (np.linalg.pinv(a[:, :, :3]) @ -a[:, :, 3:])[:, :, 0]


@dataclass
class LinearStereo:
    """Method I: the two DLT cameras."""

    p1: np.ndarray
    p2: np.ndarray

    def locate_mm(self, px: np.ndarray) -> np.ndarray:
        return triangulate_mm(self.p1, self.p2, px[0], px[1])


def calibrate_linear(points_mm: np.ndarray, px: np.ndarray) -> LinearStereo:
    """Method I from calibration points and their images `px` (2, N, 2)."""
    return LinearStereo(dlt_calibrate(points_mm, px[0]), dlt_calibrate(points_mm, px[1]))


# --- networks -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Scale:
    """An affine map of each column to [-1, 1] over the calibration data."""

    centre: np.ndarray
    half: np.ndarray

    @classmethod
    def of(cls, x: np.ndarray) -> Scale:
        lo, hi = x.min(axis=0), x.max(axis=0)
        return cls((lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-12 * np.maximum(np.abs(hi), 1)))

    @classmethod
    def symmetric(cls, x: np.ndarray) -> Scale:
        """Zero stays zero: for corrections, where 'no correction' must be the origin."""
        return cls(np.zeros(x.shape[1]), np.maximum(np.abs(x).max(axis=0), 1e-12))

    def to(self, x: np.ndarray) -> np.ndarray:
        return (x - self.centre) / self.half

    def back(self, u: np.ndarray) -> np.ndarray:
        return u * self.half + self.centre


@dataclass(frozen=True)
class Trainer:
    """How a network is trained: `kind` "lm" (Levenberg-Marquardt, regularised by `reg`,
    "bayes" as MATLAB's trainbr) or "bp" (the paper's back-propagation, a fixed step count)."""

    kind: str = "lm"
    hidden: int = 16
    reg: float | str = "bayes"
    lm_iterations: int = 100
    bp_iterations: int = 30000
    learning_rate: float = 0.05
    momentum: float = 0.9
    # Cross-validation folds of the gated corrections (each fold trains one network of the
    # committee); 0 = 5 for LM, 2 for back-propagation, whose 30000 steps cost ~0.8 s a
    # network (and whose verdicts and test errors hardly differ between 2 and 3 folds).
    folds: int = 0

    @property
    def n_folds(self) -> int:
        return self.folds or (2 if self.kind == "bp" else 5)

    def __post_init__(self) -> None:
        if self.kind not in ("lm", "bp"):
            raise ValueError(f"trainer kind must be 'lm' or 'bp', got {self.kind!r}")
        if self.hidden < 1:
            raise ValueError(f"hidden size must be positive, got {self.hidden}")
        if self.folds == 1 or self.folds < 0:
            raise ValueError(f"folds must be 0 (the default) or at least 2, got {self.folds}")

    @property
    def label(self) -> str:
        if self.kind == "bp":
            return f"BP {self.bp_iterations}"
        return "LM" + (f"-{self.reg}" if isinstance(self.reg, str) else
                       f" reg {self.reg:g}" if self.reg else "")

    def train(self, x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> MLP:
        net = nguyen_widrow((x.shape[1], self.hidden, y.shape[1]), rng)
        if self.kind == "bp":
            return train_backprop(net, x, y, iterations=self.bp_iterations,
                                  learning_rate=self.learning_rate, momentum=self.momentum).net
        return train_lm(net, x, y, max_iter=self.lm_iterations, reg=self.reg).net


@dataclass
class Gate:
    """The cross-validation verdict on a correction: mean held-out 3D errors (mm) of method I
    and of the corrected method on the calibration points, and the standard error of their
    paired difference."""

    accepted: bool
    cv_linear_mm: float
    cv_corrected_mm: float
    se_mm: float

    def to_dict(self) -> dict:
        return {"accepted": bool(self.accepted), "cv_linear_mm": round(self.cv_linear_mm, 5),
                "cv_corrected_mm": round(self.cv_corrected_mm, 5), "se_mm": round(self.se_mm, 5)}


def _gate(err_linear: np.ndarray, err_corrected: np.ndarray) -> Gate:
    d = err_linear - err_corrected
    se = float(np.std(d, ddof=1) / math.sqrt(len(d)))
    gain = float(np.mean(d))
    return Gate(gain > se and gain > 0, float(np.mean(err_linear)),
                float(np.mean(err_corrected)), se)


def _interior(points_mm: np.ndarray) -> np.ndarray:
    """Points inside the grid of their depth plane: not on the (x, y) bounding box of the
    points that share their z. A point alone on its plane is not interior."""
    inner = np.zeros(len(points_mm), bool)
    z = np.round(points_mm[:, 2], 6)
    for zv in np.unique(z):
        on = z == zv
        xy = points_mm[on, :2]
        edge = ((xy == xy.min(axis=0)) | (xy == xy.max(axis=0))).any(axis=1)
        inner[np.flatnonzero(on)[~edge]] = True
    return inner


def _folds(points_mm: np.ndarray, k: int, rng: np.random.Generator) -> list[np.ndarray]:
    """k disjoint sets of held-out points, drawn from the interior of the calibration planes
    only: the test points lie inside the calibrated volume, and a verdict on extrapolating
    to the grid's rim would judge the wrong thing (networks are worst there)."""
    pool = np.flatnonzero(_interior(points_mm))
    if len(pool) < 2 * k:
        pool = np.arange(len(points_mm))
    if k < 2 or len(pool) < 2 * k:
        raise NotEnoughDataError(f"{len(pool)} calibration points cannot make {k} folds")
    perm = rng.permutation(pool)
    return [np.sort(perm[i::k]) for i in range(k)]


def _committee(x: np.ndarray, y: np.ndarray, folds: list[np.ndarray], trainer: Trainer,
               rng: np.random.Generator) -> tuple[list[MLP], np.ndarray]:
    """One network per fold, trained without it: the networks and their held-out outputs.
    Their mean is the final model (a cross-validation committee), so cross-validation costs
    no extra training and the average tames the variance of each."""
    nets, held_out = [], np.full_like(y, np.nan)
    for f in folds:
        train = np.ones(len(x), bool)
        train[f] = False
        net = trainer.train(x[train], y[train], rng)
        nets.append(net)
        held_out[f] = net(x[f])
    return nets, held_out


def _mean_net(nets: list[MLP], x: np.ndarray) -> np.ndarray:
    return np.mean([net(x) for net in nets], axis=0)


def _image_inputs(px: np.ndarray) -> np.ndarray:
    """(2, N, 2) image points as (N, 4) rows (i1, j1, i2, j2)."""
    return np.concatenate([px[0], px[1]], axis=1)


@dataclass
class DirectStereo:
    """Method II: one network from (i1, j1, i2, j2) to (x, y, z)."""

    net: MLP
    x_scale: Scale
    y_scale: Scale

    def locate_mm(self, px: np.ndarray) -> np.ndarray:
        return self.y_scale.back(self.net(self.x_scale.to(_image_inputs(px))))


def fit_direct(points_mm: np.ndarray, px: np.ndarray, trainer: Trainer, seed: int = 0
               ) -> DirectStereo:
    """Method II from calibration points and their images `px` (2, N, 2)."""
    x = _image_inputs(px)
    xs, ys = Scale.of(x), Scale.of(points_mm)
    net = trainer.train(xs.to(x), ys.to(points_mm), np.random.default_rng([seed, 2]))
    return DirectStereo(net, xs, ys)


@dataclass
class ErrorCorrectedStereo:
    """Method III: method I plus a committee of networks that predict its 3D error from the
    four image coordinates; `gated` False applies the correction whatever the gate said."""

    linear: LinearStereo
    nets: list[MLP]
    x_scale: Scale
    e_scale: Scale
    gate: Gate

    def locate_mm(self, px: np.ndarray, gated: bool = True) -> np.ndarray:
        p = self.linear.locate_mm(px)
        if gated and not self.gate.accepted:
            return p
        return p + self.e_scale.back(_mean_net(self.nets, self.x_scale.to(_image_inputs(px))))


def fit_error_corrected(points_mm: np.ndarray, px: np.ndarray, trainer: Trainer, *,
                        folds: int | None = None, seed: int = 0,
                        linear: LinearStereo | None = None) -> ErrorCorrectedStereo:
    """Method III: the networks learn method I's 3D error at the calibration points (`linear`,
    if given, must be method I fitted to these same points)."""
    linear = linear or calibrate_linear(points_mm, px)
    rng = np.random.default_rng([seed, 3])
    x = _image_inputs(px)
    e = points_mm - linear.locate_mm(px)
    xs, es = Scale.of(x), Scale.symmetric(e)
    fold_idx = _folds(points_mm, folds or trainer.n_folds, rng)
    nets, held = _committee(xs.to(x), es.to(e), fold_idx, trainer, rng)
    out = np.concatenate(fold_idx)
    corrected = linear.locate_mm(px[:, out]) + es.back(held[out])
    gate = _gate(np.linalg.norm(e[out], axis=1),
                 np.linalg.norm(corrected - points_mm[out], axis=1))
    return ErrorCorrectedStereo(linear, nets, xs, es, gate)


@dataclass
class ImageCorrectedStereo:
    """Method IV: per camera, a committee of networks from the distorted image point to its
    ideal one (the DLT camera's image), then method I's triangulation."""

    linear: LinearStereo
    nets: tuple[list[MLP], list[MLP]]
    x_scales: tuple[Scale, Scale]
    d_scales: tuple[Scale, Scale]
    gate: Gate

    def ideal_px(self, px: np.ndarray) -> np.ndarray:
        return np.stack([px[c] + self.d_scales[c].back(
            _mean_net(self.nets[c], self.x_scales[c].to(px[c]))) for c in (0, 1)])

    def locate_mm(self, px: np.ndarray, gated: bool = True) -> np.ndarray:
        if gated and not self.gate.accepted:
            return self.linear.locate_mm(px)
        return self.linear.locate_mm(self.ideal_px(px))


def fit_image_corrected(points_mm: np.ndarray, px: np.ndarray, trainer: Trainer, *,
                        folds: int | None = None, seed: int = 0,
                        linear: LinearStereo | None = None) -> ImageCorrectedStereo:
    """Method IV: each camera's networks learn, from the observed image point, the shift to
    the DLT camera's projection of the known 3D point; in the DLT's own terms that is the
    ideal image (whatever distortion the DLT absorbed, the networks need not undo)."""
    linear = linear or calibrate_linear(points_mm, px)
    rng = np.random.default_rng([seed, 4])
    fold_idx = _folds(points_mm, folds or trainer.n_folds, rng)
    out = np.concatenate(fold_idx)
    nets, xss, dss, held = [], [], [], []
    for c, p in enumerate((linear.p1, linear.p2)):
        d = project_px(p, points_mm) - px[c]
        xs, ds = Scale.of(px[c]), Scale.symmetric(d)
        n, h = _committee(xs.to(px[c]), ds.to(d), fold_idx, trainer, rng)
        nets.append(n)
        xss.append(xs)
        dss.append(ds)
        held.append(px[c, out] + ds.back(h[out]))
    err_lin = np.linalg.norm(linear.locate_mm(px[:, out]) - points_mm[out], axis=1)
    err_cor = np.linalg.norm(linear.locate_mm(np.stack(held)) - points_mm[out], axis=1)
    return ImageCorrectedStereo(linear, (nets[0], nets[1]), (xss[0], xss[1]),
                                (dss[0], dss[1]), _gate(err_lin, err_cor))


# --- the bench ----------------------------------------------------------------------------

TRAINERS = ("lm", "bp")


def _rows(trainers: dict[str, Trainer]) -> list[tuple[str, str, str | None]]:
    """(key, label, Table 1 row) of every line of the table, in order."""
    rows = [("I", "I   linear (DLT + triangulation)", "I")]
    for meth, what in (("II", "direct net"), ("III", "linear + error net"),
                       ("IV", "image nets + linear")):
        rows += [(f"{meth}-{k}", f"{meth:3s} {what}, {t.label}", meth)
                 for k, t in trainers.items()]
    for meth in ("III", "IV"):
        rows += [(f"{meth}-{k}-raw", f"{meth:3s} {t.label}, no gate", None)
                 for k, t in trainers.items()]
    return rows + [("floor", "noise floor (true cameras)", None)]


def _mean_err(pred: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(pred - truth, axis=1)))


def _one_case(d: StereoData, trs: dict[str, Trainer], seed: int
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Every method on one simulated experiment: the located test points per row key, and
    the gate's verdict per gated row."""
    lin = calibrate_linear(d.calib_mm, d.calib_px)
    res = {"I": lin.locate_mm(d.test_px), "floor": d.floor_mm}
    verdicts = {}
    for tag, tr in trs.items():
        res[f"II-{tag}"] = fit_direct(d.calib_mm, d.calib_px, tr, seed).locate_mm(d.test_px)
        for meth, fit in (("III", fit_error_corrected), ("IV", fit_image_corrected)):
            m = fit(d.calib_mm, d.calib_px, tr, seed=seed, linear=lin)
            res[f"{meth}-{tag}"] = m.locate_mm(d.test_px)
            res[f"{meth}-{tag}-raw"] = m.locate_mm(d.test_px, gated=False)
            verdicts[f"{meth}-{tag}"] = m.gate.to_dict()
    return res, verdicts


def run_stereo_bench(seeds: int | Sequence[int] = 5, double_distortion: bool = False,
                     progress: Callable[[str], None] | None = None, *,
                     grid: tuple[int, int] = (6, 5), hidden: int = 16,
                     bp_iterations: int = 30000, lm_iterations: int = 100,
                     reg: float | str = "bayes", folds: int = 0,
                     trainers: Sequence[str] = TRAINERS) -> dict:
    """Every method on every data type over `seeds` (a count, or the seeds themselves), with
    the noise floor; `trainers` picks Levenberg-Marquardt ("lm") and/or back-propagation
    ("bp"), `folds` 0 their default fold counts. Returns a JSON-serialisable dict, which
    `format_stereo_table` prints."""
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ValueError("need at least one seed")
    unknown = set(trainers) - set(TRAINERS)
    if unknown or not trainers:
        raise ValueError(f"trainers must be among {TRAINERS}, got {tuple(trainers)}")
    t0 = time.perf_counter()
    made = {"lm": Trainer("lm", hidden, reg, lm_iterations=lm_iterations, folds=folds),
            "bp": Trainer("bp", hidden, bp_iterations=bp_iterations, folds=folds)}
    trs = {k.upper(): made[k] for k in TRAINERS if k in trainers}
    layout = _rows(trs)
    errs = {key: {t: [] for t in DATA_TYPES} for key, _, _ in layout}
    gates: dict[str, dict[str, list[dict]]] = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for seed in seed_list:
            for t in DATA_TYPES:
                ts = time.perf_counter()
                d = simulate(t, seed, double_distortion=double_distortion, grid=grid)
                res, verdicts = _one_case(d, trs, seed)
                for key, pred in res.items():
                    errs[key][t].append(_mean_err(pred, d.test_mm))
                for key, g in verdicts.items():
                    gates.setdefault(key, {u: [] for u in DATA_TYPES})[t].append(g)
                msg = (f"seed {seed} type {t}: I {errs['I'][t][-1]:.3f} mm, floor "
                       f"{errs['floor'][t][-1]:.3f} mm ({time.perf_counter() - ts:.1f} s)")
                log.info(msg)
                if progress:
                    progress(msg)
    rows = []
    for key, label, paper_row in layout:
        v = {t: np.asarray(errs[key][t]) for t in DATA_TYPES}
        rows.append({
            "key": key, "label": label,
            "paper_mm": dict(zip(DATA_TYPES, PAPER_TABLE1_MM[paper_row], strict=True))
            if paper_row else None,
            "mean_mm": {t: float(v[t].mean()) for t in DATA_TYPES},
            "std_mm": {t: float(v[t].std(ddof=1)) if len(v[t]) > 1 else 0.0
                       for t in DATA_TYPES},
            "per_seed_mm": {t: [float(e) for e in v[t]] for t in DATA_TYPES},
            "gate": gates.get(key),
            "gate_accepted": {t: sum(g["accepted"] for g in gates[key][t])
                              for t in DATA_TYPES} if key in gates else None,
        })
    return {
        "paper": PAPER, "double_distortion": bool(double_distortion), "seeds": seed_list,
        "data_types": list(DATA_TYPES), "readings": dict(READINGS),
        "setup": {"grid": list(grid), "calibration_points": 2 * grid[0] * grid[1],
                  "test_points": grid[0] * grid[1], "hidden": hidden,
                  "trainers": {k: {"label": tr.label, "folds": tr.n_folds}
                               for k, tr in trs.items()},
                  "noise_px": {t: PAPER_DATA[t].noise_px for t in DATA_TYPES},
                  "distortion_factor": 2.0 if double_distortion else 1.0},
        "rows": rows, "seconds": round(time.perf_counter() - t0, 2),
    }


def best_over_floor(result: dict) -> dict[str, dict[str, float]]:
    """For methods III and IV: the best gated variant's error over the noise floor, per type."""
    rows = {r["key"]: r for r in result["rows"]}
    floor = rows["floor"]["mean_mm"]
    out = {}
    for meth in ("III", "IV"):
        cand = [r for k, r in rows.items() if k.split("-")[0] == meth and not k.endswith("raw")]
        out[meth] = {t: min(r["mean_mm"][t] for r in cand) / floor[t]
                     for t in result["data_types"]}
    return out


def format_stereo_table(result: dict) -> str:
    """The bench's result as a text table beside the paper's Table 1, then the readings."""
    n = len(result["seeds"])
    s = result["setup"]
    dist = "distortion doubled" if result["double_distortion"] else "distortion as in the paper"
    folds = ", ".join(f"{v['label']} {v['folds']}" for v in s["trainers"].values())
    lines = [
        f"calib bench stereo - {result['paper']}, Table 1, {dist}",
        f"mean 3D error (mm) on {s['test_points']} test points (z = {TEST_Z_MM:g} mm) after "
        f"calibration on {s['calibration_points']} (z = 0, 100 mm); mean +- std over {n} "
        f"seed{'s' if n > 1 else ''}; [paper]; {s['hidden']} hidden nodes",
        f"k/{n}: seeds in which the cross-validation gate kept the correction (folds: {folds}); "
        f"{result['seconds']:.0f} s", ""]
    gate_w = len(str(n)) * 2 + 2
    width = 25 + gate_w
    lab_w = max(len(r["label"]) for r in result["rows"]) + 1
    head = f"{'method':{lab_w}s}" + "".join(f" {'type ' + t:^{width}s}"
                                            for t in result["data_types"])
    lines += [head, "-" * len(head)]
    for r in result["rows"]:
        cells = []
        for t in result["data_types"]:
            c = f"{r['mean_mm'][t]:6.3f} +- {r['std_mm'][t]:5.3f}"
            c += f" [{r['paper_mm'][t]:6.3f}]" if r["paper_mm"] else " " * 9
            c += f" {r['gate_accepted'][t]}/{n}" if r["gate_accepted"] else " " * gate_w
            cells.append(f" {c:<{width}s}")
        lines.append(f"{r['label']:{lab_w}s}" + "".join(cells))
    lines.append("")
    rows = {r["key"]: r["mean_mm"] for r in result["rows"]}
    for meth, b in best_over_floor(result).items():
        types = result["data_types"]
        over = " / ".join(f"{b[t]:.3f}" for t in types)
        gain = " / ".join(f"{rows['I'][t] / (b[t] * rows['floor'][t]):.2f}" for t in types)
        lines.append(f"best gated {meth:3s} (types {' / '.join(types)}): {over} x the noise "
                     f"floor; method I / {meth}: {gain}")
    lines += ["", "readings of the paper's garbled or missing parameters:"]
    lines += [f"  {k}: {v}" for k, v in result["readings"].items()]
    return "\n".join(line.rstrip() for line in lines)
