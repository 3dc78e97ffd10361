"""What the simulated field holds at a given time: robots, the ball, and the ground truth.

Motion is periodic (every frequency is a whole multiple of 1 / period) so that a live source
can render each frame of one period once and replay it. Each object moves inside its own cell
of a grid over the field, so robots never overlap unless a test places them so.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vision_server.markers import TEAMS, MarkerLayout


@dataclass(frozen=True)
class RobotState:
    team: str
    id: int
    x_cm: float
    y_cm: float
    theta_rad: float


@dataclass(frozen=True)
class BallState:
    x_cm: float
    y_cm: float
    z_cm: float


@dataclass(frozen=True)
class SceneState:
    t_s: float
    robots: tuple[RobotState, ...]
    ball: BallState | None

    def truth(self, frame: int) -> dict:
        """One line of truth.jsonl (units in the names: cm and rad)."""
        return {
            "frame": frame, "t_s": round(self.t_s, 9),
            "robots": [{"team": r.team, "id": r.id, "x_cm": r.x_cm, "y_cm": r.y_cm,
                        "theta_rad": wrap_angle(r.theta_rad)} for r in self.robots],
            "ball": asdict(self.ball) if self.ball else None,
        }


def wrap_angle(a: float) -> float:
    """An angle in (-pi, pi]."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


@dataclass(frozen=True)
class _Path:
    """x(t) = cx + ax sin(2 pi kx t / P + px), likewise y; theta = t0 + 2 pi kt t / P + wobble."""

    cx: float
    cy: float
    ax: float
    ay: float
    kx: int
    ky: int
    px: float
    py: float
    theta0: float
    kt: int
    wobble: float

    def at(self, t_s: float, period_s: float) -> tuple[float, float, float]:
        w = 2 * math.pi / period_s
        x = self.cx + self.ax * math.sin(w * self.kx * t_s + self.px)
        y = self.cy + self.ay * math.sin(w * self.ky * t_s + self.py)
        th = self.theta0 + w * self.kt * t_s + self.wobble * math.sin(w * t_s + self.px)
        return x, y, th


class Scene:
    """Robots and a ball on the field, static or moving, from a seed.

    `robots` and `ball` given explicitly make a static scene (tests place objects exactly);
    otherwise they are placed one per grid cell with random paths.
    """

    def __init__(self, layout: MarkerLayout, length_cm: float = 220.0, width_cm: float = 180.0,
                 n_yellow: int = 6, n_blue: int = 5, ball: bool = True, motion: bool = True,
                 speed_cm_s: float = 60.0, period_s: float = 4.0, seed: int = 0,
                 ball_radius_cm: float = 2.135) -> None:
        if n_yellow > layout.n_ids or n_blue > layout.n_ids:
            raise ValueError(f"at most {layout.n_ids} robots per team (ids 0..{layout.n_ids - 1})")
        self.layout = layout
        self.period_s = period_s
        self.ball_radius_cm = ball_radius_cm
        self._fixed: SceneState | None = None
        rng = np.random.default_rng(seed)
        members = [(TEAMS[0], i) for i in range(n_yellow)] + [(TEAMS[1], i) for i in range(n_blue)]
        n_cells = len(members) + (1 if ball else 0)
        cols = max(1, math.ceil(math.sqrt(n_cells * length_cm / width_cm)))
        rows = max(1, math.ceil(n_cells / cols))
        cw, ch = length_cm / cols, width_cm / rows
        cells = rng.permutation(cols * rows)[:n_cells]
        reach = layout.half * math.sqrt(2) + 1.0  # a turning robot sweeps its half-diagonal
        self._members = members
        self._paths: list[_Path] = []
        for k, cell in enumerate(cells):
            r, c = divmod(int(cell), cols)
            cx = -length_cm / 2 + (c + 0.5) * cw
            cy = width_cm / 2 - (r + 0.5) * ch
            is_ball = k == len(members)
            size = ball_radius_cm + 1 if is_ball else reach
            ax = max(0.0, cw / 2 - size - 1.0)
            ay = max(0.0, ch / 2 - size - 1.0)
            speed = speed_cm_s * (1.5 if is_ball else 1.0)
            if motion:
                kx = max(1, round(speed * period_s / (2 * math.pi * max(ax, 1.0)) * 0.7))
                ky = max(1, round(speed * period_s / (2 * math.pi * max(ay, 1.0)) * 0.7))
                if ky == kx:
                    ky += 1  # unequal frequencies: a Lissajous figure, not a line
                kt = int(rng.integers(-2, 3))
                wobble = float(rng.uniform(0.2, 0.8))
                amp = (ax, ay)
            else:
                kx = ky = kt = 0
                wobble = 0.0
                amp = (0.0, 0.0)
            ox, oy = (rng.uniform(-ax, ax), rng.uniform(-ay, ay)) if not motion else (0.0, 0.0)
            self._paths.append(_Path(cx + ox, cy + oy, amp[0], amp[1], kx, ky,
                                     float(rng.uniform(0, 2 * math.pi)),
                                     float(rng.uniform(0, 2 * math.pi)),
                                     float(rng.uniform(-math.pi, math.pi)), kt, wobble))
        self._has_ball = ball

    @classmethod
    def fixed(cls, layout: MarkerLayout, robots: list[RobotState], ball: BallState | None,
              ball_radius_cm: float = 2.135) -> Scene:
        """A static scene with exactly these objects."""
        s = cls(layout, n_yellow=0, n_blue=0, ball=False, motion=False,
                ball_radius_cm=ball_radius_cm)
        s._fixed = SceneState(0.0, tuple(robots), ball)
        return s

    def at(self, t_s: float) -> SceneState:
        if self._fixed is not None:
            return SceneState(t_s, self._fixed.robots, self._fixed.ball)
        robots = []
        for (team, rid), path in zip(self._members, self._paths, strict=False):
            x, y, th = path.at(t_s, self.period_s)
            robots.append(RobotState(team, rid, x, y, wrap_angle(th)))
        ball = None
        if self._has_ball:
            x, y, _ = self._paths[-1].at(t_s, self.period_s)
            ball = BallState(x, y, self.ball_radius_cm)
        return SceneState(t_s, tuple(robots), ball)
