"""Start-up: which model the daemon uses, and the daemon built from the configuration."""

from __future__ import annotations

import logging
from pathlib import Path

from calib.board import Correspondences, detect_corners
from calib.errors import CalibError, ModelFileError
from calib.mappers import fit_mapper
from calib.onnx_io import OnnxMapper, to_onnx
from vision_server.config import Config, ConfigError
from vision_server.store import ModelStore, StoreError

log = logging.getLogger(__name__)


def fit_sim_mapper(cfg: Config, world, kind: str = ""):
    """A mapper (`kind`, else the configured one) fitted from the simulated chessboard of
    `world`'s camera, with its true height as the measured one (as a user who measured it
    would), unless the configuration gives one."""
    from vision_server.sim import board_spec

    spec = board_spec(cfg)
    cam = world.camera
    yaw = _image_angle_of_x(cam)
    px = detect_corners(world.board_image(spec), spec, x_direction_deg=yaw, name="sim board")
    ring = Correspondences(spec, px, (cam.width_px, cam.height_px), 1, 0.0).ring
    height = cfg.calibration.camera_height_cm or cam.center_cm[2]
    return fit_mapper(kind or cfg.calibration.model, px, spec.corners_cm(),
                      image_size=(cam.width_px, cam.height_px), camera_height_cm=height,
                      ring=ring, board=f"{spec.size_text} @ {spec.square_cm:g} cm (simulated)",
                      seed=cfg.calibration.seed)


def sim_model(cfg: Config, source, store: ModelStore):
    """The simulated source's own model (`fit_sim_mapper`), stored as a new version."""
    return store.put(to_onnx(fit_sim_mapper(cfg, source.world)).SerializeToString())


def _image_angle_of_x(cam) -> float:
    """Direction of the field's +x in the image, degrees counter-clockwise on screen."""
    import math

    import numpy as np

    p = cam.project(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]))
    d = p[1] - p[0]
    return math.degrees(math.atan2(-d[1], d[0]))


def choose_model(cfg: Config, source, store: ModelStore, config_file: str = "command line"):
    """(mapper or None, version, how it was chosen)."""
    if cfg.model.path:
        try:
            m = OnnxMapper(cfg.model.path)
        except ModelFileError as e:
            raise ConfigError(config_file, "model.path", str(e)) from None
        return m, m.version or Path(cfg.model.path).name, f"model file {cfg.model.path}"
    try:
        loaded = store.load_current()
    except StoreError as e:
        log.error("%s", e)
        loaded = None
    if loaded is not None:
        return loaded.mapper, loaded.version, f"store {store.dir} (current {loaded.version})"
    if source.name == "sim":
        log.info("no model given and none in %s: fitting one from the simulated chessboard",
                 store.dir)
        try:
            loaded = sim_model(cfg, source, store)
        except (CalibError, StoreError) as e:
            log.error("could not fit a model from the simulated chessboard: %s", e)
            return None, "", "uncalibrated (the simulated fit failed)"
        return loaded.mapper, loaded.version, (
            f"fitted at start-up from the simulated chessboard ({loaded.mapper.kind}, held-out "
            f"{loaded.mapper.metadata.get('heldout_error_cm')} cm), stored as {loaded.version}")
    return None, "", "uncalibrated: no model; publishing pixel positions until a relearn"
