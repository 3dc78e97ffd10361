"""The simulated field: a scene, a camera and a renderer, driven from the `[sim]` config.

Used by the `sim` frame source, by `vision-server sim` (which writes frames, ground truth and
the camera to a folder) and by the tests as their bench.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from calib import setups
from calib.board import BoardSpec
from calib.camera import Camera
from vision_server.config import Config, SimConfig
from vision_server.markers import MarkerLayout
from vision_server.sim.render import Effects, Renderer
from vision_server.sim.scene import BallState, RobotState, Scene, SceneState

__all__ = ["BallState", "Effects", "RobotState", "Scene", "SceneState", "SimWorld",
           "board_spec", "sim_camera", "write_sim"]

log = logging.getLogger(__name__)


def sim_camera(sim: SimConfig) -> Camera:
    """The camera the `[sim]` table names: a preset or a camera.json, with its overrides."""
    if sim.camera.endswith(".json"):
        cam = Camera.from_json(Path(sim.camera).read_text(encoding="utf-8"))
    else:
        cam = setups.preset(sim.camera)
    if sim.width_px and sim.width_px != cam.width_px:
        factor = sim.width_px / cam.width_px
        cam = cam.scaled(factor)
    if sim.height_cm:
        c = cam.center_cm
        cam = Camera(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px,
                     cam.dist, cam.model, cam.rotation, (c[0], c[1], sim.height_cm), cam.warp_px)
    return cam


def board_spec(cfg: Config) -> BoardSpec:
    c = cfg.calibration
    return BoardSpec(c.board_cols, c.board_rows, c.square_cm, tuple(c.origin_cm))


class SimWorld:
    """Frames of the simulated field, by index, with their ground truth."""

    def __init__(self, cfg: Config, camera: Camera | None = None,
                 scene: Scene | None = None) -> None:
        self.cfg = cfg
        sim = cfg.sim
        self.layout = MarkerLayout.from_config(cfg.markers)
        self.scene = scene or Scene(
            self.layout, cfg.field.length_cm, cfg.field.width_cm, sim.robots_yellow,
            sim.robots_blue, sim.ball, sim.motion, sim.speed_cm_s, sim.period_s, sim.seed,
            cfg.markers.ball_diameter_cm / 2)
        self.effects = Effects(sim.noise_sigma, sim.blur_px, sim.lighting_gradient,
                               sim.exposure_s)
        self.fps = sim.fps
        self.set_camera(camera or sim_camera(sim))

    def set_camera(self, camera: Camera) -> None:
        """Move (or replace) the camera: what an operator does before a relearn."""
        self.camera = camera
        self.renderer = Renderer(camera, self.cfg.colors, self.cfg.field, self.layout,
                                 self.cfg.sim.supersample, self.cfg.markers.ball_diameter_cm)

    def t_of(self, index: int) -> float:
        return index / self.fps

    def states(self, index: int) -> list[SceneState]:
        """The scene at frame `index`, as sub-frames over the exposure when it blurs motion."""
        t = self.t_of(index)
        e = self.effects
        if e.exposure_s <= 0 or not self.cfg.sim.motion:
            return [self.scene.at(t)]
        offs = (np.arange(e.blur_steps) + 0.5) / e.blur_steps - 0.5
        return [self.scene.at(t + o * e.exposure_s) for o in offs]

    def truth(self, index: int) -> dict:
        return self.scene.at(self.t_of(index)).truth(index)

    def frame(self, index: int, effects: Effects | None = None) -> np.ndarray:
        rng = np.random.default_rng([self.cfg.sim.seed, index])
        return self.renderer.frame(self.states(index), effects or self.effects, rng)

    def board_image(self, spec: BoardSpec | None = None, index: int = 0,
                    effects: Effects | None = None) -> np.ndarray:
        spec = spec or board_spec(self.cfg)
        rng = np.random.default_rng([self.cfg.sim.seed, 1_000_003, index])
        e = effects or Effects(self.effects.noise_sigma, self.effects.blur_px,
                               self.effects.lighting_gradient)
        return self.renderer.board_image(spec, e, rng)


def write_sim(out_dir: str | Path, frames: int, world: SimWorld, video: str = "") -> dict:
    """Write `frames` frames (PNG sequence in out/frames, or out/video.avi with the codec
    `video`, e.g. FFV1 lossless or MJPG), truth.jsonl, camera.json, chessboard.png and
    sim.json (the rate and the board). Returns a summary."""
    import cv2

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "camera.json").write_text(world.camera.to_json(), encoding="utf-8")
    spec = board_spec(world.cfg)
    cv2.imwrite(str(out / "chessboard.png"), world.board_image(spec))
    meta = {"fps": world.fps, "frames": frames,
            "board": {"cols": spec.cols, "rows": spec.rows, "square_cm": spec.square_cm,
                      "origin_cm": list(spec.origin_cm)},
            "robot_height_cm": world.layout.height_cm,
            "ball_diameter_cm": world.cfg.markers.ball_diameter_cm,
            "noise_sigma": world.effects.noise_sigma, "blur_px": world.effects.blur_px,
            "exposure_s": world.effects.exposure_s}
    writer = None
    if video:
        w, h = world.camera.width_px, world.camera.height_px
        writer = cv2.VideoWriter(str(out / "video.avi"), cv2.VideoWriter_fourcc(*video[:4]),
                                 world.fps, (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write a {video} video here")
        meta["video"] = "video.avi"
    else:
        (out / "frames").mkdir(exist_ok=True)
        meta["images"] = "frames"
    with open(out / "truth.jsonl", "w", encoding="utf-8") as truth:
        for i in range(frames):
            img = world.frame(i)
            if writer is not None:
                writer.write(img)
            else:
                cv2.imwrite(str(out / "frames" / f"{i:06d}.png"), img)
            truth.write(json.dumps(world.truth(i)) + "\n")
            if i and i % 50 == 0:
                log.info("sim: %d of %d frames written", i, frames)
    if writer is not None:
        writer.release()
    (out / "sim.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    return meta
