"""The frame message: one JSON object per frame, the same over Zenoh, `run --print` and the
tests (its JSON Schema ships in vision_server/schemas/frame.schema.json)."""

from __future__ import annotations

import json
import time

from vision_server.frame import FrameResult

SCHEMA_VERSION = 1


def _r(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(float(v), nd)


def frame_message(res: FrameResult, camera: str = "", t_sent_s: float | None = None) -> dict:
    b = res.ball
    return {
        "schema": SCHEMA_VERSION,
        "frame": res.frame,
        "t_capture": round(res.t_capture_s, 6),
        "t_sent": round(time.time() if t_sent_s is None else t_sent_s, 6),
        "camera": camera,
        "model": res.model_version,
        "ball": None if b is None else {
            "x": _r(b.x_cm), "y": _r(b.y_cm), "px": _r(b.px, 2), "py": _r(b.py, 2),
            "confidence": _r(b.confidence)},
        "robots": [{"team": r.team, "id": r.id, "x": _r(r.x_cm), "y": _r(r.y_cm),
                    "theta": _r(r.theta_rad, 4), "px": _r(r.px, 2), "py": _r(r.py, 2),
                    "confidence": _r(r.confidence)} for r in res.robots],
    }


def encode(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":")).encode()


def _num(v: float | None, fmt: str) -> str:
    return "null" if v is None else fmt % v


_TEAMS = {"yellow": '"yellow"', "blue": '"blue"'}  # (json.dumps of each, made once)


def encode_frame(res: FrameResult, camera: str = "", t_sent_s: float | None = None) -> bytes:
    """`encode(frame_message(res, camera))`, written out directly: the frame loop sends one per
    frame, and this takes a fifth of the time (a test holds the two equal)."""
    b = res.ball
    ball = "null" if b is None else (
        f'{{"x":{_num(b.x_cm, "%.3f")},"y":{_num(b.y_cm, "%.3f")},"px":{b.px:.2f},'
        f'"py":{b.py:.2f},"confidence":{b.confidence:.3f}}}')
    robots = ",".join(
        f'{{"team":{_TEAMS.get(r.team) or json.dumps(r.team)},"id":{r.id:d},'
        f'"x":{_num(r.x_cm, "%.3f")},"y":{_num(r.y_cm, "%.3f")},'
        f'"theta":{_num(r.theta_rad, "%.4f")},"px":{r.px:.2f},'
        f'"py":{r.py:.2f},"confidence":{r.confidence:.3f}}}' for r in res.robots)
    t_sent = time.time() if t_sent_s is None else t_sent_s
    return (f'{{"schema":{SCHEMA_VERSION},"frame":{res.frame:d},"t_capture":'
            f'{res.t_capture_s:.6f},"t_sent":{t_sent:.6f},"camera":{json.dumps(camera)},'
            f'"model":{json.dumps(res.model_version)},"ball":{ball},"robots":[{robots}]}}'
            ).encode()


def schema(name: str) -> dict:
    """The JSON Schema shipped with the package: "frame" or "status"."""
    from importlib import resources

    return json.loads(resources.files("vision_server").joinpath(
        f"schemas/{name}.schema.json").read_text(encoding="utf-8"))
