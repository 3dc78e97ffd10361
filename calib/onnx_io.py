"""Every mapper as one self-contained ONNX graph (input `px` float32 (N, 2), output `field_cm`
float32 (N, 2) on the plane z = 0, normalisation inside), and `OnnxMapper`, which runs such a
file with onnxruntime and brings points down from their height with the camera centre stored in
the metadata.

The graphs are built node by node with `onnx.helper` (no torch needed to export). onnxruntime
spends about half a microsecond per node on a frame's few dozen points, so the lens inverse is
kept short: a fitted inverse polynomial as the start, then as few Newton steps with the
analytic 2 x 2 Jacobian as reach float32 precision over the model's valid region.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from calib.camera import Camera
from calib.errors import ModelFileError
from calib.mappers import HomographyMapper, HybridMapper, Mapper, MLPMapper, PlaneMapping
from calib.train import MLP

OPSET = 17
IR_VERSION = 8
PX64 = "px64"  # the input, cast to double
METADATA_KEYS = ("kind", "architecture", "board", "train_error_cm", "heldout_error_cm",
                 "camera_center_cm", "created", "version")


class _Graph:
    """A tiny graph builder: constants become initialisers, ops return their output name."""

    def __init__(self) -> None:
        self.nodes: list = []
        self.inits: list = []
        self._n = 0

    def _name(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def _tensor(self, value, dtype, proto: int, stem: str) -> str:
        arr = np.asarray(value, dtype)
        name = self._name(stem)
        self.inits.append(helper.make_tensor(name, proto, arr.shape, arr.ravel().tolist()))
        return name

    def const(self, value, stem: str = "c") -> str:
        return self._tensor(value, np.float64, TensorProto.DOUBLE, stem)

    def const_i64(self, value, stem: str = "i") -> str:
        return self._tensor(value, np.int64, TensorProto.INT64, stem)

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        out = self._name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def col(self, x: str, i: int) -> str:
        return self.op("Slice", x, self.const_i64([i]), self.const_i64([i + 1]),
                       self.const_i64([1]))

    def affine(self, x: str, scale, offset) -> str:
        """(x - offset) * scale, elementwise with broadcasting."""
        return self.op("Mul", self.op("Sub", x, self.const(offset)), self.const(scale))

    def mlp(self, x: str, net: MLP) -> str:
        a = x
        last = len(net.weights) - 1
        for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            a = self.op("Add", self.op("MatMul", a, self.const(w, "w")), self.const(b, "b"))
            if i < last:
                a = self.op("Tanh", a)
        return a

    def homography(self, q: str, h: np.ndarray) -> str:
        """[X, Y, W] = h [x, y, 1]; returns (X / W, Y / W)."""
        h = np.asarray(h, float)
        xyw = self.op("Add", self.op("MatMul", q, self.const(h[:, :2].T)), self.const(h[:, 2]))
        xy = self.op("Slice", xyw, self.const_i64([0]), self.const_i64([2]), self.const_i64([1]))
        w = self.col(xyw, 2)
        return self.op("Div", xy, w)

    def poly(self, t: str, coeffs) -> str:
        """c0 + c1 t + c2 t^2 + ... by Horner's rule; constant terms folded."""
        coeffs = list(coeffs)
        acc = self.const([coeffs[-1]])
        for c in reversed(coeffs[:-1]):
            acc = self.op("Add", self.op("Mul", acc, t), self.const([c]))
        return acc

    def model(self, out: str, doc: str) -> onnx.ModelProto:
        # float32 in and out (the contract), float64 inside: a rational lens's polynomials
        # cancel badly in float32 (1e-3 cm seen), and double costs the same on these sizes.
        cast_in = helper.make_node("Cast", ["px"], [PX64], to=TensorProto.DOUBLE)
        g = helper.make_graph(
            [cast_in] + self.nodes
            + [helper.make_node("Cast", [out], ["field_cm"], to=TensorProto.FLOAT)], "mapper",
            [helper.make_tensor_value_info("px", TensorProto.FLOAT, ["N", 2])],
            [helper.make_tensor_value_info("field_cm", TensorProto.FLOAT, ["N", 2])],
            self.inits)
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="soccer-vision calib", doc_string=doc)
        m.ir_version = IR_VERSION
        return m


# --- the lens inverse ---------------------------------------------------------------------

START_DEGREE = 7


