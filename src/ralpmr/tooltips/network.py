"""``mlp`` / ``mlp-sync``: the seed paper's dense network (6 → 4 × 1024 ReLU → 4), per tool.

Trained with scikit-learn's ``MLPRegressor`` (Adam on MSE, standardised inputs
and outputs, mini-batches reshuffled every epoch, Adam's update done in place);
``mlp-sync`` feeds it the kinematics ``latency_frames`` before each image.
"""

from __future__ import annotations

import math
import time
from functools import partial

import numpy as np
from sklearn.neural_network import MLPRegressor
from sklearn.neural_network._stochastic_optimizers import AdamOptimizer
from threadpoolctl import threadpool_limits

from ..errors import RalpmrError
from ..log import get_logger
from .base import ProjectionModel, aligned_samples, check_inputs
from .data import TOOLS

log = get_logger("tooltips")

# --------------------------------------------------------------------------- dense network


def mlp_forward(coefs, intercepts, X) -> np.ndarray:
    """Output of a ReLU network with a linear output layer (what ``MLPRegressor.predict`` computes).

    Kept beside scikit-learn because a model file holds only the weight arrays
    (no pickle), and an ``MLPRegressor`` cannot be rebuilt from arrays through
    its public API.
    """
    h = np.asarray(X, dtype=np.float32)
    for i, (W, b) in enumerate(zip(coefs, intercepts)):
        h = h @ W + b
        if i < len(coefs) - 1:
            np.maximum(h, 0, out=h)
    return h


def learning_rate_at(progress: float, lr: float) -> float:
    """Adam step size at *progress* (0 → 1) of training: a cosine decay from *lr* to 0.

    Annealing the step size to zero lets the last epochs settle into the minimum
    that a constant step only circles (Loshchilov & Hutter 2017, without restarts).
    """
    return 0.5 * lr * (1.0 + float(np.cos(np.pi * min(max(progress, 0.0), 1.0))))


class InPlaceAdam(AdamOptimizer):
    """scikit-learn's Adam with its moments and step computed in place.

    scikit-learn's ``AdamOptimizer`` builds new moment, update and temporary
    arrays (12 MB each for the paper's network) at every step; their page faults
    and memory traffic made one epoch cost ×1.3–1.45 the CPU of this in-place
    version, which does the same arithmetic in float32 in one scratch buffer per
    parameter.  ``MLPRegressor`` calls ``update_params`` once per mini-batch
    and reads ``learning_rate_init`` there, so the schedule still applies.
    """

    def __init__(self, params, learning_rate_init=0.001, beta_1=0.9, beta_2=0.999, epsilon=1e-8):
        super().__init__(params, learning_rate_init, beta_1, beta_2, epsilon)
        self._scratch = [np.empty_like(p) for p in params]

    @classmethod
    def taking_over(cls, adam: AdamOptimizer, params) -> InPlaceAdam:
        """This optimiser continuing *adam*'s state (step count and moments) on *params*."""
        new = cls(params, adam.learning_rate_init, adam.beta_1, adam.beta_2, adam.epsilon)
        new.t, new.ms, new.vs = adam.t, [np.array(m) for m in adam.ms], [np.array(v) for v in adam.vs]
        return new

    def update_params(self, params, grads):
        self.t += 1
        b1, b2 = self.beta_1, self.beta_2
        step = self.learning_rate_init * math.sqrt(1 - b2**self.t) / (1 - b1**self.t)
        for p, g, m, v, buf in zip(params, grads, self.ms, self.vs, self._scratch):
            m *= b1
            m += np.multiply(g, 1 - b1, out=buf)
            v *= b2
            np.multiply(g, g, out=buf)
            v += np.multiply(buf, 1 - b2, out=buf)
            np.sqrt(v, out=buf)
            buf += self.epsilon
            np.divide(m, buf, out=buf)
            p -= np.multiply(buf, step, out=buf)


