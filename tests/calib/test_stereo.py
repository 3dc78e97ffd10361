"""calib.stereo: the DLT and triangulation on exact data, each method of
000_c2ca2155d1e19cc4.txt on a small set-up, the bench's output, and the paper's ordering."""

import json

import numpy as np
import pytest

from calib import stereo as st
from calib.errors import NotEnoughDataError

EXACT = st.DataType("exact", st.Distortion(), 0.0)
NOISE_ONLY = st.DataType("noise only", st.Distortion(), 1.0)
SMALL_GRID = (5, 4)
LM = st.Trainer("lm", hidden=8, lm_iterations=60)


def _volume_points(rng, n):
    return np.c_[rng.uniform(390, 660, n), rng.uniform(190, 390, n), rng.uniform(0, 100, n)]


# --- the simulated set-up -----------------------------------------------------------------

def test_distortion_is_equations_5a_5b():
    d = st.Distortion(k=3e-4, d1=2e-4, d2=1e-4, s1=2e-4, s2=5e-4)
    i, j = 1.5, -2.0
    r2 = i * i + j * j
    di = 2e-4 * r2 + 3 * 2e-4 * i * i + 2e-4 * j * j + 2 * 1e-4 * i * j + 3e-4 * i * r2
    dj = 5e-4 * r2 + 2 * 2e-4 * i * j + 1e-4 * i * i + 3 * 1e-4 * j * j + 3e-4 * j * r2
    assert np.abs(d.offset_mm(np.array([i, j])) - [di, dj]).max() < 1e-15
    assert np.abs(d.scaled(2.0).offset_mm(np.array([i, j])) - [2 * di, 2 * dj]).max() < 1e-15


def test_distortion_removal_inverts_it_over_the_sensor():
    cam = st.PAPER_CAMERAS[0]
    gi, gj = np.meshgrid(np.linspace(0, 511, 23), np.linspace(0, 479, 19))
    sensor = cam.sensor_mm(np.c_[gi.ravel(), gj.ravel()])
    for dt in st.PAPER_DATA.values():
        dist = dt.distortion.scaled(2.0)
        assert np.abs(dist.remove_mm(dist.apply_mm(sensor)) - sensor).max() < 1e-12


def test_distortion_at_the_image_corners_is_2_to_4_px():
    cam = st.PAPER_CAMERAS[0]
    corners = cam.sensor_mm(np.array([[0, 0], [511, 0], [0, 479], [511, 479.0]]))
    for name, lo, hi in (("I", 2.0, 2.5), ("II", 0.3, 4.5)):
        px = np.linalg.norm(st.PAPER_DATA[name].distortion.offset_mm(corners) / cam.pixel_mm,
                            axis=1)
        assert lo <= px.min() and px.max() <= hi, (name, px)


def test_paper_cameras_look_down_and_see_every_point():
    calib, test = st.paper_points()
    assert calib.shape == (60, 3) and test.shape == (30, 3)
    assert set(calib[:, 2]) == {0.0, 100.0} and set(test[:, 2]) == {50.0}
    for cam in st.PAPER_CAMERAS:
        r = cam.rotation
        assert np.abs(r @ r.T - np.eye(3)).max() < 1e-12 and np.linalg.det(r) > 0
        axis = r[2]  # the optical axis in the world
        assert axis[2] < -0.99  # looks down, 5 degrees off the vertical
        p = cam.projection_matrix
        assert np.abs(p @ np.r_[cam.position_mm, 1.0]).max() < 1e-9
        for pts in (calib, test):
            assert cam.in_image(cam.observe_px(pts, st.PAPER_DATA["II"].distortion), 5).all()


def test_noise_is_the_quantisation_variance():
    assert st.PAPER_DATA["III"].noise_px == pytest.approx(1 / np.sqrt(12))
    assert st.PAPER_DATA["I"].noise_px == pytest.approx(0.2 / np.sqrt(12))
    d = st.simulate(NOISE_ONLY, 3)
    exact = st.simulate(EXACT, 3)
    resid = np.concatenate([(d.calib_px - exact.calib_px).ravel(),
                            (d.test_px - exact.test_px).ravel()])
    assert resid.std() == pytest.approx(1 / np.sqrt(12), rel=0.15)


def test_noise_floor_scales_with_the_noise():
    # Common random numbers: type III's noise is type I's times five, on the same distortion.
    for seed in range(3):
        f1 = st.simulate("I", seed).floor_mm
        f3 = st.simulate("III", seed).floor_mm
        test = st.paper_points()[1]
        e1 = np.linalg.norm(f1 - test, axis=1).mean()
        e3 = np.linalg.norm(f3 - test, axis=1).mean()
        assert 0.4 < e1 < 1.2
        assert e3 / e1 == pytest.approx(5.0, rel=0.01)


