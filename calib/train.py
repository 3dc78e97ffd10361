"""Small tanh networks and their trainers: Levenberg-Marquardt with an exact Jacobian (the
method of 001_affa00cbb594a16f.txt), and plain back-propagation (the method of
000_c2ca2155d1e19cc4.txt), both with Nguyen-Widrow initialisation.

The networks here have a few hundred weights, so LM's normal equations are tiny: numpy in
float64 with one BLAS thread beats any framework, and the fit is deterministic for a seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from calib.errors import FitDidNotConvergeError


@dataclass
class MLP:
    """y = W_L(... tanh(x W_1 + b_1) ...) + b_L: tanh hidden layers, a linear output layer."""

    sizes: tuple[int, ...]
    weights: list[np.ndarray]
    biases: list[np.ndarray]

    @property
    def architecture(self) -> str:
        return "-".join(map(str, self.sizes))

    @property
    def n_params(self) -> int:
        return sum(w.size + b.size for w, b in zip(self.weights, self.biases, strict=True))

    def params(self) -> np.ndarray:
        return np.concatenate([np.concatenate([w.ravel(), b]) for w, b in
                               zip(self.weights, self.biases, strict=True)])

    def with_params(self, p: np.ndarray) -> MLP:
        ws, bs, k = [], [], 0
        for w, b in zip(self.weights, self.biases, strict=True):
            ws.append(p[k:k + w.size].reshape(w.shape))
            k += w.size
            bs.append(p[k:k + b.size].copy())
            k += b.size
        return MLP(self.sizes, ws, bs)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        a = np.asarray(x, float)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            a = a @ w + b
            if i < last:
                a = np.tanh(a)
        return a

    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (N, K) and the exact Jacobian (N * K, P) of the outputs, output-major: rows
        k * N .. (k + 1) * N - 1 belong to output k. All outputs are back-propagated at once."""
        acts = [np.asarray(x, float)]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            z = acts[-1] @ w + b
            acts.append(np.tanh(z) if i < last else z)
        y = acts[-1]
        n, k_out = y.shape
        jac = np.zeros((k_out, n, self.n_params))
        offsets = np.cumsum([0] + [w.size + b.size for w, b in
                                   zip(self.weights, self.biases, strict=True)])
        # Output layer: d y_k / d W_L[i, j] = a[i] if j == k, d y_k / d b_L[j] = (j == k).
        a_in, n_in = acts[last], acts[last].shape[1]
        o = offsets[last]
        for k in range(k_out):
            jac[k, :, o + k:o + n_in * k_out:k_out] = a_in
            jac[k, :, o + n_in * k_out + k] = 1.0
        delta = self.weights[last].T[:, None, :] * (1.0 - a_in ** 2)[None]  # (K, N, n)
        for layer in range(last - 1, -1, -1):
            a_in = acts[layer]
            o = offsets[layer]
            n_w = self.weights[layer].size
            jac[:, :, o:o + n_w] = (a_in[None, :, :, None] * delta[:, :, None, :]).reshape(
                k_out, n, n_w)
            jac[:, :, o + n_w:offsets[layer + 1]] = delta
            if layer:
                delta = (delta @ self.weights[layer].T) * (1.0 - a_in ** 2)[None]
        return y, jac.reshape(k_out * n, -1)


def nguyen_widrow(sizes: tuple[int, ...], rng: np.random.Generator,
                  output_scale: float = 1.0) -> MLP:
    """Nguyen-Widrow initialisation: each hidden layer's weight vectors get the norm
    0.7 * H^(1/n_in) and biases spread over the active region of tanh, so the hidden units
    tile the (normalised, [-1, 1]) input space instead of starting saturated or alike."""
    ws, bs = [], []
    for i in range(len(sizes) - 1):
        n_in, n_out = sizes[i], sizes[i + 1]
        if i < len(sizes) - 2:
            beta = 0.7 * n_out ** (1.0 / n_in)
            w = rng.uniform(-1, 1, (n_in, n_out))
            w *= beta / np.linalg.norm(w, axis=0, keepdims=True)
            b = rng.uniform(-beta, beta, n_out)
        else:
            w = rng.uniform(-1, 1, (n_in, n_out)) * output_scale / math.sqrt(n_in)
            b = np.zeros(n_out)
        ws.append(w)
        bs.append(b)
    return MLP(tuple(sizes), ws, bs)


@dataclass
class TrainResult:
    net: MLP
    train_rmse: float
    val_rmse: float | None
    iterations: int
    seconds: float
    stop: str
    reg_lambda: float = 0.0
    history: list[float] = field(default_factory=list)


def _rmse(net: MLP, x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sqrt(np.mean((net(x) - y) ** 2)))


