"""`calib`: fit a pixel-to-field model from chessboard captures, evaluate one, benchmark them.

    calib fit IMAGE_OR_VIDEO... [--board 21x17] [--square-cm 10] [--origin-cm -100,80]
              [--model homography|mlp|hybrid] [--camera-height-cm H] --out model.onnx
    calib eval MODEL CAPTURE... [--plot out.png]
    calib bench [--setups 20] [--json out.json]
    calib bench stereo [--seeds 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from calib.board import BoardSpec, correspondences
from calib.errors import CalibError

log = logging.getLogger("calib")

VIDEO_SUFFIXES = {".avi", ".mp4", ".mkv", ".mov", ".webm", ".mjpg", ".mjpeg"}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def load_frames(paths: list[str], max_video_frames: int = 10) -> tuple[list[np.ndarray],
                                                                       list[str]]:
    """Images from files (PNG, JPEG, ...) and up to `max_video_frames` frames per video."""
    import cv2

    frames, names = [], []
    for p in paths:
        path = Path(p)
        if not path.exists():
            raise CalibError(f"{p}: no such file")
        if path.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise CalibError(f"{p}: OpenCV cannot open this video")
            n = 0
            while n < max_video_frames:
                ok, img = cap.read()
                if not ok:
                    break
                frames.append(img)
                names.append(f"{p}#{n}")
                n += 1
            cap.release()
            if n == 0:
                raise CalibError(f"{p}: no frame could be read")
        else:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise CalibError(f"{p}: not an image OpenCV can read")
            frames.append(img)
            names.append(p)
    return frames, names


def _spec(args) -> BoardSpec:
    try:
        ox, oy = (float(v) for v in args.origin_cm.split(","))
    except ValueError:
        raise SystemExit(f"calib: --origin-cm must look like -100,80, got {args.origin_cm!r}"
                         ) from None
    return BoardSpec.parse(args.board, args.square_cm, (ox, oy))


def _board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", default="21x17", help="inner corners, columns x rows")
    p.add_argument("--square-cm", type=float, default=10.0, help="square side")
    p.add_argument("--origin-cm", default="-100,80",
                   help="field position of the reference (top-left) corner")
    p.add_argument("--x-direction-deg", type=float, default=0.0,
                   help="direction of the field's +x in the image, degrees counter-clockwise "
                        "from the image's right")


def cmd_fit(args) -> int:
    from calib.mappers import fit_mapper
    from calib.onnx_io import save_onnx

    spec = _spec(args)
    t0 = time.perf_counter()
    frames, names = load_frames(args.inputs, args.frames)
    _say(f"detecting {spec.size_text} corners in {len(frames)} frame(s) ...")
    corr = correspondences(frames, spec, args.x_direction_deg, names=names)
    cov = corr.coverage()
    _say(f"found all {spec.n_corners} corners; spread across frames {corr.spread_px:.3f} px; "
         f"{cov.text()}")
    kwargs = {}
    if args.model == "mlp":
        kwargs["hidden"] = tuple(int(v) for v in args.hidden.split(",")) if args.hidden else (4,
                                                                                             25)
    elif args.model == "hybrid" and args.hidden:
        kwargs["hidden"] = tuple(int(v) for v in args.hidden.split(","))
    _say(f"fitting {args.model} ...")
    m = fit_mapper(args.model, corr.px, corr.field_cm, image_size=corr.image_size,
                   camera_height_cm=args.camera_height_cm, ring=corr.ring, seed=args.seed,
                   board=f"{spec.size_text} @ {spec.square_cm:g} cm, origin "
                         f"({spec.origin_cm[0]:g}, {spec.origin_cm[1]:g})", **kwargs)
    m.info["coverage"] = cov.hull_fraction
    out = save_onnx(m, args.out, version=args.version)
    i = m.info
    c = m.camera_center_cm
    print(f"{out}: {m.kind} ({m.architecture}); train error {i['train_error_cm']:.4f} cm mean, "
          f"{i['train_max_cm']:.4f} cm max; held-out {i['heldout_error_cm']:.4f} cm mean; camera "
          f"centre ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) cm ({i.get('camera_height_source')}); "
          f"{time.perf_counter() - t0:.2f} s")
    return 0


def residual_plot(img: np.ndarray, px: np.ndarray, err_cm: np.ndarray, model, path: str,
                  scale_px_per_cm: float | None = None) -> float:
    """Draw each corner's error vector (field cm turned into image directions with the
    model's local Jacobian) over the image; returns the scale used (pixels per cm)."""
    import cv2

    img = img.copy()
    mag = np.linalg.norm(err_cm, axis=1)
    scale = scale_px_per_cm or (25.0 / max(float(np.percentile(mag, 95)), 1e-6))
    step = 1.0
    jx = (model(px + [step, 0]) - model(px - [step, 0])) / (2 * step)  # d field / du
    jy = (model(px + [0, step]) - model(px - [0, step])) / (2 * step)
    for p, e, a, b in zip(px, err_cm, jx, jy, strict=True):
        jac = np.array([[a[0], b[0]], [a[1], b[1]]])
        try:
            d_px = np.linalg.solve(jac, e)  # the pixel step that moves the field point by e
        except np.linalg.LinAlgError:
            continue
        d = d_px / max(np.linalg.norm(d_px), 1e-12) * np.linalg.norm(e) * scale
        p0 = (int(round(p[0])), int(round(p[1])))
        p1 = (int(round(p[0] + d[0])), int(round(p[1] + d[1])))
        cv2.circle(img, p0, 2, (0, 255, 0), -1)
        cv2.arrowedLine(img, p0, p1, (0, 0, 255), 1, tipLength=0.3)
    cv2.putText(img, f"error x {scale:.0f} px/cm; mean {mag.mean():.3f} cm max {mag.max():.3f} cm",
                (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise CalibError(f"{path}: cannot write the plot")
    return scale


def cmd_eval(args) -> int:
    from calib.onnx_io import OnnxMapper

    spec = _spec(args)
    model = OnnxMapper(args.model)
    frames, names = load_frames(args.captures, args.frames)
    # The current model resolves the board's half-turn ambiguity.
    corr = correspondences(frames, spec, args.x_direction_deg, model=model, names=names)
    err_vec = model(corr.px) - corr.field_cm[:, :2]
    err = np.linalg.norm(err_vec, axis=1)
    print(f"{args.model} on {len(frames)} frame(s), {len(err)} corners: mean {err.mean():.4f} cm, "
          f"max {err.max():.4f} cm, RMS {float(np.sqrt(np.mean(err ** 2))):.4f} cm")
    if args.plot:
        scale = residual_plot(frames[0], corr.px, err_vec, model, args.plot)
        print(f"wrote {args.plot} (error vectors drawn at {scale:.0f} px per cm)")
    return 0


def cmd_bench(args) -> int:
    if args.what == "stereo":
        from calib.stereo import format_stereo_table, run_stereo_bench

        res = {"normal": run_stereo_bench(seeds=args.seeds, progress=_say if args.verbose
                                          else None),
               "doubled": run_stereo_bench(seeds=args.seeds, double_distortion=True,
                                           progress=_say if args.verbose else None)}
        print(format_stereo_table(res["normal"]))
        print()
        print(format_stereo_table(res["doubled"]))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2), encoding="utf-8")
        return 0
    from calib.bench import _methods, format_tables, run_bench, run_lenses, write_json

    methods = args.methods.split(",") if args.methods else _methods("all")
    t0 = time.perf_counter()
    bench = run_bench(args.setups, methods, args.noise_px, args.seeds,
                      progress=_say if args.verbose else None)
    lenses = None if args.no_lenses else run_lenses(args.noise_px, args.seeds,
                                                    progress=_say if args.verbose else None)
    print(format_tables(bench, lenses))
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        write_json(args.json, bench, lenses)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calib", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="progress and debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit a model from chessboard images or a video")
    f.add_argument("inputs", nargs="+", help="images or videos of the board lying still")
    _board_args(f)
    f.add_argument("--model", choices=("homography", "mlp", "hybrid"), default="hybrid")
    f.add_argument("--hidden", default="", help="hidden layer sizes, e.g. 4,25")
    f.add_argument("--camera-height-cm", type=float, default=None,
                   help="measured height of the lens above the field (recommended)")
    f.add_argument("--frames", type=int, default=10, help="frames to use per video")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--version", default="", help="version string for the metadata")
    f.add_argument("--out", required=True, help="output ONNX file")
    f.set_defaults(func=cmd_fit)

    e = sub.add_parser("eval", help="errors of a model on a board capture")
    e.add_argument("model", help="ONNX model")
    e.add_argument("captures", nargs="+", help="images or videos of a board")
    _board_args(e)
    e.add_argument("--frames", type=int, default=10)
    e.add_argument("--plot", help="write the residual plot here (PNG)")
    e.set_defaults(func=cmd_eval)

    b = sub.add_parser("bench", help="reproduce the papers' tables on simulated cameras")
    b.add_argument("what", nargs="?", default="tables", choices=("tables", "stereo"))
    b.add_argument("--setups", type=int, default=20, help="how many Table 1 set-ups")
    b.add_argument("--methods", default="", help="comma-separated methods (default: all)")
    b.add_argument("--noise-px", type=float, default=0.2, help="corner noise sigma")
    b.add_argument("--seeds", type=int, default=1, help="noise draws per case")
    b.add_argument("--no-lenses", action="store_true", help="skip the lens comparison")
    b.add_argument("--json", help="write the results as JSON")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread: these problems are tiny and threads only contend (30 x slower here).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CalibError as e:
        print(f"calib: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    except ValueError as e:
        print(f"calib: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
