"""The paper's network on scikit-learn: forward pass, step-size schedule, weights kept, CPU budget (synthetic data)."""

import numpy as np
import pytest
from sklearn.neural_network import MLPRegressor

from ralpmr.tooltips.network import _fit_network, learning_rate_at, mlp_forward


def _toy(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 6)).astype(np.float32)
    Y = np.c_[np.sin(X[:, 0]), X[:, 1] * X[:, 2], np.cos(X[:, 3]), X[:, 4] - X[:, 5]].astype(np.float32)
    return X, Y


def _fit(X, Y, Xv, Yv, **kw):
    opts = {"hidden": (32, 32), "epochs": 25, "batch_size": 32, "lr": 3e-3, "seed": 0, "cpu_budget_s": None, **kw}
    return _fit_network(X, Y, Xv, Yv, **opts)


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # 30 iterations are enough here
def test_forward_pass_is_what_mlpregressor_predicts():
    X, Y = _toy()
    net = MLPRegressor(hidden_layer_sizes=(16, 8), max_iter=30, random_state=0).fit(X, Y)
    np.testing.assert_allclose(mlp_forward(net.coefs_, net.intercepts_, X), net.predict(X), rtol=1e-4, atol=1e-4)


def test_step_size_decays_on_a_cosine_to_zero():
    steps = [learning_rate_at(p, 1e-3) for p in np.linspace(0, 1, 11)]
    assert steps[0] == pytest.approx(1e-3) and steps[5] == pytest.approx(5e-4) and steps[-1] == pytest.approx(0.0)
    assert all(a > b for a, b in zip(steps, steps[1:]))
    assert learning_rate_at(1.7, 1e-3) == pytest.approx(0.0) and learning_rate_at(-0.2, 1e-3) == pytest.approx(1e-3)


def test_training_keeps_the_best_validation_weights():
    X, Y = _toy()
    Xv, Yv = _toy(100, seed=1)
    coefs, intercepts, hist = _fit(X, Y, Xv, Yv)
    val = float(((mlp_forward(coefs, intercepts, Xv) - Yv) ** 2).mean())
    assert val == pytest.approx(min(hist["val_loss"]), rel=1e-5)
    assert hist["best_epoch"] == int(np.argmin(hist["val_loss"])) + 1 and hist["epochs_run"] == 25
    assert val < 0.5 * float(((Yv - Y.mean(0)) ** 2).mean())  # it learnt something beyond the mean


def test_without_validation_the_last_weights_are_kept():
    X, Y = _toy()
    seen = {}
    coefs, intercepts, hist = _fit(
        X, Y, X[:0], Y[:0], epochs=30, on_epoch=lambda epoch, c, b: seen.update({epoch: [w.copy() for w in c]})
    )
    assert hist["best_epoch"] == hist["epochs_run"] == 30 and sorted(seen) == list(range(1, 31))
    assert all(np.array_equal(a, b) for a, b in zip(coefs, seen[30]))
    assert not np.array_equal(seen[29][0], seen[30][0])  # the step size is still above 0 in the last epoch
    fit = float(((mlp_forward(coefs, intercepts, X) - Y) ** 2).mean())
    assert fit < 0.5 * float(((Y - Y.mean(0)) ** 2).mean())


def test_cpu_budget_ends_training():
    X, Y = _toy(100)
    _, _, hist = _fit(X, Y, X[:10], Y[:10], hidden=(8,), epochs=100000, batch_size=32, lr=1e-4, cpu_budget_s=0.5)
    assert hist["epochs_run"] < 100000 and hist["cpu_s"] >= 0.5
