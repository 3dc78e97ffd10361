"""The model store: versioned ONNX files written atomically (temporary file, fsync, rename), a
`current` pointer written the same way, older versions kept for rollback. A file that fails to
load never becomes current; a current file that has gone bad is replaced by the newest older
one that loads, loudly.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import onnx

from calib.errors import ModelFileError
from calib.onnx_io import OnnxMapper

log = logging.getLogger(__name__)

_NAME = re.compile(r"^v(\d{6})\.onnx$")


class StoreError(Exception):
    """The store could not do what was asked; what was there before is unchanged."""


@dataclass(frozen=True)
class Loaded:
    version: str
    path: Path
    mapper: OnnxMapper


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a crash leaves either the old file or the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class ModelStore:
    def __init__(self, directory: str | Path, keep: int = 5) -> None:
        self.dir = Path(directory)
        self.versions_dir = self.dir / "versions"
        self.pointer = self.dir / "current"
        self.keep = keep

    # --- reading --------------------------------------------------------------------------

    def versions(self) -> list[str]:
        if not self.versions_dir.is_dir():
            return []
        return sorted(m.group(0)[:-5] for p in self.versions_dir.iterdir()
                      if (m := _NAME.match(p.name)))

    def path_of(self, version: str) -> Path:
        return self.versions_dir / f"{version}.onnx"

    def current_version(self) -> str | None:
        try:
            v = self.pointer.read_text(encoding="utf-8").strip()
        except OSError:
            return None
        return v or None

    def load(self, version: str) -> Loaded:
        path = self.path_of(version)
        return Loaded(version, path, OnnxMapper(path))

    def load_current(self) -> Loaded | None:
        """The current model; if its file is unreadable, the newest older one that loads
        becomes current (and the bad file is set aside as *.corrupt). None if the store is
        empty."""
        cur = self.current_version()
        if cur is None:
            return None
        try:
            return self.load(cur)
        except ModelFileError as e:
            log.error("model store: current model %s is unusable (%s); falling back", cur, e)
        for v in reversed(self.versions()):
            if v >= cur:
                continue
            try:
                loaded = self.load(v)
            except ModelFileError as e:
                log.error("model store: %s is unusable too (%s)", v, e)
                continue
            self._set_aside(cur)
            atomic_write(self.pointer, (v + "\n").encode())
            log.error("model store: now using the previous model %s instead of %s", v, cur)
            return loaded
        raise StoreError(f"{self.dir}: current model {cur} is unusable and no older model loads")

    def _set_aside(self, version: str) -> None:
        p = self.path_of(version)
        try:
            os.replace(p, p.with_suffix(".onnx.corrupt"))
        except OSError:
            pass

    # --- writing --------------------------------------------------------------------------

    def next_version(self) -> str:
        vs = self.versions()
        n = int(vs[-1][1:]) + 1 if vs else 1
        # versions set aside as corrupt still hold their numbers
        for p in self.versions_dir.glob("v*.onnx.corrupt") if self.versions_dir.is_dir() else []:
            m = re.match(r"^v(\d{6})", p.name)
            if m:
                n = max(n, int(m.group(1)) + 1)
        return f"v{n:06d}"

    def put(self, model_bytes: bytes, make_current: bool = True) -> Loaded:
        """Store a model as the next version (its metadata `version` set to it), check that
        it loads, and make it current. On any failure nothing changes."""
        version = self.next_version()
        try:
            model = onnx.load_from_string(model_bytes)
        except Exception as e:  # noqa: BLE001 - onnx raises several decode errors
            raise StoreError(f"not an ONNX model: {e}") from None
        props = {p.key: p.value for p in model.metadata_props}
        props["version"] = version
        onnx.helper.set_model_props(model, props)
        data = model.SerializeToString()
        try:
            probe = OnnxMapper(data, name=version)
        except ModelFileError as e:
            raise StoreError(f"the new model does not load: {e}") from None
        path = self.path_of(version)
        try:
            atomic_write(path, data)
            if make_current:
                atomic_write(self.pointer, (version + "\n").encode())
        except OSError as e:
            try:
                if make_current and self.current_version() != version:
                    path.unlink(missing_ok=True)
            except OSError:
                pass
            raise StoreError(f"cannot write the model to {self.dir}: {e.strerror or e}") from None
        self._prune()
        log.info("model store: %s stored%s", version, " and current" if make_current else "")
        return Loaded(version, path, probe)

    def rollback(self) -> Loaded:
        """Make the newest version older than the current one current again."""
        cur = self.current_version()
        older = [v for v in self.versions() if cur is None or v < cur]
        for v in reversed(older):
            try:
                loaded = self.load(v)
            except ModelFileError as e:
                log.error("model store: cannot roll back to %s: %s", v, e)
                continue
            atomic_write(self.pointer, (v + "\n").encode())
            log.warning("model store: rolled back from %s to %s", cur, v)
            return loaded
        raise StoreError(f"no model older than {cur} to roll back to")

    def _prune(self) -> None:
        cur = self.current_version()
        vs = self.versions()
        for v in vs[:-(self.keep + 1)]:
            if v != cur:
                try:
                    self.path_of(v).unlink()
                except OSError:
                    pass
