"""The trainers: the exact Jacobian, LM on the paper's network, back-propagation."""

import time

import numpy as np

from calib.train import fit_mlp, least_squares_lm, nguyen_widrow, train_backprop, train_lm


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for sizes in [(2, 4, 25, 2), (2, 5, 2), (4, 16, 3)]:
        net = nguyen_widrow(sizes, rng)
        x = rng.uniform(-1, 1, (7, sizes[0]))
        _, jac = net.jacobian(x)
        p = net.params()
        num = np.zeros_like(jac)
        for i in range(p.size):
            q = p.copy()
            q[i] += 1e-6
            yp = net.with_params(q)(x)
            q[i] -= 2e-6
            num[:, i] = ((yp - net.with_params(q)(x)) / 2e-6).T.ravel()
        assert np.abs(jac - num).max() < 1e-7


def test_nguyen_widrow_weight_norms():
    net = nguyen_widrow((2, 4, 25, 2), np.random.default_rng(1))
    norms = np.linalg.norm(net.weights[0], axis=0)
    assert np.allclose(norms, 0.7 * 4 ** 0.5)


def _target(n=357, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 2))
    r2 = (x ** 2).sum(axis=1, keepdims=True)
    return x, x * (1 + 0.3 * r2) + 0.05 * x[:, ::-1] ** 2


def test_lm_fits_the_papers_network_quickly():
    x, y = _target()
    t0 = time.perf_counter()
    res = fit_mlp(x, y, (4, 25), restarts=1, seed=0, max_iter=300)
    assert time.perf_counter() - t0 < 30  # a sanity bound, not the benchmark
    assert res.train_rmse < 2e-3


def test_lm_early_stops_on_validation():
    x, y = _target(200)
    rng = np.random.default_rng(3)
    y_noisy = y + rng.normal(0, 0.05, y.shape)
    net = nguyen_widrow((2, 16, 16, 2), rng)
    res = train_lm(net, x[:150], y_noisy[:150], x[150:], y_noisy[150:], max_iter=500, patience=5)
    assert res.stop == "early_stop" and res.val_rmse is not None


def test_bayesian_regularisation_keeps_weights_small():
    x, y = _target(60)
    y = y + np.random.default_rng(4).normal(0, 0.05, y.shape)
    net = nguyen_widrow((2, 16, 2), np.random.default_rng(5))
    free = train_lm(net, x, y, max_iter=300)
    bayes = train_lm(net, x, y, max_iter=300, reg="bayes")
    assert bayes.reg_lambda > 0
    assert np.linalg.norm(bayes.net.params()) < np.linalg.norm(free.net.params())


def test_backprop_reduces_the_error():
    x, y = _target(60)
    net = nguyen_widrow((2, 8, 2), np.random.default_rng(6))
    before = float(np.sqrt(np.mean((net(x) - y) ** 2)))
    res = train_backprop(net, x, y, iterations=2000, learning_rate=0.05)
    assert res.train_rmse < 0.5 * before


def test_least_squares_lm_on_a_curve():
    t = np.linspace(0, 1, 50)
    y = 2.0 * np.exp(-1.5 * t) + 0.3
    p, ss, _ = least_squares_lm(lambda p: p[0] * np.exp(-p[1] * t) + p[2] - y,
                                np.array([1.0, 1.0, 0.0]))
    assert np.allclose(p, [2.0, 1.5, 0.3], atol=1e-6) and ss < 1e-12
