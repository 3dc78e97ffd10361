"""Configuration: defaults, the example file, and errors that name the file and key."""

import tomllib
from pathlib import Path

import pytest

from vision_server.cli import main
from vision_server.config import (
    Config,
    ConfigError,
    iter_keys,
    load_config,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "vision-server.toml"


def _write(tmp_path, text):
    p = tmp_path / "vs.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key, words", [
    ("[source]\nfsat = true\n", "source.fsat", "unknown key (did you mean 'fast'?)"),
    ("[zenoh]\nlisten = 7447\n", "zenoh.listen", "expected a list"),
    ("[sim]\nfps = \"fast\"\n", "sim.fps", "expected a number"),
    ("[serial]\nbaud = 12.5\n", "serial.baud", "expected an integer"),
    ("[serial]\nbaud = 10\n", "serial.baud", "below the minimum"),
    ("[calibration]\nmodel = \"svm\"\n", "calibration.model", "is not one of"),
    ("[colors.cyan]\nhsv_lo = [80, 120]\n", "colors.cyan.hsv_lo", "expected 3 values"),
    ("[colors.cyan]\nhsv_hi = [200, 255, 255]\n", "colors.cyan.hsv_hi", "outside"),
    ("[markers]\nid_colors = [\"cyan\", \"purple\"]\n", "markers.id_colors", "not a colour"),
    ("[fields]\nx = 1\n", "fields", "unknown key (did you mean 'field'?)"),
    ("[zenoh]\nconnect = [\"localhost\"]\n", "zenoh.connect[0]", "not an endpoint"),
    ("[log]\nlevel = 3\n", "log.level", "expected a string"),
    ("[source\n", "(syntax)", ""),
])
def test_bad_config_names_file_and_key(tmp_path, capsys, text, key, words):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert e.value.key == key and e.value.file == str(path)
    assert words in str(e.value)
    # the command line turns it into exit status 2 with the same message
    assert main(["config", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and key in err


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_partial_tables_keep_their_defaults(tmp_path):
    cfg = load_config(_write(tmp_path, "[colors.yellow]\nhsv_lo = [20, 100, 100]\n"))
    assert cfg.colors.yellow.hsv_lo == [20, 100, 100]
    assert cfg.colors.yellow.hsv_hi == Config().colors.yellow.hsv_hi
    assert cfg.colors.yellow.bgr == Config().colors.yellow.bgr


def test_overrides_are_checked_like_the_file():
    cfg = with_overrides(Config(), {"source.spec": "video:x.avi", "sim.seed": None})
    assert cfg.source.spec == "video:x.avi" and cfg.sim.seed == 0
    with pytest.raises(ConfigError, match="source.reconnect_max_s: is below"):
        with_overrides(cfg, {"source.reconnect_max_s": 0.1})
    with pytest.raises(ConfigError, match="command line: sim.noise_sigma"):
        with_overrides(cfg, {"sim.noise_sigma": -1.0})


def test_example_config_lists_every_key_with_its_default():
    cfg = load_config(EXAMPLE)
    assert cfg == Config()
    table = tomllib.loads(EXAMPLE.read_text())
    for key, _, doc in iter_keys():
        node = table
        for part in key.split("."):
            assert part in node, f"{key} missing from {EXAMPLE.name}"
            node = node[part]
        assert doc, f"{key} has no documentation"


def test_prefix_takes_the_camera_name():
    cfg = with_overrides(Config(), {"camera.name": "north"})
    assert cfg.prefix == "soccer/vision/north"
    assert Config().prefix == "soccer/vision"
