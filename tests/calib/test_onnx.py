"""ONNX export: the graph agrees with the in-memory mapper; files round-trip; bad files fail."""

import json

import numpy as np
import onnx
import pytest

from calib.errors import ModelFileError
from calib.mappers import KINDS, fit_mapper
from calib.onnx_io import METADATA_KEYS, OnnxMapper, save_onnx, to_onnx


def _grid(m):
    w, h = m.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, 40), np.linspace(0, h - 1, 30))
    px = np.c_[u.ravel(), v.ravel()]
    return px[m_valid(m, px)]


def m_valid(m, px):
    from calib.mappers import inside_polygon

    return inside_polygon(np.asarray(m.info["valid_px"]), px)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("camera", ["default", "fisheye", "moustache", "1280x1024"])
def test_onnx_agrees_with_memory(noisy_corners, kind, camera, tmp_path):
    cam, px, field, ring = noisy_corners(camera, 1)
    m = fit_mapper(kind, px, field, image_size=(cam.width_px, cam.height_px),
                   camera_height_cm=cam.center_cm[2], ring=ring)
    path = save_onnx(m, tmp_path / "m.onnx", version="7")
    om = OnnxMapper(path)
    grid = _grid(m)
    assert np.abs(om(grid) - m(grid)).max() < 1e-3
    assert np.abs(om(grid, 7.5) - m(grid, 7.5)).max() < 1e-3
    # round trip of the in-memory mapper through the file's parameters
    again = om.to_mapper()
    assert type(again) is type(m)
    assert np.abs(again(grid) - m(grid)).max() < 1e-9
    # metadata
    for key in METADATA_KEYS:
        assert key in om.metadata, key
    assert om.metadata["version"] == "7" and om.kind == kind
    assert json.loads(om.metadata["camera_center_cm"]) == pytest.approx(
        list(m.camera_center_cm), abs=1e-3)
    assert float(om.metadata["heldout_error_cm"]) > 0


def test_graph_uses_plain_operators(noisy_corners):
    cam, px, field, ring = noisy_corners("default", 0)
    m = fit_mapper("hybrid", px, field, image_size=(640, 480), camera_height_cm=240, ring=ring,
                   residual="on")
    model = to_onnx(m)
    ops = {n.op_type for n in model.graph.node}
    assert ops <= {"Slice", "Sub", "Mul", "Add", "Div", "Concat", "MatMul", "Tanh", "Pow",
                   "Reshape", "ReduceSum", "ReduceProd", "Cast"}
    assert [i.name for i in model.graph.input] == ["px"]
    assert [o.name for o in model.graph.output] == ["field_cm"]


def test_valid_region(noisy_corners, tmp_path):
    cam, px, field, ring = noisy_corners("default", 0)
    m = fit_mapper("mlp", px, field, image_size=(640, 480), camera_height_cm=240, ring=ring)
    om = OnnxMapper(save_onnx(m, tmp_path / "m.onnx"))
    assert om.valid(np.array([[320.0, 240.0]])).all()
    assert not om.valid(np.array([[2.0, 2.0]])).any()


def test_bad_files(tmp_path):
    p = tmp_path / "x.onnx"
    p.write_bytes(b"not a model")
    with pytest.raises(ModelFileError, match="onnxruntime cannot load it"):
        OnnxMapper(p)
    with pytest.raises(ModelFileError, match="cannot read"):
        OnnxMapper(tmp_path / "missing.onnx")
    # a valid ONNX graph that is not one of ours
    from onnx import TensorProto, helper
    g = helper.make_graph([helper.make_node("Identity", ["a"], ["b"])], "g",
                          [helper.make_tensor_value_info("a", TensorProto.FLOAT, ["N", 2])],
                          [helper.make_tensor_value_info("b", TensorProto.FLOAT, ["N", 2])])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    p.write_bytes(model.SerializeToString())
    with pytest.raises(ModelFileError, match="expected input px and output field_cm"):
        OnnxMapper(p)
    onnx.checker.check_model(model)