def train_lm(net: MLP, x: np.ndarray, y: np.ndarray, x_val: np.ndarray | None = None,
             y_val: np.ndarray | None = None, *, max_iter: int = 500, goal_mse: float = 0.0,
             reg: float | str = 0.0, patience: int = 20, min_rel_improvement: float = 1e-9,
             max_seconds: float = 60.0) -> TrainResult:
    """Levenberg-Marquardt on the sum of squared errors, with Nielsen's damping update
    and a new Jacobian only after accepted steps.

    `reg`: a weight-decay factor (objective sum(e^2) + reg * sum(w^2)), or "bayes" for MacKay's
    Bayesian regularisation (MATLAB's trainbr), which sets that factor from the data as it goes.
    With a validation set, the weights with the best validation error are returned (early
    stopping after `patience` accepted steps without improvement).
    """
    t0 = time.perf_counter()
    x, y = np.asarray(x, float), np.asarray(y, float)
    have_val = x_val is not None and len(x_val) > 0
    bayes = reg == "bayes"
    lam = 0.0 if bayes else float(reg)
    alpha_beta = [0.01, 1.0]  # MacKay's hyper-parameters (weights, data)
    with threadpool_limits(limits=1, user_api="blas"):
        p = net.params()
        n_p = p.size

        def objective(pp: np.ndarray, rr: np.ndarray) -> float:
            return float(rr @ rr + lam * (pp @ pp))

        def residual_and_jacobian(pp: np.ndarray):
            out, jac = net.with_params(pp).jacobian(x)
            return (out - y).T.ravel(), jac

        r, jac = residual_and_jacobian(p)
        a = jac.T @ jac
        g = jac.T @ r + lam * p
        mu = 1e-3 * float(np.max(np.diag(a)) + lam)
        nu = 2.0
        f = objective(p, r)
        best_val = math.inf
        best_p = p.copy()
        since_best = 0
        history = [f]
        stop = "max_iter"
        it = 0
        eye = np.eye(n_p)
        while it < max_iter:
            it += 1
            if time.perf_counter() - t0 > max_seconds:
                stop = "time"
                break
            try:
                # A + (mu + lam) I is positive definite for mu > 0: one LU solve is the
                # cheapest robust route in numpy (it has no triangular solver).
                h = -np.linalg.solve(a + (mu + lam) * eye, g)
            except np.linalg.LinAlgError:
                mu *= nu
                nu *= 2
                continue
            p_new = p + h
            r_new = (net.with_params(p_new)(x) - y).T.ravel()
            f_new = objective(p_new, r_new)
            predicted = float(h @ (mu * h - g))
            rho = (f - f_new) / predicted if predicted > 0 else -1.0
            if rho > 0:
                rel = (f - f_new) / max(f, 1e-300)
                p, f = p_new, f_new
                r, jac = residual_and_jacobian(p)
                a = jac.T @ jac
                if bayes:
                    # MacKay: gamma = effective number of parameters.
                    e_d, e_w = float(r @ r), float(p @ p)
                    al, be = alpha_beta
                    try:
                        hinv_tr = float(np.trace(np.linalg.inv(be * a + al * eye)))
                    except np.linalg.LinAlgError:
                        hinv_tr = 0.0
                    gamma = min(max(n_p - al * hinv_tr, 1.0), n_p)
                    al = gamma / (2 * max(e_w, 1e-300))
                    be = max(r.size - gamma, 1.0) / (2 * max(e_d, 1e-300))
                    alpha_beta = [al, be]
                    lam = al / be
                    f = objective(p, r)
                g = jac.T @ r + lam * p
                mu *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu = 2.0
                history.append(f)
                if have_val:
                    v = _rmse(net.with_params(p), x_val, y_val)
                    if v < best_val * (1 - 1e-6):
                        best_val, best_p, since_best = v, p.copy(), 0
                    else:
                        since_best += 1
                        if since_best >= patience:
                            stop = "early_stop"
                            break
                if goal_mse and float(r @ r) / r.size <= goal_mse:
                    stop = "goal"
                    break
                if rel < min_rel_improvement and not bayes:
                    stop = "converged"
                    break
                if np.max(np.abs(g)) < 1e-12:
                    stop = "gradient"
                    break
            else:
                mu *= nu
                nu *= 2
                if mu > 1e12 * max(1.0, float(np.max(np.diag(a)))):
                    stop = "damping"
                    break
        if not np.isfinite(p).all():
            raise FitDidNotConvergeError("Levenberg-Marquardt diverged (non-finite weights)")
        final = net.with_params(best_p if have_val else p)
    val = _rmse(final, x_val, y_val) if have_val else None
    return TrainResult(final, _rmse(final, x, y), val, it, time.perf_counter() - t0, stop,
                       lam, history)


