"""Pixel-to-field mappers with one contract (scikit-image's transforms are the model):

    m = Kind.from_estimate(px, field_cm, image_size=..., ...)   # fitted, or a CalibError
    m(px, z_cm=0.0) -> field_cm (N, 2)                          # z_cm: the point's height
    m.residuals(px, field_cm) -> (N,) cm

- `HomographyMapper`: the linear method.
- `MLPMapper`: the network of 001_affa00cbb594a16f.txt (default 2-4-25-2), tanh hidden layers,
  linear output, trained by Levenberg-Marquardt from seeded Nguyen-Widrow restarts.
- `HybridMapper`: a fitted lens-and-pose model (physics first) followed by the same network on
  what is left (method III of 000_c2ca2155d1e19cc4.txt), the network switched on only where
  cross-validation shows that it helps. The service's default.

Every mapper knows the camera's optical centre over the field, so a point seen at height z (a
robot's top, the ball's centre) is brought down to the field along its ray.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from calib.camera import Camera
from calib.errors import CalibError, FitDidNotConvergeError, NotEnoughDataError
from calib.explicit import DIST_MODELS, N_PARAMS, ExplicitFit, fit_explicit
from calib.train import MLP, fit_mlp

log = logging.getLogger(__name__)

KINDS = ("homography", "mlp", "hybrid")


def parallax(plane_cm: np.ndarray, centre_cm: np.ndarray, z_cm) -> np.ndarray:
    """Field points seen on the plane z = 0 moved to where a point at height z_cm that the
    same rays pass through stands: along the ray towards the camera's centre."""
    c = np.asarray(centre_cm, float)
    z = np.asarray(z_cm, float)
    if z.ndim:
        z = z.reshape(-1, 1)
    return c[:2] + (plane_cm - c[:2]) * (1.0 - z / c[2])


@dataclass
class FitData:
    """Correspondences with the bookkeeping the fits need: which points are on the outer
    ring (always trained on: the fit extrapolates badly without them) and which interior
    ones may be held out."""

    px: np.ndarray
    field_cm: np.ndarray
    image_size: tuple[int, int]
    ring: np.ndarray
    board: str = ""

    @classmethod
    def make(cls, px, field_cm, image_size, ring=None, board: str = "") -> FitData:
        px = np.asarray(px, float).reshape(-1, 2)
        fc = np.asarray(field_cm, float)
        fc = fc[:, :2] if fc.shape[1] >= 2 else fc
        if len(px) != len(fc):
            raise ValueError(f"{len(px)} pixel points but {len(fc)} field points")
        if len(px) < 4:
            raise NotEnoughDataError(f"{len(px)} correspondences; at least 4 are needed")
        if not (np.isfinite(px).all() and np.isfinite(fc).all()):
            raise ValueError("correspondences contain NaN or infinite values")
        if ring is None:
            hull = cv2.convexHull(fc.astype(np.float32), returnPoints=False).ravel()
            ring = np.zeros(len(px), bool)
            ring[hull] = True
            # points on the hull's edges, not only its vertices
            h = fc[hull]
            for a, b in zip(h, np.roll(h, -1, axis=0), strict=True):
                d = b - a
                n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-12)
                ring |= np.abs((fc - a) @ n) < 1e-6 * max(np.ptp(fc), 1.0)
        return cls(px, fc, tuple(int(v) for v in image_size), np.asarray(ring, bool), board)

    def folds(self, k: int, seed: int) -> list[np.ndarray]:
        """k disjoint masks over the interior points (the ring is never held out)."""
        interior = np.flatnonzero(~self.ring)
        if len(interior) < k:
            raise NotEnoughDataError(f"{len(interior)} interior points cannot make {k} folds")
        perm = np.random.default_rng(seed).permutation(interior)
        masks = []
        for i in range(k):
            m = np.zeros(len(self.px), bool)
            m[perm[i::k]] = True
            masks.append(m)
        return masks


