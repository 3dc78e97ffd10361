"""Colour classes: the config's HSV ranges compiled once into a 65,536-entry table indexed by
the pixel's BGR565 code, so classifying a pixel is one `cvtColor(BGR2BGR565)` and one
`np.take` (SSL-Vision's colour thresholding, in two array operations).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision_server.config import ColorsConfig
from vision_server.markers import MarkerLayout

SEED_BIT = 0x80  # set on the classes that start a search: the team colours and the ball


@dataclass(frozen=True)
class ColorTable:
    """Class ids: 1, 2 the teams (in layout order), 3.. the ID colours (index order), then the
    ball, the carpet, the lines and the robot body. `lut[code565]` is the class id, with
    SEED_BIT on team and ball classes."""

    lut: np.ndarray  # (65536,) uint8
    names: tuple[str, ...]  # by class id (0 = "none")
    nominal_bgr: np.ndarray  # (n_classes, 3) float: the configured colour of each class
    team_ids: tuple[int, int]
    id_ids: tuple[int, ...]
    ball_id: int
    background_id: int  # the carpet

    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)  # camera B, G, R to configured

    @classmethod
    def build(cls, colors: ColorsConfig, layout: MarkerLayout,
              gains: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> ColorTable:
        """The table for a camera whose colours times `gains` (per channel) are the
        configured ones: the HSV ranges are then matched on the corrected colours."""
        order = [*layout.team_colors, *layout.id_colors, "orange", "carpet", "line", "body"]
        names = ("none", *order)
        codes = np.arange(65536, dtype=np.uint16).view(np.uint8).reshape(256, 256, 2)
        bgr = cv2.cvtColor(codes, cv2.COLOR_BGR5652BGR)
        g = np.asarray(gains, np.float32)
        if not np.allclose(g, 1.0):
            bgr = np.clip(np.rint(bgr * g), 0, 255).astype(np.uint8)
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV).reshape(-1, 3).astype(int)
        lut = np.zeros(65536, np.uint8)
        assigned = np.zeros(65536, bool)
        nominal = [np.zeros(3)]
        # First match wins, in the order above: markers before the field, so a marker colour
        # that overlaps the carpet's range (light green is a brighter carpet) stays a marker.
        for cid, name in enumerate(order, start=1):
            cc = getattr(colors, name)
            lo, hi = cc.hsv_lo, cc.hsv_hi
            h, s, v = hsv[:, 0], hsv[:, 1], hsv[:, 2]
            if lo[0] <= hi[0]:
                in_h = (h >= lo[0]) & (h <= hi[0])
            else:  # the range wraps through red
                in_h = (h >= lo[0]) | (h <= hi[0])
            match = in_h & (s >= lo[1]) & (s <= hi[1]) & (v >= lo[2]) & (v <= hi[2]) & ~assigned
            seed = SEED_BIT if cid <= 2 or name == "orange" else 0
            lut[match] = cid | seed
            assigned |= match
            nominal.append(np.asarray(cc.bgr, float) / g)  # as this camera shows it
        n_id = len(layout.id_colors)
        return cls(lut, names, np.stack(nominal), (1, 2), tuple(range(3, 3 + n_id)),
                   3 + n_id, 4 + n_id, tuple(float(x) for x in g))

    @property
    def line_id(self) -> int:
        """The white lines' class (and a ball's highlight), next after the carpet's."""
        return self.background_id + 1

    def classify(self, bgr: np.ndarray) -> np.ndarray:
        """Class ids (with SEED_BIT) of a BGR image or of an (N, 3) pixel array."""
        img = bgr if bgr.ndim == 3 else bgr.reshape(-1, 1, 3)
        code = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2BGR565).view(np.uint16)
        out = np.take(self.lut, code[..., 0])
        return out if bgr.ndim == 3 else out.reshape(-1)
