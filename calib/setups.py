"""Named cameras: the guide's default, its variants, the lenses the benchmark needs, and the
20 set-ups of Table 1 of 001_affa00cbb594a16f.txt.

Table 1's OCR is garbled in places (experiments 17-20 read "G 0,0", "E 0,0", ...): we take the
position from the letter (E (-40, 40), F (40, 40), G (40, -40), H (-40, -40)), as in
experiments 9-12, and the rotation from the last column. Every set-up looks straight down, as
the guide's default camera does; the rotation is a yaw about the vertical.
"""

from __future__ import annotations

import math

from calib.camera import Camera

# (name, position (x, y) cm, height cm, rotation deg)
TABLE1 = (
    ("A1", (0, 0), 240, 0), ("B1", (100, 0), 240, 0), ("C1", (0, -80), 240, 0),
    ("D1", (100, -80), 240, 0), ("A2", (0, 0), 200, 0), ("B2", (100, 0), 200, 0),
    ("C2", (0, -80), 200, 0), ("D2", (100, -80), 200, 0), ("E", (-40, 40), 220, 0),
    ("F", (40, 40), 220, 0), ("G", (40, -40), 220, 0), ("H", (-40, -40), 220, 0),
    ("A1", (0, 0), 220, 10), ("A1", (0, 0), 220, -30), ("A1", (0, 0), 220, 20),
    ("A1", (0, 0), 220, 30), ("G", (40, -40), 220, -30), ("E", (-40, 40), 220, -30),
    ("F", (40, 40), 220, 30), ("H", (-40, -40), 220, 30),
)


def table1_setups(lens: str = "default") -> list[tuple[str, Camera]]:
    """The 20 experiments of Table 1 as cameras with the named lens."""
    out = []
    for i, (label, pos, h, rot) in enumerate(TABLE1, start=1):
        base = preset(lens)
        cam = Camera.overhead(base.width_px, base.height_px, base.fx_px, pos, h,
                              math.radians(rot), dist=base.dist, model=base.model,
                              principal_px=(base.cx_px, base.cy_px), warp_px=base.warp_px)
        out.append((f"exp{i:02d}-{label}-{h}cm-{rot:+d}deg", cam))
    return out


def _hires(factor: float, width: int, height: int) -> Camera:
    return Camera.default().scaled(factor).with_size(width, height)


# Lenses that OpenCV's five-coefficient model fits, and ones it does not.
_PRESETS = {
    "default": lambda: Camera.default(),
    "h200": lambda: Camera.overhead(height_cm=200),
    "h240-rot30": lambda: Camera.overhead(yaw_rad=math.radians(30)),
    "h200-rot30": lambda: Camera.overhead(height_cm=200, yaw_rad=math.radians(30)),
    "1280x1024": lambda: _hires(2, 1280, 1024),
    "1920x1080": lambda: _hires(3, 1920, 1080),
    # An ordinary lens with mild distortion and an off-centre principal point.
    "mild": lambda: Camera.overhead(f_px=420, height_cm=260, dist=(-0.08, 0.01, 0.0005, -0.0003),
                                    principal_px=(324.0, 236.5)),
    # A strong equidistant fisheye low over the field (1 m): far from any polynomial of r^2
    # in the pinhole model over the board's angles (up to 52 degrees off axis).
    "fisheye": lambda: Camera.overhead(f_px=190, height_cm=100, model="fisheye",
                                       dist=(-0.05, 0.02, 0.0, 0.0)),
    # A moderate fisheye at 1.5 m.
    "fisheye-mild": lambda: Camera.overhead(f_px=255, height_cm=150, model="fisheye",
                                            dist=(0.02, -0.01, 0.0, 0.0)),
    # Moustache (barrel in the middle, pincushion at the rim, a rational term) with the
    # decentring and thin-prism terms of a cheap lens, which the five-coefficient model lacks.
    "moustache": lambda: Camera.overhead(dist=(-0.45, 0.55, 0.002, -0.001, -0.15, 0.25, 0.0, 0.0,
                                               0.012, -0.006, 0.010, 0.004)),
    # The default lens with a smooth non-radial warp of the image (about 1.5 px).
    "warp": lambda: Camera.overhead(warp_px=(1.5, 1.2, 420.0)),
}


def preset_names() -> list[str]:
    return sorted(_PRESETS)


def preset(name: str) -> Camera:
    try:
        return _PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown camera preset {name!r}; known: {', '.join(preset_names())}"
                         ) from None
