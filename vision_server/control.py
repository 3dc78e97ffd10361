"""The control plane: Zenoh queryables `{prefix}/status`, `{prefix}/model`,
`{prefix}/snapshot`, `{prefix}/relearn` and `{prefix}/rollback`. Each request is answered in
Zenoh's thread; anything that touches the pipeline runs as a job in the frame loop. Requests
are checked before anything is done: size limit, JSON, known fields, the token where set.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable

import zenoh

from vision_server.daemon import Daemon

log = logging.getLogger(__name__)


class RequestError(Exception):
    """A request refused before anything was done; `reason` is the machine-readable word."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def parse_json(payload: bytes, allowed: set[str], max_bytes: int) -> dict:
    """The request's JSON options: empty payload -> {}; anything else must be an object with
    known keys only."""
    if len(payload) > max_bytes:
        raise RequestError("too_large", f"request of {len(payload)} bytes exceeds the limit of "
                           f"{max_bytes} (control.max_payload_bytes)")
    if not payload.strip():
        return {}
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RequestError("malformed", f"not JSON: {e}") from None
    if not isinstance(obj, dict):
        raise RequestError("malformed", f"expected a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise RequestError("malformed", f"unknown field(s) {unknown}; known: {sorted(allowed)}")
    return obj


class Control:
    def __init__(self, session: zenoh.Session, prefix: str, daemon: Daemon,
                 snapshot_fn: Callable[[], bytes] | None = None, relearn=None,
                 token: str = "", max_payload_bytes: int = 16_000_000) -> None:
        self.session = session
        self.prefix = prefix
        self.daemon = daemon
        self.snapshot_fn = snapshot_fn
        self.relearn = relearn
        self.token = token
        self.max_payload_bytes = max_payload_bytes
        self._queryables = []
        self.requests = 0
        self.refused = 0
        self._lock = threading.Lock()

    def start(self) -> None:
        routes = {"status": self._status, "model": self._model, "snapshot": self._snapshot,
                  "relearn": self._relearn, "rollback": self._rollback}
        for name, fn in routes.items():
            key = f"{self.prefix}/{name}"
            self._queryables.append(self.session.declare_queryable(
                key, lambda q, fn=fn, key=key: self._answer(q, fn, key)))
        log.info("control plane: queryables %s/{%s}", self.prefix, ",".join(routes))

    def stop(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._queryables = []

    # --- dispatch -----------------------------------------------------------------------

    def _answer(self, query: zenoh.Query, fn, key: str) -> None:
        with self._lock:
            self.requests += 1
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            params = dict(query.parameters) if query.parameters is not None else {}
            body, encoding = fn(payload, params)
        except RequestError as e:
            with self._lock:
                self.refused += 1
            body, encoding = json.dumps({"ok": False, "reason": e.reason, "error": str(e)}), None
        except Exception as e:  # noqa: BLE001 - a bug answers as an error, never kills Zenoh
            log.exception("control: %s failed", key)
            body, encoding = json.dumps({"ok": False, "reason": "internal", "error": str(e)}), None
        try:
            query.reply(key, body, encoding=encoding or zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001
            log.error("control: reply on %s failed: %s", key, e)

    def check_token(self, given: str | None) -> None:
        if self.token and given != self.token:
            raise RequestError("not_authorised", "this request needs the control token "
                               "(control.token); give it as the `token` field or ?token=")

    # --- routes -------------------------------------------------------------------------

    def _status(self, payload: bytes, params: dict):
        parse_json(payload, set(), self.max_payload_bytes)
        return json.dumps(self.daemon.status()), None

    def _model(self, payload: bytes, params: dict):
        parse_json(payload, set(), self.max_payload_bytes)
        m = self.daemon.pipeline.mapper
        if m is None:
            return json.dumps({"ok": True, "model": None, "calibrated": False}), None
        return json.dumps({"ok": True, "calibrated": True, "version": self.daemon.pipeline.version,
                           "model": m.info()}), None

    def _snapshot(self, payload: bytes, params: dict):
        parse_json(payload, set(), self.max_payload_bytes)
        if self.snapshot_fn is None:
            raise RequestError("unavailable", "snapshots are not available")
        return self.snapshot_fn(), zenoh.Encoding.IMAGE_PNG

    def _relearn(self, payload: bytes, params: dict):
        if self.relearn is None:
            raise RequestError("unavailable", "relearn is not available on this daemon")
        return json.dumps(self.relearn.handle(payload, params, self.check_token)), None

    def _rollback(self, payload: bytes, params: dict):
        opts = parse_json(payload, {"token"}, self.max_payload_bytes)
        self.check_token(opts.get("token", params.get("token")))
        if self.relearn is None:
            raise RequestError("unavailable", "no model store on this daemon")
        return json.dumps(self.relearn.rollback()), None
