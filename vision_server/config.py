"""The daemon's configuration: frozen dataclasses loaded from one TOML file.

Every key has a default (the example `deploy/vision-server.toml` lists them all). Unknown keys,
wrong types and out-of-range values raise `ConfigError` naming the file and the dotted key; the
command line turns that into exit status 2.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(Exception):
    """A configuration value that cannot be used; `file` and `key` say where it is."""

    def __init__(self, file: str, key: str, message: str) -> None:
        super().__init__(f"{file}: {key}: {message}")
        self.file, self.key, self.message = file, key, message


def _opt(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
         choices: tuple | None = None, length: int | None = None, example: str = "",
         items: str = "number") -> Any:
    """A field with its documentation and its allowed range, checked by the loader.
    `example` is a commented alternative shown in the example configuration; `items` is the
    type of a list's items: "number", "string" or "pair" ([x, y])."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "choices": choices, "length": length,
            "example": example, "items": items}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


LOG_LEVELS = ("debug", "info", "warning", "error")
MODEL_KINDS = ("homography", "mlp", "hybrid")


@dataclass(frozen=True)
class LogConfig:
    level: str = _opt("info", "log level", choices=LOG_LEVELS)


@dataclass(frozen=True)
class CameraConfig:
    name: str = _opt("", "camera name; used in the Zenoh prefix and in every message")


@dataclass(frozen=True)
class SourceConfig:
    spec: str = _opt("sim", "frame source: sim, v4l2:/dev/videoN (or v4l2:N), video:PATH, "
                     "images:DIR")
    fast: bool = _opt(False, "replay as fast as possible instead of at the recorded rate")
    loop: bool = _opt(False, "replay: start again at the end")
    replay_fps: float = _opt(60.0, "replay rate for image folders (videos carry their own)",
                             lo=0.1, hi=1000)
    width_px: int = _opt(640, "v4l2: requested frame width", lo=16, hi=8192)
    height_px: int = _opt(480, "v4l2: requested frame height", lo=16, hi=8192)
    fps: float = _opt(60.0, "v4l2: requested frame rate", lo=1, hi=1000)
    fourcc: str = _opt("MJPG", "v4l2: pixel format", choices=("MJPG", "YUYV", "GREY", ""))
    exposure: float = _opt(-1.0, "v4l2: manual exposure in the driver's units; -1 leaves auto",
                           lo=-1)
    gain: float = _opt(-1.0, "v4l2: manual gain; -1 leaves it", lo=-1)
    white_balance_k: float = _opt(-1.0, "v4l2: manual white balance in kelvin; -1 leaves auto",
                                  lo=-1, hi=15000)
    reconnect_min_s: float = _opt(0.5, "first wait before reopening a lost camera", lo=0.01,
                                  hi=60)
    reconnect_max_s: float = _opt(5.0, "longest wait between reopen attempts", lo=0.01, hi=600)
    read_timeout_s: float = _opt(1.0, "a camera silent this long is reported as stalled",
                                 lo=0.01, hi=60)


@dataclass(frozen=True)
class SimConfig:
    camera: str = _opt("default", "camera preset (see `vision-server sim --list-cameras`) or a "
                       "camera.json path")
    width_px: int = _opt(0, "override the preset's width (0 keeps it; the lens scales)", lo=0,
                         hi=8192)
    height_cm: float = _opt(0.0, "override the preset's camera height (0 keeps it)", lo=0,
                            hi=2000)
    fps: float = _opt(60.0, "simulated frame rate", lo=1, hi=1000)
    robots_yellow: int = _opt(6, "yellow robots on the field", lo=0, hi=9)
    robots_blue: int = _opt(5, "blue robots on the field", lo=0, hi=9)
    ball: bool = _opt(True, "put a ball on the field")
    motion: bool = _opt(True, "robots and ball move")
    speed_cm_s: float = _opt(60.0, "typical robot speed", lo=0, hi=1000)
    noise_sigma: float = _opt(2.0, "sensor noise, standard deviation in 8-bit levels", lo=0,
                              hi=64)
    blur_px: float = _opt(0.0, "defocus blur, Gaussian sigma in pixels", lo=0, hi=20)
    exposure_s: float = _opt(0.0, "exposure time for motion blur (0: none)", lo=0, hi=0.1)
    lighting_gradient: float = _opt(0.1, "brightness change from one end of the field to the "
                                    "other, as a fraction", lo=0, hi=0.9)
    supersample: int = _opt(4, "samples per pixel side for objects (accuracy against speed)",
                            lo=1, hi=16)
    period_s: float = _opt(2.0, "motion repeats after this time; frames are cached, so the "
                           "live source renders each one once", lo=0.1, hi=600)
    seed: int = _opt(0, "random seed of the scene and the noise", lo=0)