# --- method I -----------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_dlt_recovers_a_camera_exactly(seed):
    rng = np.random.default_rng(seed)
    cam = st.SimCamera(tuple(rng.uniform([400, 200, 900], [650, 380, 1100])),
                       (180.0, rng.uniform(-10, 10), rng.uniform(-10, 10)),
                       focal_mm=rng.uniform(8, 25))
    pts = _volume_points(rng, 40)
    p = st.dlt_calibrate(pts, st.project_px(cam.projection_matrix, pts))
    true = cam.projection_matrix / np.linalg.norm(cam.projection_matrix[2, :3])
    assert np.abs(p - true).max() / np.abs(true).max() < 1e-9
    other = _volume_points(rng, 100)
    assert np.abs(st.project_px(p, other)
                  - st.project_px(cam.projection_matrix, other)).max() < 1e-8


@pytest.mark.parametrize("seed", range(4))
def test_triangulation_with_true_cameras_is_exact(seed):
    rng = np.random.default_rng(seed)
    pts = _volume_points(rng, 200)
    p1, p2 = (c.projection_matrix for c in st.PAPER_CAMERAS)
    got = st.triangulate_mm(p1, p2, st.project_px(p1, pts), st.project_px(p2, pts))
    assert np.abs(got - pts).max() < 1e-6


def test_linear_method_on_exact_data_is_exact():
    d = st.simulate(EXACT, 0)
    lin = st.calibrate_linear(d.calib_mm, d.calib_px)
    assert np.linalg.norm(lin.locate_mm(d.test_px) - d.test_mm, axis=1).max() < 1e-6
    assert np.linalg.norm(d.floor_mm - d.test_mm, axis=1).max() < 1e-6


def test_linear_method_is_hurt_by_distortion_not_by_exactness():
    d = st.simulate(st.DataType("distortion only", st.PAPER_DATA["I"].distortion, 0.0), 0)
    lin = st.calibrate_linear(d.calib_mm, d.calib_px)
    err = np.linalg.norm(lin.locate_mm(d.test_px) - d.test_mm, axis=1)
    assert 0.5 < err.mean() < 3.0  # radial distortion of 2 px costs about a millimetre
    assert np.linalg.norm(d.floor_mm - d.test_mm, axis=1).max() < 1e-9


def test_dlt_rejects_bad_input():
    rng = np.random.default_rng(0)
    pts = _volume_points(rng, 20)
    px = st.project_px(st.PAPER_CAMERAS[0].projection_matrix, pts)
    with pytest.raises(NotEnoughDataError):
        st.dlt_calibrate(pts[:5], px[:5])
    flat = pts.copy()
    flat[:, 2] = 30.0
    with pytest.raises(NotEnoughDataError):
        st.dlt_calibrate(flat, px)
    with pytest.raises(ValueError):
        st.dlt_calibrate(pts, px[:-1])


# --- methods II, III, IV on a small set-up ------------------------------------------------

@pytest.fixture(scope="module")
def small():
    d = st.simulate("I", 0, double_distortion=True, grid=SMALL_GRID)
    lin = st.calibrate_linear(d.calib_mm, d.calib_px)
    return d, lin, _err(lin.locate_mm(d.test_px), d)


def _err(pred, d):
    return float(np.linalg.norm(pred - d.test_mm, axis=1).mean())


def test_small_setup_leaves_room_for_a_correction(small):
    d, lin, e_lin = small
    assert e_lin > 2.0 * _err(d.floor_mm, d)


def test_method_ii_direct_network(small):
    d, lin, e_lin = small
    m = st.fit_direct(d.calib_mm, d.calib_px, LM)
    e = _err(m.locate_mm(d.test_px), d)
    assert np.isfinite(e) and e < 15.0
    assert m.net.architecture == "4-8-3"


@pytest.mark.parametrize("fit", [st.fit_error_corrected, st.fit_image_corrected])
def test_methods_iii_and_iv_correct_the_linear_method(small, fit):
    d, lin, e_lin = small
    m = fit(d.calib_mm, d.calib_px, LM, seed=0, linear=lin)
    e = _err(m.locate_mm(d.test_px), d)
    assert m.gate.accepted
    assert m.gate.cv_corrected_mm < m.gate.cv_linear_mm - m.gate.se_mm
    assert e < 0.6 * e_lin
    assert e < 1.5 * _err(d.floor_mm, d)


def test_method_iii_by_backprop(small):
    d, lin, e_lin = small
    bp = st.Trainer("bp", hidden=8, bp_iterations=3000)
    m = st.fit_error_corrected(d.calib_mm, d.calib_px, bp, seed=0, linear=lin)
    assert len(m.nets) == bp.n_folds == 2
    assert _err(m.locate_mm(d.test_px, gated=False), d) < 0.8 * e_lin