def _network(hidden, batch_size: int, lr: float, seed: int) -> MLPRegressor:
    """An untrained ``MLPRegressor`` of the paper's kind: ReLU, Adam, MSE, no weight penalty, reshuffled batches."""
    return MLPRegressor(
        hidden_layer_sizes=hidden,
        activation="relu",
        solver="adam",
        alpha=0.0,
        batch_size=batch_size,
        learning_rate_init=lr,
        shuffle=True,
        # a generator, not an int: partial_fit re-seeds from an int at every call,
        # which gave every epoch the same mini-batches in the same order
        random_state=np.random.RandomState(seed),
    )


def _train_epoch(net: MLPRegressor, X, Y, step: float) -> None:
    """One ``partial_fit`` epoch at Adam step size *step*; from the second epoch on, Adam works in place."""
    if hasattr(net, "_optimizer"):  # scikit-learn's Adam reads its step size here at every update
        net._optimizer.learning_rate_init = step
    else:  # the first epoch builds the optimiser from the estimator's step size
        net.set_params(learning_rate_init=step)
    net.partial_fit(X, Y)
    if type(net._optimizer) is AdamOptimizer:  # its parameters exist now
        net._optimizer = InPlaceAdam.taking_over(net._optimizer, net.coefs_ + net.intercepts_)


def _fit_network(X, Y, Xval, Yval, *, hidden, epochs, batch_size, lr, seed, cpu_budget_s, on_epoch=None):
    """Adam on MSE with scikit-learn's ``MLPRegressor``, one ``partial_fit`` per epoch, step size on a cosine.

    Training progress is the larger of the epochs done and the CPU time used of
    *cpu_budget_s* (the step size reaches 0 at whichever runs out first, so the
    schedule completes on any machine).  With validation samples the weights of
    the best validation epoch are kept, otherwise the last ones.

    Returns ``(coefs, intercepts, history)``.
    """
    net = _network(hidden, batch_size, lr, seed)
    X, Y = np.asarray(X, np.float32), np.asarray(Y, np.float32)  # scikit-learn keeps float32: ×0.6 the CPU of float64
    Xval, Yval = np.asarray(Xval, np.float32), np.asarray(Yval, np.float32)
    best_loss, best_epoch, best = np.inf, 0, None
    hist: dict = {"val_loss": [], "cpu_s": []}
    t0 = time.process_time()
    epoch = 0
    for epoch in range(1, epochs + 1):
        used = (time.process_time() - t0) / cpu_budget_s if cpu_budget_s else 0.0
        step = learning_rate_at(max((epoch - 1) / epochs, used), lr)
        _train_epoch(net, X, Y, step)
        val = float(((mlp_forward(net.coefs_, net.intercepts_, Xval) - Yval) ** 2).mean()) if len(Xval) else 0.0
        hist["val_loss"].append(val)
        hist["cpu_s"].append(time.process_time() - t0)
        if len(Xval) and val < best_loss:
            best_loss, best_epoch = val, epoch
            best = ([c.copy() for c in net.coefs_], [b.copy() for b in net.intercepts_])
        if on_epoch is not None:
            on_epoch(epoch, net.coefs_, net.intercepts_)
        if cpu_budget_s is not None and hist["cpu_s"][-1] >= cpu_budget_s:
            break
    if not len(Xval):  # no validation: the last, annealed weights
        best_loss, best_epoch, best = 0.0, epoch, (net.coefs_, net.intercepts_)
    hist.update(epochs_run=epoch, best_epoch=best_epoch, best_val_loss=best_loss, cpu_s=hist["cpu_s"][-1])
    return best[0], best[1], hist


def _report_epoch(on_epoch, tool: int, scaler, epoch: int, coefs, intercepts) -> None:
    """Hand ``on_epoch`` a pixel predictor with this epoch's weights (for learning curves)."""
    x_mean, x_scale, y_mean, y_scale = scaler

    def predict(tool_xyz, camera_xyz):
        z = (np.c_[tool_xyz, camera_xyz] - x_mean) / x_scale
        return (mlp_forward(coefs, intercepts, z) * y_scale + y_mean).reshape(-1, 2, 2)

    on_epoch(tool, epoch, predict)