def _valid_radius(cam: Camera) -> float:
    """Distorted normalised radius that covers the image."""
    w, h = cam.width_px, cam.height_px
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    rd = np.hypot((corners[:, 0] - cam.cx_px) / cam.fx_px, (corners[:, 1] - cam.cy_px) / cam.fy_px)
    return float(rd.max())


def _disk_samples(rd_max: float) -> np.ndarray:
    ang = np.linspace(0, 2 * math.pi, 90, endpoint=False)
    rad = np.sqrt(np.linspace(0, 1, 60)) * rd_max
    return np.stack([(rad[:, None] * np.cos(ang)).ravel(),
                     (rad[:, None] * np.sin(ang)).ravel()], -1)


def _poly_start(cam: Camera, rd_max: float, degree: int | None = None) -> np.ndarray:
    """Coefficients C ((degree+1)^2, 2) of a least-squares polynomial in (xd, yd) / rd_max
    (terms u^i v^j, i + j <= degree) that approximates the pinhole lens's inverse over the
    disk rd <= rd_max: the start of the Newton steps."""
    degree = degree or START_DEGREE
    xyd = _disk_samples(rd_max)
    exact = cam.undistort(xyd)
    ok = np.isfinite(exact).all(axis=1)
    u, v = xyd[ok, 0] / rd_max, xyd[ok, 1] / rd_max
    n = degree + 1
    pu = u[:, None] ** np.arange(n)[None]
    pv = v[:, None] ** np.arange(n)[None]
    feats = (pu[:, :, None] * pv[:, None, :]).reshape(len(u), n * n)
    keep = (np.arange(n)[:, None] + np.arange(n)[None, :]).ravel() <= degree
    coeffs = np.zeros((n * n, 2))
    sol, *_ = np.linalg.lstsq(feats[:, keep], exact[ok], rcond=None)
    coeffs[keep] = sol
    return coeffs


def _radial_start(cam: Camera, rd_max: float, order: int = 6) -> np.ndarray:
    """Fisheye: coefficients c of theta ~ rd * (c0 + c1 rd^2 + ...) up to rd_max."""
    th = np.linspace(0, math.pi / 2 * 0.999, 4000)
    t2 = th * th
    k1, k2, k3, k4 = cam.dist
    rd = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    ok = np.cumprod(np.diff(rd, prepend=-1) > 0).astype(bool) & (rd <= rd_max * 1.05)
    th, rd = th[ok], rd[ok]
    target = np.where(rd > 1e-12, th / np.maximum(rd, 1e-12), 1.0)
    a = np.stack([(rd * rd) ** k for k in range(order)], axis=1)
    coeffs, *_ = np.linalg.lstsq(a, target, rcond=None)
    return coeffs