@dataclass(frozen=True)
class FieldConfig:
    length_cm: float = _opt(220.0, "field length (x)", lo=10, hi=5000)
    width_cm: float = _opt(180.0, "field width (y)", lo=10, hi=5000)
    mask_margin_cm: float = _opt(10.0, "objects this far outside the field lines still count",
                                 lo=0, hi=500)
    mask_cm: list = _opt([], "field mask polygon [[x, y], ...] in cm; empty: the field "
                         "rectangle grown by mask_margin_cm", items="pair")


@dataclass(frozen=True)
class MarkerConfig:
    robot_size_cm: float = _opt(7.5, "robot side (MiroSot cube)", lo=1, hi=50)
    robot_height_cm: float = _opt(7.5, "height of the marker (the robot's top)", lo=0, hi=100)
    ball_diameter_cm: float = _opt(4.27, "ball diameter (orange golf ball)", lo=0.5, hi=50)
    team_fraction: float = _opt(0.5, "share of the top, from the rear, that is team colour",
                                lo=0.2, hi=0.8)
    id_colors: list = _opt(["magenta", "cyan", "light_green"],
                           "ID colours in index order; id = n * left + right", items="string")
    team_colors: list = _opt(["yellow", "blue"], "the two team colours", items="string")


@dataclass(frozen=True)
class ColorClass:
    hsv_lo: list = _opt([0, 0, 0], "lower HSV bound (OpenCV: H 0-180, S and V 0-255); "
                        "H lo > H hi wraps through red", length=3)
    hsv_hi: list = _opt([180, 255, 255], "upper HSV bound", length=3)
    bgr: list = _opt([0, 0, 0], "the colour the simulator paints (B, G, R)", length=3)


def _cc(lo: list, hi: list, bgr: list, doc: str) -> Any:
    return _opt(ColorClass(lo, hi, bgr), doc)


@dataclass(frozen=True)
class ColorsConfig:
    yellow: ColorClass = _cc([18, 110, 110], [38, 255, 255], [0, 215, 235], "team yellow")
    blue: ColorClass = _cc([100, 140, 70], [125, 255, 255], [210, 90, 10], "team blue")
    magenta: ColorClass = _cc([140, 90, 90], [172, 255, 255], [200, 30, 215], "ID 0")
    cyan: ColorClass = _cc([82, 120, 110], [98, 255, 255], [225, 215, 0], "ID 1")
    light_green: ColorClass = _cc([45, 70, 170], [75, 255, 255], [110, 240, 105], "ID 2")
    orange: ColorClass = _cc([4, 150, 150], [16, 255, 255], [0, 110, 255], "the ball")
    carpet: ColorClass = _cc([45, 80, 40], [80, 255, 160], [40, 100, 35], "the field")
    line: ColorClass = _cc([0, 0, 190], [180, 40, 255], [235, 235, 235], "field lines")
    body: ColorClass = _cc([0, 0, 0], [180, 255, 60], [35, 35, 35], "robot sides")


@dataclass(frozen=True)
class DetectConfig:
    min_patch_fraction: float = _opt(0.4, "a colour patch must cover at least this share of "
                                     "its expected area", lo=0.05, hi=1)
    max_patch_fraction: float = _opt(2.5, "and at most this share (merged patches)", lo=1,
                                     hi=10)
    min_confidence: float = _opt(0.5, "robots below this pattern confidence are dropped",
                                 lo=0, hi=1)
    ball_min_fraction: float = _opt(0.3, "ball blob area over its expected area, at least",
                                    lo=0.01, hi=1)
    ball_max_fraction: float = _opt(3.0, "and at most", lo=1, hi=20)
    carpet_balance: bool = _opt(True, "follow the carpet's measured colour: when exposure, "
                                "lighting or white balance move it, the colour table is "
                                "rebuilt for the camera's gains")
    fine_top_px: float = _opt(12.0, "marker top in pixels the fine stage works at: a top k "
                              "times larger is reduced k times (0: never)", lo=0, hi=1000)


