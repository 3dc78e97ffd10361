"""The robot-soccer vision daemon: frames in, robots and ball in field centimetres out."""

__version__ = "0.1.0"
