"""`vision-server bench`: the pipeline's time per frame against one BGR-to-HSV conversion of the
same frame, measured in the same run on one core (these machines are shared and noisy, so only
the ratio is quoted); `--latency`: capture-to-receipt latency at a Zenoh subscriber in another
process on loopback."""

from __future__ import annotations

import json
import math
import multiprocessing
import socket
import statistics
import time

import cv2
import numpy as np

from calib import setups
from vision_server.config import Config, ZenohConfig
from vision_server.frame import Frame

RESOLUTIONS = (("640x480", "default"), ("1280x1024", "1280x1024"), ("1920x1080", "1920x1080"))


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _model_for(camera: str, cfg: Config) -> bytes:
    """The model a user would fit for this camera preset, as ONNX bytes."""
    from calib.onnx_io import to_onnx
    from vision_server.sim import SimWorld
    from vision_server.startup import fit_sim_mapper

    world = SimWorld(cfg, setups.preset(camera))
    return to_onnx(fit_sim_mapper(cfg, world), version="bench").SerializeToString()


def run_pipeline_bench(frames: int = 20, repeats: int = 10, resolutions=RESOLUTIONS,
                       progress=None) -> dict:
    """Per resolution: scenes of 11 robots and a ball, the model fitted from the camera's own
    board; per-stage and total time per frame, frames per second, and the ratio of the total to
    one cvtColor(BGR2HSV) of the same frame."""
    from calib.onnx_io import OnnxMapper
    from vision_server.pipeline import Pipeline
    from vision_server.sim import SimWorld

    cv2.setNumThreads(1)  # one core: the comparison is of work, not of parallelism
    cfg = Config()
    rows = []
    for label, camera in resolutions:
        world = SimWorld(cfg, setups.preset(camera))
        mapper = OnnxMapper(_model_for(camera, cfg))
        pipe = Pipeline(cfg, mapper, "bench")
        imgs = [world.frame(i * 7) for i in range(frames)]
        det, mp, tot, hsv = [], [], [], []
        for i, img in enumerate(imgs):
            f = Frame(i, 0.0, img)
            pipe.process(f)  # warm: the scale map and buffers
            # The two measured in turns, the best of each: a slow phase of this shared
            # machine then hits both alike instead of one of them.
            best, best_hsv = None, math.inf
            for _ in range(repeats):
                r = pipe.process(f)
                if best is None or r.times.total_s < best.times.total_s:
                    best = r
                best_hsv = min(best_hsv, _median_time(
                    lambda img=img: cv2.cvtColor(img, cv2.COLOR_BGR2HSV), 3))
            det.append(best.times.detect_s)
            mp.append(best.times.map_s)
            tot.append(best.times.total_s)
            hsv.append(best_hsv)
        row = {"resolution": label, "robots": len(world.truth(0)["robots"]),
               "detect_ms": 1e3 * statistics.median(det), "map_ms": 1e3 * statistics.median(mp),
               "total_ms": 1e3 * statistics.median(tot), "hsv_ms": 1e3 * statistics.median(hsv)}
        row["fps"] = 1e3 / row["total_ms"]
        row["ratio_to_hsv"] = row["total_ms"] / row["hsv_ms"]
        rows.append(row)
        if progress:
            progress(f"{label}: {row['total_ms']:.2f} ms per frame, "
                     f"{row['ratio_to_hsv']:.2f} x HSV")
    return {"threads": 1, "frames": frames, "rows": rows}


def format_pipeline(res: dict) -> str:
    lines = ["vision-server bench: pipeline (detect + map, decode excluded), one core, median of "
             f"{res['frames']} frames of 11 robots and a ball", "",
             f"{'resolution':>11s} {'detect ms':>10s} {'map ms':>8s} {'total ms':>9s} "
             f"{'fps':>7s} {'BGR2HSV ms':>11s} {'total / HSV':>12s}"]
    for r in res["rows"]:
        lines.append(f"{r['resolution']:>11s} {r['detect_ms']:10.3f} {r['map_ms']:8.3f} "
                     f"{r['total_ms']:9.3f} {r['fps']:7.0f} {r['hsv_ms']:11.3f} "
                     f"{r['ratio_to_hsv']:12.2f}")
    return "\n".join(lines)