@dataclass(frozen=True)
class ModelConfig:
    path: str = _opt("", "ONNX model to use; empty: the store's current model")


@dataclass(frozen=True)
class StoreConfig:
    dir: str = _opt("models", "model store directory (versions, the current pointer)")
    keep: int = _opt(5, "model versions kept besides the current one", lo=1, hi=1000)


@dataclass(frozen=True)
class CalibrationConfig:
    board_cols: int = _opt(21, "inner corners along the field's x", lo=3, hi=200)
    board_rows: int = _opt(17, "inner corners along the field's y", lo=3, hi=200)
    square_cm: float = _opt(10.0, "chessboard square side", lo=0.1, hi=1000)
    origin_cm: list = _opt([-100.0, 80.0], "field position of the reference (top-left) corner",
                           length=2)
    model: str = _opt("hybrid", "model kind fitted by relearn", choices=MODEL_KINDS)
    camera_height_cm: float = _opt(0.0, "measured height of the lens above the field; 0: "
                                   "estimate it from the capture (less certain)", lo=0, hi=5000)
    frames: int = _opt(5, "frames averaged per relearn capture", lo=1, hi=100)
    max_heldout_error_cm: float = _opt(0.5, "a new model must be better than this on held-out "
                                       "corners", lo=0.001, hi=100)
    min_coverage: float = _opt(0.15, "share of the image the board's corners must span", lo=0,
                               hi=1)
    seed: int = _opt(0, "seed of the network's initialisations", lo=0)


@dataclass(frozen=True)
class ZenohConfig:
    enabled: bool = _opt(True, "publish over Zenoh")
    mode: str = _opt("peer", "Zenoh mode", choices=("peer", "client"))
    connect: list = _opt([], "endpoints to connect to (a router, or another vision server)",
                         example='["tcp/192.168.10.1:7447"]', items="string")
    listen: list = _opt(["tcp/127.0.0.1:7447"], "endpoints to listen on; loopback by "
                        "default, the field LAN's address for the teams' clients to connect to",
                        example='["tcp/192.168.10.5:7447"]', items="string")
    multicast_scouting: bool = _opt(False, "Zenoh multicast scouting (224.0.0.224); off keeps "
                                    "everything on the configured endpoints")
    prefix: str = _opt("soccer/vision", "key prefix; with a camera name: prefix/<camera>")
    config_file: str = _opt("", "a Zenoh JSON5 configuration to start from (access control, "
                            "TLS, ...); the keys above override it",
                            example='"/etc/vision-server/zenoh.json5"')


@dataclass(frozen=True)
class SerialConfig:
    port: str = _opt("", "serial device (e.g. /dev/vision-radio); empty: off")
    baud: int = _opt(115200, "baud rate", lo=300, hi=12_000_000)
    max_rate_hz: float = _opt(0.0, "packets per second at most (0: every frame, decimated "
                              "only when the baud rate cannot carry it)", lo=0, hi=10000)
    queue: int = _opt(2, "packets waiting for the port at most; the newest wins", lo=1, hi=64)


@dataclass(frozen=True)
class ControlConfig:
    token: str = _opt("", "when set, relearn and rollback requests must carry it")
    max_payload_bytes: int = _opt(16_000_000, "largest control request accepted", lo=1024,
                                  hi=1 << 31)
    max_image_px: int = _opt(40_000_000, "largest posted image (width x height)", lo=1024,
                             hi=1 << 31)


@dataclass(frozen=True)
class StatusConfig:
    period_s: float = _opt(1.0, "status message period", lo=0.05, hi=3600)


