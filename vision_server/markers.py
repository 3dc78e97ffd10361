"""The robot marker's geometry, shared by the simulator that paints it and the detector that
reads it (guide, section 5).

Robot-local frame: `a` forward, `b` to the robot's left, both in cm from the top's centre. The
rear `team_fraction` of the top is the team colour; the front part is split into a left square
(b > 0) and a right square (b < 0), each one of the ID colours. id = n_ids * left + right.
"""

from __future__ import annotations

from dataclasses import dataclass

from vision_server.config import MarkerConfig

TEAMS = ("yellow", "blue")


@dataclass(frozen=True)
class Patch:
    """An axis-aligned rectangle in the robot-local frame, in cm."""

    a_min: float
    a_max: float
    b_min: float
    b_max: float

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.a_min + self.a_max) / 2, (self.b_min + self.b_max) / 2)

    @property
    def area_cm2(self) -> float:
        return (self.a_max - self.a_min) * (self.b_max - self.b_min)


@dataclass(frozen=True)
class MarkerLayout:
    size_cm: float
    height_cm: float
    team_fraction: float
    team_colors: tuple[str, str]
    id_colors: tuple[str, ...]

    @classmethod
    def from_config(cls, m: MarkerConfig) -> MarkerLayout:
        return cls(m.robot_size_cm, m.robot_height_cm, m.team_fraction,
                   tuple(m.team_colors), tuple(m.id_colors))

    @property
    def half(self) -> float:
        return self.size_cm / 2

    @property
    def n_ids(self) -> int:
        return len(self.id_colors) ** 2

    @property
    def team_patch(self) -> Patch:
        h = self.half
        return Patch(-h, -h + self.team_fraction * self.size_cm, -h, h)

    @property
    def left_patch(self) -> Patch:
        h = self.half
        return Patch(-h + self.team_fraction * self.size_cm, h, 0.0, h)

    @property
    def right_patch(self) -> Patch:
        h = self.half
        return Patch(-h + self.team_fraction * self.size_cm, h, -h, 0.0)

    @property
    def lever_cm(self) -> float:
        """Distance from the team patch's centre to the ID patches' midpoint: the heading's
        lever arm."""
        return self.left_patch.centre[0] - self.team_patch.centre[0]

    def id_of(self, left: int, right: int) -> int:
        return len(self.id_colors) * left + right

    def colors_of(self, robot_id: int) -> tuple[int, int]:
        """(left, right) ID colour indices of a robot id."""
        n = len(self.id_colors)
        if not 0 <= robot_id < n * n:
            raise ValueError(f"robot id must be 0..{n * n - 1}, got {robot_id}")
        return divmod(robot_id, n)
