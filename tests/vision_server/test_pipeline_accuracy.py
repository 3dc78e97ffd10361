"""The frame loop's accuracy against ground truth on simulated replays, the model fitted from
the simulated chessboard of the same camera (issue 4's targets)."""

import pytest

from vision_server.evaluate import mjpg, replay_accuracy
from vision_server.sim.render import Effects

CAMERAS = [("default", 1.0), ("h200", 1.0), ("h240-rot30", 1.0), ("1280x1024", 0.4)]


@pytest.mark.parametrize("camera, heading_limit_deg", CAMERAS)
def test_lossless_replay_accuracy(bench, camera, heading_limit_deg):
    world, pipe = bench(camera)
    s = replay_accuracy(world, pipe, range(0, 120, 8),
                        Effects(noise_sigma=2.0, lighting_gradient=0.1))
    assert s["robots_found"] == s["robots_true"], s
    assert s["wrong_id"] == 0 and s["phantom"] == 0 and s["ball_phantom"] == 0, s
    assert s["position_cm"]["mean"] <= 0.25 and s["position_cm"]["max"] <= 1.0, s
    assert s["heading_deg"]["mean"] <= heading_limit_deg, s
    assert s["balls_found"] == s["balls_true"] and s["ball_cm"]["mean"] <= 0.25, s


@pytest.mark.parametrize("camera, seed", [("default", 0), ("h240-rot30", 3)])
def test_mjpg_replay_keeps_every_id(bench, camera, seed):
    world, pipe = bench(camera, {"sim.seed": seed})
    s = replay_accuracy(world, pipe, range(0, 120, 8), encode=mjpg)
    assert s["robots_found"] == s["robots_true"] and s["wrong_id"] == 0, s
    assert s["phantom"] == 0 and s["ball_phantom"] == 0, s
    assert s["heading_deg"]["mean"] <= 2.0, s


def test_noise_and_motion_blur(bench):
    world, pipe = bench("default", {"sim.speed_cm_s": 150.0})
    s = replay_accuracy(world, pipe, range(0, 120, 8),
                        Effects(noise_sigma=6.0, blur_px=0.7, exposure_s=0.008))
    assert s["found_fraction"] >= 0.99 and s["wrong_id"] == 0, s


def test_accuracy_bench_prints_every_scene():
    from vision_server.bench import ACCURACY_SCENES, format_accuracy, run_accuracy_bench

    res = run_accuracy_bench(frames=1, seed=1)
    table = format_accuracy(res)
    assert [r["scene"] for r in res["rows"]] == [s[0] for s in ACCURACY_SCENES]
    for r in res["rows"]:
        assert r["scene"] in table and r["robots_true"] == 11 and r["wrong_id"] == 0