def _lens_inverse(g: _Graph, px: str, cam: Camera, rd_max: float, steps: int) -> str:
    """Pixels to ideal normalised coordinates (x/z, y/z) of `cam` as graph nodes: a
    polynomial start fitted over the disk rd <= rd_max, then `steps` Newton steps."""
    xyd = g.affine(px, [1 / cam.fx_px, 1 / cam.fy_px], [cam.cx_px, cam.cy_px])
    if cam.model == "fisheye":
        k1, k2, k3, k4 = cam.dist
        rd2 = g.op("ReduceSum", g.op("Mul", xyd, xyd), g.const_i64([1]), keepdims=1)
        rd = g.op("Sqrt", rd2)
        th = g.op("Mul", rd, g.poly(rd2, _radial_start(cam, rd_max)))
        for _ in range(steps):
            t2 = g.op("Mul", th, th)
            f = g.op("Sub", g.op("Mul", th, g.poly(t2, [1, k1, k2, k3, k4])), rd)
            df = g.poly(t2, [1, 3 * k1, 5 * k2, 7 * k3, 9 * k4])
            th = g.op("Sub", th, g.op("Div", f, df))
        # x = xd tan(theta) / rd; near the centre tan(theta) / rd -> 1, kept finite by eps.
        # (onnxruntime has Tan for float only; tan's float32 rounding is 1e-5 cm here)
        tan = g.op("Cast", g.op("Tan", g.op("Cast", th, to=TensorProto.FLOAT)),
                   to=TensorProto.DOUBLE)
        scale = g.op("Div", tan, g.op("Add", rd, g.const([1e-12])))
        return g.op("Mul", xyd, scale)
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = cam.dist
    rational = any((k4, k5, k6))
    prism = any((s1, s2, s3, s4))
    swap = g.const([[0.0, 1.0], [1.0, 0.0]])
    n = START_DEGREE + 1
    # Start: u^i v^j features as an outer product of two Pow rows, then one MatMul.
    uv = g.op("Mul", xyd, g.const([1 / rd_max]))
    exps = g.const([np.arange(n, dtype=float)])
    pu = g.op("Reshape", g.op("Pow", g.col(uv, 0), exps), g.const_i64([-1, n, 1]))
    pv = g.op("Reshape", g.op("Pow", g.col(uv, 1), exps), g.const_i64([-1, 1, n]))
    feats = g.op("Reshape", g.op("Mul", pu, pv), g.const_i64([-1, n * n]))
    pt = g.op("MatMul", feats, g.const(_poly_start(cam, rd_max)))

    def xy_prod(q):
        return g.op("ReduceProd", q, axes=[1], keepdims=1)

    for _ in range(steps):
        # Newton on distort(P) = xyd in (N, 2) form; J = [[a, b], [c, d]],
        # J^-1 e = ([d, a] * e - [b, c] * [ey, ex]) / (a d - b c).
        p2_ = g.op("Mul", pt, pt)
        r2 = g.op("ReduceSum", p2_, g.const_i64([1]), keepdims=1)
        xy = xy_prod(pt)
        num = g.poly(r2, [1, k1, k2, k3])
        dnum = g.poly(r2, [k1, 2 * k2, 3 * k3])
        if rational:
            den = g.poly(r2, [1, k4, k5, k6])
            dden = g.poly(r2, [k4, 2 * k5, 3 * k6])
            gg = g.op("Div", num, den)
            dg = g.op("Div", g.op("Sub", g.op("Mul", dnum, den), g.op("Mul", num, dden)),
                      g.op("Mul", den, den))
        else:
            gg, dg = num, dnum
        two_dg = g.op("Mul", dg, g.const([2.0]))
        # distort(P) = P g + [2 p1 xy, 2 p2 xy] + [p2, p1] (r2 + 2 P^2) + prism terms
        dist = g.op("Add", g.op("Mul", pt, gg), g.op("Add", g.op(
            "Mul", xy, g.const([2 * p1, 2 * p2])), g.op("Mul", g.op(
                "Add", g.op("Mul", p2_, g.const([2.0])), r2), g.const([p2, p1]))))
        # diag = [a, d] = g + 2 g' P^2 + [6 p2, 6 p1] P + [2 p1, 2 p2] [y, x]
        diag = g.op("Add", g.op("Add", gg, g.op("Mul", two_dg, p2_)), g.op(
            "Add", g.op("Mul", pt, g.const([6 * p2, 6 * p1])),
            g.op("Mul", g.op("MatMul", pt, swap), g.const([2 * p1, 2 * p2]))))
        # b = c = 2 g' x y + 2 p1 x + 2 p2 y
        off = g.op("Add", g.op("Mul", two_dg, xy),
                   g.op("MatMul", pt, g.const([[2 * p1], [2 * p2]])))
        off_bc = off
        if prism:
            r4 = g.op("Mul", r2, r2)
            dist = g.op("Add", dist, g.op("Add", g.op("Mul", r2, g.const([s1, s3])),
                                          g.op("Mul", r4, g.const([s2, s4]))))
            # d(prism)/dP: x row [2x, 2y] (s1 + 2 s2 r2), y row [2x, 2y] (s3 + 2 s4 r2)
            q13 = g.op("Add", g.const([2 * s1, 2 * s3]), g.op("Mul", r2, g.const([4 * s2,
                                                                                 4 * s4])))
            diag = g.op("Add", diag, g.op("Mul", pt, q13))            # [x q1, y q3]
            off_bc = g.op("Add", off, g.op("Mul", g.op("MatMul", pt, swap), q13))  # [y q1, x q3]
        e = g.op("Sub", dist, xyd)
        det = g.op("Sub", g.op("ReduceProd", diag, axes=[1], keepdims=1),
                   xy_prod(off_bc) if prism else g.op("Mul", off, off))
        numer = g.op("Sub", g.op("Mul", g.op("MatMul", diag, swap), e),
                     g.op("Mul", off_bc, g.op("MatMul", e, swap)))
        pt = g.op("Sub", pt, g.op("Div", numer, det))
    return pt


