"""Colour constancy from the carpet: darker, brighter or tinted scenes than the configured
colours are followed by a colour table rebuilt in a thread for the camera's gains."""

import functools
import time

import numpy as np
import pytest

from vision_server.config import Config, with_overrides
from vision_server.detect.colors import SEED_BIT, ColorTable
from vision_server.evaluate import dimmed, replay_accuracy, settle
from vision_server.frame import Frame
from vision_server.markers import MarkerLayout

LAYOUT = MarkerLayout.from_config(Config().markers)


def _gain(g):
    return functools.partial(dimmed, gains_bgr=g)


def test_table_for_gains_reads_a_scaled_colour_as_its_class():
    cfg = Config()
    gains = (1.25, 1.4, 1.6)  # a dim, bluish camera
    plain = ColorTable.build(cfg.colors, LAYOUT)
    table = ColorTable.build(cfg.colors, LAYOUT, gains)
    for name in ("yellow", "blue", "magenta", "cyan", "light_green", "orange", "carpet"):
        bgr = np.asarray(getattr(cfg.colors, name).bgr, float)
        seen = np.rint(bgr / gains).astype(np.uint8)[None]
        cid = table.names.index(name)
        assert (table.classify(seen)[0] & ~np.uint8(SEED_BIT)) == cid, name
        assert (plain.classify(np.rint(bgr).astype(np.uint8)[None])[0] & ~np.uint8(SEED_BIT)) == cid
    assert np.allclose(table.nominal_bgr[table.background_id],
                       np.asarray(cfg.colors.carpet.bgr) / gains)


@pytest.mark.parametrize("gain", [(0.6, 0.6, 0.6), (0.75, 0.95, 1.15), (1.2, 0.95, 0.75)],
                         ids=["dark", "warm", "cool"])
def test_scenes_away_from_the_configured_colours(bench, gain):
    world, pipe = bench("default", {"sim.seed": 4})
    encode = _gain(gain)
    settle(pipe, encode(world.frame(999)))
    assert pipe.balance.rebuilds >= 1
    s = replay_accuracy(world, pipe, range(0, 80, 8), encode=encode)
    assert s["robots_found"] == s["robots_true"] and s["wrong_id"] == 0, s
    assert s["phantom"] == 0 and s["heading_deg"]["mean"] <= 1.0, s
    assert s["balls_found"] == s["balls_true"], s


def test_without_the_balance_a_dark_scene_loses_robots(bench):
    # the light-green ID squares differ from the carpet only in brightness
    world, pipe = bench("default", {"sim.seed": 4, "detect.carpet_balance": False})
    assert pipe.balance is None
    s = replay_accuracy(world, pipe, range(0, 80, 8), encode=_gain(0.6))
    assert s["robots_found"] < 0.9 * s["robots_true"], s


def test_the_configured_colours_need_no_new_table(bench):
    world, pipe = bench("default")
    for i in range(60):
        pipe.process(Frame(i, 0.0, world.frame(i)))
    time.sleep(0.05)
    pipe.process(Frame(60, 0.0, world.frame(60)))
    assert pipe.balance.rebuilds == 0 and pipe.colors.gains == (1.0, 1.0, 1.0)


def test_a_frame_without_carpet_changes_nothing():
    from vision_server.detect.balance import PERIOD_FRAMES, CarpetBalance

    cfg = with_overrides(Config(), {})
    bal = CarpetBalance(cfg.colors, LAYOUT)
    table = ColorTable.build(cfg.colors, LAYOUT)
    white = np.full((120, 160, 3), 250, np.uint8)
    for _ in range(3 * PERIOD_FRAMES):
        assert bal.observe(white, table) is None
    assert not bal.building and bal.rebuilds == 0
