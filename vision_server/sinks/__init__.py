"""Outputs. A sink has `start()`, `publish(result)`, `stop()` and `status()`; it never raises
into the frame loop and never blocks it: a failing sink counts, reports and recovers by itself.
"""

from __future__ import annotations

import sys

from vision_server.frame import FrameResult
from vision_server.messages import encode_frame


class PrintSink:
    """One JSON frame message per line on standard output (`run --print`)."""

    name = "print"

    def __init__(self, camera: str = "", stream=None) -> None:
        self.camera = camera
        self.stream = stream or sys.stdout
        self.sent = 0
        self.failed = 0

    def start(self) -> None:
        pass

    def publish(self, res: FrameResult) -> None:
        try:
            self.stream.write(encode_frame(res, self.camera).decode() + "\n")
            self.stream.flush()
            self.sent += 1
        except (OSError, ValueError):  # a closed pipe: count it, keep the loop going
            self.failed += 1

    def stop(self) -> None:
        pass

    def status(self) -> dict:
        return {"sent": self.sent, "failed": self.failed}
