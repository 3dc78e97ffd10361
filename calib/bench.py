"""`calib bench`: Tables 2 and 3 of 001_affa00cbb594a16f.txt reproduced on simulated cameras,
with our homography and hybrid mappers and OpenCV's explicit calibration beside them.

Training points are the board's corners as the camera model projects them, with Gaussian noise
of `noise_px` (the detector's error on real captures; the rendered board is found within
0.02 px, so noise is the honest stand-in). Test points are the square centres and random
points over the board, projected exactly: the errors are the model's alone, against the
simulator's exact positions.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from calib import setups
from calib.board import BoardSpec
from calib.camera import Camera
from calib.errors import CalibError
from calib.explicit import fit_explicit, opencv_reference_to_field
from calib.mappers import fit_mapper

TABLE2 = ((8, 4), (4, 8), (8, 16), (16, 8), (8, 24), (4, 25), (25, 4), (24, 8))
TABLE3 = {"woo-park 2-10-8-2": (10, 8), "xiaobo 2-5-2": (5,)}
# The paper's figures, averaged over x and y (Table 2: mean, max; Table 3: mean over 20 runs).
PAPER = {"2-8-4-2": (0.323, 3.307), "2-4-8-2": (0.553, 3.300), "2-8-16-2": (0.216, 5.020),
         "2-16-8-2": (0.602, 3.264), "2-8-24-2": (0.327, 3.070), "2-4-25-2": (0.144, 1.980),
         "2-25-4-2": (0.498, 2.641), "2-24-8-2": (0.666, 2.921),
         "woo-park 2-10-8-2": (0.310, None), "xiaobo 2-5-2": (1.186, None)}


@dataclass
class Row:
    method: str
    case: str
    mean_cm: float
    max_cm: float
    fit_s: float
    note: str = ""


def _points(cam: Camera, spec: BoardSpec, noise_px: float, rng: np.random.Generator,
            margin_px: float = 3.0):
    px = cam.project(spec.corners_cm())
    seen = cam.in_image(px, margin_px)
    ring = np.zeros((spec.rows, spec.cols), bool)
    ring[0] = ring[-1] = ring[:, 0] = ring[:, -1] = True
    ring = ring.ravel()
    # A corner next to a hidden one is on the visible part's edge: keep it in training.
    grid = seen.reshape(spec.rows, spec.cols)
    edge = np.zeros_like(grid)
    edge[1:-1, 1:-1] = ~(grid[:-2, 1:-1] & grid[2:, 1:-1] & grid[1:-1, :-2] & grid[1:-1, 2:])
    ring = (ring | edge.ravel())[seen]
    noisy = px[seen] + rng.normal(0.0, noise_px, (int(seen.sum()), 2))
    # Test: square centres and random points inside the board's corners, seen by the camera.
    x0, y0, s = spec.origin_cm[0], spec.origin_cm[1], spec.square_cm
    rand = np.c_[rng.uniform(x0, x0 + (spec.cols - 1) * s, 400),
                 rng.uniform(y0 - (spec.rows - 1) * s, y0, 400), np.zeros(400)]
    test = np.concatenate([spec.square_centres_cm(), rand])
    tpx = cam.project(test)
    # only where training corners surround the point (no extrapolation into unseen parts)
    ok = cam.in_image(tpx, margin_px)
    if not seen.all():
        import cv2

        hull = cv2.convexHull(px[seen].astype(np.float32))
        ok &= np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), False) >= 0
                        for u, v in tpx])
    return noisy, spec.corners_cm()[seen], ring, tpx[ok], test[ok, :2]


def _run(method: str, cam: Camera, spec: BoardSpec, noise_px: float, seed: int,
         height_given: bool = True) -> tuple[float, float, float, str]:
    rng = np.random.default_rng(seed)
    px, field, ring, tpx, tfield = _points(cam, spec, noise_px, rng)
    size = (cam.width_px, cam.height_px)
    h = cam.center_cm[2] if height_given else None
    t0 = time.perf_counter()
    note = ""
    try:
        if method == "opencv":
            fit = fit_explicit(px, field, size, dist_model="k3", camera_height_cm=h,
                               check_fold=False)
            pred = opencv_reference_to_field(fit, tpx)
        else:
            if method in ("homography", "hybrid"):
                m = fit_mapper(method, px, field, image_size=size, camera_height_cm=h, ring=ring,
                               seed=seed, board=spec.size_text)
                note = m.architecture
            else:
                hidden = TABLE3.get(method) or tuple(int(v) for v in method.split("-")[1:-1])
                m = fit_mapper("mlp", px, field, image_size=size, hidden=hidden,
                               camera_height_cm=h, ring=ring, seed=seed, board=spec.size_text)
            pred = m.map_plane(tpx)
    except CalibError as e:
        return math.nan, math.nan, time.perf_counter() - t0, f"failed: {e}"
    dt = time.perf_counter() - t0
    err = np.linalg.norm(pred - tfield, axis=1)
    return float(np.nanmean(err)), float(np.nanmax(err)), dt, note


def _methods(which: str) -> list[str]:
    table2 = ["2-" + "-".join(map(str, h)) + "-2" for h in TABLE2]
    if which == "table2":
        return table2
    if which == "table3":
        return ["2-4-25-2", *TABLE3, "homography", "hybrid", "opencv"]
    return table2 + list(TABLE3) + ["homography", "hybrid", "opencv"]


def run_bench(setup_count: int = 20, methods: list[str] | None = None, noise_px: float = 0.2,
              seeds: int = 1, lens: str = "default", progress=None) -> dict:
    """The Table 1 set-ups (the first `setup_count`), every method on each; then the lens and
    small-board comparisons. Returns rows and per-method summaries."""
    methods = methods or _methods("all")
    spec = BoardSpec()
    rows: list[Row] = []
    cams = setups.table1_setups(lens)[:setup_count]
    for name, cam in cams:
        for method in methods:
            for seed in range(seeds):
                mean, mx, dt, note = _run(method, cam, spec, noise_px, seed)
                rows.append(Row(method, name, mean, mx, dt, note))
                if progress:
                    progress(f"{name:28s} {method:20s} mean {mean:.4f} cm  max {mx:.4f} cm  "
                             f"{dt:.2f} s {note}")
    summary = {}
    for method in methods:
        rs = [r for r in rows if r.method == method]
        means = np.array([r.mean_cm for r in rs])
        summary[method] = {
            "mean_cm": float(np.nanmean(means)), "max_cm": float(np.nanmax([r.max_cm for r in rs])),
            "fit_s": float(np.mean([r.fit_s for r in rs])),
            "failed": int(np.isnan(means).sum()),
            "paper_mean_cm": PAPER.get(method, (None, None))[0],
            "paper_max_cm": PAPER.get(method, (None, None))[1],
        }
    return {"noise_px": noise_px, "lens": lens, "setups": [n for n, _ in cams],
            "rows": [asdict(r) for r in rows], "summary": summary}


LENS_CASES = ("default", "mild", "fisheye", "moustache", "warp")


def run_lenses(noise_px: float = 0.2, seeds: int = 3, progress=None,
               lenses: tuple[str, ...] = LENS_CASES) -> dict:
    """hybrid against OpenCV's explicit model (and the plain network) per lens, and on a
    small 9 x 6 board seen by an ordinary lens."""
    out = {}
    cases = [(lens, setups.preset(lens), BoardSpec()) for lens in lenses]
    cases.append(("small-board 9x6 (mild)", setups.preset("mild"),
                  BoardSpec(9, 6, 10.0, (-40.0, 25.0))))
    for label, cam, spec in cases:
        res = {}
        for method in ("hybrid", "opencv", "2-4-25-2"):
            vals = [_run(method, cam, spec, noise_px, seed) for seed in range(seeds)]
            means = [v[0] for v in vals]
            res[method] = {"mean_cm": float(np.nanmean(means)),
                           "max_cm": float(np.nanmax([v[1] for v in vals])),
                           "fit_s": float(np.mean([v[2] for v in vals])),
                           "note": vals[0][3]}
            if progress:
                progress(f"{label:24s} {method:10s} mean {res[method]['mean_cm']:.4f} cm  max "
                         f"{res[method]['max_cm']:.4f} cm  {vals[0][3]}")
        res["hybrid_over_opencv"] = res["hybrid"]["mean_cm"] / res["opencv"]["mean_cm"]
        out[label] = res
    return out


def format_tables(bench: dict, lenses: dict | None) -> str:
    lines = [f"calib bench: {len(bench['setups'])} set-ups of Table 1 (lens {bench['lens']}), "
             f"corner noise {bench['noise_px']} px; test points held out (square centres and "
             "random board points)", "",
             f"{'method':22s} {'mean cm':>9s} {'max cm':>9s} {'fit s':>7s} {'paper mean':>11s} "
             f"{'paper max':>10s}"]
    for method, s in bench["summary"].items():
        pm = "" if s["paper_mean_cm"] is None else f"{s['paper_mean_cm']:.3f}"
        px = "" if s["paper_max_cm"] is None else f"{s['paper_max_cm']:.3f}"
        fail = f"  ({s['failed']} failed)" if s["failed"] else ""
        lines.append(f"{method:22s} {s['mean_cm']:9.4f} {s['max_cm']:9.4f} {s['fit_s']:7.2f} "
                     f"{pm:>11s} {px:>10s}{fail}")
    if lenses:
        lines += ["", f"{'lens / board':26s} {'hybrid':>9s} {'opencv':>9s} {'2-4-25-2':>9s} "
                  f"{'hybrid/ocv':>10s}  hybrid's choice"]
        for label, r in lenses.items():
            lines.append(f"{label:26s} {r['hybrid']['mean_cm']:9.4f} {r['opencv']['mean_cm']:9.4f} "
                         f"{r['2-4-25-2']['mean_cm']:9.4f} {r['hybrid_over_opencv']:10.2f}  "
                         f"{r['hybrid']['note']}")
    return "\n".join(lines)


def write_json(path: str, bench: dict, lenses: dict | None) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump({"table": bench, "lenses": lenses}, f, indent=2)