class Normaliser:
    """Affine maps of pixels and field points to about [-1, 1], baked into every export."""

    def __init__(self, px_centre, px_scale, field_centre, field_scale) -> None:
        self.px_centre = np.asarray(px_centre, float)
        self.px_scale = float(px_scale)
        self.field_centre = np.asarray(field_centre, float)
        self.field_scale = float(field_scale)

    @classmethod
    def for_data(cls, image_size, field_cm) -> Normaliser:
        w, h = image_size
        lo, hi = field_cm.min(axis=0), field_cm.max(axis=0)
        return cls(((w - 1) / 2, (h - 1) / 2), max(w, h) / 2, (lo + hi) / 2,
                   max(float(np.max(hi - lo)) / 2, 1e-9))

    def px(self, px):
        return (np.asarray(px, float) - self.px_centre) / self.px_scale

    def field(self, f):
        return (np.asarray(f, float) - self.field_centre) / self.field_scale

    def field_back(self, f):
        return np.asarray(f, float) * self.field_scale + self.field_centre

    def to_dict(self) -> dict:
        return {"px_centre": self.px_centre.tolist(), "px_scale": self.px_scale,
                "field_centre": self.field_centre.tolist(), "field_scale": self.field_scale}

    @classmethod
    def from_dict(cls, d) -> Normaliser:
        return cls(d["px_centre"], d["px_scale"], d["field_centre"], d["field_scale"])


def _net_to_dict(net: MLP) -> dict:
    return {"sizes": list(net.sizes), "weights": [w.tolist() for w in net.weights],
            "biases": [b.tolist() for b in net.biases]}


def _net_from_dict(d: dict) -> MLP:
    return MLP(tuple(d["sizes"]), [np.asarray(w, float) for w in d["weights"]],
               [np.asarray(b, float) for b in d["biases"]])


class PlaneMapping:
    """The contract's calls, given `map_plane(px)` (pixels to the plane z = 0) and
    `camera_center_cm`: shared by the in-memory mappers and the ONNX runtime."""

    camera_center_cm: np.ndarray

    def map_plane(self, px: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, px: np.ndarray, z_cm: float | np.ndarray = 0.0) -> np.ndarray:
        plane = self.map_plane(np.asarray(px, float).reshape(-1, 2))
        if np.all(np.asarray(z_cm) == 0):
            return plane
        return parallax(plane, self.camera_center_cm, z_cm)

    def residuals(self, px: np.ndarray, field_cm: np.ndarray) -> np.ndarray:
        f = np.asarray(field_cm, float)
        z = f[:, 2] if f.shape[1] > 2 else 0.0
        return np.linalg.norm(self(px, z) - f[:, :2], axis=1)


