"""Calibration library: chessboard correspondences, pixel-to-field mappers, training, ONNX.

Imports nothing from vision_server, Zenoh or serial, so it can be used on its own.
"""

from calib.errors import (
    BoardIncompleteError,
    BoardNotFoundError,
    BoardSizeError,
    CalibError,
    FitDidNotConvergeError,
    ModelFileError,
    NotEnoughDataError,
)

__all__ = [
    "BoardIncompleteError",
    "BoardNotFoundError",
    "BoardSizeError",
    "CalibError",
    "FitDidNotConvergeError",
    "ModelFileError",
    "NotEnoughDataError",
]
