"""Replay of a recorded video or an image folder, paced at the recorded rate or as fast as
possible, optionally looping. A file that cannot be decoded is an error naming it and the frame.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2

from vision_server.config import SourceConfig
from vision_server.frame import Frame
from vision_server.sources import SourceError, monotonic_pacer

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}


class _Replay:
    def __init__(self, path: str, cfg: SourceConfig) -> None:
        self.path = path
        self.cfg = cfg
        self.state = "closed"
        self.index = 0  # frames delivered, over every loop
        self.fps = cfg.replay_fps
        self._pacer = None

    def _pace(self) -> None:
        if not self.cfg.fast:
            if self._pacer is None:
                self._pacer = monotonic_pacer(self.fps)
            next(self._pacer)

    def _emit(self, img) -> Frame:
        f = Frame(self.index, time.time(), img, time.monotonic())
        self.index += 1
        return f


class VideoSource(_Replay):
    def __init__(self, path: str, cfg: SourceConfig) -> None:
        super().__init__(path, cfg)
        self.name = f"video:{path}"
        self._cap = None
        self._pos = 0  # frame number within the file
        self._count = 0

    def open(self) -> None:
        if not Path(self.path).is_file():
            raise SourceError(f"{self.path}: no such video file")
        self._cap = cv2.VideoCapture(self.path)
        if not self._cap.isOpened():
            raise SourceError(f"{self.path}: OpenCV cannot open this video")
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and 0 < fps < 1000 else self.cfg.replay_fps
        self._count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self._pos = 0
        self.state = "open"
        log.info("replaying %s: %d frames at %.1f fps%s", self.path, self._count, self.fps,
                 " (as fast as possible)" if self.cfg.fast else "")

    def read(self, timeout_s: float) -> Frame | None:
        if self.state != "open":
            return None
        self._pace()
        ok, img = self._cap.read()
        if not ok or img is None:
            if self._count and self._pos < self._count:
                self.state = "failed"
                raise SourceError(f"{self.path}: cannot decode frame {self._pos} of {self._count} "
                                  "(corrupt or truncated file)")
            if self._pos == 0:
                self.state = "failed"
                raise SourceError(f"{self.path}: no frame could be decoded")
            if self.cfg.loop:
                self._cap.release()
                self.open()
                return self.read(timeout_s)
            self.state = "ended"
            return None
        self._pos += 1
        return self._emit(img)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self.state = "closed" if self.state != "ended" else "ended"


class ImageFolderSource(_Replay):
    def __init__(self, path: str, cfg: SourceConfig) -> None:
        super().__init__(path, cfg)
        self.name = f"images:{path}"
        self._files: list[Path] = []
        self._pos = 0

    def open(self) -> None:
        d = Path(self.path)
        if not d.is_dir():
            raise SourceError(f"{self.path}: no such folder")
        self._files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise SourceError(f"{self.path}: no images (png, jpg, bmp, tif) in this folder")
        self._pos = 0
        self.state = "open"
        log.info("replaying %d images from %s at %.1f fps", len(self._files), self.path, self.fps)

    def read(self, timeout_s: float) -> Frame | None:
        if self.state != "open":
            return None
        if self._pos >= len(self._files):
            if not self.cfg.loop:
                self.state = "ended"
                return None
            self._pos = 0
        self._pace()
        f = self._files[self._pos]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            self.state = "failed"
            raise SourceError(f"{f}: not a readable image (frame {self._pos})")
        self._pos += 1
        return self._emit(img)

    def close(self) -> None:
        if self.state == "open":
            self.state = "closed"
