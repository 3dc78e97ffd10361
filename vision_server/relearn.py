"""Relearn: a fresh chessboard capture becomes a new model while the loop keeps running.

Frames are captured in the loop thread (no second reader of the camera) or come with the
request as an image; the fit runs in a warm worker process; the result is validated (all
corners, coverage, held-out error under the limit, no worse than the current model on the same
capture unless forced), written to the store atomically and swapped in between two frames.
A hybrid goes live in two steps: the validated lens model at once, the refined model (with the
residual network where it helps) when it has passed the same checks; status announces both.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import cv2
import numpy as np

from vision_server.config import Config
from vision_server.control import RequestError, parse_json
from vision_server.daemon import Daemon
from vision_server.relearn_worker import fit_job, warm
from vision_server.store import ModelStore, StoreError

log = logging.getLogger(__name__)

OPTIONS = {"frames", "board", "square_cm", "origin_cm", "model", "camera_height_cm", "force",
           "token", "x_direction_deg", "seed"}
PNG, JPEG = b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff"


def decode_image(data: bytes, max_px: int) -> np.ndarray:
    """A posted PNG or JPEG, checked before it is decoded (a tiny file can claim a huge
    image)."""
    if not (data.startswith(PNG) or data.startswith(JPEG)):
        raise RequestError("malformed", "the payload is neither JSON options nor a PNG or JPEG")
    w = h = None
    if data.startswith(PNG) and len(data) >= 24:
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    elif data.startswith(JPEG):
        w, h = _jpeg_size(data)
    if w is not None and h is not None and w * h > max_px:
        raise RequestError("too_large", f"image of {w} x {h} pixels exceeds the limit of "
                           f"{max_px} (control.max_image_px)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise RequestError("malformed", "the image cannot be decoded")
    if img.shape[0] * img.shape[1] > max_px:
        raise RequestError("too_large", "decoded image exceeds control.max_image_px")
    return img


def _jpeg_size(data: bytes) -> tuple[int | None, int | None]:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None, None
        marker = data[i + 1]
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2):
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7],
                                                                               "big")
        i += 2 + seg
    return None, None


class Relearn:
    def __init__(self, cfg: Config, daemon: Daemon, store: ModelStore) -> None:
        self.cfg = cfg
        self.daemon = daemon
        self.store = store
        self._busy = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self.worker_pid: int | None = None
        self.last: dict = {}
        self._refine: threading.Thread | None = None

    # --- the worker ---------------------------------------------------------------------

    def start(self) -> None:
        self._start_pool()

    def _start_pool(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
        try:
            self.worker_pid = self._pool.submit(warm).result(timeout=120)
        except Exception as e:  # noqa: BLE001
            log.error("relearn: the worker did not start: %s", e)
            self.worker_pid = None

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def _run(self, images, board, opts, current, phase, timeout_s: float = 300) -> dict:
        if self._pool is None:
            self._start_pool()
        try:
            return self._pool.submit(fit_job, images, board, opts, current, phase).result(
                timeout=timeout_s)
        except BrokenProcessPool:
            log.error("relearn: the worker died during the fit; starting a new one")
            self._start_pool()
            return {"ok": False, "reason": "worker_died",
                    "error": "the relearn worker died during the fit; the old model stays"}

    # --- requests -----------------------------------------------------------------------

    def handle(self, payload: bytes, params: dict, check_token) -> dict:
        c = self.cfg.control
        if len(payload) > c.max_payload_bytes:
            raise RequestError("too_large", f"request of {len(payload)} bytes exceeds the limit "
                               f"of {c.max_payload_bytes} (control.max_payload_bytes)")
        image = None
        if payload[:1] in (b"\x89", b"\xff"):
            image = decode_image(payload, c.max_image_px)
            opts = {k: v for k, v in params.items() if k in OPTIONS}
        else:
            opts = parse_json(payload, OPTIONS, c.max_payload_bytes)
        check_token(opts.get("token", params.get("token")))
        opts = self._options(opts)
        if not self._busy.acquire(blocking=False):
            raise RequestError("busy", "a relearn is already running")
        try:
            return self._relearn(image, opts)
        finally:
            if self._refine is None or not self._refine.is_alive():
                self._busy.release()

    def _options(self, o: dict) -> dict:
        cal = self.cfg.calibration
        board = o.get("board", f"{cal.board_cols}x{cal.board_rows}")
        try:
            cols, rows = (int(v) for v in str(board).lower().split("x"))
            origin = o.get("origin_cm", cal.origin_cm)
            origin = [float(v) for v in origin]
            assert len(origin) == 2
            out = {
                "frames": int(o.get("frames", cal.frames)),
                "board": {"cols": cols, "rows": rows,
                          "square_cm": float(o.get("square_cm", cal.square_cm)),
                          "origin_cm": origin},
                "model": str(o.get("model", cal.model)),
                "camera_height_cm": float(o.get("camera_height_cm", cal.camera_height_cm)),
                "force": bool(o.get("force", False)),
                "x_direction_deg": float(o.get("x_direction_deg", 0.0)),
                "seed": int(o.get("seed", cal.seed)),
                "min_coverage": cal.min_coverage,
            }
        except (TypeError, ValueError, AssertionError):
            raise RequestError("malformed", f"bad relearn options {o}") from None
        if out["model"] not in ("homography", "mlp", "hybrid"):
            raise RequestError("malformed", f"model must be homography, mlp or hybrid, got "
                               f"{out['model']!r}")
        if not 1 <= out["frames"] <= 100 or cols < 3 or rows < 3:
            raise RequestError("malformed", "frames must be 1-100 and the board at least 3x3")
        return out

    def _current_params(self) -> dict | None:
        m = self.daemon.pipeline.mapper
        try:
            return json.loads(m.metadata["params"]) if m is not None else None
        except (KeyError, ValueError, AttributeError):
            return None

    def _relearn(self, image, opts: dict) -> dict:
        t0 = time.perf_counter()
        if image is not None:
            images = [image]
        else:
            images = self.daemon.capture_frames(opts["frames"]).result(timeout=30)
        t_cap = time.perf_counter() - t0
        current = self._current_params()
        two_step = opts["model"] == "hybrid"
        res = self._run(images, opts["board"], opts, current, "physical" if two_step else "single")
        out = self._accept(res, opts, t0)
        out["capture_s"] = round(t_cap, 3)
        if out["ok"] and two_step:
            out["refinement"] = "running"
            self._note("relearn", f"{out['version']} (lens model) in use; refining")
            self._refine = threading.Thread(target=self._refine_step,
                                            args=(images, opts, current, t0), daemon=True,
                                            name="relearn-refine")
            self._refine.start()
        self.last = out
        return out

    def _refine_step(self, images, opts, current, t0) -> None:
        try:
            res = self._run(images, opts["board"], opts, current, "full")
            out = self._accept(res, opts, t0, refining=True)
            if out["ok"]:
                self._note("relearn", f"{out['version']} (refined: {out['architecture']}) in use")
            else:
                self._note("relearn", f"refinement not used: {out['error']}")
            self.last = {**out, "refinement": "done"}
        except Exception as e:  # noqa: BLE001 - e.g. the daemon stopped meanwhile
            log.warning("relearn: refinement abandoned: %s", e)
            self.last = {**self.last, "refinement": f"abandoned: {e}"}
        finally:
            self._busy.release()

    def _accept(self, res: dict, opts: dict, t0: float, refining: bool = False) -> dict:
        if not res.get("ok"):
            log.warning("relearn refused: %s", res.get("error"))
            return {k: v for k, v in res.items() if k != "onnx"}
        limit = self.cfg.calibration.max_heldout_error_cm
        held = res["heldout_error_cm"]
        fig = {k: res[k] for k in ("kind", "architecture", "heldout_error_cm", "train_error_cm",
                                   "current_error_cm", "coverage", "coverage_text", "frames",
                                   "fit_s")}
        if held is None or held > limit:
            return {"ok": False, "reason": "heldout_error", **fig,
                    "error": f"held-out error {held} cm exceeds calibration.max_heldout_error_cm "
                             f"= {limit} cm"}
        cur = res["current_error_cm"]
        # The refinement competes with the lens model it refines, not with the old model.
        if not refining and cur is not None and not opts["force"] and held > 1.1 * cur + 0.01:
            return {"ok": False, "reason": "worse_than_current", **fig,
                    "error": f"the new model ({held:.4f} cm held out) is worse than the current "
                             f"one on this capture ({cur:.4f} cm); send force to use it anyway"}
        if refining:
            if res["architecture"] == self.last.get("architecture"):
                return {"ok": False, "reason": "nothing_to_add", **fig,
                        "error": "cross-validation kept the lens model alone: it stays"}
            prev = self.last.get("heldout_error_cm")
            if prev is not None and held > prev:
                return {"ok": False, "reason": "not_better", **fig,
                        "error": f"refined {held:.4f} cm is not better than {prev:.4f} cm"}
        try:
            loaded = self.store.put(res["onnx"])
        except StoreError as e:
            return {"ok": False, "reason": "store_failed", **fig, "error": str(e)}
        self.daemon.submit(lambda d: d.pipeline.set_mapper_(loaded.mapper, loaded.version)
                           ).result(timeout=10)
        out = {"ok": True, "version": loaded.version, **fig,
               "in_use_after_s": round(time.perf_counter() - t0, 3)}
        log.info("relearn: %s in use (%s, held-out %.4f cm, %.2f s after the request)",
                 loaded.version, res["architecture"], held, out["in_use_after_s"])
        return out

    def _note(self, key: str, text: str) -> None:
        self.daemon.notes[key] = text

    def rollback(self) -> dict:
        try:
            loaded = self.store.rollback()
        except StoreError as e:
            return {"ok": False, "reason": "no_previous", "error": str(e)}
        self.daemon.submit(lambda d: d.pipeline.set_mapper_(loaded.mapper, loaded.version)
                           ).result(timeout=10)
        self._note("model", f"rolled back to {loaded.version}")
        return {"ok": True, "version": loaded.version}