@dataclass(frozen=True)
class Config:
    log: LogConfig = _opt(LogConfig(), "logging")
    camera: CameraConfig = _opt(CameraConfig(), "the camera's identity")
    source: SourceConfig = _opt(SourceConfig(), "where frames come from")
    sim: SimConfig = _opt(SimConfig(), "the simulated field (source = sim)")
    field: FieldConfig = _opt(FieldConfig(), "the field")
    markers: MarkerConfig = _opt(MarkerConfig(), "robot markers and the ball")
    colors: ColorsConfig = _opt(ColorsConfig(), "colour classes")
    detect: DetectConfig = _opt(DetectConfig(), "detection limits")
    model: ModelConfig = _opt(ModelConfig(), "the mapping model")
    store: StoreConfig = _opt(StoreConfig(), "the model store")
    calibration: CalibrationConfig = _opt(CalibrationConfig(), "relearn defaults")
    zenoh: ZenohConfig = _opt(ZenohConfig(), "Zenoh output and control plane")
    serial: SerialConfig = _opt(SerialConfig(), "serial output")
    control: ControlConfig = _opt(ControlConfig(), "control-plane limits and authorisation")
    status: StatusConfig = _opt(StatusConfig(), "status messages")

    @property
    def prefix(self) -> str:
        base = self.zenoh.prefix.rstrip("/")
        return f"{base}/{self.camera.name}" if self.camera.name else base


# --- loading ------------------------------------------------------------------------------

