"""The calibration library's errors: one base class, one subclass per way a fit can fail."""


class CalibError(Exception):
    """Base of every calibration failure; the message says what was wrong."""


class BoardNotFoundError(CalibError):
    """No chessboard of the expected size was found in an image."""


class BoardIncompleteError(CalibError):
    """A chessboard was seen, but not all of its corners (partly hidden or out of view)."""


class BoardSizeError(CalibError):
    """A chessboard was found whose corner grid is not the configured size."""


class NotEnoughDataError(CalibError):
    """Too few correspondences, or too little coverage, for the model asked for."""


class FitDidNotConvergeError(CalibError):
    """The optimiser stopped without reaching a usable fit."""


class ModelFileError(CalibError):
    """A model file is missing, unreadable, or not one of ours."""
