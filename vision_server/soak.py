"""`vision-server bench --soak N`: N frames through the whole daemon (the simulated source,
the pipeline, Zenoh to a subscriber and serial to a pseudo-terminal), printing frames per second
over time and resident memory at the start and the end, and accounting for every frame."""

from __future__ import annotations

import os
import threading
import time

from vision_server.config import Config, SerialConfig, ZenohConfig, with_overrides


def rss_mb() -> float:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_soak(frames: int, progress=None, warmup: int = 300, fps: float = 100.0) -> dict:
    from calib.onnx_io import OnnxMapper
    from vision_server.bench import _model_for, free_port
    from vision_server.client import client_session
    from vision_server.daemon import Daemon
    from vision_server.pipeline import Pipeline
    from vision_server.sinks.serial import SerialSink
    from vision_server.sinks.zenoh import ZenohSink
    from vision_server.sources.synthetic import SimSource

    # The simulated camera paced at `fps` (a real camera does not deliver faster than its rate).
    cfg = with_overrides(Config(), {"sim.fps": fps, "sim.period_s": 1.0})
    pipe = Pipeline(cfg, OnnxMapper(_model_for("default", cfg)), "soak")
    src = SimSource(cfg)
    src.open()
    for _ in range(src.period_frames()):  # render the period once, before measuring
        src.read(0.1)
    port = free_port()
    zsink = ZenohSink(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[]), "soak/vision")
    master, slave = os.openpty()
    ssink = SerialSink(SerialConfig(port=os.ttyname(slave), baud=4_000_000, queue=4), fps)
    received = [0]
    sub_session = client_session(f"tcp/127.0.0.1:{port}")
    sub = sub_session.declare_subscriber("soak/vision/frame",
                                         lambda s: received.__setitem__(0, received[0] + 1))
    stop_drain = threading.Event()
    serial_bytes = [0]

    def drain():
        os.set_blocking(master, False)
        while not stop_drain.is_set():
            try:
                serial_bytes[0] += len(os.read(master, 1 << 16))
            except BlockingIOError:
                time.sleep(0.002)
            except OSError:
                break

    threading.Thread(target=drain, daemon=True).start()
    d = Daemon(cfg, src, pipe, [zsink, ssink], max_frames=frames + warmup)
    d.start()
    t0 = time.monotonic()
    samples = []
    rss_start = None
    last_n, last_t = 0, t0
    report_every = max(1000, frames // 20)
    while not d.done.wait(0.5):
        n, t = d.frames_out, time.monotonic()
        if rss_start is None and n >= warmup:
            rss_start, t_start, n_start = rss_mb(), t, n
        if n - last_n >= report_every:
            fps = (n - last_n) / (t - last_t)
            samples.append({"frames": n, "t_s": round(t - t0, 1), "fps": round(fps, 1),
                            "rss_mb": round(rss_mb(), 1)})
            if progress:
                progress(f"{n:8d} frames  {fps:7.1f} fps  {rss_mb():7.1f} MB")
            last_n, last_t = n, t
    t_end = time.monotonic()
    rss_end = rss_mb()
    time.sleep(0.5)
    st = d.status()
    d.stop()
    stop_drain.set()
    sub.undeclare()
    sub_session.close()
    os.close(master)
    os.close(slave)
    if rss_start is None:
        rss_start, t_start, n_start = rss_end, t0, 0
    grabbed, out, dropped = st["frames_in"], st["frames_out"], st["frames_dropped"]
    return {
        "frames": out - n_start, "seconds": round(t_end - t_start, 1),
        "fps": round((out - n_start) / max(t_end - t_start, 1e-9), 1),
        "rss_start_mb": round(rss_start, 1), "rss_end_mb": round(rss_end, 1),
        "rss_growth_mb": round(rss_end - rss_start, 1),
        "grabbed": grabbed, "processed": out, "dropped_by_queue": dropped,
        "unaccounted": grabbed - out - dropped,
        "zenoh_sent": st["sinks"]["zenoh"]["sent"], "zenoh_received": received[0],
        "serial": st["sinks"]["serial"], "serial_bytes": serial_bytes[0],
        "errors": st["errors"], "samples": samples, "source_fps": fps,
    }


def format_soak(r: dict) -> str:
    lines = [f"vision-server bench --soak: {r['frames']} frames through the daemon (sim source "
             f"paced at {r['source_fps']:.0f} fps, pipeline, Zenoh and serial outputs)", "",
             f"{'frames':>9s} {'t s':>7s} {'fps':>8s} {'RSS MB':>8s}"]
    for s in r["samples"]:
        lines.append(f"{s['frames']:9d} {s['t_s']:7.1f} {s['fps']:8.1f} {s['rss_mb']:8.1f}")
    sr = r["serial"]
    lines += ["", f"mean {r['fps']:.1f} fps over {r['seconds']} s; resident memory "
              f"{r['rss_start_mb']} MB after warm-up, {r['rss_end_mb']} MB at the end "
              f"(growth {r['rss_growth_mb']:+.1f} MB)",
              f"frames grabbed {r['grabbed']}, processed {r['processed']}, dropped by the "
              f"drop-oldest queue {r['dropped_by_queue']}, unaccounted {r['unaccounted']}",
              f"zenoh sent {r['zenoh_sent']}, received by the subscriber {r['zenoh_received']}; "
              f"serial sent {sr['sent']}, replaced in its queue {sr['dropped']}, failures "
              f"{sr['failures']}; pipeline errors {r['errors']}"]
    return "\n".join(lines)
