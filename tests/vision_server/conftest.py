"""Shared bench: a simulated camera, a model fitted from its rendered chessboard (camera
height given, as a user who measured it would), and a pipeline running that model in ONNX."""

import functools

import numpy as np
import pytest

from calib import setups
from calib.onnx_io import OnnxMapper, to_onnx
from vision_server.config import Config, with_overrides
from vision_server.pipeline import Pipeline
from vision_server.sim import SimWorld
from vision_server.startup import fit_sim_mapper


@functools.lru_cache(maxsize=8)
def fitted_model(camera: str, kind: str = "hybrid") -> bytes:
    cfg = Config()
    m = fit_sim_mapper(cfg, SimWorld(cfg, setups.preset(camera)), kind)
    return to_onnx(m, version="test").SerializeToString()


@pytest.fixture
def bench():
    """(world, pipeline) for a camera preset and config overrides."""
    def make(camera="default", overrides=None, scene=None):
        cfg = with_overrides(Config(), overrides or {})
        world = SimWorld(cfg, setups.preset(camera), scene)
        mapper = OnnxMapper(fitted_model(camera), name=camera)
        return world, Pipeline(cfg, mapper, "test")
    return make


__all__ = ["fitted_model", "np"]
