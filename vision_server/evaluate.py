"""Accuracy against the simulator's ground truth: what the pipeline publishes, compared in
centimetres and degrees with truth.jsonl (used by the tests and `vision-server bench`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vision_server.frame import FrameResult


@dataclass
class Accuracy:
    frames: int = 0
    robots_true: int = 0
    robots_found: int = 0
    wrong_id: int = 0  # published with an id or team that no true robot nearby has
    phantom: int = 0  # published where no robot is
    balls_true: int = 0
    balls_found: int = 0
    ball_phantom: int = 0
    pos_err_cm: list = field(default_factory=list)
    heading_err_deg: list = field(default_factory=list)
    ball_err_cm: list = field(default_factory=list)

    def add(self, res: FrameResult, truth: dict, match_radius_cm: float = 5.0) -> None:
        self.frames += 1
        true = {(r["team"], r["id"]): r for r in truth["robots"]}
        self.robots_true += len(true)
        for r in res.robots:
            t = true.get((r.team, r.id))
            if t is None or r.x_cm is None:
                # a robot we published that is not in the truth under that name: is there a
                # true robot there (then its id was misread) or nothing at all?
                near = any(math.hypot(r.x_cm - q["x_cm"], r.y_cm - q["y_cm"]) < match_radius_cm
                           for q in truth["robots"]) if r.x_cm is not None else False
                if near:
                    self.wrong_id += 1
                else:
                    self.phantom += 1
                continue
            d = math.hypot(r.x_cm - t["x_cm"], r.y_cm - t["y_cm"])
            if d > match_radius_cm:
                self.wrong_id += 1  # the name of one robot on another
                continue
            self.robots_found += 1
            self.pos_err_cm.append(d)
            e = (r.theta_rad - t["theta_rad"] + math.pi) % (2 * math.pi) - math.pi
            self.heading_err_deg.append(abs(math.degrees(e)))
        b, tb = res.ball, truth.get("ball")
        if tb is not None:
            self.balls_true += 1
        if b is not None and b.x_cm is not None:
            if tb is None or math.hypot(b.x_cm - tb["x_cm"], b.y_cm - tb["y_cm"]) > 10:
                self.ball_phantom += 1
            else:
                self.balls_found += 1
                self.ball_err_cm.append(math.hypot(b.x_cm - tb["x_cm"], b.y_cm - tb["y_cm"]))

    def summary(self) -> dict:
        def st(v):
            a = np.asarray(v, float)
            return {"mean": float(a.mean()) if a.size else None,
                    "median": float(np.median(a)) if a.size else None,
                    "p95": float(np.percentile(a, 95)) if a.size else None,
                    "max": float(a.max()) if a.size else None}

        return {"frames": self.frames, "robots_true": self.robots_true,
                "robots_found": self.robots_found,
                "found_fraction": self.robots_found / max(self.robots_true, 1),
                "wrong_id": self.wrong_id, "phantom": self.phantom,
                "balls_true": self.balls_true, "balls_found": self.balls_found,
                "ball_phantom": self.ball_phantom,
                "position_cm": st(self.pos_err_cm), "heading_deg": st(self.heading_err_deg),
                "ball_cm": st(self.ball_err_cm)}


def mjpg(img: np.ndarray, quality: int = 80) -> np.ndarray:
    """What a USB webcam's MJPG stream does to a frame: JPEG with 4:2:0 chroma."""
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality,
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def dimmed(img: np.ndarray, gains_bgr=(0.6, 0.66, 0.72)) -> np.ndarray:
    """A frame as a darker, slightly warm exposure shows it (per-channel gains)."""
    return np.clip(np.rint(img * np.asarray(gains_bgr, np.float32)), 0, 255).astype(np.uint8)


def settle(pipeline, img: np.ndarray, timeout_s: float = 5.0) -> None:
    """Frames of `img` until the pipeline's carpet balance has nothing more to change (it
    samples every few frames and builds its tables in a thread), bounded in time."""
    import time

    from vision_server.detect.balance import PERIOD_FRAMES
    from vision_server.frame import Frame

    deadline = time.monotonic() + timeout_s
    bal = pipeline.balance
    while True:
        before = bal.rebuilds if bal else 0
        for _ in range(PERIOD_FRAMES + 1):
            pipeline.process(Frame(0, 0.0, img))
        while bal is not None and bal.building and time.monotonic() < deadline:
            time.sleep(0.002)
        pipeline.process(Frame(0, 0.0, img))  # takes up a table that is ready
        if bal is None or bal.rebuilds == before or time.monotonic() > deadline:
            return


def replay_accuracy(world, pipeline, indices, effects=None, encode=None) -> dict:
    """The pipeline on frames `indices` of a simulated world (rendered with `effects`, then
    passed through `encode`, e.g. `mjpg`), against their ground truth: `Accuracy.summary()`."""
    from vision_server.frame import Frame

    acc = Accuracy()
    for i in indices:
        img = world.frame(i, effects)
        if encode is not None:
            img = encode(img)
        acc.add(pipeline.process(Frame(i, float(i), img)), world.truth(i))
    return acc.summary()