def train_backprop(net: MLP, x: np.ndarray, y: np.ndarray, *, iterations: int = 30000,
                   learning_rate: float = 0.05, momentum: float = 0.9,
                   x_val: np.ndarray | None = None, y_val: np.ndarray | None = None
                   ) -> TrainResult:
    """Batch gradient descent with momentum on the mean squared error: the paper's
    back-propagation, step for step (no early stopping: the fixed count is the method)."""
    t0 = time.perf_counter()
    x, y = np.asarray(x, float), np.asarray(y, float)
    n_layers = len(net.weights)
    ws = [w.copy() for w in net.weights]
    bs = [b.copy() for b in net.biases]
    vw = [np.zeros_like(w) for w in ws]
    vb = [np.zeros_like(b) for b in bs]
    n = len(x)
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(iterations):
            acts = [x]
            for i in range(n_layers):
                z = acts[-1] @ ws[i] + bs[i]
                acts.append(np.tanh(z) if i < n_layers - 1 else z)
            delta = 2.0 * (acts[-1] - y) / n
            for i in range(n_layers - 1, -1, -1):
                gw = acts[i].T @ delta
                gb = delta.sum(axis=0)
                if i:
                    delta = (delta @ ws[i].T) * (1 - acts[i] ** 2)
                vw[i] = momentum * vw[i] - learning_rate * gw
                vb[i] = momentum * vb[i] - learning_rate * gb
                ws[i] += vw[i]
                bs[i] += vb[i]
    final = MLP(net.sizes, ws, bs)
    if not np.isfinite(final.params()).all():
        raise FitDidNotConvergeError("back-propagation diverged (non-finite weights)")
    val = _rmse(final, x_val, y_val) if x_val is not None and len(x_val) else None
    return TrainResult(final, _rmse(final, x, y), val, iterations, time.perf_counter() - t0,
                       "max_iter")


def fit_mlp(x: np.ndarray, y: np.ndarray, hidden: tuple[int, ...] = (4, 25), *,
            restarts: int = 3, seed: int = 0, val_mask: np.ndarray | None = None,
            reg: float | str = 0.0, max_iter: int = 500, output_scale: float = 1.0,
            max_seconds: float = 60.0) -> TrainResult:
    """Train `restarts` seeded networks by LM and keep the best on the held-out points
    (`val_mask` over the rows of x), or on the training error without them."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    sizes = (x.shape[1], *hidden, y.shape[1])
    if val_mask is not None and val_mask.any():
        xt, yt, xv, yv = x[~val_mask], y[~val_mask], x[val_mask], y[val_mask]
    else:
        xt, yt, xv, yv = x, y, None, None
    rng = np.random.default_rng(seed)
    best: TrainResult | None = None
    t0 = time.perf_counter()
    for _ in range(max(1, restarts)):
        net = nguyen_widrow(sizes, rng, output_scale)
        left = max(0.5, max_seconds - (time.perf_counter() - t0))
        res = train_lm(net, xt, yt, xv, yv, max_iter=max_iter, reg=reg, max_seconds=left)
        score = res.val_rmse if res.val_rmse is not None else res.train_rmse
        best_score = None if best is None else (
            best.val_rmse if best.val_rmse is not None else best.train_rmse)
        if best is None or score < best_score:
            best = res
    assert best is not None
    best.seconds = time.perf_counter() - t0
    return best


def least_squares_lm(residual, p0: np.ndarray, *, max_iter: int = 200, step: float = 1e-6,
                     tol: float = 1e-12) -> tuple[np.ndarray, float, int]:
    """Levenberg-Marquardt (Nielsen damping) for a small parameter vector with a central
    finite-difference Jacobian: for explicit camera models, where the parameters are few.
    Returns (parameters, final sum of squares, iterations)."""
    p = np.asarray(p0, float).copy()
    n = p.size

    def jac(pp):
        cols = []
        for i in range(n):
            h = step * max(1.0, abs(pp[i]))
            q = pp.copy()
            q[i] += h
            rp = residual(q)
            q[i] -= 2 * h
            cols.append((rp - residual(q)) / (2 * h))
        return np.stack(cols, axis=1)

    with threadpool_limits(limits=1, user_api="blas"):
        r = residual(p)
        f = float(r @ r)
        j = jac(p)
        a, g = j.T @ j, j.T @ r
        mu = 1e-3 * float(np.max(np.diag(a)))
        nu = 2.0
        it = 0
        while it < max_iter:
            it += 1
            try:
                h = -np.linalg.solve(a + mu * np.eye(n), g)
            except np.linalg.LinAlgError:
                mu *= nu
                nu *= 2
                continue
            r_new = residual(p + h)
            f_new = float(r_new @ r_new) if np.isfinite(r_new).all() else math.inf
            predicted = float(h @ (mu * h - g))
            rho = (f - f_new) / predicted if predicted > 0 else -1.0
            if rho > 0:
                done = (f - f_new) <= tol * max(f, 1e-300) or np.linalg.norm(h) <= tol * (
                    np.linalg.norm(p) + tol)
                p, f, r = p + h, f_new, r_new
                j = jac(p)
                a, g = j.T @ j, j.T @ r
                mu *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu = 2.0
                if done:
                    break
            else:
                mu *= nu
                nu *= 2
                if mu > 1e16:
                    break
    return p, f, it
