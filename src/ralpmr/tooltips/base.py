"""The interface every tool-tip projection model implements, and the (latency-shifted) inputs it is fed.

A model maps, per tool, the tip position (mm, in the tool arm's base frame) and
the endoscope (ECM) tip position (mm, in the ECM base frame) to the tip's pixel
in the left and the right image, ``(N, 2, 2)`` as ``[camera, xy]``.  Its state is
a JSON-able ``meta`` dict plus named numpy arrays, so it can be saved without
pickle (see :mod:`ralpmr.tooltips.projector`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from ..errors import RalpmrError
from .data import TOOLS, Samples, ToolTipRecording, samples

# --------------------------------------------------------------------------- inputs


def kinematics_at(rec: ToolTipRecording, frames, latency_frames: float = 0.0):
    """Kinematics interpolated ``latency_frames`` before each frame (causal, clamped at the start).

    Returns
    -------
    tool_xyz : ndarray (N, 2, 3)
    camera_xyz : ndarray (N, 3)
    """
    t = np.asarray(frames, dtype=float) - float(latency_frames)
    t = np.clip(t, 0.0, rec.n_frames - 1.0)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, rec.n_frames - 1)
    w = t - i0
    tool = rec.tool_xyz_mm[i0] * (1 - w)[:, None, None] + rec.tool_xyz_mm[i1] * w[:, None, None]
    cam = rec.camera_xyz_mm[i0] * (1 - w)[:, None] + rec.camera_xyz_mm[i1] * w[:, None]
    return tool, cam


def aligned_samples(rec: ToolTipRecording, frames=None, latency_frames: float = 0.0) -> Samples:
    """Labelled samples whose inputs are the kinematics ``latency_frames`` before each image."""
    s = samples(rec, frames)
    if latency_frames == 0.0:
        return s
    tool, cam = kinematics_at(rec, s.frame, latency_frames)
    return Samples(s.frame, s.tool, tool[np.arange(len(s)), s.tool], cam, s.pixels, s.n_skipped)


# --------------------------------------------------------------------------- base


class ProjectionModel(ABC):
    """Common interface: ``fit(rec, frames)``, ``predict(tool_xyz, camera_xyz, tool)``, state I/O."""

    method = ""

    def __init__(self):
        self.latency_frames = 0.0
        self.info: dict = {}
        #: called with a name after each unit of :meth:`fit` (an epoch, a solve): a progress bar's tick
        self.on_step: Callable[[str], None] | None = None

    def fit_units(self) -> int:
        """How many times :meth:`fit` calls :attr:`on_step` (the length of its progress bar)."""
        return 0

    def _step(self, name: str) -> None:
        if self.on_step is not None:
            self.on_step(name)

    @abstractmethod
    def fit(self, rec: ToolTipRecording, frames) -> ProjectionModel:
        """Fit on the labelled samples of *frames*; returns self."""

    @abstractmethod
    def predict(self, tool_xyz, camera_xyz, tool) -> np.ndarray:
        """Pixels ``(N, 2, 2)`` = ``[camera (left, right), (x, y)]`` for aligned kinematics."""

    def predict_frames(self, rec: ToolTipRecording, frames):
        """Predict the labelled samples of *frames*, feeding the kinematics the model expects.

        Returns ``(samples, predicted_pixels)``; the inputs are taken
        ``latency_frames`` before each image (only the past of the stream is used).
        """
        s = aligned_samples(rec, frames, self.latency_frames)
        return s, self.predict(s.tool_xyz, s.camera_xyz, s.tool)

    # state: a JSON-able dict and named arrays (no pickle)
    @abstractmethod
    def get_state(self) -> tuple[dict, dict]:
        """``(json-able metadata, named arrays)`` that :meth:`from_state` restores."""

    @classmethod
    @abstractmethod
    def from_state(cls, meta: dict, arrays: dict) -> ProjectionModel:
        """Rebuild a fitted model from :meth:`get_state`'s output."""


def check_inputs(tool_xyz, camera_xyz, tool):
    tool_xyz = np.atleast_2d(np.asarray(tool_xyz, dtype=float))
    camera_xyz = np.atleast_2d(np.asarray(camera_xyz, dtype=float))
    camera_xyz = np.broadcast_to(camera_xyz, tool_xyz.shape)
    tool = np.broadcast_to(np.asarray(tool, dtype=int), tool_xyz.shape[:1])
    if tool_xyz.shape[-1] != 3:
        raise RalpmrError(f"tool_xyz must have 3 columns (x, y, z mm), got shape {tool_xyz.shape}")
    if np.any((tool < 0) | (tool >= len(TOOLS))):
        raise RalpmrError(f"tool index must be 0 ({TOOLS[0]}) or 1 ({TOOLS[1]})")
    return tool_xyz, camera_xyz, tool