class MLPModel(ProjectionModel):
    """The paper's dense network, one per tool (6 inputs → 4 × 1024 ReLU → 4 outputs), via scikit-learn.

    Parameters
    ----------
    hidden : tuple of int
        Hidden layer widths (paper: four of 1024).
    epochs : int
        At most this many Adam epochs per tool network (the paper: 500 at batch
        256 on a GPU); the CPU budget usually ends training first.
    batch_size : int
        Mini-batch size.
    lr : float
        Initial Adam step size; it decays to 0 on a cosine over the training
        (see :func:`learning_rate_at`).
    cpu_budget_s : float or None
        CPU seconds of the training process for all tool networks together
        (290 s: the command stays within 5 minutes of CPU).  Each network gets
        the unspent budget in proportion to its share of the samples still to
        train, and its step-size schedule runs over that time.
    validation : {"none", "random", "blocked"}
        ``none``: train on every training frame and keep the last weights (the
        ``random`` split's default: a held-out tenth of the frames costs more
        than best-epoch selection gains).  Otherwise 10 % of the training frames
        validate and the best validation epoch is kept: drawn at random or as
        every tenth 2 s run (then they are not copies of their training neighbours).
    latency_frames : float
        Feed the kinematics this many frames before each image (``mlp-sync``).
    """

    method = "mlp"

    def __init__(
        self,
        hidden=(1024, 1024, 1024, 1024),
        epochs=500,
        batch_size=128,
        lr=1e-3,
        seed=0,
        latency_frames: float | None = 0.0,
        cpu_budget_s: float | None = 290.0,
        validation: str = "blocked",
    ):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        self.epochs, self.batch_size, self.lr, self.seed = int(epochs), int(batch_size), float(lr), int(seed)
        self.cpu_budget_s = cpu_budget_s
        if validation not in ("none", "random", "blocked"):
            raise RalpmrError(f"validation must be 'none', 'random' or 'blocked', not {validation!r}")
        self.validation = validation
        self.latency_frames = 0.0 if latency_frames is None else float(latency_frames)
        self.weights: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
        self.scalers: dict = {}
        if self.latency_frames:
            self.method = "mlp-sync"

    def _validation_frames(self, frames: np.ndarray) -> np.ndarray:
        if self.validation == "none":
            return frames[:0]
        if self.validation == "random":
            return np.random.default_rng(self.seed).permutation(frames)[: len(frames) // 10]
        return frames[(frames // 20) % 10 == 3]

    def _tool_budget_s(self, c0: float, n_samples: list[int]) -> float | None:
        """The unspent CPU budget shared by the networks still to train in proportion to their samples.

        *n_samples* counts the training samples of this network and of those after it;
        each network then gets about the same number of epochs.
        """
        if self.cpu_budget_s is None:
            return None
        return (self.cpu_budget_s - (time.process_time() - c0)) * n_samples[0] / sum(n_samples)

    def fit_units(self) -> int:
        return self.epochs * len(TOOLS)

    def _epoch_done(self, tool: int, report, epoch: int, coefs, intercepts) -> None:
        self._step(f"{TOOLS[tool]} epoch {epoch}")
        if report is not None:
            report(epoch, coefs, intercepts)

    def fit(self, rec, frames, on_epoch=None):
        """Fit one network per tool; ``on_epoch(tool, epoch, predict)`` is called after every epoch.

        ``predict(tool_xyz, camera_xyz)`` gives that epoch's pixels ``(N, 2, 2)``
        (for learning curves; see ``benchmarks/tooltips.py``).
        """
        t0, c0 = time.perf_counter(), time.process_time()
        frames = np.sort(np.asarray(frames, dtype=int))
        s = aligned_samples(rec, frames, self.latency_frames)
        is_val = np.isin(s.frame, self._validation_frames(frames))
        n_train = [int(np.sum((s.tool == k) & ~is_val)) for k in range(len(TOOLS))]
        self.weights, hists = [], []
        scalers: dict = {"x_mean": [], "x_scale": [], "y_mean": [], "y_scale": []}
        with threadpool_limits(1):  # one BLAS thread: two cost ×2–4 the CPU per epoch on a shared machine
            for k in range(len(TOOLS)):
                mk = s.tool == k
                X, Y = np.c_[s.tool_xyz[mk], s.camera_xyz[mk]], s.pixels[mk].reshape(-1, 4)
                mu, sd, my, sy = X.mean(0), X.std(0) + 1e-9, Y.mean(0), Y.std(0) + 1e-9
                for key, val in zip(scalers, (mu, sd, my, sy)):
                    scalers[key].append(val)
                report = None if on_epoch is None else partial(_report_epoch, on_epoch, k, (mu, sd, my, sy))
                callback = partial(self._epoch_done, k, report)
                v = is_val[mk]
                coefs, intercepts, hist = _fit_network(
                    (X[~v] - mu) / sd,
                    (Y[~v] - my) / sy,
                    (X[v] - mu) / sd,
                    (Y[v] - my) / sy,
                    hidden=self.hidden,
                    epochs=self.epochs,
                    batch_size=self.batch_size,
                    lr=self.lr,
                    seed=self.seed + k,
                    cpu_budget_s=self._tool_budget_s(c0, n_train[k:]),
                    on_epoch=callback,
                )
                self.weights.append((coefs, intercepts))
                hists.append(hist)
                for _ in range(hist["epochs_run"], self.epochs):  # the CPU budget ran out first: the bar goes on
                    self._step(f"{TOOLS[k]} network done")
                log.info("%s network: %d epochs in %.0f s CPU", TOOLS[k], hist["epochs_run"], hist["cpu_s"])
        self.scalers = {key: np.array(vals) for key, vals in scalers.items()}
        self.info.update(
            epochs_run=[h["epochs_run"] for h in hists],
            best_epoch=[h["best_epoch"] for h in hists],
            best_val_loss=[h["best_val_loss"] for h in hists],
            fit_s=time.perf_counter() - t0,
            fit_cpu_s=time.process_time() - c0,
            val_loss=[h["val_loss"] for h in hists],
            hidden=list(self.hidden),
            n_train=int(sum(n_train)),
            n_val=int(is_val.sum()),
        )
        return self

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = check_inputs(tool_xyz, camera_xyz, tool)
        out = np.empty((len(tool_xyz), 4))
        for k, (coefs, intercepts) in enumerate(self.weights):
            m = tool == k
            if not m.any():
                continue
            X = (np.c_[tool_xyz[m], camera_xyz[m]] - self.scalers["x_mean"][k]) / self.scalers["x_scale"][k]
            out[m] = mlp_forward(coefs, intercepts, X) * self.scalers["y_scale"][k] + self.scalers["y_mean"][k]
        return out.reshape(-1, 2, 2)

    def get_state(self):
        arrays = dict(self.scalers)
        for k, (coefs, intercepts) in enumerate(self.weights):
            for i, (W, b) in enumerate(zip(coefs, intercepts)):
                arrays[f"net{k}_W{i}"], arrays[f"net{k}_b{i}"] = W, b
        info = {key: val for key, val in self.info.items() if key != "val_loss"}  # curves stay in memory
        meta = {
            "hidden": list(self.hidden),
            "latency_frames": self.latency_frames,
            "validation": self.validation,
            "info": info,
        }
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(hidden=meta.get("hidden", ()), latency_frames=meta.get("latency_frames", 0.0))
        m.scalers = {k: np.asarray(arrays[k], float) for k in ("x_mean", "x_scale", "y_mean", "y_scale")}
        for k in range(len(TOOLS)):
            n = sum(1 for key in arrays if key.startswith(f"net{k}_W"))
            if n == 0:
                raise RalpmrError(f"network weights net{k}_W* missing from the model file")
            m.weights.append(
                (
                    [np.asarray(arrays[f"net{k}_W{i}"], np.float32) for i in range(n)],
                    [np.asarray(arrays[f"net{k}_b{i}"], np.float32) for i in range(n)],
                )
            )
        m.info = meta.get("info", {})
        return m
