"""``hybrid``: ``pinhole-sync`` plus a per-tool kernel ridge regression of what the physics misses."""

from __future__ import annotations

import time

import numpy as np
from sklearn.kernel_ridge import KernelRidge
from sklearn.metrics import make_scorer
from sklearn.metrics.pairwise import rbf_kernel
from sklearn.model_selection import GridSearchCV, GroupKFold
from threadpoolctl import threadpool_limits

from .base import ProjectionModel, check_inputs
from .data import TOOLS
from .pinhole import PinholeModel

# --------------------------------------------------------------------------- hybrid


def _median_pair_error(y_true, y_pred) -> float:
    """Median Euclidean error over (sample, camera) of 4-column ``[lx, ly, rx, ry]`` pixel targets."""
    return float(np.median(np.linalg.norm((np.asarray(y_true) - y_pred).reshape(-1, 2, 2), axis=-1)))


class HybridModel(ProjectionModel):
    """``pinhole-sync`` plus a kernel ridge regression of its residual, per tool.

    The residual model's inputs are the standardised tool and camera
    positions; its width and ridge are chosen by scikit-learn's
    ``GridSearchCV`` over ``KernelRidge`` with ``GroupKFold`` on 10 s blocks of
    training frames (so a fold never validates on the neighbours of its
    training frames), scored by the median pixel error; with too little
    evidence it shrinks to the physics.
    """

    method = "hybrid"
    GAMMAS = (0.05, 0.2, 0.8)
    ALPHAS = (0.1, 1.0, 10.0)
    CV_FOLDS = 5
    CV_BLOCK_FRAMES = 100
    #: residuals beyond this (px) are gross label errors: clipped before regressing
    CLIP_PX = 40.0

    def __init__(self, base: PinholeModel | None = None, max_nfev: int = 200):
        super().__init__()
        self.base = base
        self.max_nfev = max_nfev
        self.kr: dict = {}

    def _base(self) -> PinholeModel:
        if self.base is None:
            self.base = PinholeModel(fit_latency=True, max_nfev=self.max_nfev)
        return self.base

    def fit_units(self) -> int:
        base = self._base()
        return (0 if "n_train" in base.info else base.fit_units()) + len(TOOLS)

    def fit(self, rec, frames):
        t0 = time.perf_counter()
        self.base = self._base()
        if "n_train" not in self.base.info:  # not fitted yet (a fitted base may be shared)
            self.base.on_step = self.on_step
            self.base.fit(rec, frames)
        self.latency_frames = self.base.latency_frames
        s, pred = self.base.predict_frames(rec, frames)
        resid = np.clip((s.pixels - pred).reshape(-1, 4), -self.CLIP_PX, self.CLIP_PX)
        X = np.c_[s.tool_xyz, s.camera_xyz]
        arrays, chosen = {}, []
        search = GridSearchCV(
            KernelRidge(kernel="rbf"),
            {"gamma": list(self.GAMMAS), "alpha": list(self.ALPHAS)},
            scoring=make_scorer(_median_pair_error, greater_is_better=False),
            cv=GroupKFold(n_splits=self.CV_FOLDS),
        )
        with threadpool_limits(1):
            for k in range(len(TOOLS)):
                mk = s.tool == k
                mu, sd = X[mk].mean(0), X[mk].std(0) + 1e-9
                Z = (X[mk] - mu) / sd
                search.fit(Z, resid[mk], groups=s.frame[mk] // self.CV_BLOCK_FRAMES)
                best = search.best_estimator_
                arrays.update(
                    {
                        f"kr{k}_Z": Z,
                        f"kr{k}_coef": best.dual_coef_,
                        f"kr{k}_mean": mu,
                        f"kr{k}_scale": sd,
                        f"kr{k}_gamma": np.array(best.gamma),
                    }
                )
                chosen.append({**search.best_params_, "cv_median_px": -float(search.best_score_)})
                self._step(f"{TOOLS[k]} kernel ridge")
        self.kr = arrays
        self.info.update(base=self.base.info, kernel_ridge=chosen, fit_s=time.perf_counter() - t0)
        return self

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = check_inputs(tool_xyz, camera_xyz, tool)
        out = self.base.predict(tool_xyz, camera_xyz, tool).reshape(-1, 4)
        X = np.c_[tool_xyz, camera_xyz]
        for k in range(len(TOOLS)):
            m = tool == k
            if not m.any():
                continue
            Z = (X[m] - self.kr[f"kr{k}_mean"]) / self.kr[f"kr{k}_scale"]
            out[m] += rbf_kernel(Z, self.kr[f"kr{k}_Z"], gamma=float(self.kr[f"kr{k}_gamma"])) @ self.kr[f"kr{k}_coef"]
        return out.reshape(-1, 2, 2)

    def get_state(self):
        bmeta, barrays = self.base.get_state()
        return {"base": bmeta, "latency_frames": self.latency_frames, "info": self.info}, {**barrays, **self.kr}

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(base=PinholeModel.from_state(meta["base"], arrays))
        m.latency_frames = m.base.latency_frames
        m.kr = {k: np.asarray(v) for k, v in arrays.items() if k.startswith("kr")}
        m.info = meta.get("info", {})
        return m