# --- accuracy ---------------------------------------------------------------------------------

# (label, camera, encoding, effects, config overrides): the scenes of issue 4's targets
ACCURACY_SCENES = (
    ("640x480 h240", "default", "", None, {}),
    ("640x480 h200", "h200", "", None, {}),
    ("640x480 h240 rot30", "h240-rot30", "", None, {}),
    ("1280x1024", "1280x1024", "", None, {}),
    ("1920x1080", "1920x1080", "", None, {}),
    ("strong fisheye 1 m", "fisheye", "", None, {}),
    ("640x480 MJPG q80", "default", "mjpg", None, {}),
    ("640x480 rot30 MJPG q80", "h240-rot30", "mjpg", None, {}),
    ("1280x1024 MJPG q80", "1280x1024", "mjpg", None, {}),
    ("640x480 noise 6 + blur", "default", "", "blur", {"sim.speed_cm_s": 150.0}),
    ("640x480 40% darker, warm", "default", "dim", None, {}),
)


def run_accuracy_bench(frames: int = 15, seed: int = 0, progress=None) -> dict:
    """The pipeline against the simulator's ground truth, per scene, with the model fitted
    from the simulated chessboard of the same camera (its height given)."""
    from calib.onnx_io import OnnxMapper
    from vision_server.config import with_overrides
    from vision_server.evaluate import dimmed, mjpg, replay_accuracy, settle
    from vision_server.pipeline import Pipeline
    from vision_server.sim import SimWorld
    from vision_server.sim.render import Effects

    models: dict[str, bytes] = {}
    rows = []
    for label, camera, enc, fx, overrides in ACCURACY_SCENES:
        cfg = with_overrides(Config(), {"sim.seed": seed, **overrides})
        if camera not in models:
            models[camera] = _model_for(camera, cfg)
        world = SimWorld(cfg, setups.preset(camera))
        pipe = Pipeline(cfg, OnnxMapper(models[camera]), "bench")
        effects = Effects(noise_sigma=6.0, blur_px=0.7, exposure_s=0.008) if fx else None
        encode = {"": None, "mjpg": mjpg, "dim": dimmed}[enc]
        # the steady state: the carpet balance has followed the scene's exposure
        warm = world.frame(10_000, effects)
        settle(pipe, encode(warm) if encode else warm)
        row = {"scene": label, **replay_accuracy(world, pipe, range(0, 8 * frames, 8), effects,
                                                 encode)}
        rows.append(row)
        if progress:
            progress(f"{label}: heading mean {row['heading_deg']['mean']:.2f} deg")
    return {"frames": frames, "seed": seed, "rows": rows}


def format_accuracy(res: dict) -> str:
    def f(v, fmt="6.3f"):
        return format(v, fmt) if v is not None else "   -  "

    lines = [f"vision-server bench --accuracy: {res['frames']} frames per scene (seed "
             f"{res['seed']}), model fitted from each camera's simulated chessboard", "",
             f"{'scene':>24s} {'found':>9s} {'wrong id':>8s} {'phantom':>7s} "
             f"{'pos mean':>8s} {'pos max':>7s} {'head mean':>9s} {'head p95':>8s} "
             f"{'ball mean':>9s}",
             f"{'':>24s} {'':>9s} {'':>8s} {'':>7s} {'cm':>8s} {'cm':>7s} {'deg':>9s} "
             f"{'deg':>8s} {'cm':>9s}"]
    for r in res["rows"]:
        found = f"{r['robots_found']}/{r['robots_true']}"
        lines.append(f"{r['scene']:>24s} {found:>9s} {r['wrong_id']:8d} "
                     f"{r['phantom'] + r['ball_phantom']:7d} {f(r['position_cm']['mean'], '8.3f')} "
                     f"{f(r['position_cm']['max'], '7.3f')} {f(r['heading_deg']['mean'], '9.2f')} "
                     f"{f(r['heading_deg']['p95'], '8.2f')} {f(r['ball_cm']['mean'], '9.3f')}")
    return "\n".join(lines)


