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


COMMANDS: list[Callable] = [_add_run, _add_sim, _add_config]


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
