"""The paper's network on scikit-learn: forward pass, batch schedule, best-validation weights (synthetic data)."""

import numpy as np
import pytest
from sklearn.neural_network import MLPRegressor

from ralpmr.tooltips.network import _fit_network, batch_size_schedule, mlp_forward


def _toy(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 6)).astype(np.float32)
    Y = np.c_[np.sin(X[:, 0]), X[:, 1] * X[:, 2], np.cos(X[:, 3]), X[:, 4] - X[:, 5]].astype(np.float32)
    return X, Y


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # 30 iterations are enough here
def test_forward_pass_is_what_mlpregressor_predicts():
    X, Y = _toy()
    net = MLPRegressor(hidden_layer_sizes=(16, 8), max_iter=30, random_state=0).fit(X, Y)
    np.testing.assert_allclose(mlp_forward(net.coefs_, net.intercepts_, X), net.predict(X), rtol=1e-4, atol=1e-4)


def test_batch_size_doubles_in_equal_stages():
    sizes = [batch_size_schedule((e - 1) / 150, 64, 256) for e in range(1, 151)]
    assert sizes[:50] == [64] * 50 and sizes[50:100] == [128] * 50 and sizes[100:] == [256] * 50
    assert {batch_size_schedule(p, 64, 64) for p in np.linspace(0, 1, 11)} == {64}
    assert batch_size_schedule(0.0, 32, 256) == 32 and batch_size_schedule(0.99, 32, 256) == 256
    assert batch_size_schedule(1.5, 32, 256) == 256  # past the budget: stays at the last stage


def test_training_keeps_the_best_validation_weights():
    X, Y = _toy()
    Xv, Yv = _toy(100, seed=1)
    coefs, intercepts, hist = _fit_network(X, Y, Xv, Yv, hidden=(32, 32), epochs=25, batch_size=32,
                                           final_batch_size=64, lr=3e-3, alpha=0.0, patience=25, seed=0,
                                           cpu_limit_s=None)
    val = float(((mlp_forward(coefs, intercepts, Xv) - Yv) ** 2).mean())
    assert val == pytest.approx(min(hist["val_loss"]), rel=1e-5)
    assert hist["best_epoch"] == int(np.argmin(hist["val_loss"])) + 1 and hist["epochs_run"] == 25
    assert val < 0.5 * float(((Yv - Y.mean(0)) ** 2).mean())  # it learnt something beyond the mean


def test_patience_and_cpu_limit_stop_training():
    X, Y = _toy(100)
    _, _, hist = _fit_network(X, Y, X[:10], Y[:10], hidden=(8,), epochs=500, batch_size=32, final_batch_size=32,
                              lr=1e-3, alpha=0.0, patience=3, seed=0, cpu_limit_s=None)
    assert hist["epochs_run"] < 500 and hist["epochs_run"] - hist["best_epoch"] <= 3
    _, _, hist = _fit_network(X, Y, X[:10], Y[:10], hidden=(8,), epochs=100000, batch_size=32,
                              final_batch_size=32, lr=1e-4, alpha=0.0, patience=100000, seed=0, cpu_limit_s=0.5)
    assert hist["epochs_run"] < 100000 and hist["cpu_s"] >= 0.5
