"""The paper's network on scikit-learn: forward pass, step size, in-place Adam, reshuffling, kept weights, budget."""

import numpy as np
import pytest
from sklearn.neural_network import MLPRegressor
from sklearn.neural_network._stochastic_optimizers import AdamOptimizer

from ralpmr.tooltips.network import InPlaceAdam, _fit_network, _network, _train_epoch, learning_rate_at, mlp_forward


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


def test_in_place_adam_takes_scikit_learns_steps():
    rng = np.random.default_rng(3)
    shapes = [(6, 16), (16, 4), (16,), (4,)]
    ours = [rng.normal(size=sh).astype(np.float32) for sh in shapes]
    theirs = [p.copy() for p in ours]
    reference = AdamOptimizer(theirs, learning_rate_init=1e-2)
    reference.update_params(
        theirs, [rng.normal(size=sh).astype(np.float32) for sh in shapes]
    )  # scikit-learn's first step
    adam = InPlaceAdam.taking_over(reference, ours)
    ours[:] = [p.copy() for p in theirs]
    for step in range(6):
        grads = [rng.normal(size=sh).astype(np.float32) for sh in shapes]
        adam.learning_rate_init = reference.learning_rate_init = 1e-2 / (step + 1)  # the schedule is read at every step
        reference.update_params(theirs, grads)
        adam.update_params(ours, grads)
    assert adam.t == reference.t == 7
    for a, b in zip(ours + adam.ms + adam.vs, theirs + reference.ms + reference.vs):
        assert a.dtype == np.float32
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert not np.allclose(ours[0], rng.normal(size=shapes[0]))


def test_every_epoch_draws_new_mini_batches():
    """Adam's first moment is a recency-weighted sum of the batches' gradients, so an epoch's moment shows its order.

    At a step size of ~0 the weights, and so each sample's gradient, stay fixed, and the sum an epoch adds is
    ``m_after - 0.9**8 * m_before`` (8 batches of one sample).  With scikit-learn's int seed the epochs after the
    first (whose initialisation drew from the generator too) repeat one order.
    """
    X, Y = _toy(8)

    def epoch_sums(net):
        m = [np.zeros((6, 4), np.float32)]
        for _ in range(3):
            _train_epoch(net, X, Y, 1e-30)
            m.append(net._optimizer.ms[0].copy())
        return [after - 0.9**8 * before for before, after in zip(m, m[1:])]

    sums = epoch_sums(MLPRegressor(hidden_layer_sizes=(4,), batch_size=1, random_state=0))
    np.testing.assert_allclose(
        sums[2], sums[1], rtol=1e-4, atol=1e-9, err_msg="scikit-learn no longer re-seeds per partial_fit: see _network"
    )  # the int seed repeats the order: why _network passes a generator
    sums = epoch_sums(_network((4,), batch_size=1, lr=1e-3, seed=0))
    assert not np.allclose(sums[2], sums[1], rtol=1e-2, atol=1e-6)