def _type_name(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def _convert(value: Any, tp: Any, f: dataclasses.Field, file: str, key: str) -> Any:
    meta = f.metadata
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a table, got {type(value).__name__}")
        return _build(tp, value, file, key + ".", base=f.default_factory())
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"expected an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(file, key, f"expected a finite number, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {value!r}")
    elif tp is list:
        if not isinstance(value, list):
            raise ConfigError(file, key, f"expected a list, got {value!r}")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(file, key, f"expected {meta['length']} values, got {len(value)}")
        _check_list_items(value, meta["items"], file, key)
    else:  # pragma: no cover - a field type the loader does not know is a programming error
        raise TypeError(f"unsupported config type {_type_name(tp)} for {key}")
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if lo is not None and value < lo:
        raise ConfigError(file, key, f"{value!r} is below the minimum {lo}")
    if hi is not None and value > hi:
        raise ConfigError(file, key, f"{value!r} is above the maximum {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(file, key, f"{value!r} is not one of {list(choices)}")
    return value


def _check_list_items(value: list, items: str, file: str, key: str) -> None:
    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    check, want = {
        "string": (lambda v: isinstance(v, str), "a string"),
        "number": (number, "a number"),
        "pair": (lambda v: isinstance(v, list) and len(v) == 2 and all(map(number, v)),
                 "a pair [x, y]"),
    }[items]
    for i, v in enumerate(value):
        if not check(v):
            raise ConfigError(file, f"{key}[{i}]", f"expected {want}, got {v!r}")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    out = {}
    for name, tp in hints.items():
        if isinstance(tp, types.GenericAlias):
            tp = typing.get_origin(tp)
        out[name] = tp
    return out


def _build(cls: type, table: dict, file: str, prefix: str = "", base: Any = None) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in table:
        if k not in fields:
            near = difflib.get_close_matches(k, list(fields), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(file, prefix + k, f"unknown key{hint}")
    types_ = _field_types(cls)
    kwargs = {}
    for name, f in fields.items():
        if name in table:
            kwargs[name] = _convert(table[name], types_[name], f, file, prefix + name)
        elif base is not None:
            # Keys left out keep the enclosing field's default (each colour class has its
            # own), not the bare class default.
            kwargs[name] = getattr(base, name)
        elif dataclasses.is_dataclass(types_[name]):
            kwargs[name] = f.default_factory()
    obj = cls(**kwargs)
    _cross_checks(obj, file, prefix)
    return obj


def _cross_checks(obj: Any, file: str, prefix: str) -> None:
    if isinstance(obj, SourceConfig) and obj.reconnect_max_s < obj.reconnect_min_s:
        raise ConfigError(file, prefix + "reconnect_max_s", "is below reconnect_min_s")
    if isinstance(obj, MarkerConfig):
        if len(obj.team_colors) != 2:
            raise ConfigError(file, prefix + "team_colors", "needs exactly two colours")
        if not 2 <= len(obj.id_colors) <= 4:
            raise ConfigError(file, prefix + "id_colors", "needs two to four colours")
        names = {f.name for f in dataclasses.fields(ColorsConfig)}
        for key in ("team_colors", "id_colors"):
            for c in getattr(obj, key):
                if c not in names:
                    raise ConfigError(file, prefix + key, f"{c!r} is not a colour class "
                                      f"(one of {sorted(names)})")
        if len(set(obj.team_colors) | set(obj.id_colors)) != len(obj.team_colors) + len(
                obj.id_colors):
            raise ConfigError(file, prefix + "id_colors", "team and ID colours must differ")
    if isinstance(obj, ColorClass):
        for key in ("hsv_lo", "hsv_hi"):
            v = getattr(obj, key)
            if not (0 <= v[0] <= 180 and 0 <= v[1] <= 255 and 0 <= v[2] <= 255):
                raise ConfigError(file, prefix + key, f"{v} is outside H 0-180, S/V 0-255")
        if not all(0 <= c <= 255 for c in obj.bgr):
            raise ConfigError(file, prefix + "bgr", f"{obj.bgr} is outside 0-255")
    if isinstance(obj, FieldConfig) and obj.mask_cm and len(obj.mask_cm) < 3:
        raise ConfigError(file, prefix + "mask_cm", "a polygon needs at least three points")
    if isinstance(obj, ZenohConfig):
        for key in ("connect", "listen"):
            for i, ep in enumerate(getattr(obj, key)):
                if "/" not in ep:
                    raise ConfigError(file, f"{prefix}{key}[{i}]",
                                      f"{ep!r} is not an endpoint like tcp/127.0.0.1:7447")
        if not obj.prefix or obj.prefix.startswith("/") or "*" in obj.prefix:
            raise ConfigError(file, prefix + "prefix", f"{obj.prefix!r} is not a key prefix")


def load_config(path: str | Path | None = None) -> Config:
    """The configuration in `path` (TOML), or the built-in defaults when `path` is None."""
    if path is None:
        return Config()
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(name, "(file)", f"cannot read: {e.strerror or e}") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(name, "(syntax)", str(e)) from None
    return _build(Config, table, name)


def with_overrides(cfg: Config, overrides: dict[str, Any], origin: str = "command line") -> Config:
    """`cfg` with dotted keys replaced ({"source.spec": "video:x.avi"}), checked as the file is."""
    for dotted, value in overrides.items():
        if value is None:
            continue
        cfg = _replace_path(cfg, dotted.split("."), value, origin, "")
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any, origin: str, prefix: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
    if parts[0] not in fields:
        raise ConfigError(origin, prefix + ".".join(parts), "unknown key")
    f = fields[parts[0]]
    tp = _field_types(type(obj))[parts[0]]
    key = prefix + parts[0]
    if len(parts) == 1:
        new = _convert(value, tp, f, origin, key)
    else:
        new = _replace_path(getattr(obj, parts[0]), parts[1:], value, origin, key + ".")
    out = dataclasses.replace(obj, **{parts[0]: new})
    _cross_checks(out, origin, prefix)
    return out


def iter_keys(obj: Any = None, prefix: str = ""):
    """(dotted key, default value, doc) for every leaf key of the configuration."""
    obj = Config() if obj is None else obj
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from iter_keys(v, prefix + f.name + ".")
        else:
            yield prefix + f.name, v, f.metadata.get("doc", "")


def to_dict(obj: Any) -> dict:
    return dataclasses.asdict(obj)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def dump_toml(cfg: Config | None = None, docs: bool = True) -> str:
    """The configuration as TOML, one table per section, each key with its documentation."""
    cfg = Config() if cfg is None else cfg
    lines: list[str] = []

    def table(obj: Any, name: str, doc: str) -> None:
        leaves = [f for f in dataclasses.fields(obj)
                  if not dataclasses.is_dataclass(getattr(obj, f.name))]
        if leaves:
            if lines:
                lines.append("")
            if docs and doc:
                lines.append(f"# {doc}")
            lines.append(f"[{name}]")
            for f in leaves:
                if docs:
                    lines.append(f"# {f.metadata.get('doc', '')}")
                    if f.metadata.get("example"):
                        lines.append(f"#   e.g. {f.name} = {f.metadata['example']}")
                lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}")
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                table(v, f"{name}.{f.name}" if name else f.name, f.metadata.get("doc", ""))

    table(cfg, "", "")
    return "\n".join(lines) + "\n"
