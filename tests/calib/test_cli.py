"""The calib command: fit and eval on a rendered capture, and the benchmark on tiny sizes."""

import json

import cv2
import numpy as np

from calib.cli import main
from calib.onnx_io import OnnxMapper
from tests.calib.conftest import rendered_board


def test_fit_eval_plot(tmp_path, capsys):
    img = tmp_path / "board.png"
    cv2.imwrite(str(img), rendered_board("default", noise=1.0))
    out = tmp_path / "m.onnx"
    assert main(["fit", str(img), "--model", "hybrid", "--camera-height-cm", "240",
                 "--out", str(out)]) == 0
    text = capsys.readouterr()
    assert "held-out" in text.out and "found all 357 corners" in text.err
    m = OnnxMapper(out)
    assert m.kind == "hybrid" and float(m.metadata["heldout_error_cm"]) < 0.05
    plot = tmp_path / "res.png"
    assert main(["eval", str(out), str(img), "--plot", str(plot)]) == 0
    line = capsys.readouterr().out
    assert "357 corners: mean" in line
    assert cv2.imread(str(plot)).shape == (480, 640, 3)


def test_fit_reports_a_missing_board(tmp_path, capsys):
    img = tmp_path / "empty.png"
    cv2.imwrite(str(img), np.full((480, 640, 3), 90, np.uint8))
    assert main(["fit", str(img), "--out", str(tmp_path / "m.onnx")]) == 1
    assert "BoardNotFoundError" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_bench_runs_small(tmp_path, capsys):
    js = tmp_path / "b.json"
    assert main(["bench", "--setups", "1", "--methods", "2-4-25-2,hybrid,opencv,homography",
                 "--no-lenses", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "2-4-25-2" in out and "opencv" in out
    data = json.loads(js.read_text())
    s = data["table"]["summary"]
    assert s["2-4-25-2"]["mean_cm"] < 0.1 and s["hybrid"]["mean_cm"] < 0.05
    assert s["homography"]["mean_cm"] > 10 * s["hybrid"]["mean_cm"]