def _plane_homography(cam: Camera) -> np.ndarray:
    """Ideal normalised image coordinates to field (x, y) on z = 0, for `cam`'s pose."""
    r = cam.R
    t = cam.tvec
    m = np.stack([r[:, 0], r[:, 1], t], axis=1)
    h = np.linalg.inv(m)
    return h / h[2, 2]


# --- per-mapper graphs --------------------------------------------------------------------

def _graph_of(mapper: Mapper, steps: int = 1) -> tuple[_Graph, str]:
    g = _Graph()
    if isinstance(mapper, HomographyMapper):
        return g, g.homography(PX64, mapper.H)
    if isinstance(mapper, MLPMapper):
        n = mapper.norm
        q = g.affine(PX64, 1 / n.px_scale, n.px_centre)
        y = g.mlp(q, mapper.net)
        return g, g.op("Add", g.op("Mul", y, g.const(n.field_scale)), g.const(n.field_centre))
    if isinstance(mapper, HybridMapper):
        cam = mapper.camera
        rd_max = min(mapper.info.get("valid_rd") or _valid_radius(cam), _valid_radius(cam))
        out = g.homography(_lens_inverse(g, PX64, cam, rd_max, steps), _plane_homography(cam))
        if mapper.net is not None:
            n = mapper.norm
            q = g.affine(PX64, 1 / n.px_scale, n.px_centre)
            res = g.op("Mul", g.mlp(q, mapper.net), g.const(mapper.residual_scale_cm))
            out = g.op("Add", out, res)
        return g, out
    raise TypeError(f"no ONNX export for {type(mapper).__name__}")


EXPORT_TOL_CM = 1e-4  # the graph must agree with the in-memory model this well (10 x inside 1e-3)


def verification_pixels(mapper: Mapper) -> np.ndarray:
    """A grid over the image, restricted for the hybrid to where its lens model inverts."""
    w, h = mapper.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, 49), np.linspace(0, h - 1, 37))
    px = np.stack([u.ravel(), v.ravel()], -1)
    if isinstance(mapper, HybridMapper):
        cam = mapper.camera
        rd = np.hypot((px[:, 0] - cam.cx_px) / cam.fx_px, (px[:, 1] - cam.cy_px) / cam.fy_px)
        px = px[rd <= min(mapper.info.get("valid_rd") or np.inf, _valid_radius(cam))]
    return px


def _build_verified(mapper: Mapper) -> tuple[onnx.ModelProto, float]:
    """The smallest graph (fewest Newton steps) that agrees with the mapper to EXPORT_TOL_CM
    over its valid region, checked by running it in onnxruntime."""
    import onnxruntime as ort

    px = verification_pixels(mapper)
    want = mapper.map_plane(px)
    ok = np.isfinite(want).all(axis=1)
    px, want = px[ok], want[ok]
    best: tuple[onnx.ModelProto, float] | None = None
    for steps in range(1, 7):
        g, out = _graph_of(mapper, steps)
        model = g.model(out, f"{mapper.kind} pixel-to-field mapper ({mapper.architecture})")
        sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"px": px.astype(np.float32)})[0]
        worst = float(np.max(np.abs(got - want))) if len(px) else 0.0
        if worst < EXPORT_TOL_CM or not isinstance(mapper, HybridMapper):
            return model, worst
        if best is not None and worst > 0.5 * best[1]:
            break  # another step no longer helps: float32 or the lens's edge limits it
        best = (model, worst) if best is None or worst < best[1] else best
    assert best is not None
    return best


def _fmt(v) -> str:
    if v is None:
        return ""
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def to_onnx(mapper: Mapper, version: str = "", created: str | None = None) -> onnx.ModelProto:
    """The mapper as one ONNX model with its provenance and error figures as metadata."""
    model, worst = _build_verified(mapper)
    info = dict(mapper.info, export_max_diff_cm=float(f"{worst:.3g}"))
    props = {
        "kind": mapper.kind,
        "architecture": mapper.architecture,
        "board": info.get("board", ""),
        "train_error_cm": _fmt(info.get("train_error_cm")),
        "heldout_error_cm": _fmt(info.get("heldout_error_cm")),
        "camera_center_cm": json.dumps([round(float(v), 4) for v in mapper.camera_center_cm]),
        "created": created or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "version": version,
        "image_size": json.dumps(list(mapper.image_size)),
        "info": json.dumps(info),
        "params": json.dumps(mapper.to_params()),
    }
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    return model


def save_onnx(mapper: Mapper, path: str | Path, version: str = "") -> Path:
    path = Path(path)
    path.write_bytes(to_onnx(mapper, version).SerializeToString())
    return path


