"""The relearn worker: runs in its own process (kept warm, so a relearn pays no imports), finds
the board, fits and checks a model and returns it as ONNX bytes. It never writes the store:
only the daemon does, atomically, so killing the worker loses nothing."""

from __future__ import annotations

import os
import time

import numpy as np

from calib.board import BoardSpec, correspondences
from calib.errors import BoardIncompleteError, BoardNotFoundError, BoardSizeError, CalibError
from calib.mappers import fit_mapper, mapper_from_params
from calib.onnx_io import to_onnx


def warm() -> int:
    """Process initialiser: import and touch what a fit needs, once."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import cv2  # noqa: F401 - loaded here so the first relearn does not pay for it

    g = np.stack(np.meshgrid(np.arange(7.0), np.arange(6.0)), -1).reshape(-1, 2)
    try:
        fit_mapper("homography", g * 10 + 5, g * 10, image_size=(80, 70),
                   camera_height_cm=100.0)
    except CalibError:
        pass  # warming up only; a real fit reports its own errors
    return os.getpid()


REASONS = {BoardNotFoundError: "board_not_found", BoardIncompleteError: "board_incomplete",
           BoardSizeError: "wrong_board"}


def fit_job(images: list[np.ndarray], board: dict, opts: dict, current_params: dict | None,
            phase: str) -> dict:
    """One fit. `phase`: "physical" (the lens model alone, quick), "full" (with the gated
    residual network) or "single" (homography or mlp). Returns a dict with `ok`; on success
    the ONNX bytes and the figures; on failure a `reason` and an `error`."""
    t0 = time.perf_counter()
    spec = BoardSpec(board["cols"], board["rows"], board["square_cm"], tuple(board["origin_cm"]))
    current = mapper_from_params(current_params) if current_params else None
    try:
        corr = correspondences(images, spec, opts.get("x_direction_deg", 0.0), current)
    except CalibError as e:
        return {"ok": False, "reason": REASONS.get(type(e), "board_not_found"),
                "error": str(e)}
    cov = corr.coverage()
    if cov.hull_fraction < opts["min_coverage"]:
        return {"ok": False, "reason": "coverage",
                "error": f"{cov.text()}; at least {100 * opts['min_coverage']:.0f}% is needed "
                         "(calibration.min_coverage)"}
    kind = opts["model"]
    kwargs = {"physical_only": True} if phase == "physical" else {}
    try:
        m = fit_mapper(kind, corr.px, corr.field_cm, image_size=corr.image_size,
                       camera_height_cm=opts.get("camera_height_cm") or None, ring=corr.ring,
                       seed=opts.get("seed", 0), board=f"{spec.size_text} @ {spec.square_cm:g} cm",
                       **kwargs)
    except CalibError as e:
        return {"ok": False, "reason": "fit_failed", "error": str(e)}
    held = m.info.get("heldout_error_cm")
    current_err = None
    if current is not None:
        current_err = float(np.mean(np.linalg.norm(current(corr.px) - corr.field_cm[:, :2],
                                                   axis=1)))
    m.info["coverage"] = round(cov.hull_fraction, 4)
    m.info["relearn_phase"] = phase
    model = to_onnx(m).SerializeToString()
    return {"ok": True, "onnx": model, "kind": m.kind, "architecture": m.architecture,
            "heldout_error_cm": held, "train_error_cm": m.info.get("train_error_cm"),
            "current_error_cm": current_err, "coverage": cov.hull_fraction,
            "coverage_text": cov.text(), "frames": corr.frames, "spread_px": corr.spread_px,
            "fit_s": time.perf_counter() - t0, "pid": os.getpid()}