@pytest.mark.parametrize("trainer", [LM, st.Trainer("bp", hidden=16, bp_iterations=3000)],
                         ids=["lm", "bp"])
@pytest.mark.parametrize("fit", [st.fit_error_corrected, st.fit_image_corrected])
def test_gate_falls_back_when_there_is_nothing_to_correct(trainer, fit):
    # No distortion, heavy noise: the linear method is unbiased and a correction can only
    # fit the noise; the gate must keep method I's answer exactly.
    d = st.simulate(NOISE_ONLY, 1, grid=SMALL_GRID)
    lin = st.calibrate_linear(d.calib_mm, d.calib_px)
    m = fit(d.calib_mm, d.calib_px, trainer, seed=1, linear=lin)
    assert not m.gate.accepted
    assert np.array_equal(m.locate_mm(d.test_px), lin.locate_mm(d.test_px))


def test_bad_arguments():
    with pytest.raises(ValueError):
        st.Trainer("adam")
    with pytest.raises(ValueError):
        st.Trainer("lm", folds=1)
    with pytest.raises(ValueError):
        st.simulate("IV", 0)
    with pytest.raises(ValueError):
        st.paper_points((1, 5))
    with pytest.raises(ValueError):
        st.run_stereo_bench(seeds=[])
    with pytest.raises(ValueError):
        st.run_stereo_bench(seeds=1, trainers=("sgd",))
    d = st.simulate("I", 0, grid=(2, 2))  # 8 points: too few for 5 folds of 2 or more
    with pytest.raises(NotEnoughDataError):
        st.fit_error_corrected(d.calib_mm, d.calib_px, LM, folds=5)


# --- the bench ----------------------------------------------------------------------------

def test_bench_runs_on_a_tiny_setup():
    msgs = []
    r = st.run_stereo_bench(seeds=1, grid=(4, 4), hidden=4, bp_iterations=200, lm_iterations=10,
                            folds=2, progress=msgs.append)
    r = json.loads(json.dumps(r))  # JSON-serialisable, and the text is made from that
    assert len(msgs) == 3 and r["seeds"] == [0] and not r["double_distortion"]
    keys = [row["key"] for row in r["rows"]]
    assert keys[0] == "I" and keys[-1] == "floor"
    assert {"II-LM", "II-BP", "III-LM", "III-BP", "IV-LM", "IV-BP", "III-BP-raw"} <= set(keys)
    for row in r["rows"]:
        for t in st.DATA_TYPES:
            assert len(row["per_seed_mm"][t]) == 1 and np.isfinite(row["mean_mm"][t])
    i_row = r["rows"][0]
    assert i_row["paper_mm"] == dict(zip(st.DATA_TYPES, st.PAPER_TABLE1_MM["I"], strict=True))
    text = st.format_stereo_table(r)
    assert "noise floor" in text and "[ 1.522]" in text and "[ 4.242]" in text
    assert all(k in text for k in st.READINGS)
    assert text.count("\n") > 20


@pytest.fixture(scope="module", params=[False, True], ids=["paper", "doubled"])
def lm_bench(request):
    return st.run_stereo_bench(seeds=[0], double_distortion=request.param, trainers=("lm",))


def test_bench_reproduces_the_papers_ordering(lm_bench):
    rows = {r["key"]: r["mean_mm"] for r in lm_bench["rows"]}
    methods = ["I", "II-LM", "III-LM", "IV-LM"]
    for t in ("I", "II"):
        for m in ("III-LM", "IV-LM"):
            assert rows[m][t] < 0.75 * rows["I"][t], (m, t)
    for t in st.DATA_TYPES:
        assert max(methods, key=lambda m: rows[m][t]) == "II-LM"  # the direct net is worst
    for m in methods:  # every method suffers on the noisy type III
        assert rows[m]["III"] > 1.5 * max(rows[m]["I"], rows[m]["II"])


def test_bench_corrections_reach_the_noise_floor_and_never_hurt(lm_bench):
    rows = {r["key"]: r["mean_mm"] for r in lm_bench["rows"]}
    best = st.best_over_floor(lm_bench)
    limit = 1.15 if lm_bench["double_distortion"] else 1.1
    for m in ("III", "IV"):
        for t in ("I", "II"):
            assert best[m][t] < limit, (m, t, best[m][t])
        assert rows[f"{m}-LM"]["III"] <= rows["I"]["III"] + 1e-9
    assert all(rows["floor"][t] <= rows["I"][t] for t in st.DATA_TYPES)