class OnnxMapper(PlaneMapping):
    """A model file run by onnxruntime: `mapper(px, z_cm)` like the in-memory mappers."""

    def __init__(self, source: str | Path | bytes, name: str = "") -> None:
        import onnxruntime as ort

        if isinstance(source, (str, Path)):
            name = name or str(source)
            try:
                data = Path(source).read_bytes()
            except OSError as e:
                raise ModelFileError(f"{source}: cannot read: {e.strerror or e}") from None
        else:
            data = bytes(source)
        self.name = name or "<bytes>"
        so = ort.SessionOptions()
        # One thread: a frame's few dozen points cost microseconds, and threads cost more.
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise ModelFileError(f"{self.name}: onnxruntime cannot load it: {e}") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        inputs = [(i.name, i.shape) for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if [n for n, _ in inputs] != ["px"] or outputs != ["field_cm"]:
            raise ModelFileError(f"{self.name}: expected input px and output field_cm, got "
                                 f"{inputs} -> {outputs}")
        try:
            centre = json.loads(meta["camera_center_cm"])
            if len(centre) != 3 or not all(math.isfinite(c) for c in centre) or centre[2] <= 0:
                raise ValueError(centre)
        except (KeyError, ValueError, TypeError):
            raise ModelFileError(f"{self.name}: metadata camera_center_cm is missing or "
                                 "invalid") from None
        self.metadata = dict(meta)
        self.camera_center_cm = np.asarray(centre, float)
        self.kind = meta.get("kind", "")
        self.version = meta.get("version", "")
        self.bytes = data
        try:
            self.image_size = tuple(json.loads(meta.get("image_size", "[0, 0]")))
        except ValueError:
            self.image_size = (0, 0)
        try:
            info = json.loads(meta.get("info", "{}"))
            poly = np.asarray(info.get("valid_px") or [], float).reshape(-1, 2)
        except (ValueError, TypeError):
            poly = np.zeros((0, 2))
        self.valid_px = poly if len(poly) >= 3 else None
        self.valid_mask: np.ndarray | None = None  # (h, w) bool, where valid_px is known
        w, h = self.image_size if len(self.image_size) == 2 else (0, 0)
        if self.valid_px is not None and w > 0 and h > 0:
            # A pixel lookup table of the valid region: a frame's few dozen points are then
            # checked in microseconds.
            import cv2

            mask = np.zeros((int(h), int(w)), np.uint8)
            cv2.fillPoly(mask, [np.round(self.valid_px).astype(np.int32)], 1)
            self.valid_mask = mask.astype(bool)
        # One run on a probe point: a file that loads but cannot run is not a model.
        probe = self.map_plane(np.array([[1.0, 1.0]]))
        if probe.shape != (1, 2):
            raise ModelFileError(f"{self.name}: output has shape {probe.shape}, not (1, 2)")

    def valid(self, px: np.ndarray) -> np.ndarray:
        """Which pixels lie in the region the model was fitted for (all, if it says none)."""
        px = np.asarray(px, float).reshape(-1, 2)
        if self.valid_px is None:
            return np.ones(len(px), bool)
        if self.valid_mask is not None:
            h, w = self.valid_mask.shape
            u = np.rint(px[:, 0]).astype(int)
            v = np.rint(px[:, 1]).astype(int)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            out = np.zeros(len(px), bool)
            out[inside] = self.valid_mask[v[inside], u[inside]]
            return out
        from calib.mappers import inside_polygon

        return inside_polygon(self.valid_px, px)

    def map_plane(self, px: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(np.asarray(px, np.float32).reshape(-1, 2))
        if len(x) == 0:
            return np.zeros((0, 2))
        return self.session.run(None, {"px": x})[0].astype(float)

    def info(self) -> dict:
        """Metadata for status and the model query (parameters left out: they are large)."""
        out = {k: v for k, v in self.metadata.items() if k not in ("params", "info")}
        try:
            out["info"] = json.loads(self.metadata.get("info", "{}"))
        except ValueError:
            out["info"] = {}
        return out

    def to_mapper(self) -> Mapper:
        """The in-memory mapper this file was exported from (from its `params` metadata)."""
        from calib.mappers import mapper_from_params

        try:
            return mapper_from_params(json.loads(self.metadata["params"]))
        except (KeyError, ValueError) as e:
            raise ModelFileError(f"{self.name}: no usable params metadata ({e})") from None

