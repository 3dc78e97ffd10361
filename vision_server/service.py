"""The service as a whole: configuration in, a running daemon with its sinks and control plane
out, stopped cleanly on SIGTERM or SIGINT, reconfigured on SIGHUP."""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time

from vision_server.config import Config, ConfigError, load_config
from vision_server.daemon import Daemon
from vision_server.pipeline import Pipeline
from vision_server.sinks import PrintSink
from vision_server.sources import open_source
from vision_server.startup import choose_model
from vision_server.store import ModelStore

log = logging.getLogger(__name__)


class Service:
    def __init__(self, cfg: Config, config_file: str = "command line", print_frames: bool = False,
                 max_frames: int = 0) -> None:
        self.cfg = cfg
        self.config_file = config_file
        self.source = open_source(cfg, config_file)
        self.store = ModelStore(cfg.store.dir, cfg.store.keep)
        self.source.open()
        mapper, version, how = choose_model(cfg, self.source, self.store, config_file)
        log.info("model: %s", how)
        self.pipeline = Pipeline(cfg, mapper, version)
        sinks = []
        if print_frames:
            sinks.append(PrintSink(cfg.camera.name))
        if cfg.serial.port:
            from vision_server.sinks.serial import SerialSink

            sinks.append(SerialSink(cfg.serial, getattr(self.source, "fps", 60.0)))
        self.daemon = Daemon(cfg, self.source, self.pipeline, sinks, max_frames)
        self.daemon.notes["model"] = how
        self.session = None
        self.control = None
        self.relearn = None
        if cfg.zenoh.enabled:
            self._open_zenoh()
        self._stop = threading.Event()
        self._reload = threading.Event()

    def _open_zenoh(self) -> None:
        from vision_server.control import Control
        from vision_server.relearn import Relearn
        from vision_server.sinks.zenoh import ZenohSink, open_session

        try:
            self.session = open_session(self.cfg.zenoh)
        except Exception as e:  # noqa: BLE001 - zenoh reports bad endpoints as ZError
            raise ConfigError(self.config_file, "zenoh", f"cannot open a Zenoh session: {e}"
                              ) from None
        prefix = self.cfg.prefix
        self.daemon.sinks.append(ZenohSink(self.cfg.zenoh, prefix, self.cfg.camera.name,
                                           self.daemon.status, self.cfg.status.period_s,
                                           session=self.session))
        self.relearn = Relearn(self.cfg, self.daemon, self.store)
        self.control = Control(self.session, prefix, self.daemon, self.snapshot_png,
                               self.relearn, self.cfg.control.token,
                               self.cfg.control.max_payload_bytes)

    def snapshot_png(self) -> bytes:
        """The newest frame annotated (taken in the loop thread, drawn here)."""
        from vision_server.snapshot import annotate, png

        frame, res = self.daemon.submit(lambda d: (d.last_frame, d.last_result)).result(5)
        if frame is None:
            raise RuntimeError("no frame yet")
        return png(annotate(frame.bgr, res, self.pipeline))

    def start(self) -> None:
        self.daemon.start()
        if self.control is not None:
            self.control.start()
        if self.relearn is not None:
            self.relearn.start()

    def stop(self) -> None:
        if self.control is not None:
            self.control.stop()
        if self.relearn is not None:
            self.relearn.stop()
        self.daemon.stop()
        if self.session is not None:
            self.session.close()

    def reload_(self) -> None:
        """SIGHUP: new colour thresholds and marker settings, without a restart."""
        if self.config_file == "command line":
            log.warning("SIGHUP: no configuration file to reload")
            return
        try:
            new = load_config(self.config_file)
        except ConfigError as e:
            log.error("SIGHUP: configuration not reloaded: %s", e)
            return
        cfg = self.cfg
        import dataclasses

        cfg = dataclasses.replace(cfg, colors=new.colors, markers=new.markers, detect=new.detect,
                                  field=new.field)
        self.daemon.submit(lambda d: d.pipeline.reconfigure_(cfg)).result(timeout=5)
        self.cfg = cfg
        log.info("SIGHUP: colour thresholds, markers, detection limits and field mask reloaded")

    def run(self, seconds: float = 0.0) -> int:
        """Run until the source ends, `seconds` pass, or a signal; then stop cleanly."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, lambda *_: self._stop.set())
            if hasattr(signal, "SIGHUP"):
                handlers[signal.SIGHUP] = signal.signal(signal.SIGHUP,
                                                        lambda *_: self._reload.set())
        from vision_server.sdnotify import Notifier

        notifier = Notifier()
        self.start()
        notifier.ready(f"running on {self.source.name}")
        t0 = time.monotonic()
        last_report = t0
        last_dog = 0.0
        dog_every = notifier.watchdog_s / 3 if notifier.watchdog_s else 0.0
        try:
            while not self._stop.is_set() and not self.daemon.done.is_set():
                self._stop.wait(0.1)
                if self._reload.is_set():
                    self._reload.clear()
                    self.reload_()
                now = time.monotonic()
                if seconds and now - t0 >= seconds:
                    break
                # The watchdog is fed only while the frame loop itself is alive: a hung loop
                # gets the daemon restarted by systemd.
                if dog_every and now - last_dog >= dog_every and now - self.daemon.heartbeat < 5:
                    notifier.watchdog()
                    last_dog = now
                if now - last_report >= 5.0:
                    last_report = now
                    st = self.daemon.status()
                    notifier.status(f"{st['fps']} fps, camera {st['source']['state']}, model "
                                    f"{st['model']['version']}")
                    log.info("%d frames, %d fps, %d dropped, latency p50 %s ms, pipeline %s ms, "
                             "camera %s, model %s", st["frames_out"], st["fps"],
                             st["frames_dropped"], st["latency_ms"]["p50"],
                             st["stages_ms"]["total"], st["source"]["state"],
                             st["model"]["version"])
        finally:
            notifier.stopping()
            self.stop()
            for sig, h in handlers.items():
                signal.signal(sig, h)
        st = self.daemon.status()
        print(f"vision-server: {st['frames_out']} frames in {st['uptime_s']:.1f} s, "
              f"{st['frames_dropped']} dropped by the grab queue, model {st['model']['version']}",
              file=sys.stderr)
        return 0
