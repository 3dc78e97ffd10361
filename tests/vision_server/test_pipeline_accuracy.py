"""The frame loop's accuracy against ground truth on simulated replays, the model fitted from
the simulated chessboard of the same camera (issue 4's targets)."""

import pytest

from vision_server.evaluate import mjpg, replay_accuracy
from vision_server.sim.render import Effects

# (the two larger cameras run the fine stage on windows reduced 2 and 3 times)
CAMERAS = [("default", 1.0), ("h200", 1.0), ("h240-rot30", 1.0), ("1280x1024", 0.4),
           ("1920x1080", 0.4)]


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


@pytest.mark.parametrize("camera", ["fisheye", "moustache"])
def test_strong_lens_distortion(bench, camera):
    # Near the edge of a fisheye a marker is imaged squeezed along the radius: the pose
    # passes measure it through the model's local 2 x 2 map, not one scale (with one scale
    # the fisheye lost 2 of 165 robots and read headings 3.3 degrees off on average).
    world, pipe = bench(camera)
    s = replay_accuracy(world, pipe, range(0, 120, 8))
    assert s["robots_found"] == s["robots_true"] and s["wrong_id"] == 0, s
    assert s["phantom"] == 0 and s["heading_deg"]["mean"] <= 1.0, s


@pytest.mark.parametrize("camera, seed", [("default", 0), ("h240-rot30", 3), ("1280x1024", 1)])
def test_mjpg_replay_keeps_every_id(bench, camera, seed):
    world, pipe = bench(camera, {"sim.seed": seed})
    s = replay_accuracy(world, pipe, range(0, 120, 8), encode=mjpg)
    assert s["robots_found"] == s["robots_true"] and s["wrong_id"] == 0, s
    assert s["phantom"] == 0 and s["ball_phantom"] == 0, s
    assert s["heading_deg"]["mean"] <= 2.0, s


def test_reduced_fine_stage_agrees_with_full_resolution(bench):
    # 1280 x 1024: the marker's top spans 24 px, so the fine stage works on windows reduced
    # twice; at full resolution (fine_top_px = 0) every robot must come out the same.
    import math

    from vision_server.frame import Frame

    world, reduced = bench("1280x1024", {"sim.seed": 5})
    _, full = bench("1280x1024", {"sim.seed": 5, "detect.fine_top_px": 0.0})
    diffs_deg = []
    for i in range(0, 40, 8):
        img = world.frame(i)
        a = {(r.team, r.id): r for r in reduced.process(Frame(i, 0.0, img)).robots}
        b = {(r.team, r.id): r for r in full.process(Frame(i, 0.0, img)).robots}
        assert set(a) == set(b) and len(a) == 11
        for key, r in a.items():
            assert math.hypot(r.x_cm - b[key].x_cm, r.y_cm - b[key].y_cm) < 0.15, key
            e = (r.theta_rad - b[key].theta_rad + math.pi) % (2 * math.pi) - math.pi
            diffs_deg.append(abs(math.degrees(e)))
    # each estimate is off by about 0.3 degrees on average (and up to 1.2 at p95)
    assert max(diffs_deg) < 3.0 and sum(diffs_deg) / len(diffs_deg) < 0.6, diffs_deg
    assert reduced.detector.reduction == 2 and full.detector.reduction == 1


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
