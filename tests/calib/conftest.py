"""Shared fixtures: rendered chessboards of known cameras, and exact correspondences."""

import functools

import numpy as np
import pytest

from calib import setups
from calib.board import BoardSpec
from vision_server.config import Config
from vision_server.sim import SimWorld
from vision_server.sim.render import Effects


@functools.lru_cache(maxsize=16)
def rendered_board(camera: str, spec: BoardSpec | None = None, noise: float = 0.0) -> np.ndarray:
    world = SimWorld(Config(), setups.preset(camera))
    return world.board_image(spec or BoardSpec(), effects=Effects(noise_sigma=noise))


def ring_mask(spec: BoardSpec) -> np.ndarray:
    r = np.zeros((spec.rows, spec.cols), bool)
    r[0] = r[-1] = r[:, 0] = r[:, -1] = True
    return r.ravel()


@pytest.fixture
def noisy_corners():
    """(camera, px with 0.2 px noise, field cm, ring) for a preset and a seed."""
    def make(camera="default", seed=0, noise=0.2, spec=None):
        spec = spec or BoardSpec()
        cam = setups.preset(camera)
        rng = np.random.default_rng(seed)
        px = cam.project(spec.corners_cm()) + rng.normal(0, noise, (spec.n_corners, 2))
        return cam, px, spec.corners_cm(), ring_mask(spec)
    return make
