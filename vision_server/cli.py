"""`vision-server`: the daemon and its tools (run, sim, bench, watch, snapshot, relearn, ...).

Configuration errors end the process with exit status 2 and a message naming the file and key.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from vision_server.config import Config, ConfigError, dump_toml, load_config, with_overrides

log = logging.getLogger("vision_server")

EXIT_CONFIG = 2


def setup_logging(level: str, verbose: int) -> None:
    lvl = logging.DEBUG if verbose else getattr(logging, level.upper())
    logging.basicConfig(level=lvl, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(lvl)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", metavar="FILE", help="TOML configuration file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="debug logging")


def _load(args: argparse.Namespace, overrides: dict) -> Config:
    cfg = load_config(args.config)
    return with_overrides(cfg, overrides)


# --- sim ----------------------------------------------------------------------------------

def _add_sim(sub) -> None:
    p = sub.add_parser("sim", help="render the simulated field to a folder")
    _common(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frames", type=int, default=60, help="number of frames")
    p.add_argument("--camera", help="camera preset or camera.json (default: [sim] camera)")
    p.add_argument("--width-px", type=int, help="sensor width; the lens scales with it")
    p.add_argument("--height-cm", type=float, help="camera height above the field")
    p.add_argument("--noise", type=float, help="noise sigma in 8-bit levels")
    p.add_argument("--blur-px", type=float, help="defocus blur sigma in pixels")
    p.add_argument("--exposure-s", type=float, help="exposure time (motion blur)")
    p.add_argument("--lighting", type=float, help="lighting gradient across the field")
    p.add_argument("--static", action="store_true", help="robots and ball stand still")
    p.add_argument("--seed", type=int, help="scene and noise seed")
    p.add_argument("--video", default="", metavar="FOURCC",
                   help="write video.avi with this codec (FFV1 lossless, MJPG) instead of PNGs")
    p.add_argument("--list-cameras", action="store_true", help="list the camera presets")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args: argparse.Namespace) -> int:
    from calib import setups

    if args.list_cameras:
        for name in setups.preset_names():
            print(name)
        return 0
    cfg = _load(args, {
        "sim.camera": args.camera, "sim.width_px": args.width_px, "sim.height_cm": args.height_cm,
        "sim.noise_sigma": args.noise, "sim.blur_px": args.blur_px,
        "sim.exposure_s": args.exposure_s, "sim.lighting_gradient": args.lighting,
        "sim.seed": args.seed, "sim.motion": False if args.static else None})
    setup_logging(cfg.log.level, args.verbose)
    from vision_server.sim import SimWorld, write_sim

    try:
        world = SimWorld(cfg)
    except ValueError as e:
        raise ConfigError(args.config or "command line", "sim.camera", str(e)) from None
    meta = write_sim(args.out, args.frames, world, args.video)
    what = meta.get("video") or meta.get("images")
    print(f"wrote {args.frames} frames ({what}), truth.jsonl, camera.json, chessboard.png and "
          f"sim.json to {args.out}")
    return 0


# --- config -------------------------------------------------------------------------------

def _add_config(sub) -> None:
    p = sub.add_parser("config", help="check a configuration file and print every key")
    _common(p)
    p.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    cfg = _load(args, {})
    sys.stdout.write(dump_toml(cfg))
    return 0


def _add_run(sub) -> None:
    p = sub.add_parser("run", help="run the daemon (the simulated field when no source is given)")
    _common(p)
    p.add_argument("--source", help="sim, v4l2:/dev/videoN, video:PATH or images:DIR")
    p.add_argument("--model", help="ONNX model file (default: the store's current model)")
    p.add_argument("--frames", type=int, default=0, help="stop after N frames (0: run on)")
    p.add_argument("--seconds", type=float, default=0, help="stop after this long (0: run on)")
    p.add_argument("--fast", action="store_true", help="replay as fast as possible")
    p.add_argument("--loop", action="store_true", help="replay: start again at the end")
    p.add_argument("--print", action="store_true", dest="print_",
                   help="write one JSON frame message per line to standard output")
    p.add_argument("--camera-height-cm", type=float, help="measured camera height")
    p.add_argument("--no-zenoh", action="store_true", help="do not open a Zenoh session")
    p.add_argument("--serial", help="serial port for the binary output (overrides serial.port)")
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _load(args, {
        "source.spec": args.source, "model.path": args.model,
        "source.fast": True if args.fast else None, "source.loop": True if args.loop else None,
        "calibration.camera_height_cm": args.camera_height_cm,
        "zenoh.enabled": False if args.no_zenoh else None, "serial.port": args.serial})
    setup_logging(cfg.log.level, args.verbose)
    from vision_server.service import Service

    svc = Service(cfg, args.config or "command line", print_frames=args.print_,
                  max_frames=args.frames)
    return svc.run(seconds=args.seconds)


def _client_args(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--connect", default="", help="the daemon's Zenoh endpoint (default: the "
                   "config's first listen endpoint, else tcp/127.0.0.1:7447)")
    p.add_argument("--prefix", help="key prefix (default: the config's)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for an answer")


def _endpoint(args, cfg: Config) -> str:
    from vision_server.client import DEFAULT_ENDPOINT

    if args.connect:
        return args.connect
    listen = [e for e in cfg.zenoh.listen if "0.0.0.0" not in e]
    return listen[0] if listen else DEFAULT_ENDPOINT


def _add_watch(sub) -> None:
    p = sub.add_parser("watch", help="a live table of robots, ball, fps and latency")
    _client_args(p)
    p.add_argument("--seconds", type=float, default=0, help="stop after this long (0: Ctrl-C)")
    p.set_defaults(func=cmd_watch)


def cmd_watch(args) -> int:
    from vision_server.client import watch

    cfg = _load(args, {})
    return watch(_endpoint(args, cfg), args.prefix or cfg.prefix, args.seconds)


def _add_snapshot(sub) -> None:
    p = sub.add_parser("snapshot", help="one annotated frame as PNG from the running daemon")
    _client_args(p)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args) -> int:
    from vision_server.client import snapshot

    cfg = _load(args, {})
    return snapshot(_endpoint(args, cfg), args.prefix or cfg.prefix, args.out, args.timeout)


def _add_relearn(sub) -> None:
    p = sub.add_parser("relearn", help="ask the running daemon to relearn from a chessboard")
    _client_args(p)
    p.add_argument("--image", help="a photo of the board (PNG or JPEG) instead of live frames")
    p.add_argument("--frames", type=int, help="live frames to average")
    p.add_argument("--board", help="inner corners, e.g. 21x17")
    p.add_argument("--square-cm", type=float)
    p.add_argument("--origin-cm", help="reference corner, e.g. -100,80")
    p.add_argument("--model", choices=("homography", "mlp", "hybrid"))
    p.add_argument("--camera-height-cm", type=float)
    p.add_argument("--x-direction-deg", type=float)
    p.add_argument("--force", action="store_true", help="use it even if worse than the current")
    p.add_argument("--token", help="the control token, if the daemon has one")
    p.set_defaults(func=cmd_relearn, timeout=120.0)


def cmd_relearn(args) -> int:
    import json

    from vision_server.client import call

    cfg = _load(args, {})
    opts = {k: v for k, v in {"frames": args.frames, "board": args.board,
                              "square_cm": args.square_cm, "model": args.model,
                              "camera_height_cm": args.camera_height_cm,
                              "x_direction_deg": args.x_direction_deg, "token": args.token,
                              "force": True if args.force else None}.items() if v is not None}
    if args.origin_cm:
        opts["origin_cm"] = [float(v) for v in args.origin_cm.split(",")]
    key = f"{args.prefix or cfg.prefix}/relearn"
    if args.image:
        from pathlib import Path

        payload = Path(args.image).read_bytes()
        if opts:
            from urllib.parse import urlencode

            key += "?" + urlencode({k: v for k, v in opts.items() if not isinstance(v, list)})
    else:
        payload = json.dumps(opts).encode()
    res = call(_endpoint(args, cfg), key, payload, args.timeout)
    print(json.dumps(res, indent=2))
    return 0 if res.get("ok") else 1


def _add_rollback(sub) -> None:
    p = sub.add_parser("rollback", help="return the running daemon to its previous model")
    _client_args(p)
    p.add_argument("--token", help="the control token, if the daemon has one")
    p.add_argument("--store", help="roll back this store directly (daemon not running)")
    p.set_defaults(func=cmd_rollback)


def cmd_rollback(args) -> int:
    import json

    cfg = _load(args, {})
    if args.store:
        from vision_server.store import ModelStore, StoreError

        try:
            v = ModelStore(args.store, cfg.store.keep).rollback().version
        except StoreError as e:
            print(f"vision-server rollback: {e}", file=sys.stderr)
            return 1
        print(f"{args.store}: current model is now {v}")
        return 0
    from vision_server.client import call

    payload = json.dumps({"token": args.token} if args.token else {}).encode()
    res = call(_endpoint(args, cfg), f"{args.prefix or cfg.prefix}/rollback", payload,
               args.timeout)
    print(json.dumps(res, indent=2))
    return 0 if res.get("ok") else 1


def _add_status(sub) -> None:
    p = sub.add_parser("status", help="print the running daemon's status")
    _client_args(p)
    p.set_defaults(func=cmd_status)


def cmd_status(args) -> int:
    import json

    from vision_server.client import call

    cfg = _load(args, {})
    print(json.dumps(call(_endpoint(args, cfg), f"{args.prefix or cfg.prefix}/status", b"",
                          args.timeout), indent=2))
    return 0


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="pipeline time against BGR2HSV; --accuracy; --latency; "
                       "--soak N; --relearn")
    _common(p)
    p.add_argument("--frames", type=int, default=20, help="frames per resolution")
    p.add_argument("--resolutions", default="640x480,1280x1024,1920x1080")
    p.add_argument("--latency", action="store_true",
                   help="capture-to-receipt latency at a subscriber in another process")
    p.add_argument("--fps", type=float, default=120.0, help="--latency: frame rate")
    p.add_argument("--soak", type=int, default=0, metavar="N",
                   help="N frames through the whole daemon: fps over time and memory")
    p.add_argument("--relearn", action="store_true",
                   help="time from a relearn request to the new model in use, frames dropped")
    p.add_argument("--accuracy", action="store_true",
                   help="positions, headings and ids against the simulator's ground truth")
    p.add_argument("--seed", type=int, default=0, help="--accuracy: the scenes' random seed")
    p.add_argument("--json", help="write the results here")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    import json

    from vision_server import bench

    setup_logging("warning", args.verbose)
    say = (lambda m: print(m, file=sys.stderr)) if args.verbose else None
    if args.relearn:
        res = bench.run_relearn_bench(3, 60.0, say)
        print(bench.format_relearn(res))
    elif args.accuracy:
        res = bench.run_accuracy_bench(args.frames if args.frames != 20 else 15, args.seed, say)
        print(bench.format_accuracy(res))
    elif args.soak:
        from vision_server.soak import format_soak, run_soak

        res = run_soak(args.soak, progress=lambda m: print(m, file=sys.stderr))
        print(format_soak(res))
    elif args.latency:
        res = bench.run_latency_bench(args.frames if args.frames != 20 else 1200, args.fps, say)
        print(bench.format_latency(res))
    else:
        wanted = args.resolutions.split(",")
        res = bench.run_pipeline_bench(args.frames, 10, [r for r in bench.RESOLUTIONS
                                                        if r[0] in wanted], say)
        print(bench.format_pipeline(res))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=2)
    return 0


COMMANDS: list[Callable] = [_add_run, _add_sim, _add_config, _add_watch, _add_snapshot,
                            _add_relearn, _add_rollback, _add_status, _add_bench]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vision-server", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"vision-server: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
