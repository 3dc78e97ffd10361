"""Client side of the daemon's Zenoh interface: the `watch`, `snapshot`, `relearn`, `rollback`
and `status` commands. Sessions connect to the given endpoint only (multicast scouting off)."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from vision_server.config import ZenohConfig
from vision_server.sinks.zenoh import open_session

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def client_session(endpoint: str) -> zenoh.Session:
    return open_session(ZenohConfig(mode="peer", connect=[endpoint], listen=[],
                                    multicast_scouting=False))


def query(session: zenoh.Session, key: str, payload: bytes = b"", timeout_s: float = 10.0
          ) -> tuple[bytes, str]:
    """The first reply to a get: (payload, encoding). Raises TimeoutError without one."""
    for reply in session.get(key, payload=payload or None, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes(), str(reply.ok.encoding)
        return reply.err.payload.to_bytes(), "error"
    raise TimeoutError(f"no answer on {key} within {timeout_s:.0f} s (is the daemon running and "
                       "reachable on that endpoint?)")


def watch(endpoint: str, prefix: str, seconds: float = 0.0, out=None) -> int:
    """A live table of robots and ball, fps and latency, redrawn a few times a second."""
    out = out or sys.stdout
    s = client_session(endpoint)
    latest: dict = {}
    status: dict = {}
    lat: list[float] = []
    count = [0]
    lock = threading.Lock()

    def on_frame(sample):
        now = time.time()
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with lock:
            latest.clear()
            latest.update(msg)
            lat.append((now - msg["t_capture"]) * 1e3)
            del lat[:-300]
            count[0] += 1

    def on_status(sample):
        try:
            status.update(json.loads(sample.payload.to_bytes()))
        except ValueError:
            pass

    subs = [s.declare_subscriber(f"{prefix}/frame", on_frame),
            s.declare_subscriber(f"{prefix}/status", on_status)]
    t0 = time.monotonic()
    tty = hasattr(out, "isatty") and out.isatty()
    try:
        while not seconds or time.monotonic() - t0 < seconds:
            time.sleep(0.25)
            with lock:
                text = _table(latest, status, sorted(lat), count[0])
            out.write(("\x1b[H\x1b[2J" if tty else "") + text + "\n")
            out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        for sub in subs:
            sub.undeclare()
        s.close()
    return 0 if count[0] else 1


def _table(msg: dict, status: dict, lat: list[float], n: int) -> str:
    if not msg:
        return "waiting for frames ..."
    p50 = lat[len(lat) // 2] if lat else float("nan")
    lines = [f"frame {msg['frame']}  model {msg.get('model') or '-'}  received {n}  "
             f"fps {status.get('fps', '?')}  latency p50 {p50:.2f} ms (capture to here)  "
             f"camera {status.get('source', {}).get('state', '?')}",
             f"{'team':7s} {'id':>3s} {'x cm':>8s} {'y cm':>8s} {'theta deg':>10s} {'conf':>5s}"]
    for r in sorted(msg.get("robots", []), key=lambda r: (r["team"], r["id"])):
        th = "" if r["theta"] is None else f"{r['theta'] * 57.29578:10.1f}"
        x = "" if r["x"] is None else f"{r['x']:8.1f}"
        y = "" if r["y"] is None else f"{r['y']:8.1f}"
        lines.append(f"{r['team']:7s} {r['id']:3d} {x:>8s} {y:>8s} {th:>10s} "
                     f"{r['confidence']:5.2f}")
    b = msg.get("ball")
    lines.append("ball    " + ("-" if b is None else
                              f"    {b['x'] if b['x'] is None else round(b['x'], 1)!s:>8s} "
                              f"{b['y'] if b['y'] is None else round(b['y'], 1)!s:>8s}"))
    return "\n".join(lines)


def snapshot(endpoint: str, prefix: str, out_path: str, timeout_s: float = 10.0) -> int:
    s = client_session(endpoint)
    try:
        time.sleep(0.3)  # let the session find the daemon before asking
        data, enc = query(s, f"{prefix}/snapshot", timeout_s=timeout_s)
    finally:
        s.close()
    if not data.startswith(b"\x89PNG"):
        print(f"vision-server snapshot: {data.decode(errors='replace')}", file=sys.stderr)
        return 1
    Path(out_path).write_bytes(data)
    print(f"wrote {out_path} ({len(data)} bytes)")
    return 0


def call(endpoint: str, key: str, payload: bytes, timeout_s: float) -> dict:
    s = client_session(endpoint)
    try:
        time.sleep(0.3)
        data, _ = query(s, key, payload, timeout_s)
    finally:
        s.close()
    return json.loads(data)
