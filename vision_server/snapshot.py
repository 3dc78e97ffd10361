"""An annotated frame for the operator: colour classes, the field mask, the mapped 10 cm grid,
each robot's team, id and heading, and the ball."""

from __future__ import annotations

import math

import cv2
import numpy as np

from vision_server.detect.colors import SEED_BIT
from vision_server.frame import FrameResult
from vision_server.pipeline import Pipeline, points_in_polygon

TEAM_BGR = {"yellow": (0, 220, 255), "blue": (255, 120, 0)}


def _field_of_pixels(mapper, w: int, h: int, step: int = 2):
    u, v = np.meshgrid(np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float))
    px = np.stack([u.ravel(), v.ravel()], -1)
    f = mapper(px)
    if hasattr(mapper, "valid"):
        f[~mapper.valid(px)] = np.nan
    return f.reshape(u.shape + (2,))


def annotate(bgr: np.ndarray, res: FrameResult | None, pipeline: Pipeline,
             grid_cm: float = 10.0) -> np.ndarray:
    h, w = bgr.shape[:2]
    out = bgr.copy()
    # Colour classes: every classified pixel tinted with its class's configured colour.
    cls = pipeline.colors.classify(bgr) & ~np.uint8(SEED_BIT)
    tint = pipeline.colors.nominal_bgr[cls].astype(np.float32)
    marked = cls > 0
    out[marked] = (0.55 * out[marked] + 0.45 * tint[marked]).astype(np.uint8)
    mapper = pipeline.mapper
    if mapper is not None:
        step = 2
        f = _field_of_pixels(mapper, w, h, step)
        ok = np.isfinite(f).all(axis=-1)
        gx = np.floor(np.nan_to_num(f[..., 0]) / grid_cm)
        gy = np.floor(np.nan_to_num(f[..., 1]) / grid_cm)
        line = np.zeros(gx.shape, bool)
        line[:, 1:] |= gx[:, 1:] != gx[:, :-1]
        line[1:, :] |= gy[1:, :] != gy[:-1, :]
        line &= ok
        grid = cv2.resize(line.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        out[grid] = (0.5 * out[grid] + 0.5 * np.array([255, 255, 255])).astype(np.uint8)
        inside = points_in_polygon(pipeline.mask, np.nan_to_num(f.reshape(-1, 2), nan=1e9))
        inside = (inside.reshape(gx.shape) & ok).astype(np.uint8)
        inside = cv2.resize(inside, (w, h), interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, (0, 0, 255), 2)
    if res is not None:
        for r in res.robots:
            c = (int(round(r.px)), int(round(r.py)))
            col = TEAM_BGR.get(r.team, (255, 255, 255))
            cv2.circle(out, c, 9, col, 1, cv2.LINE_AA)
            if r.theta_rad is not None:
                # the heading drawn in the image: where the field direction maps, near the robot
                d = _image_direction(mapper, r)
                cv2.arrowedLine(out, c, (int(c[0] + 16 * d[0]), int(c[1] + 16 * d[1])), col, 1,
                                cv2.LINE_AA, tipLength=0.3)
            cv2.putText(out, f"{r.team[0].upper()}{r.id}", (c[0] + 10, c[1] - 8),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
        if res.ball is not None:
            b = (int(round(res.ball.px)), int(round(res.ball.py)))
            cv2.circle(out, b, 7, (0, 128, 255), 2, cv2.LINE_AA)
        label = f"frame {res.frame}  model {res.model_version or 'none'}  robots {len(res.robots)}"
        cv2.putText(out, label, (8, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return out


def _image_direction(mapper, r) -> tuple[float, float]:
    """Unit pixel direction of the robot's heading (from the model's local Jacobian)."""
    if mapper is None:
        return (math.cos(r.theta_rad), -math.sin(r.theta_rad))
    p = np.array([[r.px, r.py]])
    j = np.stack([(mapper(p + [1.0, 0]) - mapper(p - [1.0, 0]))[0] / 2,
                  (mapper(p + [0, 1.0]) - mapper(p - [0, 1.0]))[0] / 2], axis=1)
    try:
        d = np.linalg.solve(j, [math.cos(r.theta_rad), math.sin(r.theta_rad)])
    except np.linalg.LinAlgError:
        return (1.0, 0.0)
    d /= max(np.linalg.norm(d), 1e-12)
    return float(d[0]), float(d[1])


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