# --- latency ----------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _subscriber(endpoint: str, key: str, n: int, ready, out) -> None:
    """In another process: receive frames, note capture-to-receipt latency."""
    import threading

    from vision_server.client import client_session

    s = client_session(endpoint)
    lat: list[float] = []
    done = threading.Event()
    last = [time.monotonic()]

    def on_sample(sample):
        now = time.time()
        msg = json.loads(sample.payload.to_bytes())
        lat.append((now - msg["t_capture"]) * 1e3)
        last[0] = time.monotonic()
        if msg["frame"] >= n - 1:
            done.set()

    sub = s.declare_subscriber(key, on_sample)
    ready.set()
    t0 = time.monotonic()
    # until the last frame, or 3 s without a sample once they flow (bounded either way)
    while not done.wait(0.2) and time.monotonic() - t0 < 120:
        if lat and time.monotonic() - last[0] > 3.0:
            break
    sub.undeclare()
    s.close()
    out.put(lat)


def run_latency_bench(frames: int = 1200, fps: float = 120.0, progress=None) -> dict:
    """The daemon's path from a captured frame to a subscriber in another process on loopback:
    a replay paced at `fps` through the real pipeline and Zenoh sink."""
    from calib.onnx_io import OnnxMapper
    from vision_server.daemon import Daemon
    from vision_server.pipeline import Pipeline
    from vision_server.sim import SimWorld
    from vision_server.sinks.zenoh import ZenohSink
    from vision_server.sources import monotonic_pacer

    cfg = Config()
    world = SimWorld(cfg, setups.preset("default"))
    imgs = [world.frame(i * 3) for i in range(60)]
    port = free_port()
    zc = ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[], multicast_scouting=False)
    ctx = multiprocessing.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    pipe = Pipeline(cfg, OnnxMapper(_model_for("default", cfg)), "bench")
    sink = ZenohSink(zc, "bench/vision", "")
    sink.start()
    proc = ctx.Process(target=_subscriber, args=(f"tcp/127.0.0.1:{port}", "bench/vision/frame",
                                                 frames, ready, out), daemon=True)
    proc.start()
    ready.wait(30)
    time.sleep(1.0)

    class Paced:
        name, state = "bench", "open"

        def __init__(self):
            self.i = 0
            self.pacer = monotonic_pacer(fps)  # as a camera or a paced replay delivers

        def open(self):
            pass

        def read(self, timeout_s):
            if self.i >= frames + 20:
                self.state = "ended"
                return None
            next(self.pacer)
            # A fresh buffer, as a camera's read decodes into (the same preloaded array every
            # time would be one no camera hands over: cold in memory, 60 frames ago).
            img = imgs[self.i % len(imgs)].copy()
            f = Frame(self.i, time.time(), img)
            self.i += 1
            return f

        def close(self):
            pass

    d = Daemon(cfg, Paced(), pipe, [sink])
    d.start()
    d.wait(frames / fps * 3 + 30)
    try:
        lat = out.get(timeout=30)
    finally:
        d.stop()
        proc.join(5)
    a = np.array(lat)
    st = d.status()
    res = {"fps": fps, "frames": len(a), "p50_ms": float(np.percentile(a, 50)),
           "p90_ms": float(np.percentile(a, 90)), "p99_ms": float(np.percentile(a, 99)),
           "max_ms": float(a.max()), "pipeline_ms": st["stages_ms"]["total"],
           "dropped": st["frames_dropped"]}
    if progress:
        progress(json.dumps(res))
    return res