@dataclass
class Mapper(PlaneMapping):
    """Base of the mappers. `info` carries the provenance and error figures that go into the
    ONNX metadata."""

    image_size: tuple[int, int]
    camera_center_cm: np.ndarray
    info: dict = field(default_factory=dict)
    kind = "base"

    @property
    def architecture(self) -> str:
        return self.kind

    def to_params(self) -> dict:
        return {"kind": self.kind, "image_size": list(self.image_size),
                "camera_center_cm": np.asarray(self.camera_center_cm).tolist(),
                "info": self.info, **self._params()}

    def _params(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError


# --- the camera centre --------------------------------------------------------------------

def estimate_centre(data: FitData, camera_height_cm: float | None) -> tuple[np.ndarray, dict]:
    """The optical centre over the field from an explicit fit, with a note on its certainty.
    Without a measured height the single view's estimate is weak, and the note says so."""
    last: Exception | None = None
    for dm in ("k3", "k2"):
        try:
            fit = fit_explicit(data.px, data.field_cm, data.image_size, dist_model=dm,
                               camera_height_cm=camera_height_cm)
        except CalibError as e:
            last = e
            continue
        note = {"camera_height_source": "measured" if camera_height_cm else "estimated"}
        if not camera_height_cm:
            note.update(_height_note(fit))
        return np.asarray(fit.camera.center_cm, float), note
    raise FitDidNotConvergeError(f"no camera centre could be fitted: {last}")


def _height_note(fit: ExplicitFit) -> dict:
    """Metadata and a loud warning for a camera height estimated from the capture."""
    h, sigma = fit.camera.center_cm[2], fit.height_sigma_cm
    if math.isfinite(sigma):
        log.warning("camera height estimated from the capture: %.1f cm +- %.1f cm (one sigma); "
                    "give the measured camera_height_cm for a reliable parallax correction",
                    h, sigma)
        return {"camera_height_sigma_cm": round(sigma, 2)}
    log.warning("the capture does not determine the camera height (a flat board seen from "
                "straight above fits %.0f cm as well as half or twice that): the parallax "
                "correction of robot tops and the ball is unreliable; give the measured "
                "camera_height_cm", h)
    return {"camera_height_sigma_cm": None, "camera_height_source": "undetermined"}


def cv_errors(data: FitData, fit_fn, folds: list[np.ndarray]) -> np.ndarray:
    """Per-point held-out errors (cm) of `fit_fn(train_mask) -> callable px -> field`, each
    interior point predicted by the fit that did not see it. NaN for ring points."""
    err = np.full(len(data.px), np.nan)
    for m in folds:
        predict = fit_fn(~m)
        err[m] = np.linalg.norm(predict(data.px[m]) - data.field_cm[m], axis=1)
    return err


# --- homography ---------------------------------------------------------------------------

def _fit_homography(px: np.ndarray, field_xy: np.ndarray) -> np.ndarray:
    h, _ = cv2.findHomography(px.astype(np.float64), field_xy.astype(np.float64), 0)
    if h is None or not np.isfinite(h).all() or abs(h[2, 2]) < 1e-12:
        raise NotEnoughDataError("the points do not determine a homography (degenerate)")
    return h / h[2, 2]


def _apply_homography(h: np.ndarray, px: np.ndarray) -> np.ndarray:
    q = np.c_[px, np.ones(len(px))] @ h.T
    return q[:, :2] / q[:, 2:3]


@dataclass
class HomographyMapper(Mapper):
    H: np.ndarray = None  # pixel -> field (cm) on the plane z = 0
    kind = "homography"

    @classmethod
    def from_estimate(cls, px, field_cm, *, image_size, camera_height_cm=None, ring=None,
                      board: str = "", folds: int = 5, seed: int = 0, **_) -> HomographyMapper:
        t0 = time.perf_counter()
        data = FitData.make(px, field_cm, image_size, ring, board)
        h = _fit_homography(data.px, data.field_cm)
        centre, note = estimate_centre(data, camera_height_cm)
        def fold_fit(mask):
            hh = _fit_homography(data.px[mask], data.field_cm[mask])
            return lambda q: _apply_homography(hh, q)

        err = cv_errors(data, fold_fit, data.folds(folds, seed))
        m = cls(data.image_size, centre, {}, h)
        m.info = _info(m, data, err, t0, note)
        return m

    def map_plane(self, px):
        return _apply_homography(self.H, np.asarray(px, float).reshape(-1, 2))

    def _params(self):
        return {"H": self.H.tolist()}

    @classmethod
    def from_params(cls, d):
        return cls(tuple(d["image_size"]), np.asarray(d["camera_center_cm"]), d.get("info", {}),
                   np.asarray(d["H"], float))


# --- the plain network --------------------------------------------------------------------

@dataclass
class MLPMapper(Mapper):
    net: MLP = None
    norm: Normaliser = None
    kind = "mlp"

    @property
    def architecture(self) -> str:
        return self.net.architecture

    @classmethod
    def from_estimate(cls, px, field_cm, *, image_size, hidden=(4, 25), camera_height_cm=None,
                      ring=None, board: str = "", restarts: int = 3, seed: int = 0,
                      holdout: float = 0.2, reg: float | str = "auto", max_iter: int = 400,
                      max_seconds: float = 60.0, **_) -> MLPMapper:
        """Restarts from seeded Nguyen-Widrow weights, each stopped early on held-out interior
        points; the best on those points is kept. `reg="auto"` turns on Bayesian
        regularisation when the points are too few for the weights (fewer than two targets
        per weight): an under-determined network otherwise wanders between the corners."""
        t0 = time.perf_counter()
        data = FitData.make(px, field_cm, image_size, ring, board)
        norm = Normaliser.for_data(data.image_size, data.field_cm)
        sizes = (2, *hidden, 2)
        n_w = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        if reg == "auto":
            reg = "bayes" if 2 * len(data.px) < 2 * n_w else 0.0
        interior = np.flatnonzero(~data.ring)
        n_hold = int(round(holdout * len(interior)))
        val = np.zeros(len(data.px), bool)
        if n_hold >= 3:
            val[np.random.default_rng(seed).choice(interior, n_hold, replace=False)] = True
        res = fit_mlp(norm.px(data.px), norm.field(data.field_cm), tuple(hidden),
                      restarts=restarts, seed=seed, val_mask=val if val.any() else None,
                      reg=reg, max_iter=max_iter, max_seconds=max_seconds)
        centre, note = estimate_centre(data, camera_height_cm)
        m = cls(data.image_size, centre, {}, res.net, norm)
        err = np.full(len(data.px), np.nan)
        if val.any():
            err[val] = np.linalg.norm(m.map_plane(data.px[val]) - data.field_cm[val], axis=1)
        note.update({"regularisation": str(reg), "lm_iterations": res.iterations,
                     "lm_stop": res.stop})
        m.info = _info(m, data, err, t0, note, train_mask=~val)
        return m

    def map_plane(self, px):
        return self.norm.field_back(self.net(self.norm.px(np.asarray(px, float).reshape(-1, 2))))

    def _params(self):
        return {"net": _net_to_dict(self.net), "norm": self.norm.to_dict()}

    @classmethod
    def from_params(cls, d):
        return cls(tuple(d["image_size"]), np.asarray(d["camera_center_cm"]), d.get("info", {}),
                   _net_from_dict(d["net"]), Normaliser.from_dict(d["norm"]))


# --- physics plus network -----------------------------------------------------------------

@dataclass
class HybridMapper(Mapper):
    camera: Camera = None  # the fitted lens and pose: the physical first stage
    net: MLP | None = None  # the residual network, or None where it did not help
    norm: Normaliser = None
    residual_scale_cm: float = 1.0
    kind = "hybrid"

    @property
    def architecture(self) -> str:
        dm = self.info.get("dist_model", "k3")
        return f"camera[{dm}]" + (f"+mlp[{self.net.architecture}]" if self.net else "")

    @classmethod
    def from_estimate(cls, px, field_cm, *, image_size, hidden=(4, 25), camera_height_cm=None,
                      ring=None, board: str = "", folds: int = 5, seed: int = 0,
                      restarts: int = 2, dist_models=DIST_MODELS, residual: str = "auto",
                      max_iter: int = 200, physical_only: bool = False, **_) -> HybridMapper:
        """Choose the lens model and whether the residual network helps by cross-validation on
        the interior corners (the outer ring always trains): the simpler choice wins unless
        the more complex one is better by more than one standard error. `residual` = "auto",
        "on" or "off"; `physical_only` skips the network entirely (a fast first model)."""
        t0 = time.perf_counter()
        data = FitData.make(px, field_cm, image_size, ring, board)
        masks = data.folds(folds, seed)
        h = camera_height_cm or None
        # 1. The lens model: errors per held-out point for each candidate that fits.
        scores: dict[str, np.ndarray] = {}
        reasons: dict[str, str] = {}
        for dm in dist_models:
            if len(data.px) < 2 * N_PARAMS[dm]:
                reasons[dm] = "too few points"
                continue
            try:
                scores[dm] = cv_errors(data, lambda m, dm=dm: fit_explicit(
                    data.px[m], data.field_cm[m], data.image_size, dist_model=dm,
                    camera_height_cm=h).to_field, masks)
            except CalibError as e:
                reasons[dm] = str(e)
        if not scores:
            raise FitDidNotConvergeError(f"no lens model fits these corners: {reasons}")
        dm = _simplest_within_one_se(scores, list(dist_models))
        phys_err = scores[dm]
        fit = fit_explicit(data.px, data.field_cm, data.image_size, dist_model=dm,
                           camera_height_cm=h)
        norm = Normaliser.for_data(data.image_size, data.field_cm)
        note = {"dist_model": dm, "camera_height_source": "measured" if h else "estimated",
                "candidates_cv_cm": {k: round(float(np.nanmean(v)), 5) for k, v in scores.items()}}
        if not h:
            note.update(_height_note(fit))
        m = cls(data.image_size, np.asarray(fit.camera.center_cm, float), {}, fit.camera, None,
                norm, 1.0)
        # Where the lens model must invert exactly: the mapper's valid region (a little beyond
        # the outermost corners), as a distorted normalised radius.
        cam = fit.camera
        poly = valid_polygon(data)
        rd = np.hypot((poly[:, 0] - cam.cx_px) / cam.fx_px, (poly[:, 1] - cam.cy_px) / cam.fy_px)
        note["valid_rd"] = round(float(min(rd.max(), fit.valid_rd)), 6)
        err = phys_err
        if physical_only or residual == "off":
            note["residual"] = "off"
        else:
            # 2. The residual network, trained on what the lens model leaves.
            def fit_res(mask, fit_=None, n_restarts=1):
                f_ = fit_ or fit_explicit(data.px[mask], data.field_cm[mask], data.image_size,
                                          dist_model=dm, camera_height_cm=h)
                return f_, _fit_residual(data, mask, f_, norm, hidden, n_restarts, seed,
                                         max_iter)

            def predict(mask):  # one restart per fold: the gate needs a verdict, not the best
                f_, (net, scale) = fit_res(mask)
                return lambda q: f_.to_field(q) + _residual(net, norm, scale, q)

            hyb_err = cv_errors(data, predict, masks)
            diff = (phys_err - hyb_err)[~data.ring]
            gain, se = float(np.mean(diff)), float(np.std(diff, ddof=1) / math.sqrt(len(diff)))
            on = residual == "on" or (gain > se and gain > 0)
            note.update({"residual": "on" if on else "off",
                         "residual_cv_gain_cm": round(gain, 5), "residual_cv_se_cm": round(se, 5)})
            if on:
                _, (net, scale) = fit_res(np.ones(len(data.px), bool), fit, restarts)
                m.net, m.residual_scale_cm = net, scale
                err = hyb_err
        m.info = _info(m, data, err, t0, note)
        return m

    def physical(self, px):
        return self.camera.backproject(np.asarray(px, float).reshape(-1, 2), 0.0)[:, :2]

    def map_plane(self, px):
        px = np.asarray(px, float).reshape(-1, 2)
        out = self.physical(px)
        if self.net is not None:
            out = out + _residual(self.net, self.norm, self.residual_scale_cm, px)
        return out

    def _params(self):
        return {"camera": self.camera.to_dict(), "norm": self.norm.to_dict(),
                "net": _net_to_dict(self.net) if self.net else None,
                "residual_scale_cm": self.residual_scale_cm}

    @classmethod
    def from_params(cls, d):
        return cls(tuple(d["image_size"]), np.asarray(d["camera_center_cm"]), d.get("info", {}),
                   Camera.from_dict(d["camera"]), _net_from_dict(d["net"]) if d["net"] else None,
                   Normaliser.from_dict(d["norm"]), float(d["residual_scale_cm"]))


def _residual(net: MLP | None, norm: Normaliser, scale: float, px) -> np.ndarray:
    if net is None:
        return 0.0
    return net(norm.px(px)) * scale


def _fit_residual(data: FitData, mask: np.ndarray, fit: ExplicitFit, norm: Normaliser, hidden,
                  restarts: int, seed: int, max_iter: int) -> tuple[MLP, float]:
    """The network on the lens model's residuals, with Bayesian regularisation (MacKay): the
    residuals are small against the corner noise, and a residual net left to run (or stopped
    early on a few noisy held-out corners) fits that noise."""
    px, target = data.px[mask], data.field_cm[mask] - fit.to_field(data.px[mask])
    scale = max(float(np.sqrt(np.mean(target ** 2))), 1e-6)
    res = fit_mlp(norm.px(px), target / scale, tuple(hidden), restarts=restarts, seed=seed,
                  reg="bayes", max_iter=max_iter, output_scale=0.1)
    return res.net, scale


def _simplest_within_one_se(scores: dict[str, np.ndarray], order: list[str]) -> str:
    """The first (simplest) candidate whose held-out error is not worse than the best one's by
    more than one standard error of the paired differences: the same held-out points carry
    the same measurement noise for every candidate, so pairing cancels it."""
    means = {k: float(np.nanmean(v)) for k, v in scores.items()}
    best = min(means, key=means.get)
    for k in order:
        if k not in scores:
            continue
        d = (scores[k] - scores[best])
        d = d[np.isfinite(d)]
        if k == best or d.size < 3:
            return k
        if float(d.mean()) <= float(d.std(ddof=1)) / math.sqrt(d.size):
            return k
    return best


VALID_GROWTH = 1.25  # the valid region: the corners' hull grown by this factor


def valid_polygon(data: FitData) -> np.ndarray:
    """Pixels where the mapper may be trusted: the convex hull of the training points grown
    about its centre (robots stand up to a square or two beyond the board), clipped to the
    image. A model extrapolated further is a guess, and the frame loop treats it as none."""
    hull = cv2.convexHull(data.px.astype(np.float32)).reshape(-1, 2).astype(float)
    c = hull.mean(axis=0)
    grown = c + VALID_GROWTH * (hull - c)
    w, h = data.image_size
    grown[:, 0] = np.clip(grown[:, 0], -0.5, w - 0.5)
    grown[:, 1] = np.clip(grown[:, 1], -0.5, h - 0.5)
    return grown


def inside_polygon(poly: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Points inside a convex polygon (vertices in either winding order)."""
    px = np.asarray(px, float).reshape(-1, 2)
    a = poly
    b = np.roll(poly, -1, axis=0)
    cross = ((b[:, 0] - a[:, 0])[None] * (px[:, 1:2] - a[None, :, 1])
             - (b[:, 1] - a[:, 1])[None] * (px[:, 0:1] - a[None, :, 0]))
    return (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)


def _info(m: Mapper, data: FitData, heldout: np.ndarray, t0: float, extra: dict,
          train_mask: np.ndarray | None = None) -> dict:
    tm = np.ones(len(data.px), bool) if train_mask is None else train_mask
    train = m.residuals(data.px[tm], data.field_cm[tm])
    held = heldout[np.isfinite(heldout)]
    return {
        "kind": m.kind, "architecture": m.architecture, "board": data.board,
        "n_points": int(len(data.px)),
        "train_error_cm": round(float(train.mean()), 6),
        "train_max_cm": round(float(train.max()), 6),
        "heldout_error_cm": round(float(held.mean()), 6) if held.size else None,
        "heldout_max_cm": round(float(held.max()), 6) if held.size else None,
        "fit_seconds": round(time.perf_counter() - t0, 3),
        "valid_px": np.round(valid_polygon(data), 2).tolist(),
        **extra,
    }


MAPPERS = {"homography": HomographyMapper, "mlp": MLPMapper, "hybrid": HybridMapper}


def fit_mapper(kind: str, px, field_cm, **kwargs) -> Mapper:
    """`MAPPERS[kind].from_estimate(px, field_cm, **kwargs)` with a clear error for the kind."""
    if kind not in MAPPERS:
        raise ValueError(f"model kind must be one of {KINDS}, got {kind!r}")
    return MAPPERS[kind].from_estimate(px, field_cm, **kwargs)


def mapper_from_params(d: dict) -> Mapper:
    kind = d.get("kind")
    if kind not in MAPPERS:
        raise ValueError(f"unknown mapper kind {kind!r}")
    return MAPPERS[kind].from_params(d)