def format_latency(r: dict) -> str:
    return ("vision-server bench --latency: capture to receipt at a Zenoh subscriber in another "
            f"process, loopback, {r['fps']:.0f} frames/s, {r['frames']} frames\n\n"
            f"{'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'pipeline ms':>12s} "
            f"{'dropped':>8s}\n"
            f"{r['p50_ms']:8.3f} {r['p90_ms']:8.3f} {r['p99_ms']:8.3f} {r['max_ms']:8.3f} "
            f"{r['pipeline_ms']:12.3f} {r['dropped']:8d}")


def run_relearn_bench(repeats: int = 3, fps: float = 60.0, progress=None) -> dict:
    """Time from a relearn request to a validated new model in use (with the warm worker),
    and what the frame loop dropped meanwhile, on the simulated field at `fps`."""
    import tempfile

    from calib.camera import Camera
    from vision_server.config import with_overrides
    from vision_server.daemon import Daemon
    from vision_server.pipeline import Pipeline
    from vision_server.relearn import Relearn
    from vision_server.sources.synthetic import SimSource
    from vision_server.store import ModelStore

    cfg = with_overrides(Config(), {"sim.fps": fps, "sim.period_s": 1.0,
                                    "calibration.frames": 3})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        store = ModelStore(tmp)
        src = SimSource(cfg)
        src.open()
        for _ in range(src.period_frames()):
            src.read(0.1)  # render the period before measuring
        d = Daemon(cfg, src, Pipeline(cfg))
        rl = Relearn(cfg, d, store)
        d.start()
        rl.start()
        try:
            for k in range(repeats):
                cam = Camera.overhead(position_cm=(5.0 * k, -3.0 * k), height_cm=230 + 5 * k,
                                      yaw_rad=0.05 * k)
                src.move_camera(cam)
                src.show_board(True)
                for _ in range(3):
                    src.read(0.1)
                time.sleep(0.3)
                drop0, out0, t0 = d.grab.dropped, d.frames_out, time.monotonic()
                res = rl.handle(json.dumps({"camera_height_cm": cam.center_cm[2],
                                            "force": True}).encode(), {}, lambda t: None)
                t_first = time.monotonic() - t0
                while rl.last.get("refinement") == "running" and time.monotonic() - t0 < 120:
                    time.sleep(0.02)
                t_refined = time.monotonic() - t0
                frames = d.frames_out - out0
                row = {"first_model_s": round(res.get("in_use_after_s", t_first), 3),
                       "first": res.get("architecture"),
                       "first_heldout_cm": res.get("heldout_error_cm"),
                       "refined_s": round(rl.last.get("in_use_after_s", t_refined), 3),
                       "refined": rl.last.get("architecture") if rl.last.get("ok") else
                       rl.last.get("error"),
                       "loop_fps": round(frames / max(time.monotonic() - t0, 1e-9), 1),
                       "dropped": d.grab.dropped - drop0, "ok": bool(res.get("ok"))}
                rows.append(row)
                src.show_board(False)
                if progress:
                    progress(json.dumps(row))
        finally:
            rl.stop()
            d.stop()
    return {"fps": fps, "rows": rows}


def format_relearn(r: dict) -> str:
    lines = [f"vision-server bench --relearn: request to validated model in use, warm worker, "
             f"simulated field at {r['fps']:.0f} frames/s", "",
             f"{'first model s':>14s} {'refined s':>10s} {'loop fps':>9s} {'dropped':>8s}  "
             "models"]
    for x in r["rows"]:
        lines.append(f"{x['first_model_s']:14.3f} {x['refined_s']:10.3f} {x['loop_fps']:9.1f} "
                     f"{x['dropped']:8d}  {x['first']} -> {x['refined']}")
    return "\n".join(lines)
